// The fused score kernel (issue 14, item 4) against the two-pass kernel it replaced, and its
// AVX2+FMA build against the baseline-ISA build, on random workloads: one window and none,
// partial blocks, d_robot < d, far windows, windows ordered so that every block raises the
// running maximum. Plus the per-step helpers of GuidanceField against plain loops.
#include "guidance/score_kernel.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "guidance/guidance_field.h"
#include "guidance/kernel_density.h"

namespace traceflow::guidance {
namespace {

// ‖x − y‖ / ‖y‖ in double (0 when both are zero).
double RelativeError(const std::vector<float>& x, const std::vector<float>& y) {
  double diff = 0.0, norm = 0.0;
  for (std::size_t i = 0; i < x.size(); ++i) {
    diff += (static_cast<double>(x[i]) - y[i]) * (static_cast<double>(x[i]) - y[i]);
    norm += static_cast<double>(y[i]) * y[i];
  }
  if (norm == 0.0) return diff == 0.0 ? 0.0 : INFINITY;
  return std::sqrt(diff / norm);
}

double RelativeError(double x, double y) { return y == 0.0 ? std::fabs(x) : std::fabs(x - y) / std::fabs(y); }

struct Workload {
  ChunkShape shape;
  std::vector<float> a, windows, log_prior;
  int count = 0;
  float sigma = 0.3f;
  std::string name;
};

// Windows around A at a spread that keeps several responsibilities alive (as in
// kernel_density_test), every third one farther out; `offset` moves all windows away from A.
Workload MakeWorkload(std::mt19937& rng, ChunkShape shape, int count, float offset, bool ascending) {
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::uniform_real_distribution<float> unif(0.2f, 1.0f);
  Workload w;
  w.shape = shape;
  w.count = count;
  const std::size_t n = shape.size();
  w.a.resize(n);
  for (float& x : w.a) x = normal(rng);
  const float spread = w.sigma / std::sqrt(static_cast<float>(shape.horizon * shape.robot_dim)) * 2.0f;
  w.windows.resize(static_cast<std::size_t>(count) * n);
  for (int i = 0; i < count; ++i) {
    // ascending: window i is farther than window i + 1, so each block raises the max.
    const float scale = ascending ? spread * (1.0f + 0.2f * static_cast<float>(count - i))
                                  : (i % 3 == 2 ? 4.0f * spread : spread);
    for (std::size_t j = 0; j < n; ++j) w.windows[i * n + j] = w.a[j] + offset + scale * normal(rng);
  }
  std::vector<float> sims(static_cast<std::size_t>(count));
  for (float& s : sims) s = unif(rng);
  w.log_prior.resize(static_cast<std::size_t>(count));
  LogSoftmaxPrior(sims.data(), sims.size(), 10.0f, w.log_prior.data());
  w.name = "H=" + std::to_string(shape.horizon) + " d=" + std::to_string(shape.dim) +
           " d_robot=" + std::to_string(shape.robot_dim) + " K=" + std::to_string(count) +
           " offset=" + std::to_string(offset) + (ascending ? " ascending" : "");
  return w;
}

std::vector<Workload> Workloads() {
  std::mt19937 rng(2024);
  const ChunkShape shapes[] = {{1, 1, 1},   {3, 5, 5},    {10, 7, 7},  {10, 8, 3},
                               {15, 32, 8}, {50, 32, 14}, {50, 32, 32}};
  const int counts[] = {0, 1, 2, 3, 4, 5, 7, 8, 16, 24};
  std::vector<Workload> out;
  for (const ChunkShape& s : shapes) {
    for (int k : counts) {
      out.push_back(MakeWorkload(rng, s, k, 0.0f, false));
      if (k >= 2) out.push_back(MakeWorkload(rng, s, k, 0.0f, true));
    }
    for (int k : {1, 6, 9}) out.push_back(MakeWorkload(rng, s, k, 1e5f, false));  // far windows
  }
  return out;
}

struct ScoreResult {
  std::vector<float> score;
  float norm = 0.0f;
};

ScoreResult RunScore(const Workload& w, ScoreKernel kernel, float scale) {
  KernelDensity density(w.shape, w.windows.data(), w.log_prior.data(), static_cast<std::size_t>(w.count),
                        w.sigma);
  density.set_score_kernel(kernel);
  ScoreResult r;
  r.score.assign(w.shape.size(), std::numeric_limits<float>::quiet_NaN());
  r.norm = density.Score(w.a.data(), scale, r.score.data());
  return r;
}

// How much the last subtraction of the score, Σ r_i C_i − A' (C_i = A_i − μ, A' = A − μ),
// amplifies rounding: (‖Σ r_i C_i‖ + ‖A'‖) / ‖Σ r_i C_i − A'‖, in double with exact
// responsibilities. Any float kernel errs by about 1e-7 · κ relative to the score (the
// two-pass one as much as the fused one), so agreement is asked within 1e-6 · κ.
double Conditioning(const Workload& w) {
  const ChunkShape& s = w.shape;
  const auto k = static_cast<std::size_t>(w.count);
  std::vector<std::size_t> active;
  for (int h = 0; h < s.horizon; ++h) {
    for (int c = 0; c < s.robot_dim; ++c) active.push_back(static_cast<std::size_t>(h) * s.dim + c);
  }
  std::vector<double> mu(active.size(), 0.0), logit(k);
  for (std::size_t i = 0; i < k; ++i) {
    for (std::size_t j = 0; j < active.size(); ++j)
      mu[j] += w.windows[i * s.size() + active[j]] / static_cast<double>(k);
  }
  double max_logit = -INFINITY;
  for (std::size_t i = 0; i < k; ++i) {
    double sq = 0.0;
    for (std::size_t idx : active) {
      const double d = static_cast<double>(w.a[idx]) - w.windows[i * s.size() + idx];
      sq += d * d;
    }
    logit[i] = w.log_prior[i] - sq / (2.0 * w.sigma * w.sigma);
    max_logit = std::max(max_logit, logit[i]);
  }
  double z = 0.0;
  for (double& l : logit) z += (l = std::exp(l - max_logit));
  double u2 = 0.0, a2 = 0.0, d2 = 0.0;
  for (std::size_t j = 0; j < active.size(); ++j) {
    double u = 0.0;
    for (std::size_t i = 0; i < k; ++i) u += logit[i] / z * (w.windows[i * s.size() + active[j]] - mu[j]);
    const double a = w.a[active[j]] - mu[j];
    u2 += u * u, a2 += a * a, d2 += (u - a) * (u - a);
  }
  return d2 == 0.0 ? 1.0 : (std::sqrt(u2) + std::sqrt(a2)) / std::sqrt(d2);
}

void ExpectSameScores(ScoreKernel kernel, ScoreKernel reference) {
  double worst = 0.0, worst_kappa = 1.0;
  int ill_conditioned = 0;
  for (const Workload& w : Workloads()) {
    const ScoreResult got = RunScore(w, kernel, -0.7f);
    const ScoreResult want = RunScore(w, reference, -0.7f);
    for (std::size_t j = 0; j < got.score.size(); ++j) ASSERT_TRUE(std::isfinite(got.score[j])) << w.name;
    // Padded columns get exactly zero.
    for (int h = 0; h < w.shape.horizon; ++h) {
      for (int c = w.shape.robot_dim; c < w.shape.dim; ++c) {
        EXPECT_EQ(got.score[static_cast<std::size_t>(h) * w.shape.dim + c], 0.0f) << w.name;
      }
    }
    const double kappa = w.count == 0 ? 1.0 : Conditioning(w);
    ill_conditioned += kappa > 10.0;
    const double e = RelativeError(got.score, want.score);
    EXPECT_LE(e, 1e-6 * kappa) << w.name << " kappa " << kappa;
    EXPECT_LE(RelativeError(got.norm, want.norm), 1e-6 * kappa) << w.name << " kappa " << kappa;
    if (e / kappa > worst / worst_kappa) worst = e, worst_kappa = kappa;
  }
  // Most workloads are well conditioned: the bound is 1e-6 · (a small factor) there.
  EXPECT_LT(ill_conditioned, 10);
  std::printf(
      "largest relative difference / kappa: %.3g (difference %.3g at kappa %.3g); %d of the workloads "
      "have kappa > 10\n",
      worst / worst_kappa, worst, worst_kappa, ill_conditioned);
}

TEST(FusedScore, MatchesTheTwoPassKernel) { ExpectSameScores(ScoreKernel::kFused, ScoreKernel::kTwoPass); }

TEST(FusedScore, BaselineIsaBuildMatchesTheFastBuilds) {
  std::printf("widest build this CPU runs: %s\n", detail::IsaName(detail::BestIsa()));
  ExpectSameScores(ScoreKernel::kFusedPortable, ScoreKernel::kFused);
}

TEST(FusedScore, BaselineIsaBuildMatchesTheTwoPassKernel) {
  ExpectSameScores(ScoreKernel::kFusedPortable, ScoreKernel::kTwoPass);
}

// Far windows: the fused pass keeps the exact responsibilities too (one window wins).
TEST(FusedScore, FarWindowsPickTheNearestOne) {
  std::mt19937 rng(6);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  constexpr ChunkShape shape{50, 32, 32};
  const std::size_t n = shape.size();
  const int k = 6;
  std::vector<float> windows(n * k), a(n), log_prior(k, 0.0f);
  for (float& x : windows) x = 1e5f + 0.01f * normal(rng);
  for (float& x : a) x = 0.1f * normal(rng);
  // The answer with the nearest window alone.
  double best_sq = INFINITY;
  int best = 0;
  for (int i = 0; i < k; ++i) {
    double sq = 0.0;
    for (std::size_t j = 0; j < n; ++j) {
      const double d = static_cast<double>(a[j]) - windows[static_cast<std::size_t>(i) * n + j];
      sq += d * d;
    }
    if (sq < best_sq) best_sq = sq, best = i;
  }
  KernelDensity all(shape, windows.data(), log_prior.data(), k, 0.3f);
  KernelDensity one(shape, windows.data() + static_cast<std::size_t>(best) * n, log_prior.data(), 1, 0.3f);
  for (ScoreKernel kernel : {ScoreKernel::kFused, ScoreKernel::kFusedPortable}) {
    all.set_score_kernel(kernel);
    one.set_score_kernel(ScoreKernel::kTwoPass);
    std::vector<float> got(n), want(n);
    all.Score(a.data(), 1.0f, got.data());
    one.Score(a.data(), 1.0f, want.data());
    EXPECT_LE(RelativeError(got, want), 1e-6);
  }
}

// A similarity of 1e38 puts all the prior on one window and log w = −inf on the others;
// with that window in the last block, every block before it has only zero weights (the
// running maximum is still −inf there). The score is that of the window alone.
TEST(FusedScore, ZeroPriorsBeforeTheOnlyWeightedWindow) {
  std::mt19937 rng(13);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  constexpr ChunkShape shape{10, 8, 7};
  const std::size_t n = shape.size();
  for (int k : {2, 9, 12, 17}) {
    std::vector<float> windows(n * static_cast<std::size_t>(k)), a(n),
        sims(static_cast<std::size_t>(k), 0.2f);
    for (float& x : windows) x = 0.3f * normal(rng);
    for (float& x : a) x = 0.3f * normal(rng);
    sims.back() = 1e38f;
    std::vector<float> log_prior(static_cast<std::size_t>(k));
    LogSoftmaxPrior(sims.data(), sims.size(), 10.0f, log_prior.data());
    ASSERT_TRUE(std::isinf(log_prior[0]));
    KernelDensity all(shape, windows.data(), log_prior.data(), static_cast<std::size_t>(k), 0.3f);
    const float zero = 0.0f;
    KernelDensity one(shape, windows.data() + (static_cast<std::size_t>(k) - 1) * n, &zero, 1, 0.3f);
    one.set_score_kernel(ScoreKernel::kTwoPass);
    std::vector<float> want(n);
    one.Score(a.data(), 1.0f, want.data());
    for (ScoreKernel kernel : {ScoreKernel::kFused, ScoreKernel::kFusedPortable, ScoreKernel::kTwoPass}) {
      all.set_score_kernel(kernel);
      std::vector<float> got(n);
      const float norm = all.Score(a.data(), 1.0f, got.data());
      ASSERT_TRUE(std::isfinite(norm)) << "K=" << k;
      EXPECT_LE(RelativeError(got, want), 1e-6) << "K=" << k;
    }
  }
}

// The guided step with the fused kernel against the step as it was (bounded and direct,
// caps on and off, empty sets), on shapes of at least 70 entries, where g+ and g− are
// well conditioned (a 1×1 chunk is covered above, with its conditioning).
TEST(FusedScore, GuidedStepMatchesTheTwoPassStep) {
  std::mt19937 rng(99);
  std::uniform_real_distribution<float> unit(0.0f, 1.0f);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  const ChunkShape shapes[] = {{10, 7, 7}, {10, 8, 3}, {15, 32, 8}, {50, 32, 14}, {50, 32, 32}};
  int caps = 0;
  for (int trial = 0; trial < 200; ++trial) {
    const ChunkShape shape = shapes[trial % 5];
    const std::size_t n = shape.size();
    const int k_pos = trial % 17, k_neg = (trial / 3) % 9;
    Workload pos = MakeWorkload(rng, shape, k_pos, 0.0f, trial % 2 == 0);
    std::vector<float> neg(static_cast<std::size_t>(k_neg) * n), sims(static_cast<std::size_t>(k_pos));
    for (std::size_t j = 0; j < neg.size(); ++j) neg[j] = pos.a[j % n] + 0.05f * normal(rng);
    for (float& s : sims) s = unit(rng);
    std::vector<float> v(n);
    const float v_scale = 0.01f + 3.0f * unit(rng);
    for (float& x : v) x = v_scale * normal(rng);
    GuidanceConfig cfg;
    cfg.mode = trial % 4 == 3 ? GuidanceMode::kDirect : GuidanceMode::kBounded;
    cfg.c_pos = 0.6f * unit(rng);
    cfg.c_neg = 0.6f * unit(rng);
    cfg.c_total = 0.6f * unit(rng);
    auto field =
        GuidanceField::Create(cfg, shape, {pos.windows.data(), sims.data(), static_cast<std::size_t>(k_pos)},
                              {neg.data(), nullptr, static_cast<std::size_t>(k_neg)});
    ASSERT_TRUE(field.ok()) << field.status().ToString();
    const float t = 0.35f + 0.65f * unit(rng);
    std::vector<float> g_old(n), g_new(n);
    StepRecord old_rec, new_rec;
    field->set_score_kernel(ScoreKernel::kTwoPass);
    ASSERT_TRUE(field->Compute(pos.a.data(), t, v.data(), g_old.data(), &old_rec).ok());
    for (ScoreKernel kernel : {ScoreKernel::kFused, ScoreKernel::kFusedPortable}) {
      field->set_score_kernel(kernel);
      ASSERT_TRUE(field->Compute(pos.a.data(), t, v.data(), g_new.data(), &new_rec).ok());
      const std::string what = pos.name + " K-=" + std::to_string(k_neg) + " trial " + std::to_string(trial);
      EXPECT_LE(RelativeError(g_new, g_old), 1e-6) << what;
      EXPECT_LE(RelativeError(new_rec.v_norm, old_rec.v_norm), 1e-6) << what;
      EXPECT_LE(RelativeError(new_rec.g_norm, old_rec.g_norm), 1e-6) << what;
      EXPECT_LE(RelativeError(new_rec.g_pos_norm, old_rec.g_pos_norm), 1e-6) << what;
      EXPECT_LE(RelativeError(new_rec.g_neg_norm, old_rec.g_neg_norm), 1e-6) << what;
      EXPECT_LE(RelativeError(new_rec.g_pos_raw_norm, old_rec.g_pos_raw_norm), 1e-6) << what;
      EXPECT_LE(RelativeError(new_rec.g_neg_raw_norm, old_rec.g_neg_raw_norm), 1e-6) << what;
      EXPECT_EQ(new_rec.cap_pos, old_rec.cap_pos) << what;
      EXPECT_EQ(new_rec.cap_neg, old_rec.cap_neg) << what;
      EXPECT_EQ(new_rec.cap_total, old_rec.cap_total) << what;
      EXPECT_EQ(new_rec.lambda, old_rec.lambda) << what;
    }
    caps += old_rec.cap_pos + old_rec.cap_neg + old_rec.cap_total;
  }
  EXPECT_GT(caps, 30);  // the caps were exercised, not just the direct sums
}

// Every bad entry (NaN, ±Inf, beyond ±1e9) at every position of A_t or v, vector body and
// scalar tail alike, is refused by both builds, with the same message as the two-pass step.
TEST(FusedScore, StepRefusesEveryBadEntryInBothBuilds) {
  const ChunkShape shape{3, 7, 5};  // 21 floats: two 8-lane slices and a 5-float tail
  const std::size_t n = shape.size();
  std::mt19937 rng(5);
  Workload pos = MakeWorkload(rng, shape, 3, 0.0f, false);
  std::vector<float> sims(3, 0.5f), v(n, 0.25f), g(n, 7.0f);
  auto field = GuidanceField::Create(GuidanceConfig{}, shape, {pos.windows.data(), sims.data(), 3}, {});
  ASSERT_TRUE(field.ok());
  const float bad_values[] = {std::numeric_limits<float>::quiet_NaN(), std::numeric_limits<float>::infinity(),
                              -std::numeric_limits<float>::infinity(), 1.5e9f, -2e9f};
  for (float bad : bad_values) {
    for (std::size_t j = 0; j < n; ++j) {
      for (int which = 0; which < 2; ++which) {
        std::vector<float> a = pos.a, vv = v;
        (which == 0 ? a : vv)[j] = bad;
        field->set_score_kernel(ScoreKernel::kTwoPass);
        const Status want = field->Compute(a.data(), 0.9f, vv.data(), g.data(), nullptr);
        ASSERT_EQ(want.code(), StatusCode::kInvalidArgument);
        for (ScoreKernel kernel : {ScoreKernel::kFused, ScoreKernel::kFusedPortable}) {
          field->set_score_kernel(kernel);
          std::vector<float> out(n, 7.0f);
          const Status got = field->Compute(a.data(), 0.9f, vv.data(), out.data(), nullptr);
          EXPECT_EQ(got.code(), StatusCode::kInvalidArgument) << bad << " at " << j;
          EXPECT_EQ(got.message(), want.message());
          for (float x : out) EXPECT_EQ(x, 7.0f);  // output untouched
        }
      }
    }
  }
}

// The helpers against plain loops, in both builds, for sizes around the vector widths.
TEST(FusedScore, StepHelpersMatchPlainLoops) {
  std::mt19937 rng(8);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  for (detail::Isa isa : {detail::Isa::kAvx2Fma, detail::Isa::kBaseline}) {
    for (std::size_t n : {0u, 1u, 7u, 8u, 9u, 15u, 16u, 17u, 31u, 32u, 33u, 47u, 48u, 49u, 70u, 1600u}) {
      std::vector<float> a(n), b(n), out(n);
      for (float& x : a) x = normal(rng);
      for (float& x : b) x = normal(rng);
      float b_sq = -1.0f;
      EXPECT_TRUE(detail::BothWithinSquaredNorm(isa, a.data(), b.data(), n, 1e9f, &b_sq));
      double want_sq = 0.0;
      for (float x : b) want_sq += static_cast<double>(x) * x;
      EXPECT_NEAR(b_sq, want_sq, 1e-5 * (1.0 + want_sq)) << n;
      const float sq = detail::AddScaledSquaredNorm(isa, a.data(), 0.5f, b.data(), -2.0f, out.data(), n);
      double want_add = 0.0;
      for (std::size_t j = 0; j < n; ++j) {
        const double w = 0.5 * a[j] - 2.0 * b[j];
        EXPECT_NEAR(out[j], w, 1e-6 * (1.0 + std::fabs(w)));
        want_add += w * w;
      }
      EXPECT_NEAR(sq, want_add, 1e-5 * (1.0 + want_add)) << n;
      detail::Subtract(isa, a.data(), b.data(), out.data(), n);
      for (std::size_t j = 0; j < n; ++j) EXPECT_EQ(out[j], a[j] - b[j]);
      // A value exactly at the bound passes; just beyond it does not.
      if (n > 0) {
        a[n - 1] = 1e9f;
        EXPECT_TRUE(detail::BothWithinSquaredNorm(isa, a.data(), b.data(), n, 1e9f, &b_sq));
        b[n / 2] = std::nextafter(1e9f, 2e9f);
        EXPECT_FALSE(detail::BothWithinSquaredNorm(isa, a.data(), b.data(), n, 1e9f, &b_sq));
      }
    }
  }
}

}  // namespace
}  // namespace traceflow::guidance
