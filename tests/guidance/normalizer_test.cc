// Tests of the policy normalizer against values computed by hand, and of reading openpi's
// norm_stats.json format.
#include "guidance/normalizer.h"

#include <cmath>
#include <limits>
#include <vector>

#include <gtest/gtest.h>

namespace traceflow::guidance {
namespace {

// The shape openpi's serialize_json writes (pydantic, indent 2), trimmed to 3 dimensions.
constexpr const char* kOpenpiStats = R"({
  "norm_stats": {
    "state": {
      "mean": [0.5, 0.5, 0.5],
      "std": [1.0, 1.0, 1.0],
      "q01": null,
      "q99": null
    },
    "actions": {
      "mean": [1.0, -2.0, 0.25],
      "std": [0.5, 2.0, 0.0],
      "q01": [-1.0, 0.0, 0.5],
      "q99": [3.0, 10.0, 0.5]
    }
  }
})";

TEST(Normalizer, IdentityCopiesTheActiveColumns) {
  const Normalizer n = Normalizer::Identity(2);
  const std::vector<float> x = {1.5f, -2.0f, 9.0f, 3.0f, 4.0f, 9.0f};  // rows of stride 3
  std::vector<float> y(6, -7.0f);
  ASSERT_TRUE(n.Normalize(x.data(), 2, y.data(), 3, 3).ok());
  EXPECT_EQ(y, (std::vector<float>{1.5f, -2.0f, -7.0f, 3.0f, 4.0f, -7.0f}));
}

TEST(Normalizer, ZScoreMatchesHandValues) {
  auto n = Normalizer::ZScore({1.0f, -2.0f}, {0.5f, 2.0f}, 2);
  ASSERT_TRUE(n.ok()) << n.status().ToString();
  // (2 − 1)/(0.5 + 1e-6) = 1.999996, (0 + 2)/(2 + 1e-6) = 0.9999995,
  // (1 − 1)/0.500001 = 0,             (−6 + 2)/2.000001 = −1.999999.
  const std::vector<float> x = {2.0f, 0.0f, 1.0f, -6.0f};
  std::vector<float> y(4);
  ASSERT_TRUE(n->Normalize(x.data(), 2, y.data()).ok());
  EXPECT_NEAR(y[0], 1.999996, 1e-6);
  EXPECT_NEAR(y[1], 0.9999995, 1e-6);
  EXPECT_NEAR(y[2], 0.0, 1e-7);
  EXPECT_NEAR(y[3], -1.999999, 1e-6);
  std::vector<float> back(4);
  ASSERT_TRUE(n->Unnormalize(y.data(), 2, back.data()).ok());
  for (int i = 0; i < 4; ++i) EXPECT_NEAR(back[i], x[i], 1e-6) << i;
}

TEST(Normalizer, QuantileMatchesHandValuesWithoutClipping) {
  auto n = Normalizer::Quantile({-1.0f, 0.0f}, {3.0f, 10.0f}, 2);
  ASSERT_TRUE(n.ok()) << n.status().ToString();
  // 2(x − q01)/(q99 − q01 + 1e-6) − 1:
  //   x = −1 → −1;  x = 3 → 2·4/4.000001 − 1 = 0.9999995;  x = 1 → 2·2/4.000001 − 1 = −2.5e−7;
  //   x = 0 → −1;   x = 10 → 0.9999998;   x = 15 (outside q99, no clipping) → 2·15/10.000001 − 1 = 1.9999997.
  const std::vector<float> x = {-1.0f, 0.0f, 3.0f, 10.0f, 1.0f, 15.0f};
  std::vector<float> y(6);
  ASSERT_TRUE(n->Normalize(x.data(), 3, y.data()).ok());
  EXPECT_NEAR(y[0], -1.0, 1e-7);
  EXPECT_NEAR(y[1], -1.0, 1e-7);
  EXPECT_NEAR(y[2], 0.9999995, 1e-6);
  EXPECT_NEAR(y[3], 0.9999998, 1e-6);
  EXPECT_NEAR(y[4], -2.5e-7, 1e-6);
  EXPECT_NEAR(y[5], 1.9999997, 1e-6);
  std::vector<float> back(6);
  ASSERT_TRUE(n->Unnormalize(y.data(), 3, back.data()).ok());
  for (int i = 0; i < 6; ++i) EXPECT_NEAR(back[i], x[i], 2e-6) << i;
}

