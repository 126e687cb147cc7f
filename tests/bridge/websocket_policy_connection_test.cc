// WebSocketPolicyConnection against a policy server written in the test from SPEC §11's wire
// format alone (fake_openpi_server.py: Python websockets + msgpack, /usr/bin/python3, on a
// free loopback port): the metadata frame, the request's traceflow/* keys and arrays, reply
// decoding, a text-frame error, a slow reply that never blocks Submit/TryTakeReply, and
// reconnecting with backoff after the server is killed and restarted on the same port.
#include "client/bridge/websocket_policy_connection.h"

#include <gtest/gtest.h>

#include <chrono>
#include <fstream>
#include <memory>
#include <sstream>
#include <string>
#include <thread>

#include "common/process/child_process.h"
#include "tests/support/temp_dir.h"

namespace traceflow::bridge {
namespace {

using namespace std::chrono_literals;
using traceflow::testing::TempDir;

// The fake server as a child process; its stdout goes to a log file, where it announces
// "port N" once it listens.
class FakeServer {
 public:
  explicit FakeServer(std::string log) : log_(std::move(log)) {}
  // Starts on `port` (0 = free); returns the port it listens on, or -1.
  // `mode` "refuse" makes it refuse every request (a text frame, then close).
  int Start(int port = 0, const std::string& mode = "") {
    process::SpawnOptions options;
    options.argv = {"/usr/bin/python3", std::string(TRACEFLOW_SOURCE_DIR) + "/tests/bridge/fake_openpi_server.py",
                    std::to_string(port)};
    if (!mode.empty()) options.argv.push_back(mode);
    options.log_path = log_;
    options.truncate_log = true;
    if (!child_.Start(options).ok()) return -1;
    int announced = -1;
    const Status ready = process::WaitUntilReady(
        child_,
        [&] {
          std::ifstream in(log_);
          std::string word;
          return in >> word >> announced && word == "port" && announced > 0;
        },
        20s, 20ms);
    return ready.ok() ? announced : -1;
  }
  void Kill() { child_.Kill(); }

 private:
  std::string log_;
  process::ChildProcess child_;  // killed when the test ends
};

ChunkRequest MakeRequest(std::uint64_t seq, int n_exec) {
  ChunkRequest r;
  r.seq = seq;
  r.episode = "ep-ws";
  r.task = "packing";
  r.guidance = "on";
  r.n_exec = n_exec;
  r.row_dim = 3;
  for (int i = 0; i < n_exec * 3; ++i) r.executed.push_back(0.5f);
  r.observation.Array("observation/x", ObservationArray::Dtype::kFloat32, {2}).f32 = {0.25f, 0.5f};
  r.observation.Array("observation/image", ObservationArray::Dtype::kUint8, {2, 2, 3}).u8.assign(12, 7);
  r.observation.SetInt("observation/step", 3);
  r.observation.SetString("prompt", "pack the fruits");
  return r;
}

bool WaitReply(WebSocketPolicyConnection& c, ChunkReply* reply, std::chrono::milliseconds timeout) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < end) {
    if (c.TryTakeReply(reply)) return true;
    std::this_thread::sleep_for(1ms);
  }
  return false;
}

// The fake server on a free port and a started connection to it.
struct FakeDeployment {
  explicit FakeDeployment(WebSocketPolicyOptions o = {}) : dir("bridge-ws"), server((dir.path() / "server.log").string()) {
    port = server.Start();
    o.uri = "ws://127.0.0.1:" + std::to_string(port);
    connection = std::make_unique<WebSocketPolicyConnection>(o);
  }
  TempDir dir;
  FakeServer server;
  int port = -1;
  std::unique_ptr<WebSocketPolicyConnection> connection;
};

