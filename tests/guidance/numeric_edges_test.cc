// Finite inputs at the edges of float's range (issue 15): each one is either refused with
// INVALID_ARGUMENT or gives a correct, finite answer; none gives OK with NaN in g or in the
// step record. And far-away windows keep their exact responsibilities.
#include <cmath>
#include <limits>
#include <random>
#include <vector>

#include <gtest/gtest.h>

#include "guidance/guidance_field.h"
#include "guidance/kernel_density.h"

namespace traceflow::guidance {
namespace {

constexpr ChunkShape kShape{10, 8, 7};  // H, d, d_robot

std::vector<float> Normal(std::mt19937& rng, std::size_t n, float scale = 1.0f, float offset = 0.0f) {
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::vector<float> x(n);
  for (float& v : x) v = offset + scale * normal(rng);
  return x;
}

bool AllFiniteRecord(const StepRecord& r) {
  for (float x : {r.v_norm, r.g_pos_norm, r.g_neg_norm, r.g_norm, r.g_pos_raw_norm, r.g_neg_raw_norm}) {
    if (!std::isfinite(x)) return false;
  }
  return true;
}

bool AllFiniteVec(const std::vector<float>& x) {
  for (float v : x) {
    if (!std::isfinite(v)) return false;
  }
  return true;
}

struct Query {
  std::vector<float> a, v, pos, sims, neg;
};

Query MakeQuery(unsigned seed, int k_pos, int k_neg) {
  std::mt19937 rng(seed);
  Query q;
  const std::size_t n = kShape.size();
  q.a = Normal(rng, n);
  q.v = Normal(rng, n);
  q.pos = Normal(rng, n * static_cast<std::size_t>(k_pos));
  q.neg = Normal(rng, n * static_cast<std::size_t>(k_neg));
  q.sims.assign(static_cast<std::size_t>(k_pos), 0.5f);
  return q;
}

Status RunField(const GuidanceConfig& cfg, Query& q, int k_pos, int k_neg, std::vector<float>* g, StepRecord* rec) {
  auto field = GuidanceField::Create(cfg, kShape, {q.pos.data(), q.sims.data(), static_cast<std::size_t>(k_pos)},
                                     {q.neg.data(), nullptr, static_cast<std::size_t>(k_neg)});
  if (!field.ok()) return field.status();
  g->assign(kShape.size(), 0.0f);
  return field->Compute(q.a.data(), 0.9f, q.v.data(), g->data(), rec);
}

TEST(NumericEdges, HugeSimilarityPutsAllPriorOnThatWindow) {
  Query q = MakeQuery(1, 3, 0);
  q.sims = {0.2f, 1e38f, -0.4f};
  GuidanceConfig cfg;
  cfg.mode = GuidanceMode::kDirect;
  std::vector<float> g;
  StepRecord rec;
  ASSERT_TRUE(RunField(cfg, q, 3, 0, &g, &rec).ok());
  EXPECT_TRUE(AllFiniteVec(g));
  EXPECT_TRUE(AllFiniteRecord(rec));
  // The same as a field holding window 1 alone.
  Query one = q;
  one.pos.assign(q.pos.begin() + static_cast<std::ptrdiff_t>(kShape.size()),
                 q.pos.begin() + static_cast<std::ptrdiff_t>(2 * kShape.size()));
  one.sims = {1.0f};
  std::vector<float> g1;
  ASSERT_TRUE(RunField(cfg, one, 1, 0, &g1, nullptr).ok());
  for (std::size_t j = 0; j < g.size(); ++j) EXPECT_NEAR(g[j], g1[j], 1e-5f * (1.0f + std::fabs(g1[j]))) << j;
}

TEST(NumericEdges, ValuesBeyondTheGuidanceRangeAreRefused) {
  GuidanceConfig cfg;
  std::vector<float> g;
  {
    Query q = MakeQuery(2, 2, 2);
    q.a[5] = 1e19f;
    const Status s = RunField(cfg, q, 2, 2, &g, nullptr);
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("A_t"), std::string::npos) << s.ToString();
    EXPECT_NE(s.message().find("1e9"), std::string::npos) << s.ToString();
  }
  {
    Query q = MakeQuery(3, 2, 2);
    q.neg[3] = 3e38f;
    q.neg[4] = -3e38f;
    const Status s = RunField(cfg, q, 2, 2, &g, nullptr);
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("failure window 0"), std::string::npos) << s.ToString();
  }
  {
    Query q = MakeQuery(4, 2, 2);
    for (float& x : q.v) x = 1e20f;
    cfg.c_pos = 0.0f;
    const Status s = RunField(cfg, q, 2, 2, &g, nullptr);
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
    EXPECT_NE(s.message().find("v_base"), std::string::npos) << s.ToString();
  }
}