TEST(Normalizer, InPlaceAndStridedLayoutsTouchOnlyTheActiveBlock) {
  // A 2×4 chunk (d = 4) whose first 2 columns are the robot's.
  auto n = Normalizer::ZScore({1.0f, 1.0f}, {1.0f, 1.0f}, 2);
  ASSERT_TRUE(n.ok());
  std::vector<float> chunk = {3.0f, 1.0f, 42.0f, 43.0f, -1.0f, 2.0f, 44.0f, 45.0f};
  ASSERT_TRUE(n->Normalize(chunk.data(), 2, chunk.data(), 4, 4).ok());
  EXPECT_NEAR(chunk[0], 2.0 / 1.000001, 1e-6);
  EXPECT_NEAR(chunk[1], 0.0, 1e-7);
  EXPECT_EQ(chunk[2], 42.0f);
  EXPECT_EQ(chunk[3], 43.0f);
  EXPECT_NEAR(chunk[4], -2.0 / 1.000001, 1e-6);
  EXPECT_EQ(chunk[7], 45.0f);
  // Packed rows (stride 2) into padded rows (stride 4).
  const std::vector<float> packed = {2.0f, 3.0f};
  std::vector<float> padded(4, 0.0f);
  ASSERT_TRUE(n->Normalize(packed.data(), 1, padded.data(), 2, 4).ok());
  EXPECT_NEAR(padded[1], 2.0 / 1.000001, 1e-6);
  EXPECT_EQ(padded[2], 0.0f);
  EXPECT_EQ(n->Normalize(packed.data(), 1, padded.data(), 1, 4).code(), StatusCode::kInvalidArgument);
}

TEST(Normalizer, NonFiniteInputIsRejectedAndTheOutputLeftAlone) {
  auto n = Normalizer::ZScore({0.0f}, {1.0f}, 1);
  ASSERT_TRUE(n.ok());
  const std::vector<float> x = {1.0f, std::numeric_limits<float>::quiet_NaN()};
  std::vector<float> y = {5.0f, 5.0f};
  const Status s = n->Normalize(x.data(), 2, y.data());
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("row 1"), std::string::npos) << s.message();
  EXPECT_EQ(y, (std::vector<float>{5.0f, 5.0f}));
  const std::vector<float> inf = {std::numeric_limits<float>::infinity()};
  EXPECT_EQ(n->Unnormalize(inf.data(), 1, y.data()).code(), StatusCode::kInvalidArgument);
  // std = 0 divides by 1e-6: 1e35 / 1e-6 overflows float32.
  auto tight = Normalizer::ZScore({0.0f}, {0.0f}, 1);
  ASSERT_TRUE(tight.ok());
  const std::vector<float> big = {1e35f};
  EXPECT_EQ(tight->Normalize(big.data(), 1, y.data()).code(), StatusCode::kInvalidArgument);
}

TEST(Normalizer, BadStatisticsAreRejected) {
  EXPECT_EQ(Normalizer::ZScore({0.0f}, {-1.0f}, 1).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Normalizer::ZScore({0.0f}, {1.0f}, 2).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Normalizer::ZScore({NAN}, {1.0f}, 1).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Normalizer::Quantile({1.0f}, {0.0f}, 1).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Normalizer::Quantile({0.0f}, {INFINITY}, 1).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Normalizer::ZScore({0.0f}, {1.0f}, 0).status().code(), StatusCode::kInvalidArgument);
}

