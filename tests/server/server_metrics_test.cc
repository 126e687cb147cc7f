// /metrics (server/metrics.h, server/metrics_http.h): the text format's escaping and
// histogram lines, the stats' counters by code and latency bucket, the --metrics-* options,
// and a real tracebank-server child scraped over loopback before and after requests sent
// with the C++ client; the scrape is checked with a strict parser of the text format.
// With TRACEFLOW_METRICS_DUMP_DIR set, the end-to-end test also writes its two scrapes and
// the requests it sent there, for tests/server/metrics_format_test.py (the reference
// parser, prometheus_client).
#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <fstream>
#include <limits>
#include <map>
#include <optional>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "client/trace_bank_client.h"
#include "proto/tensor_codec.h"
#include "bank/trace_bank.h"
#include "bank/trace_store.h"
#include "server/config.h"
#include "server/metrics.h"
#include "server/metrics_http.h"
#include "server/stats.h"
#include "tests/server/server_process.h"
#include "tests/server/server_test_util.h"

// Last: its <resolv.h> defines `_res`, which breaks Eigen headers included after it.
#include <httplib.h>

namespace traceflow::server {
namespace {

using namespace std::chrono_literals;
using testing::TempDir;

// ---- a strict parser of the text format 0.0.4 ------------------------------------------

struct Exposition {
  std::map<std::string, std::string> types;  // family name -> counter / gauge / histogram / ...
  // Series key `name{a="x",b="y"}` (labels in the order written, unescaped) -> value.
  std::map<std::string, double> samples;
  std::vector<std::string> order;  // series keys in the order written
};

bool IsNameChar(char c, bool first) {
  return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || c == '_' || c == ':' || (!first && c >= '0' && c <= '9');
}

// Reads a metric or label name at `s[pos]`; empty when there is none.
std::string ReadName(const std::string& s, std::size_t& pos) {
  const std::size_t start = pos;
  while (pos < s.size() && IsNameChar(s[pos], pos == start)) ++pos;
  return s.substr(start, pos - start);
}

double ParseValue(const std::string& v, bool* ok) {
  *ok = true;
  if (v == "+Inf") return std::numeric_limits<double>::infinity();
  if (v == "-Inf") return -std::numeric_limits<double>::infinity();
  if (v == "NaN") return std::numeric_limits<double>::quiet_NaN();
  std::size_t used = 0;
  double d = 0;
  try {
    d = std::stod(v, &used);
  } catch (...) {
    used = 0;
  }
  *ok = !v.empty() && used == v.size();
  return d;
}

// The family a sample name belongs to: itself, or a histogram's name_bucket/_sum/_count.
std::string FamilyOf(const Exposition& e, const std::string& sample) {
  if (e.types.count(sample) != 0) return sample;
  for (const char* suffix : {"_bucket", "_sum", "_count"}) {
    const std::string s(suffix);
    if (sample.size() > s.size() && sample.compare(sample.size() - s.size(), s.size(), s) == 0) {
      const std::string base = sample.substr(0, sample.size() - s.size());
      auto it = e.types.find(base);
      if (it != e.types.end() && (it->second == "histogram" || it->second == "summary")) return base;
    }
  }
  return "";
}

// Parses `text`; an error names the first line that breaks the format.
::testing::AssertionResult ParseExposition(const std::string& text, Exposition* out) {
  if (!text.empty() && text.back() != '\n') return ::testing::AssertionFailure() << "the text does not end in \\n";
  std::istringstream in(text);
  std::string line;
  int n = 0;
  while (std::getline(in, line)) {
    ++n;
    auto fail = [&](const std::string& why) {
      return ::testing::AssertionFailure() << "line " << n << " (" << line << "): " << why;
    };
    if (line.empty()) continue;
    if (line[0] == '#') {
      std::istringstream words(line);
      std::string hash, kind, name;
      words >> hash >> kind >> name;
      if (hash != "#") return fail("a comment starts with '# '");
      if (kind == "TYPE") {
        std::string type, extra;
        words >> type;
        if (words >> extra) return fail("TYPE has extra words");
        if (type != "counter" && type != "gauge" && type != "histogram" && type != "summary" && type != "untyped") {
          return fail("unknown type");
        }
        if (out->types.count(name) != 0) return fail("second TYPE line of a family");
        out->types[name] = type;
      } else if (kind == "HELP") {
        if (name.empty()) return fail("HELP without a name");
      }
      continue;
    }
    std::size_t pos = 0;
    const std::string name = ReadName(line, pos);
    if (name.empty()) return fail("no metric name");
    std::string key = name;
    if (pos < line.size() && line[pos] == '{') {
      ++pos;
      key += '{';
      bool first = true;
      while (true) {
        if (pos >= line.size()) return fail("unterminated label set");
        if (line[pos] == '}') {
          ++pos;
          break;
        }
        if (!first) {
          if (line[pos] != ',') return fail("labels are separated by ','");
          ++pos;
          key += ',';
        }
        first = false;
        const std::string label = ReadName(line, pos);
        if (label.empty()) return fail("no label name");
        if (pos + 1 >= line.size() || line[pos] != '=' || line[pos + 1] != '"') return fail("label=\"value\" expected");
        pos += 2;
        std::string value;
        while (true) {
          if (pos >= line.size()) return fail("unterminated label value");
          const char c = line[pos++];
          if (c == '"') break;
          if (c == '\\') {
            if (pos >= line.size()) return fail("dangling backslash");
            const char esc = line[pos++];
            if (esc == 'n') {
              value += '\n';
            } else if (esc == '\\' || esc == '"') {
              value += esc;
            } else {
              return fail("unknown escape");
            }
          } else {
            value += c;
          }
        }
        key += label + "=\"" + value + "\"";
      }
      key += '}';
    }
    if (pos >= line.size() || line[pos] != ' ') return fail("one space before the value");
    std::string value = line.substr(pos + 1);
    if (const std::size_t sp = value.find(' '); sp != std::string::npos) value = value.substr(0, sp);  // a timestamp
    bool ok = false;
    const double v = ParseValue(value, &ok);
    if (!ok) return fail("the value is not a number");
    if (FamilyOf(*out, name).empty()) return fail("a sample before its family's TYPE line");
    if (out->samples.count(key) != 0) return fail("the series appears twice");
    out->samples[key] = v;
    out->order.push_back(key);
  }
  return ::testing::AssertionSuccess();
}

double Value(const Exposition& e, const std::string& key) {
  auto it = e.samples.find(key);
  return it == e.samples.end() ? std::numeric_limits<double>::quiet_NaN() : it->second;
}

double ValueOr0(const Exposition& e, const std::string& key) {
  auto it = e.samples.find(key);
  return it == e.samples.end() ? 0.0 : it->second;
}

// ---- the text format -------------------------------------------------------------------

TEST(MetricsText, EscapesLabelValuesAndHelp) {
  EXPECT_EQ(EscapeLabelValue("plain"), "plain");
  EXPECT_EQ(EscapeLabelValue("a\"b"), "a\\\"b");
  EXPECT_EQ(EscapeLabelValue("a\\b"), "a\\\\b");
  EXPECT_EQ(EscapeLabelValue("a\nb"), "a\\nb");
  EXPECT_EQ(EscapeLabelValue("\\\"\n"), "\\\\\\\"\\n");
  EXPECT_EQ(EscapeLabelValue("état"), "état");  // UTF-8 stays
  EXPECT_EQ(EscapeHelp("a\\b\nc \"q\""), "a\\\\b\\nc \"q\"");  // quotes stay in HELP

  MetricsWriter w;
  w.Family("x_total", "counter", "Help with a \\ and a\nline feed");
  w.Sample("x_total", {{"bank", "we\"ird\\na\nme"}, {"code", "OK"}}, 3);
  EXPECT_EQ(w.text(),
            "# HELP x_total Help with a \\\\ and a\\nline feed\n"
            "# TYPE x_total counter\n"
            "x_total{bank=\"we\\\"ird\\\\na\\nme\",code=\"OK\"} 3\n");
  Exposition e;
  ASSERT_TRUE(ParseExposition(w.text(), &e));
  EXPECT_EQ(Value(e, "x_total{bank=\"we\"ird\\na\nme\",code=\"OK\"}"), 3);  // unescaped back
}

TEST(MetricsText, FormatsValues) {
  EXPECT_EQ(FormatSampleValue(0), "0");
  EXPECT_EQ(FormatSampleValue(42), "42");
  EXPECT_EQ(FormatSampleValue(18446744073709551615.0), "1.8446744073709552e+19");
  EXPECT_EQ(FormatSampleValue(0.25), "0.25");
  EXPECT_EQ(FormatSampleValue(0.0001), "0.0001");
  EXPECT_EQ(FormatSampleValue(std::numeric_limits<double>::infinity()), "+Inf");
  EXPECT_EQ(FormatSampleValue(-std::numeric_limits<double>::infinity()), "-Inf");
  EXPECT_EQ(FormatSampleValue(std::numeric_limits<double>::quiet_NaN()), "NaN");
}

TEST(MetricsText, HistogramBucketsAreCumulative) {
  const double bounds[] = {0.001, 0.01, 0.1};
  const std::uint64_t counts[] = {1, 0, 2, 3};  // per bucket; the last is above 0.1
  MetricsWriter w;
  w.Family("d_seconds", "histogram", "Durations");
  w.Histogram("d_seconds", {{"method", "Health"}}, bounds, counts, 3, 1.5);
  EXPECT_EQ(w.text(),
            "# HELP d_seconds Durations\n"
            "# TYPE d_seconds histogram\n"
            "d_seconds_bucket{method=\"Health\",le=\"0.001\"} 1\n"
            "d_seconds_bucket{method=\"Health\",le=\"0.01\"} 1\n"
            "d_seconds_bucket{method=\"Health\",le=\"0.1\"} 3\n"
            "d_seconds_bucket{method=\"Health\",le=\"+Inf\"} 6\n"
            "d_seconds_sum{method=\"Health\"} 1.5\n"
            "d_seconds_count{method=\"Health\"} 6\n");
}

TEST(MetricsText, ParserRejectsBrokenLines) {
  const char* broken[] = {
      "# TYPE a counter\na{x=\"1} 1\n",   // unterminated value
      "# TYPE a counter\na{x=\"\\t\"} 1\n",  // unknown escape
      "# TYPE a counter\na 1x\n",          // not a number
      "a 1\n",                             // no TYPE
      "# TYPE a counter\na 1\na 2\n",      // series twice
      "# TYPE a counter\na 1",             // no final line feed
  };
  for (const char* text : broken) {
    Exposition e;
    EXPECT_FALSE(ParseExposition(text, &e)) << text;
  }
}

// ---- the stats' counters ---------------------------------------------------------------

TEST(MetricsStats, CountsEveryReplyByCodeAndLatencyBucket) {
  EXPECT_EQ(LatencyBucket(0), 0u);
  EXPECT_EQ(LatencyBucket(100), 0u);  // le is inclusive
  EXPECT_EQ(LatencyBucket(101), 1u);
  EXPECT_EQ(LatencyBucket(10'000'000), kLatencyBucketsUs.size() - 1);
  EXPECT_EQ(LatencyBucket(10'000'001), kLatencyBucketsUs.size());  // +Inf

  ServerStats stats({"svc/A", "svc/B"});
  stats.Record("svc/A", StatusCode::kOk, 50);
  stats.Record("svc/A", StatusCode::kOk, 3000);
  stats.Record("svc/A", StatusCode::kInvalidArgument, 20'000'000);
  stats.Record("nope", StatusCode::kUnimplemented, -5);  // negative latency counts as 0
  const std::vector<MethodCounters> counters = stats.Counters();
  ASSERT_EQ(counters.size(), 3u);  // "<unknown>", svc/A, svc/B in name order
  EXPECT_EQ(counters[0].method, kUnknownMethod);
  EXPECT_EQ(counters[0].by_code[static_cast<int>(StatusCode::kUnimplemented)], 1u);
  EXPECT_EQ(counters[0].buckets[0], 1u);
  const MethodCounters& a = counters[1];
  EXPECT_EQ(a.method, "svc/A");
  EXPECT_EQ(a.by_code[0], 2u);
  EXPECT_EQ(a.by_code[static_cast<int>(StatusCode::kInvalidArgument)], 1u);
  EXPECT_EQ(a.buckets[0], 1u);
  EXPECT_EQ(a.buckets[LatencyBucket(3000)], 1u);
  EXPECT_EQ(a.buckets.back(), 1u);
  EXPECT_EQ(a.sum_us, 50u + 3000u + 20'000'000u);
  std::uint64_t b_total = 0;
  for (std::uint64_t n : counters[2].buckets) b_total += n;
  EXPECT_EQ(b_total, 0u);
  // GetStats sees the same requests.
  for (const MethodSnapshot& s : stats.Snapshot()) {
    if (s.method == "svc/A") {
      EXPECT_EQ(s.requests, 3u);
    }
  }
}

// ---- the rendering of the server's metrics, in-process -------------------------------

TEST(MetricsRender, CountsStoreFailuresAndShowsEveryBank) {
  TempDir dir;
  auto engine = bank::TraceBank::Open(dir.File("render.db"));
  ASSERT_TRUE(engine.ok()) << engine.status().ToString();
  bank::BankInfo info;
  info.name = "b.1";
  info.key_dim = 4;
  info.action_dim = 2;
  info.anchor_stride = 5;
  ASSERT_TRUE((*engine)->CreateBank(info, "").ok());
  ServerStats stats({"traceflow.v1.TraceBank/Health"});
  stats.Record("traceflow.v1.TraceBank/Health", StatusCode::kOk, 120);

  Exposition first;
  ASSERT_TRUE(ParseExposition(RenderServerMetrics(stats, **engine), &first));
  EXPECT_EQ(Value(first, "tracebank_requests_total{method=\"Health\",code=\"OK\"}"), 1);
  EXPECT_EQ(Value(first, "tracebank_request_duration_seconds_bucket{method=\"Health\",le=\"0.0001\"}"), 0);
  EXPECT_EQ(Value(first, "tracebank_request_duration_seconds_bucket{method=\"Health\",le=\"0.00025\"}"), 1);
  EXPECT_EQ(Value(first, "tracebank_request_duration_seconds_sum{method=\"Health\"}"), 0.00012);
  EXPECT_EQ(Value(first, "tracebank_banks"), 1);
  EXPECT_EQ(Value(first, "tracebank_traces{bank=\"b.1\",outcome=\"success\"}"), 0);
  EXPECT_EQ(first.samples.count("tracebank_request_duration_seconds_count{method=\"<unknown>\"}"), 0u);

  // A file that is no database: opening it fails in SQLite (SQLITE_NOTADB), counted once or more.
  const std::string junk = dir.File("junk.db");
  std::ofstream(junk) << std::string(4096, 'x');
  EXPECT_FALSE(bank::TraceStore::Open(junk).ok());
  Exposition second;
  ASSERT_TRUE(ParseExposition(RenderServerMetrics(stats, **engine), &second));
  EXPECT_GT(Value(second, "tracebank_store_errors_total"), Value(first, "tracebank_store_errors_total"));
}

// ---- the options -----------------------------------------------------------------------

TEST(ClientReports, KeepsTheLatestReportPerClientBoundedAndForgetsSilentOnes) {
  using Clock = ClientReports::Clock;
  ClientReports reports;
  const Clock::time_point t0 = Clock::now();
  v1::ClientReport r;
  r.set_client_id("arm-1/77");
  r.set_breaker(v1::ClientReport::BREAKER_STATE_OPEN);
  r.set_queries(5);
  EXPECT_TRUE(reports.Update(r, t0));
  r.set_breaker(v1::ClientReport::BREAKER_STATE_CLOSED);
  r.set_queries(9);
  EXPECT_TRUE(reports.Update(r, t0 + std::chrono::seconds(2)));
  auto snap = reports.Snapshot(t0 + std::chrono::seconds(5));
  ASSERT_EQ(snap.size(), 1u);
  EXPECT_EQ(snap[0].breaker, v1::ClientReport::BREAKER_STATE_CLOSED);
  EXPECT_EQ(snap[0].queries, 9u);
  EXPECT_DOUBLE_EQ(snap[0].age_s, 3.0);
  // Malformed: ignored and counted, the kept report untouched.
  for (const char* bad : {"", "has space", "quote\"", "tab\t"}) {
    v1::ClientReport b = r;
    b.set_client_id(bad);
    EXPECT_FALSE(reports.Update(b, t0));
  }
  v1::ClientReport long_id = r;
  long_id.set_client_id(std::string(129, 'a'));
  EXPECT_FALSE(reports.Update(long_id, t0));
  v1::ClientReport bad_state = r;
  bad_state.set_breaker(static_cast<v1::ClientReport::BreakerState>(9));
  EXPECT_FALSE(reports.Update(bad_state, t0));
  EXPECT_EQ(reports.ignored(), 6u);
  EXPECT_TRUE(ValidClientId(std::string(128, 'a')));
  EXPECT_TRUE(ValidClientId("host.example-1:5/robot@2_x"));
  // A client silent for longer than kForgetAfter is no longer shown.
  EXPECT_TRUE(reports.Snapshot(t0 + ClientReports::kForgetAfter + std::chrono::seconds(3)).empty());
  // Bounded: the client heard from longest ago makes room for a new one.
  ClientReports full;
  for (std::size_t i = 0; i < ClientReports::kMaxClients; ++i) {
    v1::ClientReport c;
    c.set_client_id("c" + std::to_string(i));
    c.set_breaker(v1::ClientReport::BREAKER_STATE_CLOSED);
    ASSERT_TRUE(full.Update(c, t0 + std::chrono::milliseconds(static_cast<int>(i))));
  }
  v1::ClientReport newcomer;
  newcomer.set_client_id("new");
  ASSERT_TRUE(full.Update(newcomer, t0 + std::chrono::seconds(10)));
  const auto all = full.Snapshot(t0 + std::chrono::seconds(10));
  EXPECT_EQ(all.size(), ClientReports::kMaxClients);
  EXPECT_TRUE(std::none_of(all.begin(), all.end(), [](const auto& e) { return e.client_id == "c0"; }));
  EXPECT_TRUE(std::any_of(all.begin(), all.end(), [](const auto& e) { return e.client_id == "new"; }));
}

TEST(MetricsConfig, ParsesHostAndPort) {
  auto v4 = ParseHostPort("127.0.0.1:9464");
  ASSERT_TRUE(v4.ok());
  EXPECT_EQ(v4->host, "127.0.0.1");
  EXPECT_EQ(v4->port, 9464);
  auto v6 = ParseHostPort("[::1]:0");
  ASSERT_TRUE(v6.ok());
  EXPECT_EQ(v6->host, "::1");
  EXPECT_EQ(v6->port, 0);
  for (const char* bad : {"127.0.0.1", ":9464", "127.0.0.1:", "127.0.0.1:65536", "127.0.0.1:-1", "::1:9464",
                          "[::1:9464", "127.0.0.1:94x"}) {
    EXPECT_FALSE(ParseHostPort(bad).ok()) << bad;
  }
  EXPECT_TRUE(IsLoopbackHost("127.0.0.1"));
  EXPECT_TRUE(IsLoopbackHost("127.3.2.1"));
  EXPECT_TRUE(IsLoopbackHost("::1"));
  EXPECT_TRUE(IsLoopbackHost("[::1]"));
  EXPECT_FALSE(IsLoopbackHost("0.0.0.0"));
  EXPECT_FALSE(IsLoopbackHost("10.0.0.1"));
  EXPECT_FALSE(IsLoopbackHost("localhost"));  // numeric only, as for --bind
}

Command Parse(std::vector<std::string> args, std::string* err_text = nullptr) {
  args.insert(args.begin(), "tracebank-server");
  std::vector<const char*> argv;
  for (const std::string& a : args) argv.push_back(a.c_str());
  std::ostringstream out, err;
  Command cmd = ParseCommandLine(static_cast<int>(argv.size()), argv.data(), out, err);
  if (err_text != nullptr) *err_text = err.str();
  return cmd;
}

TEST(MetricsConfig, RefusesARemoteHostWithoutTheFlag) {
  Command off = Parse({"--db", "x.db"});
  ASSERT_EQ(off.kind, Command::Kind::kServe);
  EXPECT_TRUE(off.config.metrics_bind.empty());  // default: no endpoint

  Command local = Parse({"--db", "x.db", "--metrics-bind", "127.0.0.1:0", "--metrics-port-file", "p"});
  ASSERT_EQ(local.kind, Command::Kind::kServe);
  EXPECT_EQ(local.config.metrics_bind, "127.0.0.1:0");
  EXPECT_EQ(local.config.metrics_port_file, "p");

  std::string err;
  Command remote = Parse({"--db", "x.db", "--metrics-bind", "0.0.0.0:9464"}, &err);
  EXPECT_EQ(remote.kind, Command::Kind::kExit);
  EXPECT_EQ(remote.exit_code, 2);
  EXPECT_NE(err.find("--metrics-allow-remote"), std::string::npos) << err;

  Command allowed = Parse({"--db", "x.db", "--metrics-bind", "0.0.0.0:9464", "--metrics-allow-remote"});
  EXPECT_EQ(allowed.kind, Command::Kind::kServe);
  EXPECT_TRUE(allowed.config.metrics_allow_remote);

  EXPECT_EQ(Parse({"--db", "x.db", "--metrics-bind", "127.0.0.1"}).exit_code, 2);
  EXPECT_EQ(Parse({"--db", "x.db", "--metrics-port-file", "p"}).exit_code, 2);  // no bind
}

TEST(MetricsConfig, ReadsTheTomlKeys) {
  TempDir dir;
  const std::string toml = dir.path().string() + "/server.toml";
  {
    std::ofstream out(toml);
    out << "db = \"x.db\"\nmetrics-bind = \"[::1]:9464\"\nmetrics-port-file = \"port\"\n";
  }
  Command cmd = Parse({"--config", toml});
  ASSERT_EQ(cmd.kind, Command::Kind::kServe);
  EXPECT_EQ(cmd.config.metrics_bind, "[::1]:9464");
  EXPECT_EQ(cmd.config.metrics_port_file, "port");
}

// ---- the HTTP endpoint in-process --------------------------------------------------------

TEST(MetricsHttp, ServesMetricsAndNothingElse) {
  TempDir dir;
  MetricsHttpOptions options;
  options.port_file = dir.path().string() + "/port";
  auto server = MetricsHttpServer::Start(options, [] { return std::string("# TYPE up gauge\nup 1\n"); });
  ASSERT_TRUE(server.ok()) << server.status().ToString();
  const int port = (*server)->port();
  ASSERT_GT(port, 0);
  EXPECT_EQ(process::ReadFile(options.port_file), std::to_string(port) + "\n");

  httplib::Client http("127.0.0.1", port);
  http.set_connection_timeout(5, 0);
  http.set_read_timeout(5, 0);
  auto res = http.Get("/metrics");
  ASSERT_TRUE(res) << httplib::to_string(res.error());
  EXPECT_EQ(res->status, 200);
  EXPECT_EQ(res->get_header_value("Content-Type"), kMetricsContentType);
  EXPECT_EQ(res->body, "# TYPE up gauge\nup 1\n");
  auto other = http.Get("/");
  ASSERT_TRUE(other);
  EXPECT_EQ(other->status, 404);
  auto post = http.Post("/metrics", "", "text/plain");
  ASSERT_TRUE(post);
  EXPECT_NE(post->status, 200);

  // The same port again is refused while it is taken.
  MetricsHttpOptions same;
  same.port = port;
  EXPECT_EQ(MetricsHttpServer::Start(same, [] { return std::string(); }).status().code(), StatusCode::kUnavailable);
  (*server)->Stop();
  (*server)->Stop();  // idempotent
}

// ---- the real server ---------------------------------------------------------------------

std::optional<int> WaitForPort(const std::string& path, std::chrono::milliseconds timeout) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < end) {
    const std::string text = process::ReadFile(path);
    if (!text.empty() && text.back() == '\n') return std::stoi(text);
    std::this_thread::sleep_for(5ms);
  }
  return std::nullopt;
}

