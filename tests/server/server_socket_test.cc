// Socket-level tests of the real tracebank-server binary on a free loopback port, driven by
// a raw DEALER: round trips equal to the engine in-process, every kind of bad input answered
// with its documented code (and the server still healthy), deadlines, size limits, signals.
#include <sys/stat.h>

#include <filesystem>
#include <limits>
#include <map>
#include <random>
#include <set>
#include <thread>

#include <gtest/gtest.h>

#include "tests/server/server_process.h"
#include "tests/server/server_test_util.h"

namespace traceflow::server {
namespace {

using namespace traceflow::server::testing;  // NOLINT

class ServerSocketTest : public ::testing::Test {
 protected:
  void TearDown() override { server_.Kill(); }

  // Health answers OK on a fresh socket.
  void ExpectHealthy(const std::string& after) {
    RawClient c(ctx_, server_.endpoint());
    auto r = c.Call(Envelope("Health", v1::HealthRequest(), 9999), 10s);
    ASSERT_TRUE(r.has_value()) << "no Health reply after " << after;
    EXPECT_EQ(r->code(), v1::OK) << after << ": " << r->message();
    EXPECT_EQ(r->request_id(), 9999u);
    v1::HealthReply h;
    ASSERT_TRUE(h.ParseFromString(r->payload()));
    EXPECT_EQ(h.status(), "SERVING");
  }

  v1::ReplyEnvelope MustCall(RawClient& c, const v1::RequestEnvelope& e) {
    auto r = c.Call(e, 20s);
    EXPECT_TRUE(r.has_value()) << "no reply to " << e.method();
    return r.value_or(v1::ReplyEnvelope());
  }