TEST(Normalizer, ReadsOpenpiNormStats) {
  auto stats = ParseOpenpiNormStats(kOpenpiStats);
  ASSERT_TRUE(stats.ok()) << stats.status().ToString();
  EXPECT_EQ(stats->mean, (std::vector<float>{1.0f, -2.0f, 0.25f}));
  EXPECT_EQ(stats->q99, (std::vector<float>{3.0f, 10.0f, 0.5f}));

  auto z = Normalizer::FromStats(NormalizationKind::kZScore, *stats, 3);
  ASSERT_TRUE(z.ok()) << z.status().ToString();
  const std::vector<float> x = {2.0f, 0.0f, 0.25f};
  std::vector<float> y(3);
  ASSERT_TRUE(z->Normalize(x.data(), 1, y.data()).ok());
  EXPECT_NEAR(y[0], 1.999996, 1e-6);
  EXPECT_NEAR(y[1], 0.9999995, 1e-6);
  EXPECT_NEAR(y[2], 0.0, 1e-7);  // std = 0 and x = mean

  // Statistics longer than d_robot: the first d_robot entries are used, as openpi slices them.
  auto q2 = Normalizer::FromStats(NormalizationKind::kQuantile, *stats, 2);
  ASSERT_TRUE(q2.ok()) << q2.status().ToString();
  EXPECT_EQ(q2->dim(), 2);
  // A constant dimension (q01 = q99 = 0.5): 2(x − 0.5)/1e-6 − 1; at x = 0.5 exactly −1.
  auto q3 = Normalizer::FromStats(NormalizationKind::kQuantile, *stats, 3);
  ASSERT_TRUE(q3.ok());
  ASSERT_TRUE(q3->Normalize(x.data(), 1, y.data()).ok());
  EXPECT_NEAR(y[2], -1.0 - 2.0 * 0.25 / 1e-6, 1.0);

  // The "state" entry has no quantiles.
  auto state = ParseOpenpiNormStats(kOpenpiStats, "state");
  ASSERT_TRUE(state.ok()) << state.status().ToString();
  EXPECT_TRUE(state->q01.empty());
  const auto no_q = Normalizer::FromStats(NormalizationKind::kQuantile, *state, 3);
  EXPECT_EQ(no_q.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(no_q.status().message().find("q01"), std::string::npos);
}

TEST(Normalizer, NormStatsErrorsAreClear) {
  auto missing = ParseOpenpiNormStats(kOpenpiStats, "action");
  ASSERT_EQ(missing.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(missing.status().message().find("\"action\""), std::string::npos) << missing.status().message();
  EXPECT_NE(missing.status().message().find("actions, state"), std::string::npos)
      << missing.status().message();

  auto stats = ParseOpenpiNormStats(kOpenpiStats);
  ASSERT_TRUE(stats.ok());
  auto too_short = Normalizer::FromStats(NormalizationKind::kZScore, *stats, 14);
  ASSERT_EQ(too_short.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(too_short.status().message().find("3 entries"), std::string::npos)
      << too_short.status().message();
  EXPECT_NE(too_short.status().message().find("d_robot = 14"), std::string::npos);

  EXPECT_EQ(ParseOpenpiNormStats("{not json").status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(ParseOpenpiNormStats(R"({"actions": {"mean": [1], "std": [1]}})").status().code(),
            StatusCode::kInvalidArgument);
  auto null_entry =
      ParseOpenpiNormStats(R"({"norm_stats": {"actions": {"mean": [1, null], "std": [1, 1]}}})");
  ASSERT_EQ(null_entry.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(null_entry.status().message().find("mean[1]"), std::string::npos)
      << null_entry.status().message();
  // Python's json writes NaN as a bare token, which is not JSON.
  EXPECT_EQ(
      ParseOpenpiNormStats(R"({"norm_stats": {"actions": {"mean": [NaN], "std": [1]}}})").status().code(),
      StatusCode::kInvalidArgument);
  EXPECT_EQ(
      ParseOpenpiNormStats(R"({"norm_stats": {"actions": {"mean": [1, 2], "std": [1]}}})").status().code(),
      StatusCode::kInvalidArgument);
  EXPECT_EQ(ParseOpenpiNormStats(R"({"norm_stats": {"actions": {"mean": "x", "std": [1]}}})").status().code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(
      ParseOpenpiNormStats(R"({"norm_stats": {"actions": {"mean": [1e39], "std": [1]}}})").status().code(),
      StatusCode::kInvalidArgument);
}

TEST(Normalizer, KindNamesRoundTrip) {
  for (auto k : {NormalizationKind::kIdentity, NormalizationKind::kZScore, NormalizationKind::kQuantile}) {
    auto parsed = ParseNormalizationKind(NormalizationKindName(k));
    ASSERT_TRUE(parsed.ok());
    EXPECT_EQ(*parsed, k);
  }
  EXPECT_EQ(*ParseNormalizationKind("z_score"), NormalizationKind::kZScore);
  EXPECT_EQ(ParseNormalizationKind("minmax").status().code(), StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace traceflow::guidance
