// The sidecar's circuit breaker (SidecarConfig::breaker, docs/sidecar.md "When the bank is
// down") against the in-test FakeServer: once a call finds no connection, queries skip the
// bank and come back in about the time of an unguided query (the base policy's sampler
// alone) instead of waiting out their deadline; a bank that comes back on the same endpoint
// is found by the non-blocking probe and guides again. With the breaker off, every query
// against the gone bank waits its deadline (what the breaker removes). A slow bank opens it
// after `breaker_deadline_misses` misses in a row; a half-open query that misses again
// doubles the probe interval.
#include <algorithm>
#include <cstdio>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "guidance/sidecar/sidecar.h"
#include "tests/client/fake_server.h"
#include "tests/client/timing.h"
#include "tests/sidecar/sidecar_test_util.h"

namespace traceflow::sidecar {
namespace {

using std::chrono::microseconds;
using std::chrono::milliseconds;
using testing::Answer;
using testing::Delayed;
using testing::ErrorReply;
using testing::FakeAction;
using testing::FakeServer;
using sidecar_test::kShape;
using sidecar_test::MakeSidecar;
using sidecar_test::Noise;
using sidecar_test::RawWindow;
using sidecar_test::WindowsReply;

constexpr milliseconds kDeadline{20};
// A skipped query does no bank call: it costs the sampler (a point mass, 10 Euler steps) and
// bookkeeping, microseconds. The bound leaves room for a shared 2-core machine and the
// sanitizers and is still a tenth of the deadline a waiting query spends.
constexpr microseconds kFast{2000};

FakeAction GoodBank(const v1::RequestEnvelope& req) {
  if (req.method().ends_with("/OpenSession")) {
    v1::OpenSessionReply r;
    r.set_session_id(42);
    r.set_as_of_round(2);
    return Answer(req, r);
  }
  if (req.method().ends_with("/CloseSession")) return Answer(req, v1::CloseSessionReply());
  if (req.method().ends_with("/Retrieve")) {
    return Answer(req, WindowsReply({RawWindow(1.2f), RawWindow(1.1f)}, {0.9f, 0.8f}, {RawWindow(-1.2f)}));
  }
  return ErrorReply(req, v1::UNIMPLEMENTED, "fake: no such method");
}

SidecarConfig Config(const std::string& endpoint) {
  SidecarConfig c;
  c.client.endpoint = endpoint;
  c.bank = "bank";
  c.task = "pick";
  c.deadline = kDeadline;
  c.record = false;
  c.shape = kShape;
  return c;
}

guidance::VelocityFn PointMass() {
  return [](const float* a, float t, float* v) {
    for (std::size_t i = 0; i < kShape.size(); ++i) v[i] = a[i] / t;
    return Status::Ok();
  };
}

struct Timed {
  QueryDiagnostics diag;
  testing::CallTiming timing;
};

// The fake bank answers with a 3-value token (WindowsReply): the query's must match it.
const std::vector<float> kToken = {0.6f, 0.8f, 0.0f};

Timed QueryOnce(Sidecar& sidecar, int step) {
  const std::vector<float>& token = kToken;
  QueryInput in;
  in.token = token.data();
  in.token_size = token.size();
  in.n_exec = 5;
  const std::vector<float> noise = Noise(static_cast<unsigned>(step));
  std::vector<float> chunk(kShape.size());
  Timed out;
  Status s;
  out.timing = testing::TimeCall([&] { s = sidecar.Query(in, PointMass(), noise.data(), chunk.data(), &out.diag); });
  EXPECT_TRUE(s.ok()) << s.ToString();
  return out;
}

microseconds Median(std::vector<microseconds> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? microseconds(0) : v[v.size() / 2];
}

// The unguided latency of this machine: the same queries with retrieval disabled.
microseconds UnguidedMedian(const std::string& endpoint) {
  SidecarConfig c = Config(endpoint);
  c.guidance.k_pos = c.guidance.k_neg = 0;
  Sidecar off = MakeSidecar(c);
  std::vector<microseconds> t;
  for (int i = 0; i < 10; ++i) t.push_back(QueryOnce(off, i).timing.charged());
  return Median(t);
}

TEST(SidecarBreaker, GoneBankFailsFastAndComesBackGuided) {
  auto server = std::make_unique<FakeServer>([](const v1::RequestEnvelope& r, int) { return GoodBank(r); });
  const std::string endpoint = server->endpoint();
  const microseconds unguided = UnguidedMedian(endpoint);
  Sidecar sidecar = MakeSidecar(Config(endpoint));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  int step = 0;
  for (int i = 0; i < 3; ++i) {
    const Timed q = QueryOnce(sidecar, step++);
    EXPECT_TRUE(q.diag.guided) << UnguidedReasonName(q.diag.reason) << ": " << q.diag.retrieval_status.ToString();
  }
  EXPECT_EQ(sidecar.counters().breaker_trips, 0u);

  // The bank goes away (its socket closes: the connection drops).
  server.reset();
  std::vector<microseconds> dead;
  int slow = 0;
  for (int i = 0; i < 30; ++i) {
    const Timed q = QueryOnce(sidecar, step++);
    EXPECT_FALSE(q.diag.guided);
    EXPECT_EQ(q.diag.reason, UnguidedReason::kUnavailable) << q.diag.retrieval_status.ToString();
    dead.push_back(q.timing.charged());
    if (q.timing.charged() > kFast) {
      ++slow;
      std::printf("slow query %d while the bank is gone: %s\n", i, q.timing.ToString().c_str());
    }
    std::this_thread::sleep_for(milliseconds(2));
  }
  // Only the query that found the connection gone waits (up to its deadline); plus one
  // scheduling hiccup at most.
  EXPECT_LE(slow, 2);
  EXPECT_GE(sidecar.counters().breaker_trips, 1u);
  EXPECT_GE(sidecar.counters().breaker_skips, 28u);
  EXPECT_EQ(sidecar.counters().count(UnguidedReason::kUnavailable), 30u) << "skipped queries are misses";
  const microseconds dead_median = Median(dead);
  EXPECT_LE(dead_median, unguided + microseconds(500))
      << "bank gone: median " << dead_median.count() << " us, unguided " << unguided.count() << " us";

  // The bank comes back on the same endpoint: guided again once the probe sees the connection.
  server = std::make_unique<FakeServer>([](const v1::RequestEnvelope& r, int) { return GoodBank(r); }, std::nullopt,
                                        endpoint);
  int guided = 0, queries = 0;
  const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(5);
  while (guided < 3 && std::chrono::steady_clock::now() < until) {
    guided += QueryOnce(sidecar, step++).diag.guided;
    ++queries;
    std::this_thread::sleep_for(milliseconds(5));
  }
  EXPECT_EQ(guided, 3) << "retrieval never came back after " << queries << " queries";
  std::printf("unguided median %lld us; bank gone: median %lld us, %d of 30 slower than %lld us; back after %d "
              "queries\n",
              static_cast<long long>(unguided.count()), static_cast<long long>(dead_median.count()), slow,
              static_cast<long long>(kFast.count()), queries);
}

TEST(SidecarBreaker, WithoutTheBreakerEveryQueryWaitsOnTheGoneBank) {
  auto server = std::make_unique<FakeServer>([](const v1::RequestEnvelope& r, int) { return GoodBank(r); });
  SidecarConfig c = Config(server->endpoint());
  c.breaker = false;
  Sidecar sidecar = MakeSidecar(c);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  EXPECT_TRUE(QueryOnce(sidecar, 0).diag.guided);
  server.reset();
  int waited = 0;
  for (int i = 1; i <= 5; ++i) {
    const Timed q = QueryOnce(sidecar, i);
    EXPECT_EQ(q.diag.reason, UnguidedReason::kUnavailable);
    waited += q.timing.wall >= kDeadline - milliseconds(2);
  }
  EXPECT_EQ(waited, 5) << "each query waits its deadline for the connection";
  EXPECT_EQ(sidecar.counters().breaker_trips, 0u);
  EXPECT_EQ(sidecar.counters().breaker_skips, 0u);
}

TEST(SidecarBreaker, SlowBankOpensItAfterMissesInARowAndBacksOff) {
  FakeServer server([](const v1::RequestEnvelope& r, int) {
    if (r.method().ends_with("/Retrieve")) return Delayed(GoodBank(r), milliseconds(30));
    return GoodBank(r);
  });
  SidecarConfig c = Config(server.endpoint());
  c.breaker_deadline_misses = 3;
  c.breaker_probe_interval = milliseconds(40);
  c.breaker_max_probe_interval = milliseconds(1000);
  Sidecar sidecar = MakeSidecar(c);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  for (int i = 0; i < 3; ++i) EXPECT_EQ(QueryOnce(sidecar, i).diag.reason, UnguidedReason::kDeadline);
  EXPECT_EQ(sidecar.counters().breaker_trips, 1u);
  // Open: queries skip the bank (the connection stands, so each probe lets one query through
  // as half-open; it misses and the interval doubles: 40, 80, 160 ms).
  const auto t0 = std::chrono::steady_clock::now();
  int sent = 0;
  for (int i = 3; std::chrono::steady_clock::now() - t0 < milliseconds(300); ++i) {
    const Timed q = QueryOnce(sidecar, i);
    sent += q.diag.reason == UnguidedReason::kDeadline;
    std::this_thread::sleep_for(milliseconds(2));
  }
  // Half-open queries at about 40, 40+80+20 = 140 (each waits a 20 ms deadline) and 320 ms:
  // two or three in 300 ms, where no breaker would have sent about 15.
  EXPECT_GE(sent, 1);
  EXPECT_LE(sent, 3);
  EXPECT_EQ(sidecar.counters().breaker_trips, 1u + static_cast<std::uint64_t>(sent));
  EXPECT_GT(sidecar.counters().breaker_skips, 10u);
}

// The reports a sidecar sends for the server's /metrics (SidecarConfig::report_interval):
// the first request reports, then at most one per interval; after the bank was gone and is
// back, the report that reaches it says half-open with the trip and the skips counted.
TEST(SidecarBreaker, ReportsItsBreakerToTheBankAtMostOncePerInterval) {
  struct Seen {
    std::mutex mu;
    std::vector<v1::ClientReport> reports;
    int requests = 0;
  };
  auto seen = std::make_shared<Seen>();
  auto handler = [seen](const v1::RequestEnvelope& r, int) {
    v1::ClientReport report;
    bool has = false;
    if (r.method().ends_with("/Retrieve")) {
      v1::RetrieveRequest q;
      q.ParseFromString(r.payload());
      has = q.has_report();
      report = q.report();
    } else if (r.method().ends_with("/OpenSession")) {
      v1::OpenSessionRequest q;
      q.ParseFromString(r.payload());
      has = q.has_report();
      report = q.report();
    }
    std::lock_guard lock(seen->mu);
    ++seen->requests;
    if (has) seen->reports.push_back(report);
    return GoodBank(r);
  };
  auto server = std::make_unique<FakeServer>(handler);
  const std::string endpoint = server->endpoint();
  SidecarConfig c = Config(endpoint);
  c.client_id = "arm-3/test";
  c.report_interval = milliseconds(200);
  Sidecar sidecar = MakeSidecar(c);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  int step = 0;
  for (int i = 0; i < 5; ++i) EXPECT_TRUE(QueryOnce(sidecar, step++).diag.guided);
  {
    std::lock_guard lock(seen->mu);
    EXPECT_GE(seen->requests, 6);  // OpenSession and five Retrieves
    ASSERT_EQ(seen->reports.size(), 1u) << "one report per interval, not one per request";
    EXPECT_EQ(seen->reports[0].client_id(), "arm-3/test");
    EXPECT_EQ(seen->reports[0].breaker(), v1::ClientReport::BREAKER_STATE_CLOSED);
    EXPECT_EQ(seen->reports[0].breaker_trips(), 0u);
  }
  // The bank goes away: the breaker opens and queries skip it.
  server.reset();
  for (int i = 0; i < 10; ++i) {
    EXPECT_FALSE(QueryOnce(sidecar, step++).diag.guided);
    std::this_thread::sleep_for(milliseconds(2));
  }
  ASSERT_GE(sidecar.counters().breaker_trips, 1u);
  std::this_thread::sleep_for(milliseconds(250));  // a report is due again
  {
    std::lock_guard lock(seen->mu);
    seen->reports.clear();
  }
  server = std::make_unique<FakeServer>(handler, std::nullopt, endpoint);
  const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(5);
  bool reported = false;
  while (!reported && std::chrono::steady_clock::now() < until) {
    QueryOnce(sidecar, step++);
    std::lock_guard lock(seen->mu);
    reported = !seen->reports.empty();
    if (!reported) std::this_thread::sleep_for(milliseconds(5));
  }
  ASSERT_TRUE(reported) << "no report reached the bank after it came back";
  {
    std::lock_guard lock(seen->mu);
    const v1::ClientReport& back = seen->reports.front();
    EXPECT_EQ(back.breaker(), v1::ClientReport::BREAKER_STATE_HALF_OPEN) << back.ShortDebugString();
    EXPECT_EQ(back.breaker_trips(), sidecar.counters().breaker_trips);
    EXPECT_GE(back.breaker_skips(), 9u);
    EXPECT_GE(back.queries(), 15u);
    EXPECT_EQ(back.guided(), 5u);
    seen->reports.clear();
  }

  // report_interval 0: nothing is ever attached; a bad client_id is refused by the config.
  SidecarConfig quiet = Config(endpoint);
  quiet.report_interval = milliseconds(0);
  Sidecar silent = MakeSidecar(quiet);
  ASSERT_TRUE(silent.BeginEpisode().ok());
  QueryOnce(silent, step++);
  {
    std::lock_guard lock(seen->mu);
    EXPECT_TRUE(seen->reports.empty());
  }
  SidecarConfig bad = Config(endpoint);
  bad.client_id = "has space";
  EXPECT_EQ(bad.Validate().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(ParseSidecarConfig(R"({"bank": "b", "chunk": {"horizon": 10, "dim": 8, "robot_dim": 4},
    "client_id": "r/1", "report_interval_ms": -1})")
                .status()
                .code(),
            StatusCode::kInvalidArgument);
  auto parsed = ParseSidecarConfig(R"({"bank": "b", "chunk": {"horizon": 10, "dim": 8, "robot_dim": 4},
    "client_id": "r/1", "report_interval_ms": 250})");
  ASSERT_TRUE(parsed.ok()) << parsed.status().ToString();
  EXPECT_EQ(parsed->client_id, "r/1");
  EXPECT_EQ(parsed->report_interval, milliseconds(250));
}

TEST(SidecarBreaker, ConfigFileKeysAndValidation) {
  auto parsed = ParseSidecarConfig(R"({"bank": "b", "chunk": {"horizon": 10, "dim": 8, "robot_dim": 4},
    "breaker": {"enabled": false, "probe_interval_ms": 30, "max_probe_interval_ms": 900, "deadline_misses": 4}})");
  ASSERT_TRUE(parsed.ok()) << parsed.status().ToString();
  EXPECT_FALSE(parsed->breaker);
  EXPECT_EQ(parsed->breaker_probe_interval, milliseconds(30));
  EXPECT_EQ(parsed->breaker_max_probe_interval, milliseconds(900));
  EXPECT_EQ(parsed->breaker_deadline_misses, 4);
  auto defaults = ParseSidecarConfig(R"({"bank": "b", "chunk": {"horizon": 10, "dim": 8, "robot_dim": 4}})");
  ASSERT_TRUE(defaults.ok());
  EXPECT_TRUE(defaults->breaker);
  EXPECT_EQ(defaults->breaker_probe_interval, milliseconds(50));
  EXPECT_EQ(defaults->breaker_deadline_misses, 0);
  EXPECT_EQ(ParseSidecarConfig(R"({"bank": "b", "chunk": {"horizon": 10, "dim": 8, "robot_dim": 4},
    "breaker": {"probe_ms": 30}})")
                .status()
                .code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(ParseSidecarConfig(R"({"bank": "b", "chunk": {"horizon": 10, "dim": 8, "robot_dim": 4},
    "breaker": {"probe_interval_ms": 500, "max_probe_interval_ms": 100}})")
                .status()
                .code(),
            StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace traceflow::sidecar
