// Configuration (flags, config file, the loopback rule), keys (files, authorized-keys
// parsing, User-Id roles) and the bounded stats.
#include <sys/stat.h>

#include <fstream>
#include <sstream>

#include <gtest/gtest.h>

#include "server/auth.h"
#include "server/config.h"
#include "server/stats.h"
#include "tests/server/server_test_util.h"

namespace traceflow::server {
namespace {

using traceflow::server::testing::TempDir;

Command Parse(std::vector<std::string> args, std::string* err_text = nullptr) {
  args.insert(args.begin(), "tracebank-server");
  std::vector<const char*> argv;
  for (const std::string& a : args) argv.push_back(a.c_str());
  std::ostringstream out, err;
  Command c = ParseCommandLine(static_cast<int>(argv.size()), argv.data(), out, err);
  if (err_text != nullptr) *err_text = err.str();
  return c;
}

TEST(ConfigTest, LoopbackEndpoints) {
  EXPECT_TRUE(IsLoopbackEndpoint("tcp://127.0.0.1:5555"));
  EXPECT_TRUE(IsLoopbackEndpoint("tcp://127.0.0.1:*"));
  EXPECT_TRUE(IsLoopbackEndpoint("tcp://127.3.2.1:80"));
  EXPECT_TRUE(IsLoopbackEndpoint("tcp://[::1]:5555"));
  EXPECT_FALSE(IsLoopbackEndpoint("tcp://0.0.0.0:5555"));
  EXPECT_FALSE(IsLoopbackEndpoint("tcp://*:5555"));
  EXPECT_FALSE(IsLoopbackEndpoint("tcp://10.0.0.1:5555"));
  EXPECT_FALSE(IsLoopbackEndpoint("tcp://eth0:5555"));
  EXPECT_FALSE(IsLoopbackEndpoint("tcp://localhost:5555"));  // names are not trusted
  EXPECT_FALSE(IsLoopbackEndpoint("tcp://127.0.0.1.evil.com:5555"));
  EXPECT_FALSE(IsLoopbackEndpoint("tcp://[::]:5555"));
  EXPECT_FALSE(IsLoopbackEndpoint("ipc:///tmp/x"));
  EXPECT_FALSE(IsLoopbackEndpoint("127.0.0.1:5555"));
}

TEST(ConfigTest, FlagsDefaultsAndErrors) {
  Command c = Parse({"--db", "x.db"});
  ASSERT_EQ(c.kind, Command::Kind::kServe);
  EXPECT_EQ(c.config.bind, "tcp://127.0.0.1:5555");
  EXPECT_EQ(c.config.max_request_bytes, 64u << 20);
  EXPECT_EQ(c.config.socket_max_message_bytes(), 128u << 20);
  EXPECT_EQ(c.config.default_deadline_ms, 30000u);

  c = Parse({"--db", "x.db", "--threads", "3", "--max-request-bytes", "2MiB", "--log-level", "debug"});
  ASSERT_EQ(c.kind, Command::Kind::kServe);
  EXPECT_EQ(c.config.threads, 3);
  EXPECT_EQ(c.config.max_request_bytes, 2u << 20);
  EXPECT_EQ(c.config.log_level, "debug");

  std::string err;
  EXPECT_EQ(Parse({"--db", "x.db", "--bogus"}, &err).exit_code, 2);
  EXPECT_EQ(Parse({"--db", "x.db", "--threads", "zero"}).exit_code, 2);
  EXPECT_EQ(Parse({"--db", "x.db", "--threads", "0"}).exit_code, 2);
  EXPECT_EQ(Parse({"--db", "x.db", "--log-level", "loud"}).exit_code, 2);
  c = Parse({}, &err);
  EXPECT_EQ(c.kind, Command::Kind::kExit);
  EXPECT_EQ(c.exit_code, 2);
  EXPECT_NE(err.find("--db"), std::string::npos) << err;
  EXPECT_EQ(Parse({"--help"}).exit_code, 0);
  EXPECT_EQ(Parse({"--help"}).kind, Command::Kind::kExit);
}

TEST(ConfigTest, SearchOptionsReachTheEngine) {
  Command c = Parse({"--db", "x.db"});
  ASSERT_EQ(c.kind, Command::Kind::kServe);
  bank::TraceBankOptions o = c.config.bank_options();
  EXPECT_TRUE(o.gate_screening);
  EXPECT_EQ(o.search_batch, 4);
  EXPECT_GE(o.search_slots, 1);  // 0 on the command line = the machine's cores
  EXPECT_GT(c.config.threads, o.search_slots);  // room for searches to queue and combine

  c = Parse({"--db", "x.db", "--gate-screening", "false", "--search-slots", "3", "--search-batch", "8"});
  ASSERT_EQ(c.kind, Command::Kind::kServe);
  o = c.config.bank_options();
  EXPECT_FALSE(o.gate_screening);
  EXPECT_EQ(o.search_slots, 3);
  EXPECT_EQ(o.search_batch, 8);

  EXPECT_EQ(bank::TraceBankOptions{}.gate_screen_format, bank::ScreenFormat::kAuto);
  EXPECT_EQ(Parse({"--db", "x.db"}).config.bank_options().gate_screen_format, bank::ScreenFormat::kAuto);
  EXPECT_EQ(Parse({"--db", "x.db", "--gate-screen-format", "int8"}).config.bank_options().gate_screen_format,
            bank::ScreenFormat::kInt8);
  EXPECT_EQ(Parse({"--db", "x.db", "--gate-screen-format", "bf16"}).config.bank_options().gate_screen_format,
            bank::ScreenFormat::kBf16);
  EXPECT_EQ(Parse({"--db", "x.db", "--gate-screen-format", "fp8"}).exit_code, 2);
  EXPECT_EQ(Parse({"--db", "x.db", "--search-batch", "0"}).exit_code, 2);
  EXPECT_EQ(Parse({"--db", "x.db", "--search-batch", "17"}).exit_code, 2);
  EXPECT_EQ(Parse({"--db", "x.db", "--search-slots", "-1"}).exit_code, 2);
}

TEST(ConfigTest, TraceCacheIsAQuarterOfTheMemoryUnlessSet) {
  Command c = Parse({"--db", "x.db"});
  ASSERT_EQ(c.kind, Command::Kind::kServe);
  EXPECT_EQ(c.config.trace_cache_mib, 0u);
  const std::uint64_t limit = MemoryLimitBytes();
  EXPECT_GE(limit, std::uint64_t{64} << 20);
  EXPECT_EQ(c.config.bank_options().trace_cache_bytes, std::max<std::uint64_t>(limit / 4, std::uint64_t{64} << 20));
  c = Parse({"--db", "x.db", "--trace-cache-mib", "1536"});
  ASSERT_EQ(c.kind, Command::Kind::kServe);
  EXPECT_EQ(c.config.bank_options().trace_cache_bytes, std::size_t{1536} << 20);

  // The cgroup files: v2 "max" and v1's page-rounded 2^63 mean no limit.
  EXPECT_EQ(ParseCgroupMemoryLimit("max\n"), std::nullopt);
  EXPECT_EQ(ParseCgroupMemoryLimit("9223372036854771712\n"), std::nullopt);
  EXPECT_EQ(ParseCgroupMemoryLimit("2147483648\n"), std::uint64_t{2147483648});
  EXPECT_EQ(ParseCgroupMemoryLimit("536870912"), std::uint64_t{536870912});
  EXPECT_EQ(ParseCgroupMemoryLimit(""), std::nullopt);
  EXPECT_EQ(ParseCgroupMemoryLimit("12 MB"), std::nullopt);
  EXPECT_EQ(ParseCgroupMemoryLimit("-1"), std::nullopt);
}

TEST(ConfigTest, StoreReadersReachTheStore) {
  Command c = Parse({"--db", "x.db"});
  ASSERT_EQ(c.kind, Command::Kind::kServe);
  EXPECT_GE(c.config.bank_options().store.read_connections, 1);  // 0 = the machine's cores
  c = Parse({"--db", "x.db", "--store-readers", "5"});
  ASSERT_EQ(c.kind, Command::Kind::kServe);
  EXPECT_EQ(c.config.bank_options().store.read_connections, 5);
  std::string err;
  EXPECT_EQ(Parse({"--db", "x.db", "--store-readers", "-1"}, &err).exit_code, 2);
  EXPECT_NE(err.find("--store-readers"), std::string::npos) << err;
  EXPECT_EQ(Parse({"--db", "x.db", "--store-readers", "65"}).exit_code, 2);
}

TEST(ConfigTest, NonLoopbackBindNeedsKeysOrInsecure) {
  std::string err;
  Command c = Parse({"--db", "x.db", "--bind", "tcp://0.0.0.0:5555"}, &err);
  EXPECT_EQ(c.kind, Command::Kind::kExit);
  EXPECT_EQ(c.exit_code, 2);
  EXPECT_NE(err.find("refusing to bind"), std::string::npos) << err;
  EXPECT_EQ(Parse({"--db", "x.db", "--bind", "tcp://0.0.0.0:5555", "--insecure"}).kind, Command::Kind::kServe);
  EXPECT_EQ(Parse({"--db", "x.db", "--bind", "tcp://0.0.0.0:5555", "--curve-secret-key", "s.key",
                   "--curve-authorized-keys", "keys"})
                .kind,
            Command::Kind::kServe);
  // Half a Curve configuration is an error even on loopback.
  EXPECT_EQ(Parse({"--db", "x.db", "--curve-secret-key", "s.key"}).exit_code, 2);
}

TEST(ConfigTest, HealthSubcommandNeedsNoDbAndTakesClientKeys) {
  Command c = Parse({"health"});
  ASSERT_EQ(c.kind, Command::Kind::kHealth);
  EXPECT_EQ(c.health.endpoint, "tcp://127.0.0.1:5555");
  EXPECT_EQ(c.health.timeout_ms, 2000);
  EXPECT_TRUE(c.health.curve_server_key_file.empty());

  // --curve-secret-key after `health` is the probe's key, not the server's.
  c = Parse({"health", "--endpoint", "tcp://10.0.0.5:7000", "--timeout-ms", "250", "--curve-server-key", "s.pub",
             "--curve-secret-key", "p.key"});
  ASSERT_EQ(c.kind, Command::Kind::kHealth);
  EXPECT_EQ(c.health.endpoint, "tcp://10.0.0.5:7000");
  EXPECT_EQ(c.health.timeout_ms, 250);
  EXPECT_EQ(c.health.curve_server_key_file, "s.pub");
  EXPECT_EQ(c.health.curve_secret_key_file, "p.key");
  EXPECT_TRUE(c.health.curve_public_key_file.empty());
  EXPECT_TRUE(c.config.curve_secret_key_file.empty());

  std::string err;
  c = Parse({"health", "--curve-secret-key", "p.key"}, &err);
  EXPECT_EQ(c.kind, Command::Kind::kExit);
  EXPECT_EQ(c.exit_code, 2);
  EXPECT_NE(err.find("--curve-server-key"), std::string::npos) << err;
  EXPECT_EQ(Parse({"health", "--timeout-ms", "-1"}).exit_code, 2);
  EXPECT_EQ(Parse({"health", "--db", "x.db"}).exit_code, 2);  // a server flag is not a probe flag
  EXPECT_EQ(Parse({"health", "--help"}).exit_code, 0);
}

TEST(ConfigTest, ConfigFileAndFlagsOverrideIt) {
  TempDir dir;
  const std::string path = dir.File("server.toml");
  std::ofstream(path) << "# tracebank-server\ndb = \"/data/bank.db\"\nthreads = 6\nlog-level = \"warn\"\n"
                         "default-deadline-ms = 500\ninsecure = true\nbind = \"tcp://0.0.0.0:7000\"\n";
  Command c = Parse({"--config", path, "--threads", "2"});
  ASSERT_EQ(c.kind, Command::Kind::kServe);
  EXPECT_EQ(c.config.db_path, "/data/bank.db");
  EXPECT_EQ(c.config.threads, 2);
  EXPECT_EQ(c.config.log_level, "warn");
  EXPECT_EQ(c.config.default_deadline_ms, 500u);
  EXPECT_TRUE(c.config.insecure);
  EXPECT_EQ(Parse({"--config", dir.File("missing.toml")}).exit_code, 2);
}

TEST(ConfigTest, Keygen) {
  TempDir dir;
  const std::string prefix = dir.File("client");
  Command c = Parse({"keygen", "--out", prefix});
  ASSERT_EQ(c.kind, Command::Kind::kKeygen);
  EXPECT_EQ(c.keygen_prefix, prefix);
  if (!zmq_has("curve")) GTEST_SKIP() << "libzmq without Curve";
  ASSERT_TRUE(WriteKeyPair(prefix, false).ok());
  struct stat st {};
  ASSERT_EQ(::stat((prefix + ".key").c_str(), &st), 0);
  EXPECT_EQ(st.st_mode & 0777, 0600u);
  EXPECT_EQ(WriteKeyPair(prefix, false).code(), StatusCode::kAlreadyExists);
  auto secret = ReadZ85KeyFile(prefix + ".key", "secret-key");
  auto pub = ReadZ85KeyFile(prefix + ".pub", "public-key");
  ASSERT_TRUE(secret.ok() && pub.ok());
  char derived[41] = {};
  ASSERT_EQ(zmq_curve_public(derived, secret->c_str()), 0);
  EXPECT_EQ(std::string(derived), *pub);  // the pair belongs together
  ASSERT_TRUE(WriteKeyPair(prefix, true).ok());
  EXPECT_NE(*ReadZ85KeyFile(prefix + ".pub", "public-key"), *pub);
}

TEST(AuthTest, KeyFilesBareAndZcert) {
  TempDir dir;
  char pub[41], sec[41];
  if (zmq_curve_keypair(pub, sec) != 0) GTEST_SKIP() << "libzmq without Curve";
  std::ofstream(dir.File("bare")) << "  " << sec << "\n\n";
  std::ofstream(dir.File("zcert")) << "#   ZeroMQ CURVE **Secret** Certificate\nmetadata\ncurve\n    public-key = \""
                                   << pub << "\"\n    secret-key = \"" << sec << "\"\n";
  std::ofstream(dir.File("junk")) << "not a key\n";
  EXPECT_EQ(*ReadZ85KeyFile(dir.File("bare"), "secret-key"), sec);
  EXPECT_EQ(*ReadZ85KeyFile(dir.File("zcert"), "secret-key"), sec);
  EXPECT_EQ(*ReadZ85KeyFile(dir.File("zcert"), "public-key"), pub);
  EXPECT_EQ(ReadZ85KeyFile(dir.File("junk"), "secret-key").status().code(), StatusCode::kNotFound);
  EXPECT_EQ(ReadZ85KeyFile(dir.File("absent"), "secret-key").status().code(), StatusCode::kNotFound);
}

TEST(AuthTest, AuthorizedKeysFile) {
  char a[41], b[41], s[41];
  if (zmq_curve_keypair(a, s) != 0) GTEST_SKIP() << "libzmq without Curve";
  ASSERT_EQ(zmq_curve_keypair(b, s), 0);
  const std::string text = std::string("# role key name\n\nadmin ") + a + " ops  # the operator\n  reader " + b + "\n";
  auto keys = ParseAuthorizedKeys(text);
  ASSERT_TRUE(keys.ok()) << keys.status().ToString();
  ASSERT_EQ(keys->size(), 2u);
  EXPECT_EQ((*keys)[0].role, Role::kAdmin);
  EXPECT_EQ((*keys)[0].name, "ops");
  EXPECT_EQ((*keys)[1].role, Role::kReader);
  EXPECT_EQ((*keys)[1].name, std::string(b).substr(0, 8));
  EXPECT_EQ(UserIdFor((*keys)[0]), "admin:ops");
  EXPECT_EQ(RoleFromUserId("admin:ops"), Role::kAdmin);
  EXPECT_EQ(RoleFromUserId("reader:x"), Role::kReader);
  EXPECT_FALSE(RoleFromUserId("root:x").has_value());
  EXPECT_FALSE(RoleFromUserId("").has_value());

  auto bad = ParseAuthorizedKeys(std::string("admin ") + a + "\nwriter " + b + "\n");
  EXPECT_EQ(bad.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(bad.status().message().find("line 2"), std::string::npos) << bad.status().message();
  EXPECT_FALSE(ParseAuthorizedKeys("reader tooshort\n").ok());
  EXPECT_FALSE(ParseAuthorizedKeys(std::string("reader ") + a + "\nadmin " + a + "\n").ok());  // twice
  EXPECT_FALSE(ParseAuthorizedKeys(std::string("reader ") + a + " name extra\n").ok());
  EXPECT_TRUE(ParseAuthorizedKeys("# nobody\n").ok());
}

TEST(AuthTest, HashInsideAKeyIsAZ85Digit) {
  // '#' is the last Z85 digit: a key may hold it anywhere but first.
  std::string with_hash;
  char pub[41], sec[41];
  for (int i = 0; i < 2000 && with_hash.empty(); ++i) {
    if (zmq_curve_keypair(pub, sec) != 0) GTEST_SKIP() << "libzmq without Curve";
    if (std::string_view(pub).find('#') != std::string_view::npos) with_hash = pub;
  }
  ASSERT_FALSE(with_hash.empty());
  ASSERT_EQ(zmq_curve_keypair(pub, sec), 0);
  const std::string other = pub;
  auto keys = ParseAuthorizedKeys("# comment\nreader " + with_hash + " bot #trailing comment\nadmin " + other +
                                  " # no name\n");
  ASSERT_TRUE(keys.ok()) << keys.status().ToString();
  ASSERT_EQ(keys->size(), 2u);
  EXPECT_EQ((*keys)[0].public_key, with_hash);
  EXPECT_EQ((*keys)[0].name, "bot");
  EXPECT_EQ((*keys)[1].public_key, other);
  EXPECT_EQ((*keys)[1].name, other.substr(0, 8));
}

TEST(StatsTest, PercentilesOverABoundedWindow) {
  ServerStats stats({"m"}, 100);
  for (int i = 1; i <= 100; ++i) stats.Record("m", StatusCode::kOk, i * 1000);
  auto snap = stats.Snapshot();
  ASSERT_EQ(snap.size(), 1u);
  EXPECT_EQ(snap[0].requests, 100u);
  EXPECT_DOUBLE_EQ(snap[0].p50_ms, 50.0);
  EXPECT_DOUBLE_EQ(snap[0].p90_ms, 90.0);
  EXPECT_DOUBLE_EQ(snap[0].p99_ms, 99.0);
  EXPECT_DOUBLE_EQ(snap[0].max_ms, 100.0);
  // 100 fast requests push the slow ones out of the window; max stays.
  for (int i = 0; i < 100; ++i) stats.Record("m", i % 10 == 0 ? StatusCode::kNotFound : StatusCode::kOk, 10);
  snap = stats.Snapshot();
  EXPECT_DOUBLE_EQ(snap[0].p99_ms, 0.01);
  EXPECT_DOUBLE_EQ(snap[0].max_ms, 100.0);
  EXPECT_EQ(snap[0].errors_by_code.at("NOT_FOUND"), 10u);
  EXPECT_EQ(snap[0].errors_by_code.size(), 1u);
  // Unknown names share one entry: memory does not grow with what clients send.
  for (int i = 0; i < 1000; ++i) stats.Record("junk" + std::to_string(i), StatusCode::kUnimplemented, 5);
  snap = stats.Snapshot();
  ASSERT_EQ(snap.size(), 2u);
  EXPECT_EQ(snap[0].method, std::string(kUnknownMethod));
  EXPECT_EQ(snap[0].requests, 1000u);
}

TEST(StatsTest, StagesAreKeptPerMethodWithMeansOverAnySpan) {
  ServerStats stats({"traceflow.v1.TraceBank/Retrieve", "traceflow.v1.TraceBank/Health"}, 4);
  EXPECT_TRUE(stats.StageSnapshots().empty());
  // Full and short method names are the same stage; unknown methods and stages are dropped.
  stats.RecordStage("traceflow.v1.TraceBank/Retrieve", "queue", 1000);
  stats.RecordStage("Retrieve", "queue", 3000);
  stats.RecordStage("Retrieve", "engine.total", 5000);
  stats.RecordStage("Health", "queue", 200);
  stats.RecordStage("Health", "engine.total", 7);   // Health has no engine stages
  stats.RecordStage("Retrieve", "no-such-stage", 7);
  stats.RecordStage("Nope", "queue", 7);
  stats.RecordStage("Retrieve", std::string(200, 'x'), 7);  // longer than any stage name
  auto snap = stats.StageSnapshots();
  ASSERT_EQ(snap.size(), 3u);
  EXPECT_EQ(snap[0].stage, "Retrieve.queue");  // by method (the order given), then by stage
  EXPECT_EQ(snap[0].count, 2u);
  EXPECT_DOUBLE_EQ(snap[0].mean_ms, 2.0);
  EXPECT_DOUBLE_EQ(snap[0].total_ms, 4.0);
  EXPECT_DOUBLE_EQ(snap[0].max_ms, 3.0);
  EXPECT_EQ(snap[1].stage, "Retrieve.engine.total");
  EXPECT_EQ(snap[2].stage, "Health.queue");
  EXPECT_DOUBLE_EQ(snap[2].p50_ms, 0.2);
  // The window keeps the latest 4; count, total and max cover everything since start.
  for (int i = 0; i < 4; ++i) stats.RecordStage("Retrieve", "queue", 10);
  snap = stats.StageSnapshots();
  EXPECT_EQ(snap[0].count, 6u);
  EXPECT_DOUBLE_EQ(snap[0].p99_ms, 0.01);
  EXPECT_DOUBLE_EQ(snap[0].mean_ms, 0.01);
  EXPECT_DOUBLE_EQ(snap[0].total_ms, 4.04);
  EXPECT_DOUBLE_EQ(snap[0].max_ms, 3.0);
  stats.RecordStage("Retrieve", "queue", -5);  // a clock step backwards counts as 0
  EXPECT_DOUBLE_EQ(stats.StageSnapshots()[0].total_ms, 4.04);
}

TEST(StatsTest, NearestRank) {
  std::vector<std::int64_t> v;
  EXPECT_EQ(NearestRankQuantile(v, 0.5), 0);
  v = {5};
  EXPECT_EQ(NearestRankQuantile(v, 0.99), 5);
  v = {4, 1, 3, 2};
  EXPECT_EQ(NearestRankQuantile(v, 0.5), 2);
  EXPECT_EQ(NearestRankQuantile(v, 1.0), 4);
}

}  // namespace
}  // namespace traceflow::server