TEST(NumericEdges, SigmaAndGainsOutsideTheirRangeAreRefused) {
  GuidanceConfig cfg;
  cfg.sigma_pos = 1e-20f;
  EXPECT_EQ(cfg.Validate().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(cfg.Validate().message().find("sigma_pos"), std::string::npos);
  cfg = GuidanceConfig{};
  cfg.sigma_neg = 1e7f;
  EXPECT_EQ(cfg.Validate().code(), StatusCode::kInvalidArgument);
  cfg = GuidanceConfig{};
  cfg.lambda_max = 1e7f;
  EXPECT_EQ(cfg.Validate().code(), StatusCode::kInvalidArgument);
  cfg = GuidanceConfig{};
  cfg.temperature = 1e30f;
  EXPECT_EQ(cfg.Validate().code(), StatusCode::kInvalidArgument);
  cfg = GuidanceConfig{};
  cfg.sigma_pos = cfg.sigma_neg = kMinSigma;
  EXPECT_TRUE(cfg.Validate().ok());
}

// The worst in-range case: inputs at ±1e9, the smallest σ, the largest gains, direct mode
// (nothing capped): OK, with g and every norm finite.
TEST(NumericEdges, ExtremesInsideTheRangeStayFinite) {
  for (const GuidanceMode mode : {GuidanceMode::kDirect, GuidanceMode::kBounded}) {
    Query q = MakeQuery(5, 4, 4);
    for (std::size_t j = 0; j < q.a.size(); ++j) q.a[j] = (j % 2 ? 1.0f : -1.0f) * kMaxGuidanceMagnitude;
    for (std::size_t j = 0; j < q.pos.size(); ++j) q.pos[j] = (j % 3 ? -1.0f : 1.0f) * kMaxGuidanceMagnitude;
    for (std::size_t j = 0; j < q.neg.size(); ++j) q.neg[j] = (j % 5 ? 1.0f : -0.5f) * kMaxGuidanceMagnitude;
    for (float& x : q.v) x = kMaxGuidanceMagnitude;
    GuidanceConfig cfg;
    cfg.mode = mode;
    cfg.sigma_pos = cfg.sigma_neg = kMinSigma;
    cfg.lambda_max = kMaxGain;
    cfg.beta_neg = kMaxGain;
    std::vector<float> g;
    StepRecord rec;
    const Status s = RunField(cfg, q, 4, 4, &g, &rec);
    ASSERT_TRUE(s.ok()) << s.ToString();
    EXPECT_TRUE(AllFiniteVec(g));
    EXPECT_TRUE(AllFiniteRecord(rec)) << rec.g_norm << " " << rec.g_pos_raw_norm;
    EXPECT_GT(rec.g_norm, 0.0f);
  }
}

// Six windows 1e5 away from A, spread by O(0.01), at pi0 shape: the exact responsibilities put (almost)
// all weight on the nearest one, as a double-precision reference computes them.
TEST(NumericEdges, FarWindowsKeepTheirExactResponsibilities) {
  std::mt19937 rng(6);
  constexpr ChunkShape shape{50, 32, 32};
  const std::size_t n = shape.size();
  const int k = 6;
  std::vector<float> windows = Normal(rng, n * k, 0.01f, 1e5f);
  std::vector<float> a = Normal(rng, n, 0.1f);
  std::vector<float> log_prior(k, 0.0f);
  KernelDensity density(shape, windows.data(), log_prior.data(), k, 0.3f);
  std::vector<float> r(k);
  density.Responsibilities(a.data(), r.data());
  // Reference: distances in double over the active block.
  std::vector<double> logit(k);
  double max_logit = -std::numeric_limits<double>::infinity();
  for (int i = 0; i < k; ++i) {
    double sq = 0;
    for (int h = 0; h < shape.horizon; ++h) {
      for (int c = 0; c < shape.robot_dim; ++c) {
        const std::size_t j = static_cast<std::size_t>(h) * shape.dim + c;
        const double diff = static_cast<double>(a[j]) - windows[static_cast<std::size_t>(i) * n + j];
        sq += diff * diff;
      }
    }
    logit[static_cast<std::size_t>(i)] = -sq / (2 * 0.09);
    max_logit = std::max(max_logit, logit[static_cast<std::size_t>(i)]);
  }
  double sum = 0;
  for (double l : logit) sum += std::exp(l - max_logit);
  int best = 0;
  for (int i = 0; i < k; ++i) {
    const double want = std::exp(logit[static_cast<std::size_t>(i)] - max_logit) / sum;
    EXPECT_NEAR(r[static_cast<std::size_t>(i)], want, 1e-4) << "window " << i;
    if (want > 0.5) best = i;
  }
  EXPECT_GT(r[static_cast<std::size_t>(best)], 0.99f);
}

}  // namespace
}  // namespace traceflow::guidance
