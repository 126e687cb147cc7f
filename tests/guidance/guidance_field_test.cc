// Property tests of the bounded guidance field: caps, direct mode, the λ(t) schedule,
// zero guidance where it must be zero, and NaN rejection.
#include "guidance/guidance_field.h"

#include <cmath>
#include <limits>
#include <random>
#include <vector>

#include <gtest/gtest.h>

namespace traceflow::guidance {
namespace {

float ActiveNorm(const ChunkShape& s, const std::vector<float>& x) {
  double sum = 0.0;
  for (int h = 0; h < s.horizon; ++h) {
    for (int c = 0; c < s.robot_dim; ++c) {
      const double v = x[static_cast<std::size_t>(h) * s.dim + c];
      sum += v * v;
    }
  }
  return static_cast<float>(std::sqrt(sum));
}

struct RandomQuery {
  ChunkShape shape;
  std::vector<float> a, v, pos, pos_sims, neg;
  int k_pos = 0, k_neg = 0;
};

RandomQuery MakeQuery(std::mt19937& rng, ChunkShape shape, int k_pos, int k_neg) {
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::uniform_real_distribution<float> unif(-1.0f, 1.0f);
  std::uniform_real_distribution<float> scale(0.01f, 3.0f);
  RandomQuery q;
  q.shape = shape;
  q.k_pos = k_pos;
  q.k_neg = k_neg;
  const std::size_t n = shape.size();
  const float v_scale = scale(rng);
  q.a.resize(n);
  q.v.resize(n);
  for (float& x : q.a) x = normal(rng);
  for (float& x : q.v) x = v_scale * normal(rng);
  const float w_scale = scale(rng);
  q.pos.resize(static_cast<std::size_t>(k_pos) * n);
  q.neg.resize(static_cast<std::size_t>(k_neg) * n);
  for (std::size_t j = 0; j < q.pos.size(); ++j) q.pos[j] = q.a[j % n] + w_scale * normal(rng);
  for (std::size_t j = 0; j < q.neg.size(); ++j) q.neg[j] = q.a[j % n] + w_scale * normal(rng);
  q.pos_sims.resize(k_pos);
  for (float& s : q.pos_sims) s = unif(rng);
  return q;
}

WindowSet Pos(const RandomQuery& q) { return {q.pos.data(), q.pos_sims.data(), static_cast<std::size_t>(q.k_pos)}; }
WindowSet Neg(const RandomQuery& q) { return {q.neg.data(), nullptr, static_cast<std::size_t>(q.k_neg)}; }

std::vector<float> ComputeG(const GuidanceConfig& cfg, const RandomQuery& q, WindowSet pos, WindowSet neg,
                            float t, StepRecord* rec = nullptr) {
  auto field = GuidanceField::Create(cfg, q.shape, pos, neg);
  EXPECT_TRUE(field.ok()) << field.status().ToString();
  std::vector<float> g(q.shape.size(), std::numeric_limits<float>::quiet_NaN());
  const Status s = field->Compute(q.a.data(), t, q.v.data(), g.data(), rec);
  EXPECT_TRUE(s.ok()) << s.ToString();
  return g;
}

const ChunkShape kShapes[] = {{1, 1, 1}, {10, 7, 7}, {10, 8, 3}, {50, 32, 14}, {50, 32, 32}};

TEST(GuidanceField, CapsBoundEachTermAndTheSum) {
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> cap(0.0f, 0.6f);
  std::uniform_real_distribution<float> time(0.0f, 1.0f);
  int active_caps = 0;
  for (int trial = 0; trial < 400; ++trial) {
    const ChunkShape shape = kShapes[trial % 5];
    RandomQuery q = MakeQuery(rng, shape, 1 + trial % 16, 1 + trial % 8);
    GuidanceConfig cfg;
    cfg.c_pos = cap(rng);
    cfg.c_neg = cap(rng);
    cfg.c_total = cap(rng);
    cfg.lambda_max = 0.05f + 2.0f * cap(rng);
    cfg.beta_neg = 0.1f + cap(rng);
    const float t = 0.31f + 0.69f * time(rng);
    const float v_norm = ActiveNorm(shape, q.v);
    const float tol = 1e-5f * v_norm + 1e-7f;

    StepRecord rec;
    const std::vector<float> g = ComputeG(cfg, q, Pos(q), Neg(q), t, &rec);
    EXPECT_NEAR(rec.v_norm, v_norm, 1e-4f * v_norm);
    EXPECT_LE(ActiveNorm(shape, g), cfg.c_total * v_norm + tol);
    EXPECT_LE(rec.g_pos_norm, cfg.c_pos * v_norm + tol);
    EXPECT_LE(rec.g_neg_norm, cfg.c_neg * v_norm + tol);
    active_caps += rec.cap_pos + rec.cap_neg + rec.cap_total;

    // Each term alone, with the total cap out of the way, obeys its own cap.
    GuidanceConfig loose = cfg;
    loose.c_total = 1e9f;
    const std::vector<float> g_pos = ComputeG(loose, q, Pos(q), {}, t);
    const std::vector<float> g_neg = ComputeG(loose, q, {}, Neg(q), t);
    EXPECT_LE(ActiveNorm(shape, g_pos), cfg.c_pos * v_norm + tol);
    EXPECT_LE(ActiveNorm(shape, g_neg), cfg.c_neg * v_norm + tol);
  }
  EXPECT_GT(active_caps, 100) << "the random inputs should exercise the caps";
}

TEST(GuidanceField, DirectModeEqualsSumOfTerms) {
  std::mt19937 rng(11);
  for (int trial = 0; trial < 100; ++trial) {
    const ChunkShape shape = kShapes[trial % 5];
    RandomQuery q = MakeQuery(rng, shape, 1 + trial % 16, 1 + trial % 8);
    GuidanceConfig cfg;
    cfg.mode = GuidanceMode::kDirect;
    const float t = 0.95f;
    StepRecord rec;
    const std::vector<float> g = ComputeG(cfg, q, Pos(q), Neg(q), t, &rec);
    const std::vector<float> g_pos = ComputeG(cfg, q, Pos(q), {}, t);
    const std::vector<float> g_neg = ComputeG(cfg, q, {}, Neg(q), t);
    for (std::size_t i = 0; i < g.size(); ++i) {
      ASSERT_NEAR(g[i], g_pos[i] + g_neg[i], 1e-5f * (1.0f + std::fabs(g[i])));
    }
    EXPECT_FALSE(rec.cap_pos || rec.cap_neg || rec.cap_total);
    EXPECT_NEAR(rec.g_pos_norm, ActiveNorm(shape, g_pos), 1e-4f * (1.0f + rec.g_pos_norm));
  }
}

TEST(GuidanceField, DirectModeIsNotBoundedByTheBaseVelocity) {
  std::mt19937 rng(3);
  RandomQuery q = MakeQuery(rng, {10, 7, 7}, 4, 2);
  for (float& x : q.v) x *= 1e-3f;  // a nearly converged base flow
  GuidanceConfig bounded;
  GuidanceConfig direct;
  direct.mode = GuidanceMode::kDirect;
  const float v_norm = ActiveNorm(q.shape, q.v);
  EXPECT_LE(ActiveNorm(q.shape, ComputeG(bounded, q, Pos(q), Neg(q), 1.0f)), 0.2f * v_norm * (1 + 1e-5f));
  EXPECT_GT(ActiveNorm(q.shape, ComputeG(direct, q, Pos(q), Neg(q), 1.0f)), 10.0f * v_norm);
}

TEST(GuidanceField, ZeroBelowTCutWithoutWindowsAndOnPaddedColumns) {
  std::mt19937 rng(5);
  const ChunkShape shape{50, 32, 14};
  RandomQuery q = MakeQuery(rng, shape, 16, 8);
  GuidanceConfig cfg;
  for (GuidanceMode mode : {GuidanceMode::kBounded, GuidanceMode::kDirect}) {
    cfg.mode = mode;
    for (float t : {0.0f, 0.1f, 0.3f}) {
      StepRecord rec;
      for (float x : ComputeG(cfg, q, Pos(q), Neg(q), t, &rec)) ASSERT_EQ(x, 0.0f) << "t=" << t;
      EXPECT_EQ(rec.lambda, 0.0f);
    }
    for (float x : ComputeG(cfg, q, {}, {}, 1.0f)) ASSERT_EQ(x, 0.0f);
    const std::vector<float> g = ComputeG(cfg, q, Pos(q), Neg(q), 0.9f);
    EXPECT_GT(ActiveNorm(shape, g), 0.0f);
    for (int h = 0; h < shape.horizon; ++h) {
      for (int c = shape.robot_dim; c < shape.dim; ++c) ASSERT_EQ(g[h * shape.dim + c], 0.0f);
    }
  }
}

TEST(GuidanceField, SingleSuccessWindowPullsTheChunkTowardIt) {
  std::mt19937 rng(9);
  for (int trial = 0; trial < 50; ++trial) {
    const ChunkShape shape = kShapes[trial % 5];
    RandomQuery q = MakeQuery(rng, shape, 1, 0);
    GuidanceConfig cfg;
    cfg.mode = GuidanceMode::kDirect;
    const std::vector<float> g = ComputeG(cfg, q, Pos(q), {}, 1.0f);
    // The Euler update applies −Δt·g: the chunk must get closer to the window.
    const float dt = 0.1f;
    double before = 0.0, after = 0.0;
    for (std::size_t i = 0; i < g.size(); ++i) {
      const double moved = q.a[i] - dt * g[i];
      before += (q.a[i] - q.pos[i]) * (q.a[i] - q.pos[i]);
      after += (moved - q.pos[i]) * (moved - q.pos[i]);
    }
    EXPECT_LT(after, before);
  }
}

TEST(GuidanceField, FailureWindowPushesTheChunkAway) {
  std::mt19937 rng(13);
  RandomQuery q = MakeQuery(rng, {10, 7, 7}, 0, 1);
  GuidanceConfig cfg;
  cfg.mode = GuidanceMode::kDirect;
  const std::vector<float> g = ComputeG(cfg, q, {}, Neg(q), 1.0f);
  double before = 0.0, after = 0.0;
  for (std::size_t i = 0; i < g.size(); ++i) {
    const double moved = q.a[i] - 0.1 * g[i];
    before += (q.a[i] - q.neg[i]) * (q.a[i] - q.neg[i]);
    after += (moved - q.neg[i]) * (moved - q.neg[i]);
  }
  EXPECT_GT(after, before);
}

TEST(GuidanceConfig, LambdaIsLinearAboveTCutAndZeroBelow) {
  GuidanceConfig cfg;
  EXPECT_FLOAT_EQ(cfg.Lambda(1.0f), cfg.lambda_max);
  EXPECT_EQ(cfg.Lambda(cfg.t_cut), 0.0f);
  EXPECT_EQ(cfg.Lambda(0.0f), 0.0f);
  EXPECT_EQ(cfg.Lambda(0.29f), 0.0f);
  EXPECT_NEAR(cfg.Lambda((1.0f + cfg.t_cut) / 2.0f), cfg.lambda_max / 2.0f, 1e-6f);
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> above(cfg.t_cut, 1.0f);
  for (int i = 0; i < 1000; ++i) {
    const float a = above(rng), b = above(rng);
    // Linear: the value at the midpoint is the mean of the ends, and the slope is constant.
    EXPECT_NEAR(cfg.Lambda((a + b) / 2.0f), (cfg.Lambda(a) + cfg.Lambda(b)) / 2.0f, 1e-6f);
    if (std::fabs(a - b) > 1e-2f) {
      EXPECT_NEAR((cfg.Lambda(a) - cfg.Lambda(b)) / (a - b), cfg.lambda_max / (1.0f - cfg.t_cut), 1e-3f);
    }
    EXPECT_GE(cfg.Lambda(a), 0.0f);
  }
}

TEST(GuidanceConfig, DefaultsAreThePapersReferenceConfiguration) {
  const GuidanceConfig cfg;
  EXPECT_TRUE(cfg.Validate().ok());
  EXPECT_EQ(cfg.steps, 10);
  EXPECT_EQ(cfg.k_pos, 16);
  EXPECT_EQ(cfg.k_neg, 8);
  EXPECT_FLOAT_EQ(cfg.sigma_pos, 0.30f);
  EXPECT_FLOAT_EQ(cfg.sigma_neg, 0.30f);
  EXPECT_FLOAT_EQ(cfg.lambda_max, 0.20f);
  EXPECT_FLOAT_EQ(cfg.beta_neg, 0.10f);
  EXPECT_FLOAT_EQ(cfg.t_cut, 0.30f);
  EXPECT_FLOAT_EQ(cfg.c_pos, 0.20f);
  EXPECT_FLOAT_EQ(cfg.c_neg, 0.10f);
  EXPECT_FLOAT_EQ(cfg.c_total, 0.20f);
  EXPECT_FLOAT_EQ(cfg.temperature, 10.0f);
  EXPECT_EQ(cfg.mode, GuidanceMode::kBounded);
}

TEST(GuidanceConfig, PresetsAreThePapersTwoConfigurations) {
  const GuidanceConfig reference;
  const Result<GuidanceConfig> ref = GuidancePreset("reference");
  ASSERT_TRUE(ref.ok());
  EXPECT_EQ(ref->k_pos, reference.k_pos);
  EXPECT_FLOAT_EQ(ref->c_total, reference.c_total);
  const Result<GuidanceConfig> real = GuidancePreset("realworld");
  ASSERT_TRUE(real.ok());
  EXPECT_TRUE(real->Validate().ok());
  EXPECT_EQ(real->k_pos, 8);
  EXPECT_EQ(real->k_neg, 8);
  EXPECT_FLOAT_EQ(real->c_total, 0.10f);
  // Everything else as the reference configuration.
  EXPECT_FLOAT_EQ(real->c_pos, reference.c_pos);
  EXPECT_FLOAT_EQ(real->c_neg, reference.c_neg);
  EXPECT_FLOAT_EQ(real->lambda_max, reference.lambda_max);
  EXPECT_FLOAT_EQ(real->sigma_pos, reference.sigma_pos);
  EXPECT_EQ(real->mode, reference.mode);
  EXPECT_EQ(GuidancePreset("paper").status().code(), StatusCode::kInvalidArgument);
}

TEST(GuidanceConfig, KeyValueSettingsSetOneFieldOrNameTheirError) {
  GuidanceConfig c;
  ASSERT_TRUE(ApplyGuidanceSetting("c_total=0.5", &c).ok());
  EXPECT_FLOAT_EQ(c.c_total, 0.5f);
  ASSERT_TRUE(ApplyGuidanceSetting("k_pos=1", &c).ok());
  EXPECT_EQ(c.k_pos, 1);
  ASSERT_TRUE(ApplyGuidanceSetting("mode=direct", &c).ok());
  EXPECT_EQ(c.mode, GuidanceMode::kDirect);
  ASSERT_TRUE(ApplyGuidanceSetting("sigma_pos=1e-1", &c).ok());
  EXPECT_FLOAT_EQ(c.sigma_pos, 0.1f);
  const GuidanceConfig before = c;
  for (const char* bad : {"c_total", "c_total=", "c_total=abc", "c_total=0.5x", "c_total=nan", "c_total=inf",
                          "k_pos=1.5", "k_pos=", "unknown=1", "mode=soft", "=1"}) {
    const Status s = ApplyGuidanceSetting(bad, &c);
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << bad;
    EXPECT_NE(s.message().find(bad), std::string::npos) << s.ToString();
  }
  EXPECT_FLOAT_EQ(c.c_total, before.c_total);
  EXPECT_EQ(c.k_pos, before.k_pos);
  // Ranges are Validate's: a setting may parse and still be refused there.
  ASSERT_TRUE(ApplyGuidanceSetting("t_cut=2", &c).ok());
  EXPECT_EQ(c.Validate().code(), StatusCode::kInvalidArgument);
}

TEST(GuidanceField, RecordsTheKernelsEffectiveWindowsWhenAsked) {
  std::mt19937 rng(5);
  const ChunkShape shape{10, 7, 7};
  RandomQuery q = MakeQuery(rng, shape, 6, 3);
  GuidanceConfig cfg;
  auto field = GuidanceField::Create(cfg, shape, Pos(q), Neg(q));
  ASSERT_TRUE(field.ok());
  std::vector<float> g(shape.size());
  StepRecord off, on;
  ASSERT_TRUE(field->Compute(q.a.data(), 0.9f, q.v.data(), g.data(), &off).ok());
  EXPECT_EQ(off.eff_pos, 0.0f);  // not recorded unless asked
  field->set_record_effective_windows(true);
  ASSERT_TRUE(field->Compute(q.a.data(), 0.9f, q.v.data(), g.data(), &on).ok());
  // exp(entropy) of the responsibilities, recomputed here from the density.
  std::vector<float> r(6);
  auto density = field->success_density();
  density.Responsibilities(q.a.data(), r.data());
  double h = 0.0;
  for (float x : r) h -= x > 0.0f ? x * std::log(static_cast<double>(x)) : 0.0;
  EXPECT_NEAR(on.eff_pos, std::exp(h), 1e-4);
  EXPECT_GE(on.eff_pos, 1.0f - 1e-5f);
  EXPECT_LE(on.eff_pos, 6.0f + 1e-4f);
  EXPECT_GE(on.eff_neg, 1.0f - 1e-5f);
  EXPECT_LE(on.eff_neg, 3.0f + 1e-4f);
  // The guidance itself does not change.
  std::vector<float> g_off(shape.size());
  field->set_record_effective_windows(false);
  ASSERT_TRUE(field->Compute(q.a.data(), 0.9f, q.v.data(), g_off.data(), nullptr).ok());
  EXPECT_EQ(g, g_off);
  // Identical windows share the weight evenly: K effective windows.
  std::vector<float> same(3 * shape.size());
  for (std::size_t j = 0; j < same.size(); ++j) same[j] = q.a[j % shape.size()] + 0.1f;
  const std::vector<float> sims(3, 0.5f);
  auto even = GuidanceField::Create(cfg, shape, {same.data(), sims.data(), 3}, {});
  ASSERT_TRUE(even.ok());
  even->set_record_effective_windows(true);
  StepRecord rec;
  ASSERT_TRUE(even->Compute(q.a.data(), 0.9f, q.v.data(), g.data(), &rec).ok());
  EXPECT_NEAR(rec.eff_pos, 3.0f, 1e-4);
  EXPECT_EQ(rec.eff_neg, 0.0f);
}

TEST(GuidanceField, SimilarityScaledCapsOpenOnlyForCloseSuccesses) {
  std::mt19937 rng(9);
  const ChunkShape shape{10, 7, 7};
  RandomQuery q = MakeQuery(rng, shape, 4, 2);
  // Windows far from A_t, so that every cap binds.
  for (float& x : q.pos) x = 5.0f * x;
  for (float& x : q.neg) x = 5.0f * x;
  GuidanceConfig paper;
  GuidanceConfig trust = paper;
  trust.trust_gain = 4.0f;
  trust.trust_similarity = 0.5f;
  ASSERT_TRUE(trust.Validate().ok());
  const auto step = [&](const GuidanceConfig& cfg, std::vector<float> sims, StepRecord* rec) {
    q.pos_sims = std::move(sims);
    return ComputeG(cfg, q, Pos(q), Neg(q), 0.9f, rec);
  };
  // Similar successes (a = 1): the caps open by 1 + 4 = 5, the success term is longer.
  StepRecord open, fixed;
  const std::vector<float> g_open = step(trust, {1.0f, 1.0f, 1.0f, 1.0f}, &open);
  const std::vector<float> g_fixed = step(paper, {1.0f, 1.0f, 1.0f, 1.0f}, &fixed);
  EXPECT_FLOAT_EQ(open.cap_scale, 5.0f);
  EXPECT_FLOAT_EQ(open.similarity, 1.0f);
  EXPECT_FLOAT_EQ(fixed.cap_scale, 1.0f);
  EXPECT_TRUE(fixed.cap_total);
  EXPECT_LE(open.g_norm, 5.0f * paper.c_total * open.v_norm * (1.0f + 1e-5f));
  EXPECT_GT(open.g_norm, 1.5f * fixed.g_norm);
  EXPECT_NEAR(ActiveNorm(shape, g_open), open.g_norm, 1e-4f * open.g_norm);
  // Half way between the threshold and 1 (a = 0.75): x3.
  StepRecord half;
  (void)step(trust, {0.75f, 0.75f, 0.75f, 0.75f}, &half);
  EXPECT_NEAR(half.cap_scale, 3.0f, 1e-5f);
  // At or below the threshold the field is the paper's, bit for bit.
  StepRecord low;
  const std::vector<float> g_low = step(trust, {0.5f, 0.2f, -0.3f, 0.4f}, &low);
  const std::vector<float> g_paper = step(paper, {0.5f, 0.2f, -0.3f, 0.4f}, nullptr);
  EXPECT_FLOAT_EQ(low.cap_scale, 1.0f);
  EXPECT_EQ(g_low, g_paper);
  // Direct mode has no cap to scale.
  GuidanceConfig direct = trust;
  direct.mode = GuidanceMode::kDirect;
  GuidanceConfig direct_paper = paper;
  direct_paper.mode = GuidanceMode::kDirect;
  EXPECT_EQ(step(direct, {1.0f, 1.0f, 1.0f, 1.0f}, nullptr), step(direct_paper, {1.0f, 1.0f, 1.0f, 1.0f}, nullptr));
  // Out-of-range settings are refused.
  GuidanceConfig bad = trust;
  bad.trust_similarity = 1.0f;
  EXPECT_EQ(bad.Validate().code(), StatusCode::kInvalidArgument);
  bad = trust;
  bad.trust_gain = -1.0f;
  EXPECT_EQ(bad.Validate().code(), StatusCode::kInvalidArgument);
}

TEST(GuidanceConfig, RejectsOutOfRangeFields) {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  std::vector<std::pair<const char*, GuidanceConfig>> bad;
  auto with = [&](const char* name, auto mutate) {
    GuidanceConfig c;
    mutate(c);
    bad.emplace_back(name, c);
  };
  with("steps", [](GuidanceConfig& c) { c.steps = 0; });
  with("k_pos", [](GuidanceConfig& c) { c.k_pos = -1; });
  with("sigma_pos", [](GuidanceConfig& c) { c.sigma_pos = 0.0f; });
  with("sigma_neg", [](GuidanceConfig& c) { c.sigma_neg = -0.1f; });
  with("sigma_pos", [&](GuidanceConfig& c) { c.sigma_pos = nan; });
  with("t_cut", [](GuidanceConfig& c) { c.t_cut = 1.0f; });
  with("t_cut", [](GuidanceConfig& c) { c.t_cut = -0.1f; });
  with("c_pos", [](GuidanceConfig& c) { c.c_pos = -0.01f; });
  with("c_total", [](GuidanceConfig& c) { c.c_total = std::numeric_limits<float>::infinity(); });
  with("lambda_max", [](GuidanceConfig& c) { c.lambda_max = -1.0f; });
  with("beta_neg", [&](GuidanceConfig& c) { c.beta_neg = nan; });
  for (const auto& [name, cfg] : bad) {
    const Status s = cfg.Validate();
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << name;
    EXPECT_NE(s.message().find(name), std::string::npos) << s.message();
    EXPECT_FALSE(GuidanceField::Create(cfg, {10, 7, 7}, {}, {}).ok()) << name;
  }
  EXPECT_FALSE(GuidanceField::Create(GuidanceConfig{}, {10, 7, 8}, {}, {}).ok());
  EXPECT_FALSE(GuidanceField::Create(GuidanceConfig{}, {0, 7, 7}, {}, {}).ok());
  EXPECT_TRUE(ParseGuidanceMode("direct").ok());
  EXPECT_FALSE(ParseGuidanceMode("uncapped").ok());
}

TEST(GuidanceField, RejectsNonFiniteInputs) {
  std::mt19937 rng(17);
  const ChunkShape shape{10, 7, 7};
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float inf = std::numeric_limits<float>::infinity();
  {
    RandomQuery q = MakeQuery(rng, shape, 3, 2);
    q.pos[shape.size() + 12] = nan;
    auto f = GuidanceField::Create(GuidanceConfig{}, shape, Pos(q), Neg(q));
    ASSERT_FALSE(f.ok());
    EXPECT_NE(f.status().message().find("success window 1"), std::string::npos) << f.status().message();
  }
  {
    RandomQuery q = MakeQuery(rng, shape, 3, 2);
    q.neg[5] = -inf;
    EXPECT_EQ(GuidanceField::Create(GuidanceConfig{}, shape, Pos(q), Neg(q)).status().code(),
              StatusCode::kInvalidArgument);
  }
  {
    RandomQuery q = MakeQuery(rng, shape, 3, 2);
    q.pos_sims[2] = nan;
    EXPECT_FALSE(GuidanceField::Create(GuidanceConfig{}, shape, Pos(q), Neg(q)).ok());
  }
  RandomQuery q = MakeQuery(rng, shape, 3, 2);
  auto field = GuidanceField::Create(GuidanceConfig{}, shape, Pos(q), Neg(q));
  ASSERT_TRUE(field.ok());
  std::vector<float> g(shape.size(), 42.0f);
  std::vector<float> a = q.a, v = q.v;
  a[3] = nan;
  EXPECT_EQ(field->Compute(a.data(), 0.9f, v.data(), g.data(), nullptr).code(), StatusCode::kInvalidArgument);
  a = q.a;
  v[0] = inf;
  EXPECT_EQ(field->Compute(a.data(), 0.9f, v.data(), g.data(), nullptr).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(field->Compute(q.a.data(), nan, q.v.data(), g.data(), nullptr).code(), StatusCode::kInvalidArgument);
  for (float x : g) EXPECT_EQ(x, 42.0f) << "a rejected step must leave the output untouched";
}

TEST(GuidanceField, ZeroBaseVelocityGivesZeroBoundedGuidance) {
  std::mt19937 rng(19);
  RandomQuery q = MakeQuery(rng, {10, 7, 7}, 4, 2);
  std::fill(q.v.begin(), q.v.end(), 0.0f);
  StepRecord rec;
  for (float x : ComputeG(GuidanceConfig{}, q, Pos(q), Neg(q), 1.0f, &rec)) ASSERT_EQ(x, 0.0f);
  EXPECT_GT(rec.g_pos_raw_norm, 0.0f);
  EXPECT_TRUE(rec.cap_pos);
}

}  // namespace
}  // namespace traceflow::guidance