TEST(WebSocketPolicyConnection, SpeaksTheOpenpiProtocolWithTraceflowKeys) {
  FakeDeployment setup;
  ASSERT_GT(setup.port, 0);
  WebSocketPolicyConnection& c = *setup.connection;
  ASSERT_TRUE(c.Start().ok());
  ASSERT_TRUE(c.WaitConnected(10.0)) << c.last_error();
  EXPECT_EQ(c.generation(), 1u);
  const PolicyMetadata meta = c.metadata();
  EXPECT_TRUE(meta.traceflow);
  EXPECT_EQ(meta.action_horizon, 4);
  EXPECT_EQ(meta.action_dim, 3);
  EXPECT_EQ(meta.bank, "fake");

  ASSERT_TRUE(c.Submit(MakeRequest(5, 2)).ok());
  ChunkReply reply;
  ASSERT_TRUE(WaitReply(c, &reply, 5000ms));
  ASSERT_TRUE(reply.status.ok()) << reply.status.ToString();
  EXPECT_EQ(reply.seq, 5u);
  ASSERT_EQ(reply.horizon, 4);
  ASSERT_EQ(reply.row_dim, 3);
  EXPECT_FLOAT_EQ(reply.actions[0], 2.0f);  // n_exec
  EXPECT_FLOAT_EQ(reply.actions[1], 3.0f);  // sum of the 2 × 3 executed values 0.5
  EXPECT_FLOAT_EQ(reply.actions[2], 3.0f);  // observation/x, /image, /step
  EXPECT_FLOAT_EQ(reply.actions[3], 1.0f);  // traceflow/episode is a str
  EXPECT_FLOAT_EQ(reply.actions[4], 1.0f);  // prompt
  EXPECT_FLOAT_EQ(reply.actions[5], 0.25f);
  EXPECT_EQ(reply.episode_id, 100);
  EXPECT_TRUE(reply.guided);
  EXPECT_EQ(reply.reason, "ok");
  EXPECT_DOUBLE_EQ(reply.retrieval_ms, 1.5);
  EXPECT_EQ(reply.success_windows, 1);
  EXPECT_EQ(reply.failure_windows, 0);
  EXPECT_GT(reply.latency_ms, 0.0);

  ChunkRequest end = MakeRequest(6, 1);
  end.end_episode = true;
  ASSERT_TRUE(c.Submit(end).ok());
  ASSERT_TRUE(WaitReply(c, &reply, 5000ms));
  EXPECT_TRUE(reply.status.ok());
  EXPECT_EQ(reply.seq, 6u);
  EXPECT_EQ(reply.horizon, 0);  // a control reply carries no actions
  EXPECT_EQ(reply.episode_id, 100);
}

TEST(WebSocketPolicyConnection, SlowRepliesNeverBlockAndErrorsReconnect) {
  FakeDeployment setup;
  ASSERT_GT(setup.port, 0);
  WebSocketPolicyConnection& c = *setup.connection;
  ASSERT_TRUE(c.Start().ok());
  ASSERT_TRUE(c.WaitConnected(10.0)) << c.last_error();

  ChunkRequest slow = MakeRequest(1, 0);
  slow.observation.Array("observation/delay_ms", ObservationArray::Dtype::kFloat32, {1}).f32[0] = 300.0f;
  const auto t0 = std::chrono::steady_clock::now();
  ASSERT_TRUE(c.Submit(slow).ok());
  ChunkReply reply;
  EXPECT_FALSE(c.TryTakeReply(&reply));
  EXPECT_LT(std::chrono::steady_clock::now() - t0, 50ms);  // neither call waited on the server
  ASSERT_TRUE(WaitReply(c, &reply, 5000ms));
  EXPECT_GE(reply.latency_ms, 290.0);

  // A failing request: a text frame, then the server closes; the connection comes back.
  ChunkRequest bad = MakeRequest(2, 0);
  bad.observation.Array("observation/fail", ObservationArray::Dtype::kFloat32, {1});
  ASSERT_TRUE(c.Submit(bad).ok());
  ASSERT_TRUE(WaitReply(c, &reply, 5000ms));
  EXPECT_FALSE(reply.status.ok());
  EXPECT_NE(reply.status.message().find("the policy failed"), std::string::npos);
  const auto until = std::chrono::steady_clock::now() + 5s;
  while (c.generation() < 2 && std::chrono::steady_clock::now() < until) std::this_thread::sleep_for(5ms);
  EXPECT_EQ(c.generation(), 2u);
  EXPECT_TRUE(c.WaitConnected(5.0));
}

