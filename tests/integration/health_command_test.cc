// `tracebank-server health` end to end: the real binary probing the real server (plain and
// CurveZMQ with keys made by `tracebank-server keygen`), a dead endpoint, and a scripted
// server that answers but is not SERVING. Asserts exit codes, the printed line, and that a
// probe of a dead endpoint ends within its timeout.
#include <algorithm>
#include <chrono>
#include <fstream>
#include <regex>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <zmq.h>

#include "tests/client/fake_server.h"
#include "tests/server/server_process.h"
#include "tests/server/server_test_util.h"

namespace traceflow::server {
namespace {

using namespace traceflow::server::testing;  // NOLINT
using std::chrono::milliseconds;

struct ProbeRun {
  int rc = -1;
  std::string output;  // stdout and stderr together
  milliseconds elapsed{0};
};

// Runs `tracebank-server health ARGS...` to completion (20 s at most).
ProbeRun RunHealth(const TempDir& dir, const std::vector<std::string>& args) {
  static int serial = 0;
  const std::string log = dir.File("health-" + std::to_string(++serial) + ".log");
  std::vector<std::string> argv = {TRACEFLOW_SERVER_BINARY, "health"};
  argv.insert(argv.end(), args.begin(), args.end());
  ProbeRun run;
  const auto t0 = std::chrono::steady_clock::now();
  run.rc = RunToExit(argv, log);
  run.elapsed = std::chrono::duration_cast<milliseconds>(std::chrono::steady_clock::now() - t0);
  run.output = ReadFile(log);
  return run;
}

// The one line printed for a SERVING server at `endpoint`.
::testing::AssertionResult IsServingLine(const std::string& output, const std::string& endpoint) {
  const std::regex line("SERVING version [0-9]+\\.[0-9]+\\.[0-9]+ uptime [0-9]+ s at (.*)\n");
  std::smatch m;
  if (!std::regex_match(output, m, line)) return ::testing::AssertionFailure() << "output: '" << output << "'";
  if (m[1] != endpoint) return ::testing::AssertionFailure() << "endpoint '" << m[1] << "' != '" << endpoint << "'";
  return ::testing::AssertionSuccess();
}

std::string Trimmed(std::string s) {
  while (!s.empty() && (s.back() == '\n' || s.back() == ' ')) s.pop_back();
  return s;
}

std::size_t Lines(const std::string& s) { return static_cast<std::size_t>(std::count(s.begin(), s.end(), '\n')); }

TEST(HealthCommand, HelpListsTheFlags) {
  TempDir dir;
  const ProbeRun run = RunHealth(dir, {"--help"});
  EXPECT_EQ(run.rc, 0) << run.output;
  for (const char* flag : {"--endpoint", "--timeout-ms", "--curve-server-key", "--curve-public-key",
                           "--curve-secret-key", "tcp://127.0.0.1:5555", "2000"}) {
    EXPECT_NE(run.output.find(flag), std::string::npos) << flag << " missing from:\n" << run.output;
  }
}

TEST(HealthCommand, BadUsageExitsTwo) {
  TempDir dir;
  ProbeRun run = RunHealth(dir, {"--curve-server-key", dir.File("server.pub")});
  EXPECT_EQ(run.rc, 2) << run.output;
  EXPECT_NE(run.output.find("Curve needs both --curve-server-key"), std::string::npos) << run.output;
  run = RunHealth(dir, {"--timeout-ms", "0"});
  EXPECT_EQ(run.rc, 2) << run.output;
  EXPECT_NE(run.output.find("--timeout-ms must be in"), std::string::npos) << run.output;
  run = RunHealth(dir, {"--no-such-flag"});
  EXPECT_EQ(run.rc, 2) << run.output;
}

TEST(HealthCommand, LiveServerExitsZeroAndPrintsOneLine) {
  TempDir dir;
  ServerProcess server(dir.path().string());
  ASSERT_TRUE(server.Start({"--threads", "1"}));
  const ProbeRun run = RunHealth(dir, {"--endpoint", server.endpoint()});
  EXPECT_EQ(run.rc, 0) << run.output;
  EXPECT_TRUE(IsServingLine(run.output, server.endpoint()));
  EXPECT_NE(run.output.find(std::string("version ") + "0.1.0"), std::string::npos) << run.output;
}

TEST(HealthCommand, DeadEndpointExitsOneWithinItsTimeout) {
  TempDir dir;
  std::string endpoint;
  {
    ServerProcess server(dir.path().string());
    ASSERT_TRUE(server.Start({"--threads", "1"}));
    endpoint = server.endpoint();
    ASSERT_EQ(server.Stop(), 0);  // the port was just freed: nothing listens there now
  }
  const ProbeRun run = RunHealth(dir, {"--endpoint", endpoint, "--timeout-ms", "500"});
  EXPECT_EQ(run.rc, 1) << run.output;
  EXPECT_EQ(Lines(run.output), 1u) << run.output;
  EXPECT_NE(run.output.find("tracebank-server health: unhealthy: UNAVAILABLE"), std::string::npos) << run.output;
  EXPECT_NE(run.output.find("no reply within 500 ms"), std::string::npos) << run.output;
  EXPECT_NE(run.output.find(endpoint), std::string::npos) << run.output;
  // The whole process, start-up included, ends soon after the 500 ms budget.
  EXPECT_GE(run.elapsed, milliseconds(450));
  EXPECT_LT(run.elapsed, milliseconds(500 + 1500)) << run.elapsed.count() << " ms";
}

TEST(HealthCommand, ServerThatIsNotServingExitsOne) {
  TempDir dir;
  ::traceflow::testing::FakeServer fake([](const v1::RequestEnvelope& request, int) {
    v1::HealthReply reply;
    reply.set_status("DRAINING");
    reply.set_server_version("9.9.9");
    return ::traceflow::testing::Answer(request, reply);
  });
  const ProbeRun run = RunHealth(dir, {"--endpoint", fake.endpoint(), "--timeout-ms", "1000"});
  EXPECT_EQ(run.rc, 1) << run.output;
  EXPECT_EQ(Lines(run.output), 1u) << run.output;
  EXPECT_NE(run.output.find("unhealthy: UNAVAILABLE: not serving"), std::string::npos) << run.output;
  EXPECT_NE(run.output.find("status 'DRAINING'"), std::string::npos) << run.output;
  EXPECT_EQ(fake.count("Health"), 1);
}

class HealthCommandCurve : public ::testing::Test {
 protected:
  void SetUp() override {
    if (!zmq_has("curve")) GTEST_SKIP() << "libzmq without Curve";
    const std::string log = dir_.File("keygen.log");
    for (const char* who : {"server", "probe", "stranger"}) {
      ASSERT_EQ(RunToExit({TRACEFLOW_SERVER_BINARY, "keygen", "--out", dir_.File(who)}, log), 0) << ReadFile(log);
    }
    std::ofstream(dir_.File("authorized_keys")) << "reader " << Trimmed(ReadFile(dir_.File("probe.pub"))) << " probe\n";
    ASSERT_TRUE(server_.Start({"--curve-secret-key", dir_.File("server.key"), "--curve-authorized-keys",
                               dir_.File("authorized_keys"), "--threads", "1"}));
  }