  TempDir dir_;
  ServerProcess server_{dir_.path().string()};
  zmq::context_t ctx_{1};
};

TEST_F(ServerSocketTest, RoundTripsMatchTheEngineInProcess) {
  ASSERT_TRUE(server_.Start({"--threads", "2"}));
  RawClient c(ctx_, server_.endpoint());
  v1::ReplyEnvelope r = MustCall(c, Envelope("Health", v1::HealthRequest(), 1));
  ASSERT_EQ(r.code(), v1::OK);
  v1::HealthReply health;
  ASSERT_TRUE(health.ParseFromString(r.payload()));
  EXPECT_EQ(health.server_version(), "0.1.0");

  const std::vector<bank::TraceData> traces = MixedTraces(21, 24);
  ASSERT_EQ(MustCall(c, Envelope("CreateBank", CreateBankRequest(), 2)).code(), v1::OK);
  r = MustCall(c, Envelope("ImportTraces", ImportRequest(traces), 3));
  ASSERT_EQ(r.code(), v1::OK) << r.message();
  EXPECT_EQ(r.request_id(), 3u);
  EXPECT_GT(r.server_time_us(), 0u);

  auto direct = OpenDirectEngine(dir_.File("direct.db"), traces);
  ASSERT_NE(direct, nullptr);

  v1::OpenSessionRequest open;
  open.set_bank("b");
  open.set_task("pick");
  r = MustCall(c, Envelope("OpenSession", open, 4));
  ASSERT_EQ(r.code(), v1::OK);
  v1::OpenSessionReply session;
  ASSERT_TRUE(session.ParseFromString(r.payload()));
  auto direct_session = direct->OpenSession("b", "pick");
  ASSERT_TRUE(direct_session.ok());

  std::mt19937 rng(5);
  for (int q = 0; q < 5; ++q) {
    const std::vector<float> token = UnitVector(rng, kKeyDim);
    for (bool stateless : {true, false}) {
      r = MustCall(c, Envelope("Retrieve", RetrieveRequest(token, stateless ? 0 : session.session_id(), 2),
                               100 + q, 5000));
      ASSERT_EQ(r.code(), v1::OK) << r.message();
      v1::RetrieveReply got;
      ASSERT_TRUE(got.ParseFromString(r.payload()));
      bank::RetrieveRequest want_req;
      want_req.bank = "b";
      want_req.session_id = stateless ? 0 : direct_session->session_id;
      want_req.token = token;
      want_req.n_exec = 2;
      want_req.k_pos = 4;
      want_req.k_neg = 3;
      want_req.horizon = 6;
      want_req.scope = stateless ? bank::TaskScope::kWholeBank : bank::TaskScope::kSameTask;
      auto want = direct->Retrieve(want_req);
      ASSERT_TRUE(want.ok()) << want.status().ToString();
      ExpectSameWindows(got.success(), want->windows.success, 6, "success");
      ExpectSameWindows(got.failure(), want->windows.failure, 6, "failure");
      EXPECT_EQ(got.has_progress_estimate(), want->windows.progress.has_value());
    }
  }
  // A REQ client: the empty delimiter is mirrored, so REQ gets a normal reply.
  RawClient req(ctx_, server_.endpoint(), nullptr, zmq::socket_type::req);
  auto frames = (req.SendFrames({Envelope("GetInfo", v1::GetInfoRequest(), 7).SerializeAsString()}), req.RecvFrames());
  ASSERT_TRUE(frames.has_value());
  ASSERT_EQ(frames->size(), 1u);
  v1::ReplyEnvelope info_reply;
  ASSERT_TRUE(info_reply.ParseFromString(frames->at(0)));
  EXPECT_EQ(info_reply.code(), v1::OK);
  EXPECT_EQ(info_reply.request_id(), 7u);

  r = MustCall(c, Envelope("GetStats", v1::GetStatsRequest(), 8));
  ASSERT_EQ(r.code(), v1::OK);
  v1::GetStatsReply stats;
  ASSERT_TRUE(stats.ParseFromString(r.payload()));
  EXPECT_EQ(stats.open_sessions(), 1);
  bool saw_retrieve = false;
  for (const auto& m : stats.methods()) {
    if (m.method() == kPrefix + "Retrieve") {
      saw_retrieve = true;
      EXPECT_EQ(m.requests(), 10u);
      EXPECT_GT(m.max_ms(), 0.0);
      EXPECT_LE(m.p50_ms(), m.p99_ms());
    }
  }
  EXPECT_TRUE(saw_retrieve);

  // Stage timings: every Retrieve passed through each stage once; the engine's parts add up
  // to no more than its total (each is truncated to whole microseconds), which is within
  // the handler's time.
  std::map<std::string, v1::StageStats> stages;
  for (const auto& st : stats.stages()) stages[st.stage()] = st;
  for (const char* stage : {"queue", "parse", "handle", "encode", "reply", "engine.session_wait", "engine.advance",
                            "engine.success_search", "engine.failure_search", "engine.windows", "engine.total"}) {
    const std::string name = std::string("Retrieve.") + stage;
    ASSERT_EQ(stages.count(name), 1u) << name;
    EXPECT_EQ(stages[name].count(), 10u) << name;
    EXPECT_LE(stages[name].p50_ms(), stages[name].p99_ms()) << name;
    EXPECT_LE(stages[name].p99_ms(), stages[name].max_ms()) << name;
    EXPECT_GE(stages[name].total_ms(), stages[name].max_ms()) << name;
  }
  const double parts = stages["Retrieve.engine.session_wait"].total_ms() + stages["Retrieve.engine.advance"].total_ms() +
                       stages["Retrieve.engine.success_search"].total_ms() +
                       stages["Retrieve.engine.failure_search"].total_ms() + stages["Retrieve.engine.windows"].total_ms();
  EXPECT_LE(parts, stages["Retrieve.engine.total"].total_ms() + 0.001);
  EXPECT_GT(stages["Retrieve.engine.success_search"].total_ms(), 0.0);
  EXPECT_LE(stages["Retrieve.engine.total"].total_ms(), stages["Retrieve.handle"].total_ms() + 0.001);
  EXPECT_EQ(stages.count("Health.queue"), 1u);
  EXPECT_GE(stages["Health.queue"].count(), 1u);  // the one above (and the launcher's readiness probes)
  EXPECT_EQ(stages.count("Health.engine.total"), 0u);
}

// Threads share one socket (leader/followers): whatever the pool size, every pipelined
// request of every client is read and answered exactly once, with its own id, including
// those that arrive while a thread is sending a reply (the socket's FD is edge-triggered).
TEST_F(ServerSocketTest, EveryPipelinedRequestOfManyClientsIsAnsweredOnce) {
  for (const char* threads : {"1", "3"}) {
    server_.Kill();
    ASSERT_TRUE(server_.Start({"--threads", threads})) << threads;
    constexpr int kClients = 6, kBursts = 20, kPerBurst = 6;
    std::vector<std::string> failures(kClients);
    std::vector<std::thread> clients;
    for (int c = 0; c < kClients; ++c) {
      clients.emplace_back([&, c] {
        RawClient client(ctx_, server_.endpoint());
        for (int b = 0; b < kBursts; ++b) {
          std::set<std::uint64_t> want;
          for (int i = 0; i < kPerBurst; ++i) {
            const std::uint64_t id = 1000000 * (c + 1) + 1000 * b + i;
            want.insert(id);
            if (i % 3 == 2) {
              client.SendFrames({Envelope("GetInfo", v1::GetInfoRequest(), id).SerializeAsString()});
            } else {
              client.SendFrames({Envelope("Health", v1::HealthRequest(), id).SerializeAsString()});
            }
          }
          for (int i = 0; i < kPerBurst; ++i) {
            auto r = client.Recv(10s);
            if (!r.has_value()) {
              failures[c] = "burst " + std::to_string(b) + ": " + std::to_string(want.size()) + " replies missing";
              return;
            }
            if (r->code() != v1::OK || want.erase(r->request_id()) != 1) {
              failures[c] = "burst " + std::to_string(b) + ": unexpected reply id " + std::to_string(r->request_id()) +
                            " code " + std::to_string(r->code());
              return;
            }
          }
          if (client.Recv(std::chrono::milliseconds(1 + (b + c) % 3)).has_value()) {
            failures[c] = "burst " + std::to_string(b) + ": a reply came twice";
            return;
          }
        }
      });
    }
    for (std::thread& t : clients) t.join();
    for (int c = 0; c < kClients; ++c) EXPECT_EQ(failures[c], "") << "--threads " << threads << ", client " << c;
    // None of them waited for the periodic check: the socket signalled every one.
    RawClient c(ctx_, server_.endpoint());
    v1::ReplyEnvelope r = MustCall(c, Envelope("GetStats", v1::GetStatsRequest(), 1));
    ASSERT_EQ(r.code(), v1::OK);
    v1::GetStatsReply stats;
    ASSERT_TRUE(stats.ParseFromString(r.payload()));
    EXPECT_EQ(stats.late_reads(), 0u) << "--threads " << threads;
  }
}

TEST_F(ServerSocketTest, BadInputGetsItsStatusAndTheServerKeepsServing) {
  ASSERT_TRUE(server_.Start({"--threads", "2", "--max-request-bytes", "1MiB"}));
  RawClient c(ctx_, server_.endpoint());
  ASSERT_EQ(MustCall(c, Envelope("CreateBank", CreateBankRequest(), 1)).code(), v1::OK);
  ASSERT_EQ(MustCall(c, Envelope("ImportTraces", ImportRequest(MixedTraces(3, 6)), 2)).code(), v1::OK);

  auto expect_code = [&](const std::vector<std::string>& frames, v1::StatusCode code, const std::string& what,
                         std::uint64_t id = 0) {
    RawClient s(ctx_, server_.endpoint());
    s.SendFrames(frames);
    auto reply = s.Recv(10s);
    ASSERT_TRUE(reply.has_value()) << what << ": no reply";
    EXPECT_EQ(reply->code(), code) << what << ": " << reply->message();
    EXPECT_FALSE(reply->message().empty()) << what;
    EXPECT_TRUE(reply->payload().empty()) << what;
    if (id != 0) {
      EXPECT_EQ(reply->request_id(), id) << what;
    }
    ExpectHealthy(what);
  };
  const std::string health = Envelope("Health", v1::HealthRequest(), 31).SerializeAsString();
  expect_code({"\x12\xff\xff\xff\xff\xff\xff garbage bytes"}, v1::INVALID_ARGUMENT, "random bytes");
  expect_code({health.substr(0, 12)}, v1::INVALID_ARGUMENT, "truncated frame");  // inside the method
  expect_code({""}, v1::INVALID_ARGUMENT, "empty frame");
  expect_code({health, "extra"}, v1::INVALID_ARGUMENT, "extra frame", 31);
  expect_code({health, health, health}, v1::INVALID_ARGUMENT, "three frames", 31);

  v1::RetrieveRequest shaped = RetrieveRequest(std::vector<float>(kKeyDim, 0.25f));
  proto::EncodeTensor(std::vector<float>(kKeyDim, 0.25f), {4, 4}, shaped.mutable_token());
  expect_code({Envelope("Retrieve", shaped, 32).SerializeAsString()}, v1::INVALID_ARGUMENT, "2-D token", 32);
  std::vector<bank::TraceData> nan = MixedTraces(4, 2);
  nan[1].keys[0] = std::numeric_limits<float>::quiet_NaN();
  expect_code({Envelope("ImportTraces", ImportRequest(nan), 33).SerializeAsString()}, v1::INVALID_ARGUMENT,
              "NaN key", 33);
  std::vector<float> nan_token(kKeyDim, 0.25f);
  nan_token[2] = std::numeric_limits<float>::quiet_NaN();
  expect_code({Envelope("Retrieve", RetrieveRequest(nan_token), 34).SerializeAsString()}, v1::INVALID_ARGUMENT,
              "NaN token", 34);
  expect_code({Envelope("Nope", v1::HealthRequest(), 35).SerializeAsString()}, v1::UNIMPLEMENTED,
              "unknown method", 35);
  v1::RequestEnvelope bad_payload = Envelope("Retrieve", v1::HealthRequest(), 36);
  bad_payload.set_payload("\xff\xff\xff");
  expect_code({bad_payload.SerializeAsString()}, v1::INVALID_ARGUMENT, "bad payload", 36);

  // Between the app limit (1 MiB) and the socket limit (2 MiB): read and refused.
  v1::RequestEnvelope big = Envelope("Health", v1::HealthRequest(), 37);
  big.set_payload(std::string(1536 << 10, 'x'));
  expect_code({big.SerializeAsString()}, v1::RESOURCE_EXHAUSTED, "oversized request", 37);
  // Over the socket limit: libzmq drops the connection; no reply, and the server lives on.
  {
    RawClient s(ctx_, server_.endpoint());
    big.set_payload(std::string(3 << 20, 'x'));
    s.SendFrames({big.SerializeAsString()});
    EXPECT_FALSE(s.Recv(1500ms).has_value());
  }
  ExpectHealthy("a request over the socket limit");

  // REQ framing with extra frames: the delimiter comes back, then one reply frame.
  {
    RawClient s(ctx_, server_.endpoint());
    s.SendFrames({"", health, "extra"});
    auto frames = s.RecvFrames(10s);
    ASSERT_TRUE(frames.has_value());
    ASSERT_EQ(frames->size(), 2u);
    EXPECT_TRUE(frames->at(0).empty());
    v1::ReplyEnvelope reply;
    ASSERT_TRUE(reply.ParseFromString(frames->at(1)));
    EXPECT_EQ(reply.code(), v1::INVALID_ARGUMENT);
  }

  // Random messages (1-3 frames of random bytes): each one gets exactly one reply.
  std::mt19937 rng(17);
  RawClient fuzz(ctx_, server_.endpoint());
  constexpr int kMessages = 150;
  for (int i = 0; i < kMessages; ++i) {
    std::vector<std::string> frames(1 + rng() % 3);
    for (std::string& f : frames) {
      f.resize(rng() % 200);
      for (char& ch : f) ch = static_cast<char>(rng());
    }
    fuzz.SendFrames(frames);
  }
  int replies = 0;
  while (replies < kMessages && fuzz.RecvFrames(5s).has_value()) ++replies;
  EXPECT_EQ(replies, kMessages);
  EXPECT_FALSE(fuzz.RecvFrames(200ms).has_value());
  ExpectHealthy("random messages");

  RawClient s(ctx_, server_.endpoint());
  v1::ReplyEnvelope r = MustCall(s, Envelope("GetStats", v1::GetStatsRequest(), 40));
  ASSERT_EQ(r.code(), v1::OK);
  v1::GetStatsReply stats;
  ASSERT_TRUE(stats.ParseFromString(r.payload()));
  EXPECT_GE(stats.malformed_requests(), 2u);  // the random bytes and the truncated frame at least
  v1::ReplyEnvelope info = MustCall(s, Envelope("GetInfo", v1::GetInfoRequest(), 41));
  v1::GetInfoReply bank_info;
  ASSERT_TRUE(bank_info.ParseFromString(info.payload()));
  EXPECT_EQ(bank_info.banks(0).traces().success() + bank_info.banks(0).traces().failure(), 6);
  EXPECT_TRUE(server_.running());
}

TEST_F(ServerSocketTest, ExpiredDeadlinesAreDeadlineExceeded) {
  // Two threads: while one runs the import, the other keeps reading the socket (a single
  // thread reads nothing while it runs a request, so a request's clock would start later).
  ASSERT_TRUE(server_.Start({"--threads", "2"}));
  RawClient c(ctx_, server_.endpoint());
  ASSERT_EQ(MustCall(c, Envelope("CreateBank", CreateBankRequest(), 1)).code(), v1::OK);
  // A slow import occupies one thread; a Health with a 1 ms budget is read by the other and
  // queues behind the import (the reader stays the reader while no thread is free).
  c.SendFrames({Envelope("ImportTraces", ImportRequest(MixedTraces(5, 150)), 2).SerializeAsString()});
  c.SendFrames({Envelope("Health", v1::HealthRequest(), 3, 1).SerializeAsString()});
  std::map<std::uint64_t, v1::ReplyEnvelope> replies;
  for (int i = 0; i < 2; ++i) {
    auto r = c.Recv(20s);
    ASSERT_TRUE(r.has_value());
    replies[r->request_id()] = *r;
  }
  EXPECT_EQ(replies[2].code(), v1::OK) << replies[2].message();
  EXPECT_EQ(replies[3].code(), v1::DEADLINE_EXCEEDED) << replies[3].message();
  EXPECT_TRUE(replies[3].payload().empty());
  // A slow request that is itself over its budget when it finishes.
  v1::ReplyEnvelope r = MustCall(c, Envelope("ImportTraces", ImportRequest(MixedTraces(6, 150)), 4, 1));
  EXPECT_EQ(r.code(), v1::DEADLINE_EXCEEDED) << r.message();
  EXPECT_TRUE(r.payload().empty());
  ExpectHealthy("expired deadlines");
}

TEST_F(ServerSocketTest, AFullQueueIsResourceExhausted) {
  ASSERT_TRUE(server_.Start({"--threads", "1", "--max-queued-requests", "1"}));
  RawClient c(ctx_, server_.endpoint());
  ASSERT_EQ(MustCall(c, Envelope("CreateBank", CreateBankRequest(), 1)).code(), v1::OK);
  c.SendFrames({Envelope("ImportTraces", ImportRequest(MixedTraces(5, 150)), 2).SerializeAsString()});
  for (std::uint64_t id = 3; id <= 5; ++id) c.SendFrames({Envelope("Health", v1::HealthRequest(), id).SerializeAsString()});
  std::map<std::uint64_t, v1::ReplyEnvelope> replies;
  for (int i = 0; i < 4; ++i) {
    auto r = c.Recv(20s);
    ASSERT_TRUE(r.has_value()) << "every request gets an answer";
    replies[r->request_id()] = *r;
  }
  int refused = 0;
  for (std::uint64_t id = 3; id <= 5; ++id) {
    if (replies[id].code() == v1::RESOURCE_EXHAUSTED) {
      ++refused;
      EXPECT_NE(replies[id].message().find("overloaded"), std::string::npos);
    } else {
      EXPECT_EQ(replies[id].code(), v1::OK);
    }
  }
  // One slot: the import (queued or running) and at most one Health fit; the rest are refused.
  EXPECT_GE(refused, 2);
  EXPECT_EQ(replies[2].code(), v1::OK) << replies[2].message();
  ExpectHealthy("overload");
}

TEST_F(ServerSocketTest, SigtermFinishesInFlightWorkAndCheckpoints) {
  ASSERT_TRUE(server_.Start({"--threads", "2"}));
  RawClient c(ctx_, server_.endpoint());
  ASSERT_EQ(MustCall(c, Envelope("CreateBank", CreateBankRequest(), 1)).code(), v1::OK);
  ASSERT_EQ(MustCall(c, Envelope("ImportTraces", ImportRequest(MixedTraces(8, 20)), 2)).code(), v1::OK);
  struct stat st {};
  const std::string wal = server_.db() + "-wal";
  ASSERT_EQ(::stat(wal.c_str(), &st), 0);
  EXPECT_GT(st.st_size, 0);  // there is something to checkpoint
  // A request in flight when the signal comes still gets its answer.
  c.SendFrames({Envelope("ImportTraces", ImportRequest(MixedTraces(9, 150)), 3).SerializeAsString()});
  std::this_thread::sleep_for(30ms);
  const pid_t pid = server_.pid();
  kill(pid, SIGTERM);
  auto r = c.Recv(20s);
  ASSERT_TRUE(r.has_value()) << "the in-flight import was dropped";
  EXPECT_EQ(r->code(), v1::OK) << r->message();
  EXPECT_EQ(server_.Stop(SIGTERM), 0) << ReadFile(server_.log());
  EXPECT_TRUE(::stat(wal.c_str(), &st) != 0 || st.st_size == 0) << "WAL of " << st.st_size << " bytes left";
  // Everything is in the main file.
  auto bank = bank::TraceBank::Open(server_.db());
  ASSERT_TRUE(bank.ok());
  auto stats = (*bank)->store().Stats("b");
  ASSERT_TRUE(stats.ok());
  EXPECT_EQ(stats->traces.success + stats->traces.failure, 170);
}

TEST_F(ServerSocketTest, SigintExitsZero) {
  ASSERT_TRUE(server_.Start({}));
  ExpectHealthy("start");
  EXPECT_EQ(server_.Stop(SIGINT), 0) << ReadFile(server_.log());
}

TEST_F(ServerSocketTest, RefusesUnsafeBindsAndBadFlags) {
  // Never sends traffic: the server must refuse before binding.
  const std::string log = dir_.File("refuse.log");
  EXPECT_EQ(RunToExit({TRACEFLOW_SERVER_BINARY, "--db", dir_.File("x.db"), "--bind", "tcp://0.0.0.0:45999"}, log), 2);
  EXPECT_NE(ReadFile(log).find("refusing to bind"), std::string::npos) << ReadFile(log);
  EXPECT_FALSE(std::filesystem::exists(dir_.File("x.db")));
  EXPECT_EQ(RunToExit({TRACEFLOW_SERVER_BINARY, "--db", dir_.File("x.db"), "--no-such-flag"}, log), 2);
  EXPECT_EQ(RunToExit({TRACEFLOW_SERVER_BINARY, "--db", dir_.File("x.db"), "--threads", "-1"}, log), 2);
  EXPECT_EQ(RunToExit({TRACEFLOW_SERVER_BINARY}, log), 2);
  EXPECT_EQ(RunToExit({TRACEFLOW_SERVER_BINARY, "--help"}, log), 0);
  EXPECT_EQ(RunToExit({TRACEFLOW_SERVER_BINARY, "--version"}, log), 0);
  EXPECT_NE(ReadFile(log).find("0.1.0"), std::string::npos);
  // A port that is taken: exit 1 with a clear message.
  ASSERT_TRUE(server_.Start({}));
  const std::string busy = dir_.File("busy.log");
  EXPECT_EQ(RunToExit({TRACEFLOW_SERVER_BINARY, "--db", dir_.File("y.db"), "--bind", server_.endpoint()}, busy), 1);
  EXPECT_NE(ReadFile(busy).find("cannot bind"), std::string::npos) << ReadFile(busy);
}

}  // namespace
}  // namespace traceflow::server
