// The sidecar against the real tracebank-server, killed and restarted: the server runs as a
// child process on a loopback port with a temporary database; a bank is created and a few
// traces imported through the client; the sidecar queries guided; the server is SIGKILLed
// while the sidecar retrieves in a loop (every query still returns within deadline + 5 ms,
// bar one scheduling hiccup per phase, unguided, misses counted); the server restarts on
// the same database and port, and retrieval is guided again (the lost session is reopened).
// With the circuit breaker, the queries after the first that found the bank gone do not
// wait on it at all.
#include <atomic>
#include <cmath>
#include <cstdio>
#include <memory>
#include <random>
#include <thread>

#include <gtest/gtest.h>
#include <signal.h>

#include "guidance/sidecar/sidecar.h"
#include "proto/tensor_codec.h"
#include "tests/client/timing.h"
#include "tests/sidecar/sidecar_test_util.h"
#include "tests/support/temp_dir.h"

#ifdef TRACEFLOW_SERVER_BINARY
#include "tests/server/server_process.h"
#endif

namespace traceflow::sidecar {
namespace {

#ifdef TRACEFLOW_SERVER_BINARY

using std::chrono::milliseconds;
using Clock = std::chrono::steady_clock;

constexpr milliseconds kDeadline{20};
constexpr std::chrono::microseconds kSlack = testing::kDeadlineOvershoot;  // the documented bound (charged time)

using ::traceflow::testing::TempDir;
using sidecar_test::Key;
using sidecar_test::kShape;
using sidecar_test::Noise;
using server::testing::ReadFile;
using server::testing::ServerProcess;

guidance::VelocityFn PointMass(float value) {
  return [value](const float* a, float t, float* v) {
    for (std::size_t i = 0; i < kShape.size(); ++i) v[i] = (a[i] - value) / t;
    return Status::Ok();
  };
}

struct LoopStats {
  int queries = 0;
  int guided = 0;
  int late = 0;  // queries back later than deadline + slack
  int waited = 0;  // queries back later than 3 ms charged (they waited on the bank)
  testing::WorstOver worst{kDeadline};
};

// The deadline rule of the sidecar tests (sidecar_test.cc): every query is back within the
// deadline + 5 ms of charged time, except that one query per phase may be late by a hiccup
// the starvation measurement cannot see (a hypervisor's steal time; seen once in CI under
// the sanitizers: +8 ms with 0.6 ms of starvation on a shared 2-core VM), and never by more
// than another deadline. A sidecar that blocks on a dead bank is late at every query.
constexpr int kLatePerPhase = 1;

// One query; checks the return time. Returns the diagnostics.
QueryDiagnostics QueryOnce(Sidecar& sidecar, int step, LoopStats* stats) {
  const std::vector<float> token = Key(step, 0.0f);
  QueryInput in;
  in.token = token.data();
  in.token_size = token.size();
  in.n_exec = 5;
  const std::vector<float> noise = Noise(static_cast<unsigned>(step));
  std::vector<float> chunk(kShape.size());
  QueryDiagnostics diag;
  Status s;
  const auto t =
      testing::TimeCall([&] { s = sidecar.Query(in, PointMass(0.0f), noise.data(), chunk.data(), &diag); });
  EXPECT_TRUE(s.ok()) << s.ToString();
  if (t.charged() > kDeadline + kSlack) {
    ++stats->late;
    std::printf("late query %d (%s): %s\n", step, std::string(UnguidedReasonName(diag.reason)).c_str(),
                t.ToString().c_str());
  }
  EXPECT_LE(t.charged(), 2 * kDeadline + kSlack)
      << "query " << step << " (" << UnguidedReasonName(diag.reason) << "): " << t.ToString();
  for (float x : chunk) EXPECT_TRUE(std::isfinite(x));
  if (t.charged() > milliseconds(3)) ++stats->waited;
  ++stats->queries;
  stats->guided += diag.guided;
  stats->worst.Add(t);
  return diag;
}

TEST(SidecarKill, SurvivesAServerKillAndRecoversAfterRestart) {
  TempDir dir;
  // The database, the endpoint file and the log are in `dir`, for both server processes.
  const std::vector<std::string> flags = {"--threads", "2"};
  auto server = std::make_unique<ServerProcess>(dir.path().string());
  ASSERT_TRUE(server->Start(flags));
  const std::string endpoint = server->endpoint();
  const std::string log = server->log();
  ASSERT_EQ(endpoint.rfind("tcp://127.0.0.1:", 0), 0u) << endpoint;

  // Admin: a bank of tokens (no head) and a few traces.
  client::ClientOptions admin_options;
  admin_options.endpoint = endpoint;
  admin_options.deadline = milliseconds(5000);
  auto admin = client::TraceBankClient::Create(admin_options);
  ASSERT_TRUE(admin.ok());
  ASSERT_TRUE(admin->Health().ok()) << ReadFile(log);
  ASSERT_TRUE(sidecar_test::CreateBankOfThreeTraces(*admin, "killbank"));

  SidecarConfig config;
  config.client.endpoint = endpoint;
  config.bank = "killbank";
  config.task = "pick";
  config.deadline = kDeadline;
  config.shape = kShape;
  config.normalization = guidance::NormalizationKind::kQuantile;
  config.norm_stats.q01.assign(4, -2.0f);
  config.norm_stats.q99.assign(4, 2.0f);
  auto made = Sidecar::Create(config);
  ASSERT_TRUE(made.ok()) << made.status().ToString();
  Sidecar sidecar = std::move(made).value();
  ASSERT_TRUE(sidecar.BeginEpisode().ok());

  // 1. Guided while the server lives.
  LoopStats alive;
  int step = 0;
  for (int i = 0; i < 10; ++i) {
    const QueryDiagnostics d = QueryOnce(sidecar, step++, &alive);
    if (d.guided) {
      EXPECT_GT(d.success_count, 0);
    }
    std::this_thread::sleep_for(milliseconds(2));
  }
  // A live bank on loopback answers well within 20 ms; a loaded test machine may miss a few.
  EXPECT_LE(alive.late, kLatePerPhase);
  EXPECT_GE(alive.guided, 6) << "misses while alive: " << sidecar.counters().misses();

  // 2. SIGKILL from another thread while the sidecar retrieves in a loop.
  const auto misses_before = sidecar.counters().misses();
  std::atomic<bool> killed{false};
  std::thread killer([&] {
    std::this_thread::sleep_for(milliseconds(37));  // lands inside some query
    kill(server->pid(), SIGKILL);
    killed = true;
  });
  LoopStats dying;
  int after_kill = 0;
  int waited_after_kill = 0;
  while (after_kill < 20) {
    const bool was_killed = killed;
    const int waited_before = dying.waited;
    const QueryDiagnostics d = QueryOnce(sidecar, step++, &dying);
    if (was_killed) waited_after_kill += dying.waited - waited_before;
    if (killed) {
      ++after_kill;
      if (after_kill > 1) {  // the query in flight when the kill landed may still have been answered
        EXPECT_FALSE(d.guided);
        EXPECT_TRUE(IsMiss(d.reason)) << UnguidedReasonName(d.reason);
      }
    }
    if (dying.queries >= 2000) break;              // the killer thread never ran: reported below
    std::this_thread::sleep_for(milliseconds(2));  // a control loop's pace, shortened
  }
  killer.join();
  ASSERT_EQ(after_kill, 20) << "the killer thread never ran";
  EXPECT_LE(dying.late, kLatePerPhase) << "queries later than deadline + " << kSlack.count() << " us";
  // The circuit breaker (docs/sidecar.md): only the queries that found the bank gone (the
  // one the kill landed in, the first after it) waited on it; the rest ran unguided at once.
  EXPECT_LE(waited_after_kill, 2 + kLatePerPhase) << waited_after_kill << " queries after the kill waited";
  EXPECT_GE(sidecar.counters().breaker_skips, 15u);
  server->Kill();  // reap
  const auto misses_dead = sidecar.counters().misses() - misses_before;
  EXPECT_GE(misses_dead, 19u);
  // Mostly "unavailable"; a query whose disconnect event a starved I/O thread delivers
  // late counts as "deadline".
  EXPECT_GE(sidecar.counters().count(UnguidedReason::kUnavailable), 10u);
  EXPECT_GE(sidecar.counters().count(UnguidedReason::kUnavailable) +
                sidecar.counters().count(UnguidedReason::kDeadline),
            19u);

  // 3. Restart on the same database and port: guided again, with a reopened session.
  server = std::make_unique<ServerProcess>(dir.path().string());
  ASSERT_TRUE(server->Start(flags, endpoint));
  EXPECT_EQ(server->endpoint(), endpoint);
  LoopStats back;
  int guided_again = 0;
  const auto until = Clock::now() + std::chrono::seconds(5);
  while (guided_again < 5 && Clock::now() < until) {
    const QueryDiagnostics d = QueryOnce(sidecar, step++, &back);
    guided_again += d.guided;
    std::this_thread::sleep_for(milliseconds(2));
  }
  EXPECT_EQ(guided_again, 5) << "retrieval never came back after the restart";
  EXPECT_LE(back.late, kLatePerPhase) << "queries later than deadline + " << kSlack.count() << " us";
  EXPECT_GE(sidecar.counters().count(UnguidedReason::kSessionLost), 1u)
      << "the new server knows no old session";
  EXPECT_EQ(sidecar.counters().sessions_opened, 2u);
  EXPECT_TRUE(sidecar.EndEpisode().ok());

  std::printf("alive: %d/%d guided\n", alive.guided, alive.queries);
  alive.worst.Print("alive");
  std::printf("killed: %d queries, %llu misses\n", dying.queries,
              static_cast<unsigned long long>(misses_dead));
  dying.worst.Print("killed");
  std::printf("restarted: %d queries until 5 guided\n", back.queries);
  back.worst.Print("restarted");
  EXPECT_EQ(server->Stop(SIGTERM), 0) << ReadFile(log);
}

#endif  // TRACEFLOW_SERVER_BINARY

}  // namespace
}  // namespace traceflow::sidecar
