// The evaluator's statistics beyond McNemar (client/eval/mcnemar.h: the Wilson interval and
// the paired sign test's counts) and its command line's seed splits (client/eval/cli.h).
// The Wilson reference values are computed here from the closed form with long double.
#include <cmath>
#include <cstdint>
#include <iterator>
#include <vector>

#include <gtest/gtest.h>

#include "client/eval/cli.h"
#include "client/eval/mcnemar.h"

namespace traceflow::eval {
namespace {

TEST(Wilson, MatchesTheClosedFormAndKnownValues) {
  // Known 95 % values: 0/10 -> [0, 0.2775], 5/10 -> [0.2366, 0.7634], 10/10 -> [0.7225, 1].
  EXPECT_NEAR(WilsonInterval(0, 10).low, 0.0, 1e-12);
  EXPECT_NEAR(WilsonInterval(0, 10).high, 0.27754, 1e-4);
  EXPECT_NEAR(WilsonInterval(5, 10).low, 0.23659, 1e-4);
  EXPECT_NEAR(WilsonInterval(5, 10).high, 0.76341, 1e-4);
  EXPECT_NEAR(WilsonInterval(10, 10).low, 0.72246, 1e-4);
  EXPECT_NEAR(WilsonInterval(10, 10).high, 1.0, 1e-12);
  const long double z = 1.959963984540054L;
  for (int n : {1, 7, 40, 1000}) {
    for (int k = 0; k <= n; k += std::max(1, n / 9)) {
      const long double p = static_cast<long double>(k) / n;
      const long double c = (p + z * z / (2 * n)) / (1 + z * z / n);
      const long double h = z * std::sqrt(p * (1 - p) / n + z * z / (4.0L * n * n)) / (1 + z * z / n);
      const Interval ci = WilsonInterval(k, n);
      EXPECT_NEAR(ci.low, static_cast<double>(std::max(0.0L, c - h)), 1e-12) << k << "/" << n;
      EXPECT_NEAR(ci.high, static_cast<double>(std::min(1.0L, c + h)), 1e-12) << k << "/" << n;
      EXPECT_LE(ci.low, static_cast<double>(p) + 1e-15);
      EXPECT_GE(ci.high, static_cast<double>(p) - 1e-15);
    }
  }
  EXPECT_EQ(WilsonInterval(3, 0).low, 0.0);
  EXPECT_EQ(WilsonInterval(3, 0).high, 1.0);
}

TEST(SignTest, CountsStrictlyBetterAndWorsePairsAndDropsTies) {
  const Discordance d = CountSigns({4, 2, 2, 0, 3, 1}, {3, 2, 4, 1, 3, 0});
  EXPECT_EQ(d.b, 2);  // 4 > 3, 1 > 0
  EXPECT_EQ(d.c, 2);  // 2 < 4, 0 < 1
  const Discordance worse = CountSigns({0, 0, 0, 0, 0, 0}, {1, 2, 3, 4, 1, 1});
  EXPECT_EQ(worse.b, 0);
  EXPECT_EQ(worse.c, 6);
  EXPECT_NEAR(McNemarExactP(worse.b, worse.c), 2.0 / 64.0, 1e-15);
}

TEST(SeedList, ParsesSinglesRangesAndLists) {
  Result<std::vector<std::uint64_t>> s = ParseSeedList("3001,3004-3006");
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_EQ(*s, (std::vector<std::uint64_t>{3001, 3004, 3005, 3006}));
  EXPECT_FALSE(ParseSeedList("").ok());
  EXPECT_FALSE(ParseSeedList("30x1").ok());
  EXPECT_FALSE(ParseSeedList("3005-3001").ok());
  EXPECT_FALSE(ParseSeedList("-3").ok());
}

TEST(SeedSplit, DefaultsToTheSplitsFirstSeedAndRejectsSeedsOutsideIt) {
  EvalOptions o;
  o.task = "mujoco";
  ASSERT_TRUE(ResolveCommandLine({}, &o).ok());
  EXPECT_EQ(o.split, "dev");
  EXPECT_EQ(o.run_seeds, (std::vector<std::uint64_t>{3001}));

  EvalOptions t;
  t.task = "mujoco";
  t.split = "test";
  ASSERT_TRUE(ResolveCommandLine({"4001-4003", ""}, &t).ok());
  EXPECT_EQ(t.run_seeds, (std::vector<std::uint64_t>{4001, 4002, 4003}));

  EvalOptions leak;
  leak.task = "mujoco";
  leak.split = "dev";
  const Status s = ResolveCommandLine({"4001", ""}, &leak);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << "a TEST seed must not run under the dev split";

  EvalOptions mock;  // the mock keeps its single --seed unless a split is asked for
  ASSERT_TRUE(ResolveCommandLine({}, &mock).ok());
  EXPECT_TRUE(mock.run_seeds.empty());
  EXPECT_EQ(mock.EffectiveRunSeeds(), (std::vector<std::uint64_t>{1}));
}

TEST(ArmSelection, PicksArmsByShortNameInTheGivenOrder) {
  EvalOptions o;
  ASSERT_TRUE(ResolveCommandLine({"", "direct,base"}, &o).ok());
  ASSERT_EQ(o.arms.size(), 2u);
  EXPECT_EQ(o.arms[0].name, "TraceFlow (direct)");
  EXPECT_EQ(o.arms[0].guidance.mode, guidance::GuidanceMode::kDirect);
  EXPECT_EQ(o.arms[1].kind, ArmKind::kBase);
  EvalOptions bad;
  EXPECT_EQ(ResolveCommandLine({"", "base,oracle"}, &bad).code(), StatusCode::kInvalidArgument);
  EvalOptions rule;
  rule.rounds = 3;
  rule.admission = "failure";
  ASSERT_TRUE(ResolveCommandLine({"", "stacking"}, &rule).ok());
  ASSERT_EQ(rule.arms.size(), 1u);
  EXPECT_EQ(rule.arms[0].admission, "failure");
  EXPECT_EQ(rule.arms[0].rounds, 3);
}

TEST(ArmSelection, KPosAndKNegOverrideEveryTraceFlowArmButNotBase) {
  EvalOptions o;
  CliExtras x;
  x.arms = "base,bounded,direct";
  x.k_pos = 1;
  ASSERT_TRUE(ResolveCommandLine(x, &o).ok());
  ASSERT_EQ(o.arms.size(), 3u);
  EXPECT_EQ(o.arms[0].guidance.k_pos, 0);  // Base retrieves nothing
  EXPECT_EQ(o.arms[1].guidance.k_pos, 1);
  EXPECT_EQ(o.arms[2].guidance.k_pos, 1);
  EXPECT_EQ(o.arms[1].guidance.k_neg, guidance::GuidanceConfig{}.k_neg);  // untouched
  // Without --arms the default arms get the override too.
  EvalOptions all;
  CliExtras y;
  y.k_neg = 0;
  ASSERT_TRUE(ResolveCommandLine(y, &all).ok());
  ASSERT_FALSE(all.arms.empty());
  for (const ArmSpec& a : all.arms) {
    if (a.kind != ArmKind::kBase) {
      EXPECT_EQ(a.guidance.k_neg, 0) << a.name;
      EXPECT_EQ(a.guidance.k_pos, guidance::GuidanceConfig{}.k_pos) << a.name;
    }
  }
}

TEST(ArmSelection, PresetAndGuidanceSettingsApplyToTraceFlowArmsKeepingTheirMode) {
  EvalOptions o;
  CliExtras x;
  x.arms = "base,bounded,direct";
  x.preset = "realworld";
  x.guidance = {"c_pos=0.5", "lambda_max=0.3"};
  ASSERT_TRUE(ResolveCommandLine(x, &o).ok());
  ASSERT_EQ(o.arms.size(), 3u);
  EXPECT_EQ(o.arms[0].guidance.k_pos, 0);  // Base untouched
  for (std::size_t i = 1; i < 3; ++i) {
    EXPECT_EQ(o.arms[i].guidance.k_pos, 8);
    EXPECT_EQ(o.arms[i].guidance.k_neg, 8);
    EXPECT_FLOAT_EQ(o.arms[i].guidance.c_total, 0.10f);
    EXPECT_FLOAT_EQ(o.arms[i].guidance.c_pos, 0.5f);
    EXPECT_FLOAT_EQ(o.arms[i].guidance.lambda_max, 0.3f);
  }
  EXPECT_EQ(o.arms[1].guidance.mode, guidance::GuidanceMode::kBounded);
  EXPECT_EQ(o.arms[2].guidance.mode, guidance::GuidanceMode::kDirect);
  // A bad key or an out-of-range value is an error naming it.
  EvalOptions bad;
  CliExtras y;
  y.guidance = {"c_toal=1"};
  const Status s = ResolveCommandLine(y, &bad);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("c_toal"), std::string::npos) << s.ToString();
  EvalOptions range;
  CliExtras z;
  z.guidance = {"t_cut=1.5"};
  EXPECT_EQ(ResolveCommandLine(z, &range).code(), StatusCode::kInvalidArgument);
}

TEST(ArmSelection, TheSimilarityCapsArmKeepsItsCapsOverAPreset) {
  EvalOptions o;
  CliExtras x;
  x.arms = "base,simcaps";
  x.preset = "realworld";
  ASSERT_TRUE(ResolveCommandLine(x, &o).ok());
  ASSERT_EQ(o.arms.size(), 2u);
  const ArmSpec& caps = o.arms[1];
  EXPECT_TRUE(caps.similarity_caps);
  EXPECT_EQ(caps.guidance.mode, guidance::GuidanceMode::kBounded);
  EXPECT_EQ(caps.guidance.k_pos, 8);  // the preset
  EXPECT_FLOAT_EQ(caps.guidance.trust_gain, kSimilarityCapsGain);
  EXPECT_FLOAT_EQ(caps.guidance.trust_similarity, kSimilarityCapsThreshold);
  // The paper's arms never get them.
  EvalOptions d;
  ASSERT_TRUE(ResolveCommandLine({}, &d).ok());
  for (const ArmSpec& a : DefaultArms(1)) EXPECT_FLOAT_EQ(a.guidance.trust_gain, 0.0f) << a.name;
  // --guidance still wins over the arm's own settings.
  EvalOptions w;
  CliExtras y;
  y.arms = "simcaps";
  y.guidance = {"trust_gain=2"};
  ASSERT_TRUE(ResolveCommandLine(y, &w).ok());
  EXPECT_FLOAT_EQ(w.arms[0].guidance.trust_gain, 2.0f);
}

TEST(EvalFlags, LayoutBaseAndHeadFlagsReachTheTaskOptions) {
  EvalOptions o;
  CliExtras x;
  CLI::App app;
  AddEvalFlags(app, &o, &x);
  const char* argv[] = {"eval", "--task", "mujoco", "--layout", "regions", "--jitter", "0.01", "--base",
                        "ordered", "--head", "t-dense5", "--preset", "realworld", "--guidance", "c_total=0.3",
                        "--diagnostics", "off"};
  ASSERT_NO_THROW(app.parse(static_cast<int>(std::size(argv)), argv));
  EXPECT_EQ(o.mujoco.layout, "regions");
  EXPECT_DOUBLE_EQ(o.mujoco.jitter, 0.01);
  EXPECT_EQ(o.mujoco.base, "ordered");
  EXPECT_EQ(o.mujoco.head, "t-dense5");
  EXPECT_EQ(x.preset, "realworld");
  ASSERT_EQ(x.guidance.size(), 1u);
  EXPECT_FALSE(o.diagnostics);
  CLI::App strict;
  EvalOptions p;
  CliExtras q;
  AddEvalFlags(strict, &p, &q);
  const char* wrong[] = {"eval", "--layout", "grid"};
  EXPECT_THROW(strict.parse(3, wrong), CLI::ValidationError);
}

}  // namespace
}  // namespace traceflow::eval
