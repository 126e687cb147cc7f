// The evaluator's retrieval lag (client/eval/arm_runner.h RetrievalLag, ArmSpec::retrieval_lag,
// --retrieval-lag and the -lag1 arm suffix; docs/evaluation.md, "Retrieval lag"): which
// head input each query retrieves with, the command line that sets it, and an evaluation of
// the packing mock through the real server where lag 0 is the evaluator of before.
#include <cmath>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "client/eval/arm_runner.h"
#include "client/eval/cli.h"
#include "client/eval/evaluation.h"

namespace traceflow::eval {
namespace {

std::vector<float> Read(const float* p, std::size_t n) { return std::vector<float>(p, p + n); }

TEST(RetrievalLag, LagZeroPassesTheQuerysOwnHeadInput) {
  RetrievalLag lag(0);
  const std::vector<float> a{1, 2, 3}, b{4, 5, 6};
  lag.BeginEpisode();
  EXPECT_EQ(lag.Key(a.data(), a.size()), a.data());  // the same pointer: nothing copied
  EXPECT_EQ(lag.Key(b.data(), b.size()), b.data());
  EXPECT_EQ(lag.lagged(), 0u);
}

TEST(RetrievalLag, LagOneRetrievesWithThePreviousQueryOfTheSameEpisode) {
  RetrievalLag lag(1);
  const std::vector<float> x0{1, 0, 0}, x1{0, 1, 0}, x2{0, 0, 1}, y0{7, 7, 7};
  lag.BeginEpisode();
  // The first query has no previous state of its episode: its own (as vlm_timing="lag").
  EXPECT_EQ(Read(lag.Key(x0.data(), 3), 3), x0);
  EXPECT_EQ(Read(lag.Key(x1.data(), 3), 3), x0);  // query 1 retrieves with observation 0
  EXPECT_EQ(Read(lag.Key(x2.data(), 3), 3), x1);
  EXPECT_EQ(lag.lagged(), 2u);
  // A new episode never sees the last one's state.
  lag.BeginEpisode();
  EXPECT_EQ(Read(lag.Key(y0.data(), 3), 3), y0);
  EXPECT_EQ(Read(lag.Key(x0.data(), 3), 3), y0);
  EXPECT_EQ(lag.lagged(), 3u);
}

Result<EvalOptions> Resolve(const std::string& arms, int retrieval_lag) {
  EvalOptions o;
  CliExtras x;
  x.arms = arms;
  x.retrieval_lag = retrieval_lag;
  TF_RETURN_IF_ERROR(ResolveCommandLine(x, &o));
  return o;
}

TEST(RetrievalLagCli, ArmSuffixesAndTheFlagSetEachArmsLag) {
  Result<EvalOptions> o = Resolve("base,bounded,bounded-lag1,simcaps-lag1", -1);
  ASSERT_TRUE(o.ok()) << o.status().ToString();
  ASSERT_EQ(o->arms.size(), 4u);
  EXPECT_EQ(o->arms[0].retrieval_lag, 0);
  EXPECT_EQ(o->arms[1].name, "TraceFlow (bounded)");
  EXPECT_EQ(o->arms[1].retrieval_lag, 0);
  EXPECT_EQ(o->arms[2].name, "TraceFlow (bounded, lag 1)");
  EXPECT_EQ(o->arms[2].retrieval_lag, 1);
  EXPECT_EQ(o->arms[3].name, "TraceFlow (bounded, sim. caps, lag 1)");
  EXPECT_EQ(o->arms[3].retrieval_lag, 1);
  EXPECT_TRUE(o->arms[3].similarity_caps);

  // --retrieval-lag 1 lags every TraceFlow arm; a -lag0 suffix keeps one at 0.
  o = Resolve("base,bounded,direct-lag0", 1);
  ASSERT_TRUE(o.ok()) << o.status().ToString();
  EXPECT_EQ(o->arms[0].retrieval_lag, 0);
  EXPECT_EQ(o->arms[1].retrieval_lag, 1);
  EXPECT_EQ(o->arms[2].retrieval_lag, 0);
  EXPECT_EQ(o->arms[2].name, "TraceFlow (direct)");
  o = Resolve("", 1);  // the default arms
  ASSERT_TRUE(o.ok()) << o.status().ToString();
  for (const ArmSpec& a : o->arms) EXPECT_EQ(a.retrieval_lag, a.kind == ArmKind::kBase ? 0 : 1) << a.name;

  Result<EvalOptions> bad = Resolve("base-lag1", -1);
  EXPECT_EQ(bad.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(bad.status().message().find("base does not retrieve"), std::string::npos) << bad.status().ToString();
  bad = Resolve("bounded-lag2", -1);
  EXPECT_EQ(bad.status().code(), StatusCode::kInvalidArgument);

  EvalOptions v;
  v.arms = DefaultArms(1);
  v.arms[0].retrieval_lag = 1;  // Base
  EXPECT_EQ(v.Validate().code(), StatusCode::kInvalidArgument);
  v.arms = DefaultArms(1);
  v.arms[1].retrieval_lag = 2;
  EXPECT_EQ(v.Validate().code(), StatusCode::kInvalidArgument);
}

#ifdef TRACEFLOW_SERVER_BINARY
TEST(RetrievalLagEvaluation, LagZeroIsTheEvaluatorOfBeforeAndLagOneRunsGuided) {
  EvalOptions o;
  o.seed = 11;
  o.episodes = 40;
  o.demos = 60;
  o.threads = 2;
  o.server_binary = TRACEFLOW_SERVER_BINARY;
  const std::vector<ArmSpec> all = DefaultArms(1);
  o.arms = {all[1], WithRetrievalLag(all[1], 0), WithRetrievalLag(all[1], 1)};
  Result<EvalReport> r = RunEvaluation(o, nullptr);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  const ArmResult &plain = r->arms[0], &lag0 = r->arms[1], &lag1 = r->arms[2];
  EXPECT_EQ(lag0.spec.name, plain.spec.name);
  EXPECT_EQ(lag1.spec.name, "TraceFlow (bounded, lag 1)");
  // Lag 0: the same episodes, step for step, as an arm that never heard of the lag.
  ASSERT_EQ(lag0.episodes.size(), plain.episodes.size());
  for (std::size_t e = 0; e < plain.episodes.size(); ++e) {
    EXPECT_EQ(lag0.episodes[e].entry_order, plain.episodes[e].entry_order) << e;
    EXPECT_EQ(lag0.episodes[e].steps, plain.episodes[e].steps) << e;
  }
  // (Sums over worker threads: equal up to the order of the additions.)
  EXPECT_NEAR(lag0.diagnostics.chunk_shift, plain.diagnostics.chunk_shift, 1e-9 * plain.diagnostics.chunk_shift);
  EXPECT_EQ(lag0.diagnostics.target_changed, plain.diagnostics.target_changed);
  // Lag 1: every query still guided, none missed; the consecutive-query diagnosis is filled.
  EXPECT_GT(lag1.queries, 0u);
  EXPECT_EQ(lag1.guided, lag1.queries);
  EXPECT_EQ(lag1.misses, 0u);
  EXPECT_GT(lag1.diagnostics.consecutive, 0u);
  EXPECT_LE(lag1.diagnostics.windows_changed, lag1.diagnostics.consecutive);
  EXPECT_GT(std::abs(lag1.diagnostics.chunk_shift - plain.diagnostics.chunk_shift),
            1e-6 * plain.diagnostics.chunk_shift)
      << "the lag changed no chunk";
  // The table names the lag only when an arm has one.
  const std::string table = FormatTable(*r);
  EXPECT_NE(table.find("lag 1: windows changed"), std::string::npos) << table;
  EvalReport without = *r;
  without.arms.pop_back();
  EXPECT_EQ(FormatTable(without).find("Consecutive guided queries"), std::string::npos);
}
#endif

}  // namespace
}  // namespace traceflow::eval