// The requests the end-to-end test sends, as (method, code, count).
struct Sent {
  std::string method;
  std::string code;
  int count;
};

TEST(MetricsEndpoint, CountersMoveWithTheRequestsSent) {
  TempDir dir;
  testing::ServerProcess server(dir.path().string());
  const std::string port_file = dir.path().string() + "/metrics_port";
  ASSERT_TRUE(server.Start({"--threads", "2", "--metrics-bind", "127.0.0.1:0", "--metrics-port-file", port_file}));
  const std::optional<int> port = WaitForPort(port_file, 20s);
  ASSERT_TRUE(port.has_value()) << process::ReadFile(server.log());
  EXPECT_NE(process::ReadFile(server.log()).find("metrics on http://127.0.0.1:" + std::to_string(*port) + "/metrics"),
            std::string::npos);

  httplib::Client http("127.0.0.1", *port);
  http.set_connection_timeout(5, 0);
  http.set_read_timeout(10, 0);
  auto scrape = [&](std::string* text) -> ::testing::AssertionResult {
    auto res = http.Get("/metrics");
    if (!res) return ::testing::AssertionFailure() << "GET /metrics: " << httplib::to_string(res.error());
    if (res->status != 200) return ::testing::AssertionFailure() << "GET /metrics: " << res->status;
    if (res->get_header_value("Content-Type").rfind("text/plain; version=0.0.4", 0) != 0) {
      return ::testing::AssertionFailure() << "Content-Type " << res->get_header_value("Content-Type");
    }
    *text = res->body;
    return ::testing::AssertionSuccess();
  };
  std::string before_text, after_text;
  ASSERT_TRUE(scrape(&before_text));

  client::ClientOptions options;
  options.endpoint = server.endpoint();
  options.deadline = 10s;
  options.retries = 0;  // a retried call would count twice
  auto created = client::TraceBankClient::Create(options);
  ASSERT_TRUE(created.ok()) << created.status().ToString();
  client::TraceBankClient& c = *created;
  const std::vector<Sent> sent = {{"Health", "OK", 3},
                                  {"GetInfo", "OK", 1},
                                  {"CreateBank", "OK", 1},
                                  {"CreateBank", "INVALID_ARGUMENT", 1},
                                  {"Retrieve", "OK", 2}};
  for (int i = 0; i < 3; ++i) ASSERT_TRUE(c.Health().ok());
  ASSERT_TRUE(c.GetInfo(v1::GetInfoRequest()).ok());
  v1::CreateBankRequest bank;
  bank.set_name("metrics-bank");
  bank.set_key_dim(4);
  bank.set_action_dim(2);
  ASSERT_TRUE(c.CreateBank(bank).ok());
  v1::CreateBankRequest invalid = bank;
  invalid.set_name("another");
  invalid.set_action_dim(0);
  const auto refused = c.CreateBank(invalid);
  ASSERT_FALSE(refused.ok());
  EXPECT_EQ(refused.status().code(), StatusCode::kInvalidArgument);
  // A sidecar's report rides on a Retrieve; a malformed one is ignored, its Retrieve answered.
  v1::RetrieveRequest query;
  query.set_bank("metrics-bank");
  proto::EncodeTensor(std::vector<float>{1, 0, 0, 0}, {4}, query.mutable_token());
  query.set_scope(v1::SCOPE_WHOLE_BANK);
  v1::ClientReport* report = query.mutable_report();
  report->set_client_id("robot-7/1234");
  report->set_breaker(v1::ClientReport::BREAKER_STATE_HALF_OPEN);
  report->set_breaker_trips(3);
  report->set_breaker_skips(5);
  report->set_queries(40);
  report->set_guided(30);
  auto answered = c.Retrieve(query);
  ASSERT_TRUE(answered.ok()) << answered.status().ToString();
  report->set_client_id("not a valid id");
  ASSERT_TRUE(c.Retrieve(query).ok());
  ASSERT_TRUE(scrape(&after_text));

  Exposition before, after;
  ASSERT_TRUE(ParseExposition(before_text, &before)) << before_text;
  ASSERT_TRUE(ParseExposition(after_text, &after)) << after_text;
  EXPECT_EQ(after.types["tracebank_requests_total"], "counter");
  EXPECT_EQ(after.types["tracebank_request_duration_seconds"], "histogram");
  EXPECT_EQ(after.types["tracebank_open_sessions"], "gauge");
  for (const Sent& s : sent) {
    const std::string key = "tracebank_requests_total{method=\"" + s.method + "\",code=\"" + s.code + "\"}";
    EXPECT_EQ(ValueOr0(after, key) - ValueOr0(before, key), s.count) << key;
  }
  // Nothing else moved: the total over every series is the requests sent.
  double moved = 0;
  for (const auto& [key, v] : after.samples) {
    if (key.rfind("tracebank_requests_total{", 0) == 0) moved += v - ValueOr0(before, key);
  }
  EXPECT_EQ(moved, 8);
  EXPECT_EQ(after.types["tracebank_sidecar_breaker_state"], "gauge");
  EXPECT_EQ(after.types["tracebank_sidecar_breaker_trips_total"], "counter");
  const std::string client = "client=\"robot-7/1234\"";
  EXPECT_EQ(Value(after, "tracebank_sidecar_breaker_state{" + client + ",state=\"half_open\"}"), 1);
  EXPECT_EQ(Value(after, "tracebank_sidecar_breaker_state{" + client + ",state=\"closed\"}"), 0);
  EXPECT_EQ(Value(after, "tracebank_sidecar_breaker_state{" + client + ",state=\"open\"}"), 0);
  EXPECT_EQ(Value(after, "tracebank_sidecar_breaker_trips_total{" + client + "}"), 3);
  EXPECT_EQ(Value(after, "tracebank_sidecar_breaker_skips_total{" + client + "}"), 5);
  EXPECT_EQ(Value(after, "tracebank_sidecar_queries_total{" + client + "}"), 40);
  EXPECT_EQ(Value(after, "tracebank_sidecar_guided_queries_total{" + client + "}"), 30);
  EXPECT_GE(Value(after, "tracebank_sidecar_report_age_seconds{" + client + "}"), 0);
  EXPECT_EQ(Value(after, "tracebank_sidecar_reports_ignored_total"), 1);
  EXPECT_EQ(before.samples.count("tracebank_sidecar_queries_total{" + client + "}"), 0u);

  // Each method's histogram: cumulative buckets in order, +Inf = _count = its request count.
  for (const std::string method : {"Health", "GetInfo", "CreateBank", "Retrieve"}) {
    const std::string labels = "{method=\"" + method + "\"";
    double previous = 0, last = -1;
    int buckets = 0;
    for (const std::string& key : after.order) {
      if (key.rfind("tracebank_request_duration_seconds_bucket" + labels + ",le=", 0) != 0) continue;
      const double v = after.samples.at(key);
      EXPECT_GE(v, previous) << key;
      previous = v;
      last = v;
      ++buckets;
      if (key.find("le=\"+Inf\"") != std::string::npos) break;
    }
    EXPECT_EQ(buckets, static_cast<int>(kLatencyBucketsUs.size()) + 1) << method;
    const double count = Value(after, "tracebank_request_duration_seconds_count" + labels + "}");
    EXPECT_EQ(last, count) << method;
    double requests = 0;
    for (const auto& [key, v] : after.samples) {
      if (key.rfind("tracebank_requests_total" + labels + ",code=", 0) == 0) requests += v;
    }
    EXPECT_EQ(count, requests) << method;
    EXPECT_GE(Value(after, "tracebank_request_duration_seconds_sum" + labels + "}"), 0) << method;
  }
  EXPECT_EQ(Value(after, "tracebank_request_duration_seconds_count{method=\"Health\"}") -
                Value(before, "tracebank_request_duration_seconds_count{method=\"Health\"}"),
            3);
  EXPECT_EQ(Value(after, "tracebank_banks"), 1);
  EXPECT_EQ(Value(after, "tracebank_anchors{bank=\"metrics-bank\",outcome=\"success\"}"), 0);
  EXPECT_EQ(Value(after, "tracebank_anchors{bank=\"metrics-bank\",outcome=\"failure\"}"), 0);
  EXPECT_EQ(Value(after, "tracebank_open_sessions"), 0);
  EXPECT_EQ(Value(after, "tracebank_malformed_requests_total"), 0);
  EXPECT_EQ(Value(after, "tracebank_late_reads_total"), Value(after, "tracebank_late_reads_total"));  // present
  EXPECT_EQ(Value(after, "tracebank_store_errors_total"), 0);
  EXPECT_GE(Value(after, "tracebank_uptime_seconds"), 0);

  auto missing = http.Get("/other");
  ASSERT_TRUE(missing);
  EXPECT_EQ(missing->status, 404);
  auto below = http.Get("/metrics/x");
  ASSERT_TRUE(below);
  EXPECT_EQ(below->status, 404);

  if (const char* dump = std::getenv("TRACEFLOW_METRICS_DUMP_DIR"); dump != nullptr && *dump != '\0') {
    std::ofstream(std::string(dump) + "/before.txt") << before_text;
    std::ofstream(std::string(dump) + "/after.txt") << after_text;
    std::ofstream sent_file(std::string(dump) + "/sent.txt");
    for (const Sent& s : sent) sent_file << s.method << ' ' << s.code << ' ' << s.count << '\n';
  }
  EXPECT_EQ(server.Stop(), 0) << process::ReadFile(server.log());
}

TEST(MetricsEndpoint, ATakenPortStopsTheStart) {
  TempDir dir;
  auto taken = MetricsHttpServer::Start(MetricsHttpOptions{}, [] { return std::string(); });
  ASSERT_TRUE(taken.ok()) << taken.status().ToString();
  const std::string endpoint_file = dir.File("endpoint"), log = dir.File("server.log");
  const int rc = testing::RunToExit({TRACEFLOW_SERVER_BINARY, "--db", dir.File("bank.db"), "--bind",
                                     "tcp://127.0.0.1:*", "--endpoint-file", endpoint_file, "--metrics-bind",
                                     "127.0.0.1:" + std::to_string((*taken)->port())},
                                    log);
  EXPECT_EQ(rc, 1) << process::ReadFile(log);
  EXPECT_NE(process::ReadFile(log).find("cannot start the metrics endpoint"), std::string::npos);
  EXPECT_EQ(process::ReadFile(endpoint_file), "");  // the ROUTER never started
}

}  // namespace
}  // namespace traceflow::server