  // Probe flags with `server` as the server key and `client` as this probe's key pair.
  std::vector<std::string> Flags(const std::string& server, const std::string& client, bool with_public = true) {
    std::vector<std::string> f = {"--endpoint", server_.endpoint(), "--timeout-ms", "1000",
                                  "--curve-server-key", dir_.File(server + ".pub"),
                                  "--curve-secret-key", dir_.File(client + ".key")};
    if (with_public) {
      f.push_back("--curve-public-key");
      f.push_back(dir_.File(client + ".pub"));
    }
    return f;
  }

  TempDir dir_;
  ServerProcess server_{dir_.path().string()};
};

TEST_F(HealthCommandCurve, CorrectKeysExitZero) {
  ProbeRun run = RunHealth(dir_, Flags("server", "probe"));
  EXPECT_EQ(run.rc, 0) << run.output << ReadFile(server_.log());
  EXPECT_TRUE(IsServingLine(run.output, server_.endpoint()));
  // The public key is optional: derived from the secret key.
  run = RunHealth(dir_, Flags("server", "probe", /*with_public=*/false));
  EXPECT_EQ(run.rc, 0) << run.output;
  EXPECT_TRUE(IsServingLine(run.output, server_.endpoint()));
}

// The server drops a handshake it cannot open without a word; the client library reports a
// server that drops every connection during the Curve handshake as UNAUTHENTICATED.
TEST_F(HealthCommandCurve, WrongServerKeyExitsOne) {
  const ProbeRun run = RunHealth(dir_, Flags("stranger", "probe"));
  EXPECT_EQ(run.rc, 1) << run.output;
  EXPECT_EQ(Lines(run.output), 1u) << run.output;
  EXPECT_EQ(run.output.rfind("tracebank-server health: unhealthy: UNAUTHENTICATED: ", 0), 0u) << run.output;
  EXPECT_NE(run.output.find("no reply within 1000 ms"), std::string::npos) << run.output;
  EXPECT_NE(run.output.find("during the CurveZMQ handshake: check the server's public key"), std::string::npos)
      << run.output;
  EXPECT_LT(run.elapsed, milliseconds(1000 + 1500)) << run.elapsed.count() << " ms";
}

TEST_F(HealthCommandCurve, UnknownClientKeyIsUnauthenticated) {
  const ProbeRun run = RunHealth(dir_, Flags("server", "stranger"));
  EXPECT_EQ(run.rc, 1) << run.output;
  EXPECT_EQ(Lines(run.output), 1u) << run.output;
  EXPECT_NE(run.output.find("tracebank-server health: unhealthy: UNAUTHENTICATED"), std::string::npos)
      << run.output;
  EXPECT_NE(run.output.find("rejected this client's CurveZMQ credentials"), std::string::npos) << run.output;
}

TEST_F(HealthCommandCurve, NoKeysGetNoReply) {
  const ProbeRun run = RunHealth(dir_, {"--endpoint", server_.endpoint(), "--timeout-ms", "500"});
  EXPECT_EQ(run.rc, 1) << run.output;
  EXPECT_EQ(Lines(run.output), 1u) << run.output;
  EXPECT_EQ(run.output.rfind("tracebank-server health: unhealthy: ", 0), 0u) << run.output;
  EXPECT_NE(run.output.find("no reply within 500 ms"), std::string::npos) << run.output;
}

TEST_F(HealthCommandCurve, MissingKeyFileExitsOneNamingIt) {
  std::vector<std::string> flags = Flags("server", "probe", /*with_public=*/false);
  flags[7] = dir_.File("absent.key");
  const ProbeRun run = RunHealth(dir_, flags);
  EXPECT_EQ(run.rc, 1) << run.output;
  EXPECT_NE(run.output.find("unhealthy: NOT_FOUND: cannot read Curve key file " + dir_.File("absent.key")),
            std::string::npos)
      << run.output;
}

}  // namespace
}  // namespace traceflow::server