TEST(WebSocketPolicyConnection, ReconnectsWithBackoffAfterTheServerRestarts) {
  WebSocketPolicyOptions options;
  options.backoff_initial_s = 0.02;
  options.backoff_max_s = 0.2;
  FakeDeployment setup(options);
  ASSERT_GT(setup.port, 0);
  const int port = setup.port;
  FakeServer& server = setup.server;
  WebSocketPolicyConnection& c = *setup.connection;
  ASSERT_TRUE(c.Start().ok());
  ASSERT_TRUE(c.WaitConnected(10.0));
  server.Kill();
  const auto until = std::chrono::steady_clock::now() + 5s;
  while (c.connected() && std::chrono::steady_clock::now() < until) std::this_thread::sleep_for(5ms);
  EXPECT_FALSE(c.connected());
  EXPECT_EQ(c.Submit(MakeRequest(1, 0)).code(), StatusCode::kFailedPrecondition);
  std::this_thread::sleep_for(400ms);
  EXPECT_GE(c.failed_attempts(), 2u);  // it kept trying, backing off
  ASSERT_EQ(server.Start(port), port);
  ASSERT_TRUE(c.WaitConnected(10.0)) << c.last_error();
  EXPECT_EQ(c.generation(), 2u);
  ASSERT_TRUE(c.Submit(MakeRequest(9, 0)).ok());
  ChunkReply reply;
  ASSERT_TRUE(WaitReply(c, &reply, 5000ms));
  EXPECT_TRUE(reply.status.ok());
  EXPECT_EQ(reply.seq, 9u);
}

// A server that accepts every connection and refuses every request: the connection backs
// off between attempts as it does for connection failures (the handshake succeeding does
// not reset the backoff; only a good reply does) and counts the refused requests. Before,
// it reconnected at once after each refusal: a request per tick, a reconnect per tick.
TEST(WebSocketPolicyConnection, BacksOffOnRepeatedRequestFailures) {
  WebSocketPolicyOptions options;
  options.backoff_initial_s = 0.05;
  options.backoff_max_s = 0.4;
  TempDir dir("bridge-ws-refuse");
  FakeServer server((dir.path() / "server.log").string());
  const int port = server.Start(0, "refuse");
  ASSERT_GT(port, 0);
  options.uri = "ws://127.0.0.1:" + std::to_string(port);
  WebSocketPolicyConnection c(options);
  ASSERT_TRUE(c.Start().ok());
  ASSERT_TRUE(c.WaitConnected(10.0)) << c.last_error();
  // A control loop at 50 Hz: it submits whenever connected, for 1.5 s (75 ticks).
  std::uint64_t seq = 0, refused = 0;
  ChunkReply reply;
  const auto end = std::chrono::steady_clock::now() + 1500ms;
  while (std::chrono::steady_clock::now() < end) {
    if (c.connected()) (void)c.Submit(MakeRequest(++seq, 0));
    while (c.TryTakeReply(&reply)) refused += reply.status.ok() ? 0 : 1;
    std::this_thread::sleep_for(20ms);
  }
  // Waits 0.05 + 0.1 + 0.2 + 0.4 + 0.4 ... s: at most ~6 connections in 1.5 s, not 75.
  EXPECT_LE(c.generation(), 8u) << "reconnected after every refused request";
  EXPECT_GE(c.generation(), 2u);
  EXPECT_GE(c.failed_requests(), 2u);
  EXPECT_EQ(c.failed_requests(), refused);
  EXPECT_LE(seq, 12u);
}

TEST(WebSocketPolicyConnection, RefusesBadOptions) {
  WebSocketPolicyOptions options;
  options.uri = "http://127.0.0.1:8000";
  WebSocketPolicyConnection c(options);
  EXPECT_EQ(c.Start().code(), StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace traceflow::bridge
