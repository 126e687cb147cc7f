// Tests of the trace density's score and responsibilities against independent references
// written here with plain double loops.
#include "guidance/kernel_density.h"

#include <cmath>
#include <random>
#include <vector>

#include <gtest/gtest.h>

namespace traceflow::guidance {
namespace {

// log p(a) up to a constant, in double, with plain loops (independent of the library).
double ReferenceLogDensity(const ChunkShape& s, const std::vector<double>& a,
                           const std::vector<float>& windows, const std::vector<float>& log_prior,
                           double sigma) {
  const std::size_t k = log_prior.size();
  std::vector<double> logits(k);
  double max_logit = -INFINITY;
  for (std::size_t i = 0; i < k; ++i) {
    double sq = 0.0;
    for (int h = 0; h < s.horizon; ++h) {
      for (int c = 0; c < s.robot_dim; ++c) {
        const std::size_t idx = static_cast<std::size_t>(h) * s.dim + c;
        const double diff = a[idx] - windows[i * s.size() + idx];
        sq += diff * diff;
      }
    }
    logits[i] = log_prior[i] - sq / (2.0 * sigma * sigma);
    max_logit = std::max(max_logit, logits[i]);
  }
  double sum = 0.0;
  for (double l : logits) sum += std::exp(l - max_logit);
  return max_logit + std::log(sum);
}

struct Case {
  int horizon, dim, robot_dim;
  int count;
};

class ScoreFiniteDifference : public ::testing::TestWithParam<Case> {};

TEST_P(ScoreFiniteDifference, MatchesCentralDifferenceOfLogDensity) {
  const Case c = GetParam();
  const ChunkShape shape{c.horizon, c.dim, c.robot_dim};
  const float sigma = 0.3f;
  std::mt19937 rng(1234u + static_cast<unsigned>(c.horizon * 97 + c.dim * 7 + c.count));
  std::normal_distribution<float> normal(0.0f, 1.0f);
  for (int trial = 0; trial < 3; ++trial) {
    std::vector<float> a(shape.size());
    for (float& x : a) x = normal(rng);
    // Windows near A so that several responsibilities are non-negligible, and some far.
    const float spread = sigma / std::sqrt(static_cast<float>(c.horizon * c.robot_dim)) * 2.0f;
    std::vector<float> windows(static_cast<std::size_t>(c.count) * shape.size());
    for (int i = 0; i < c.count; ++i) {
      const float scale = (i % 3 == 2) ? 4.0f * spread : spread;
      for (std::size_t j = 0; j < shape.size(); ++j) windows[i * shape.size() + j] = a[j] + scale * normal(rng);
    }
    std::vector<float> sims(c.count), log_prior(c.count);
    std::uniform_real_distribution<float> unif(0.2f, 1.0f);
    for (float& s : sims) s = unif(rng);
    LogSoftmaxPrior(sims.data(), sims.size(), 10.0f, log_prior.data());

    KernelDensity density(shape, windows.data(), log_prior.data(), c.count, sigma);
    std::vector<float> score(shape.size());
    density.Score(a.data(), 1.0f, score.data());

    std::vector<double> ad(a.begin(), a.end());
    std::vector<double> fd(shape.size(), 0.0);
    const double h = 1e-4;
    for (std::size_t j = 0; j < shape.size(); ++j) {
      const double saved = ad[j];
      ad[j] = saved + h;
      const double up = ReferenceLogDensity(shape, ad, windows, log_prior, sigma);
      ad[j] = saved - h;
      const double down = ReferenceLogDensity(shape, ad, windows, log_prior, sigma);
      ad[j] = saved;
      fd[j] = (up - down) / (2.0 * h);
    }
    double diff2 = 0.0, norm2 = 0.0;
    for (std::size_t j = 0; j < shape.size(); ++j) {
      diff2 += (fd[j] - score[j]) * (fd[j] - score[j]);
      norm2 += fd[j] * fd[j];
    }
    ASSERT_GT(norm2, 0.0);
    EXPECT_LE(std::sqrt(diff2 / norm2), 1e-3)
        << "H=" << c.horizon << " d=" << c.dim << " d_robot=" << c.robot_dim << " K=" << c.count;
    // Padded columns get exactly zero score.
    for (int row = 0; row < c.horizon; ++row) {
      for (int col = c.robot_dim; col < c.dim; ++col) {
        EXPECT_EQ(score[static_cast<std::size_t>(row) * c.dim + col], 0.0f);
      }
    }
  }
}

INSTANTIATE_TEST_SUITE_P(Shapes, ScoreFiniteDifference,
                         ::testing::Values(Case{1, 1, 1, 1}, Case{1, 1, 1, 4}, Case{2, 3, 3, 5},
                                           Case{10, 7, 7, 16}, Case{10, 8, 7, 8},
                                           Case{15, 32, 8, 16}, Case{50, 32, 14, 16},
                                           Case{50, 32, 32, 16}));

TEST(Responsibilities, FiniteAndCorrectAtHugeSquaredDistances) {
  const ChunkShape shape{50, 32, 32};
  const std::size_t n = shape.size();
  std::vector<float> a(n, 0.0f);
  // Window i sits at squared distance n·c_i² from A: 12 800 to ~25 000.
  const std::vector<float> offsets = {2.83f, 2.84f, 3.0f, 3.95f};
  std::vector<float> windows(offsets.size() * n);
  for (std::size_t i = 0; i < offsets.size(); ++i) {
    for (std::size_t j = 0; j < n; ++j) windows[i * n + j] = offsets[i];
  }
  std::vector<float> log_prior(offsets.size());
  LogUniformPrior(offsets.size(), log_prior.data());
  const float sigma = 30.0f;  // wide enough that more than one window keeps weight
  KernelDensity density(shape, windows.data(), log_prior.data(), offsets.size(), sigma);
  std::vector<float> r(offsets.size());
  density.Responsibilities(a.data(), r.data());

  // Reference in double: r_i = exp(l_i − max) / Σ exp(l_j − max).
  std::vector<double> logits(offsets.size());
  double max_logit = -INFINITY;
  for (std::size_t i = 0; i < offsets.size(); ++i) {
    const double sq = static_cast<double>(n) * offsets[i] * offsets[i];
    EXPECT_GT(sq, 10000.0);
    logits[i] = -sq / (2.0 * sigma * sigma);
    max_logit = std::max(max_logit, logits[i]);
  }
  double sum = 0.0;
  for (double l : logits) sum += std::exp(l - max_logit);
  double total = 0.0;
  for (std::size_t i = 0; i < offsets.size(); ++i) {
    ASSERT_TRUE(std::isfinite(r[i]));
    EXPECT_NEAR(r[i], std::exp(logits[i] - max_logit) / sum, 1e-5);
    total += r[i];
  }
  EXPECT_NEAR(total, 1.0, 1e-6);

  // At σ = 0.3 the naive exp(−sq/2σ²) is exactly 0 for all; log space still picks the nearest.
  KernelDensity narrow(shape, windows.data(), log_prior.data(), offsets.size(), 0.3f);
  narrow.Responsibilities(a.data(), r.data());
  EXPECT_EQ(std::exp(-12800.0f / (2.0f * 0.09f)), 0.0f);
  EXPECT_FLOAT_EQ(r[0], 1.0f);
  // The others are e^{-3600} and smaller: zero up to float precision (the vectorized exp
  // flushes at e^{-88}).
  for (std::size_t i = 1; i < r.size(); ++i) EXPECT_LT(r[i], 1e-30f);
  std::vector<float> score(n);
  narrow.Score(a.data(), 1.0f, score.data());
  for (float s : score) ASSERT_TRUE(std::isfinite(s));
  EXPECT_NEAR(score[0], 2.83f / 0.09f, 1e-2);
}

TEST(Priors, LogSoftmaxMatchesDirectSoftmaxAndIsStable) {
  const std::vector<float> sims = {0.9f, 0.5f, 0.1f, -0.3f};
  std::vector<float> log_w(sims.size());
  LogSoftmaxPrior(sims.data(), sims.size(), 10.0f, log_w.data());
  double z = 0.0;
  for (float s : sims) z += std::exp(10.0 * s);
  for (std::size_t i = 0; i < sims.size(); ++i) {
    EXPECT_NEAR(std::exp(log_w[i]), std::exp(10.0 * sims[i]) / z, 1e-6);
  }
  // Huge temperature: a naive softmax overflows; the log form stays finite.
  LogSoftmaxPrior(sims.data(), sims.size(), 1e4f, log_w.data());
  EXPECT_NEAR(log_w[0], 0.0f, 1e-6);
  for (float l : log_w) EXPECT_FALSE(std::isnan(l));

  std::vector<float> uniform(8);
  LogUniformPrior(uniform.size(), uniform.data());
  for (float l : uniform) EXPECT_NEAR(l, std::log(1.0f / 8.0f), 1e-7);
}

TEST(KernelDensity, EmptySetGivesZeroScore) {
  const ChunkShape shape{4, 3, 2};
  std::vector<float> a(shape.size(), 1.5f), score(shape.size(), 7.0f);
  KernelDensity empty(shape, nullptr, nullptr, 0, 0.3f);
  empty.Score(a.data(), 1.0f, score.data());
  for (float s : score) EXPECT_EQ(s, 0.0f);
  EXPECT_TRUE(std::isinf(empty.LogDensity(a.data())));
}

}  // namespace
}  // namespace traceflow::guidance
