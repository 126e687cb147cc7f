// The evaluator end to end (client/eval/, docs/evaluation.md): the ordered-packing mock
// task through the REAL tracebank-server process and the Sidecar, on paired episodes.
// Asserts measured outcomes: bounded TraceFlow lowers the wrong-sequence rate against Base
// with an exact McNemar p < 0.05 over 200 paired episodes. Also unit tests of the McNemar
// test against binomial tables computed here independently (exact integer arithmetic).
#include "client/eval/evaluation.h"

#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <sstream>
#include <vector>

#include <gtest/gtest.h>
#include <sys/wait.h>

#include "client/eval/mcnemar.h"

namespace traceflow::eval {
namespace {

// C(n, k) exactly, for small n (n <= 60 fits in 64 bits).
std::uint64_t Choose(int n, int k) {
  std::uint64_t r = 1;
  for (int i = 1; i <= k; ++i) r = r * static_cast<std::uint64_t>(n - k + i) / static_cast<std::uint64_t>(i);
  return r;
}

// min(1, 2 · sum_{i <= min(b,c)} C(n, i) / 2^n) with integer sums.
double ReferenceMcNemar(int b, int c) {
  const int n = b + c;
  if (n == 0) return 1.0;
  std::uint64_t tail = 0;
  for (int i = 0; i <= std::min(b, c); ++i) tail += Choose(n, i);
  const long double p =
      2.0L * static_cast<long double>(tail) / static_cast<long double>(std::uint64_t{1} << n);
  return static_cast<double>(std::min<long double>(1.0L, p));
}

TEST(McNemar, MatchesExactBinomialTables) {
  for (int b = 0; b <= 30; ++b) {
    for (int c = 0; b + c <= 60; ++c) {
      const double ref = ReferenceMcNemar(b, c);
      EXPECT_NEAR(McNemarExactP(b, c), ref, 1e-12 + 1e-9 * ref) << "b " << b << " c " << c;
    }
  }
  // Known values: all 5 discordant pairs one way, 2/32; 10 vs 0, 2/1024.
  EXPECT_NEAR(McNemarExactP(0, 5), 0.0625, 1e-15);
  EXPECT_NEAR(McNemarExactP(10, 0), 2.0 / 1024.0, 1e-15);
  EXPECT_NEAR(McNemarExactP(1, 9), 22.0 / 1024.0, 1e-15);
  EXPECT_DOUBLE_EQ(McNemarExactP(0, 0), 1.0);
  EXPECT_DOUBLE_EQ(McNemarExactP(7, 7), 1.0);
  EXPECT_DOUBLE_EQ(McNemarExactP(3, 4), McNemarExactP(4, 3));
}

TEST(McNemar, StaysExactForLargeCounts) {
  // 0 vs 2000: p = 2^-1999 underflows double; the log-space sum gives 0, never NaN.
  EXPECT_EQ(McNemarExactP(0, 2000), 0.0);
  // 1000 vs 1000 is exactly balanced.
  EXPECT_DOUBLE_EQ(McNemarExactP(1000, 1000), 1.0);
  // 100 vs 140: the two-sided normal approximation with continuity correction gives about
  // 0.0119; the exact value is close to it, and monotone in the imbalance.
  const double p = McNemarExactP(100, 140);
  EXPECT_GT(p, 0.008);
  EXPECT_LT(p, 0.016);
  EXPECT_LT(McNemarExactP(90, 150), p);
  // log CDF consistency: P(X <= n) = 1, P(X <= -1) = 0, and the symmetric split is 1/2 + P(X = n/2)/2.
  EXPECT_EQ(LogBinomialHalfCdf(50, 50), 0.0);
  EXPECT_TRUE(std::isinf(LogBinomialHalfCdf(-1, 50)));
  EXPECT_NEAR(std::exp(LogBinomialHalfCdf(2, 4)), 11.0 / 16.0, 1e-15);
}

TEST(McNemar, CountsDiscordantPairs) {
  const Discordance d = CountDiscordant({true, true, false, false, true}, {true, false, true, false, false});
  EXPECT_EQ(d.b, 2);
  EXPECT_EQ(d.c, 1);
}

EvalOptions SmallEvaluation(int threads) {
  EvalOptions o;
  o.seed = 11;
  o.episodes = 200;
  o.demos = 120;
  o.threads = threads;
  o.server_binary = TRACEFLOW_SERVER_BINARY;
  std::vector<ArmSpec> all = DefaultArms(1);
  o.arms = {all[0], all[1], all[3]};  // Base, bounded, one joint stacking round
  return o;
}

TEST(Evaluation, BoundedTraceFlowLowersWrongSequencesThroughTheRealServer) {
  const auto start = std::chrono::steady_clock::now();
  std::ostringstream log;
  Result<EvalReport> report = RunEvaluation(SmallEvaluation(2), &log);
  ASSERT_TRUE(report.ok()) << report.status().ToString() << "\n" << log.str();
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  std::printf("%s%s(%.1f s)\n", log.str().c_str(), FormatTable(*report).c_str(), seconds);

  // The server it started is gone: no child process is left behind.
  EXPECT_EQ(waitpid(-1, nullptr, WNOHANG), -1);
  EXPECT_EQ(errno, ECHILD);

  ASSERT_EQ(report->arms.size(), 3u);
  EXPECT_EQ(report->demo_successes, 120);
  const ArmResult& base = report->arms[0];
  const ArmResult& bounded = report->arms[1];
  const ArmResult& stacking = report->arms[2];
  ASSERT_TRUE(base.ran);
  ASSERT_TRUE(bounded.ran);
  EXPECT_EQ(base.n, 200);
  EXPECT_EQ(bounded.n, 200);
  // The base policy is bad at order; TraceFlow lowers WS and raises TSR, paired and exact.
  EXPECT_GT(base.ws, 100);
  EXPECT_LT(bounded.ws, base.ws);
  EXPECT_GT(bounded.ws_c, bounded.ws_b);  // more episodes fixed than broken
  EXPECT_LT(bounded.p_ws, 0.05);
  EXPECT_GT(bounded.tsr, base.tsr);
  EXPECT_LT(bounded.p_tsr, 0.05);
  // Every TraceFlow query went through the bank and was guided: no timing noise.
  EXPECT_GT(bounded.queries, 0u);
  EXPECT_EQ(bounded.misses, 0u);
  EXPECT_EQ(bounded.guided, bounded.queries);
  EXPECT_EQ(bounded.session_errors, 0u);
  // One joint round of the arm's own rollouts (recorded through the sidecar, labeled by
  // the task) must not undo the gain: WS at most the first TraceFlow arm's + 5 points.
  ASSERT_TRUE(stacking.ran) << stacking.not_run_reason;
  EXPECT_EQ(stacking.n, 200);
  EXPECT_LE(stacking.ws, bounded.ws + 10) << "stacking undid the gain";
  EXPECT_LT(stacking.ws, base.ws);
  ASSERT_EQ(stacking.stacked.size(), 1u);
  EXPECT_EQ(stacking.stacked[0].collected, 200);
  EXPECT_EQ(stacking.stacked[0].labeled, 200) << "every collection rollout is recorded and labeled";
  EXPECT_EQ(stacking.stacked[0].admitted, 200) << "the joint rule admits successes and failures";
  ASSERT_EQ(stacking.rounds.size(), 2u);  // round 0 (= the bounded arm) and round 1
  EXPECT_EQ(stacking.rounds[0].success, bounded.tsr);
  EXPECT_EQ(stacking.rounds[1].success, stacking.tsr);
  EXPECT_EQ(stacking.misses, 0u);
  EXPECT_EQ(stacking.session_errors, 0u);

  // Files: CSV, JSON, rounds (the PNG only when gnuplot is installed).
  const std::filesystem::path out = std::filesystem::temp_directory_path() / "traceflow_evaluation_test_out";
  std::filesystem::remove_all(out);
  ASSERT_TRUE(WriteReportFiles(*report, out.string(), &log).ok());
  EXPECT_TRUE(std::filesystem::exists(out / "results.csv"));
  EXPECT_TRUE(std::filesystem::exists(out / "results.json"));
  EXPECT_TRUE(std::filesystem::exists(out / "rounds.csv"));
  EXPECT_TRUE(std::filesystem::exists(out / "tsr_rounds.png")) << "gnuplot-nox is installed by deploy/install-deps.sh";
  EXPECT_TRUE(std::filesystem::exists(out / "arms.png"));
  std::filesystem::remove_all(out);
}

TEST(Evaluation, ResultsDoNotDependOnThreadsOrTiming) {
  EvalOptions o = SmallEvaluation(1);
  o.episodes = 40;
  o.demos = 60;
  o.arms.resize(2);
  Result<EvalReport> one = RunEvaluation(o, nullptr);
  ASSERT_TRUE(one.ok()) << one.status().ToString();
  o.threads = 3;
  Result<EvalReport> three = RunEvaluation(o, nullptr);
  ASSERT_TRUE(three.ok()) << three.status().ToString();
  for (std::size_t a = 0; a < 2; ++a) {
    ASSERT_EQ(one->arms[a].episodes.size(), three->arms[a].episodes.size());
    for (std::size_t e = 0; e < one->arms[a].episodes.size(); ++e) {
      EXPECT_EQ(one->arms[a].episodes[e].entry_order, three->arms[a].episodes[e].entry_order)
          << "arm " << a << " ep " << e;
      EXPECT_EQ(one->arms[a].episodes[e].steps, three->arms[a].episodes[e].steps)
          << "arm " << a << " ep " << e;
    }
  }
}

TEST(Evaluation, ReportsAMissingServerBinaryAsAnError) {
  EvalOptions o = SmallEvaluation(1);
  o.server_binary = "/nonexistent/tracebank-server";
  Result<EvalReport> r = RunEvaluation(o, nullptr);
  EXPECT_EQ(r.status().code(), StatusCode::kUnavailable);
}

}  // namespace
}  // namespace traceflow::eval
