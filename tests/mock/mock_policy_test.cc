// Tests of the mock flow-matching policy: the closed-form mixture velocity against an
// independent derivation (Tweedie's formula with a finite-difference score), and sampling
// with the EulerSampler against the mixture's mean and mode weights.
#include <cmath>
#include <cstdio>
#include <limits>
#include <numbers>
#include <vector>

#include <gtest/gtest.h>

#include "guidance/euler_sampler.h"
#include "sim/packing_mock/mixture_policy.h"
#include "sim/packing_mock/random.h"

namespace traceflow::mock {
namespace {

// A 3-mode mixture over D = 12 dimensions with well-separated means.
std::vector<MixtureComponent> ThreeModes(std::size_t dim) {
  std::vector<MixtureComponent> c(3);
  const double weights[3] = {0.5, 0.3, 0.2};
  const double stds[3] = {0.05, 0.1, 0.03};
  Rng rng(11);
  for (std::size_t k = 0; k < 3; ++k) {
    c[k].weight = weights[k];
    c[k].stddev = stds[k];
    c[k].mean.resize(dim);
    for (float& x : c[k].mean) x = static_cast<float>(2.0 * rng.Normal());
  }
  return c;
}

// log p_t(x) of A_t = t·noise + (1−t)·A_0 for the mixture, written from the marginal
// N(x; (1−t) mu_k, ((1−t)² s_k² + t²) I) alone (no posterior, no conditional means).
double LogDensity(const std::vector<MixtureComponent>& c, const std::vector<double>& x, double t) {
  double w_total = 0.0;
  for (const auto& k : c) w_total += k.weight;
  std::vector<double> terms;
  for (const auto& k : c) {
    const double var = (1 - t) * (1 - t) * k.stddev * k.stddev + t * t;
    double sq = 0.0;
    for (std::size_t i = 0; i < x.size(); ++i)
      sq += (x[i] - (1 - t) * k.mean[i]) * (x[i] - (1 - t) * k.mean[i]);
    terms.push_back(std::log(k.weight / w_total) - 0.5 * x.size() * std::log(2 * std::numbers::pi * var) -
                    sq / (2 * var));
  }
  double top = -std::numeric_limits<double>::infinity();
  for (double v : terms) top = std::max(top, v);
  double s = 0.0;
  for (double v : terms) s += std::exp(v - top);
  return top + std::log(s);
}

// The velocity by Tweedie's formula: E[noise | x] = −t ∇ log p_t(x) and
// E[A_0 | x] = (x − t E[noise | x]) / (1 − t), so v = (E[noise | x] − x) / (1 − t) for t < 1;
// the score by central differences of LogDensity.
std::vector<double> TweedieVelocity(const std::vector<MixtureComponent>& c, const std::vector<double>& x,
                                    double t) {
  const double h = 1e-5;
  std::vector<double> v(x.size());
  for (std::size_t i = 0; i < x.size(); ++i) {
    std::vector<double> xp = x, xm = x;
    xp[i] += h;
    xm[i] -= h;
    const double score = (LogDensity(c, xp, t) - LogDensity(c, xm, t)) / (2 * h);
    const double e_noise = -t * score;
    v[i] = (e_noise - x[i]) / (1 - t);
  }
  return v;
}

TEST(MixturePolicy, VelocityMatchesTweedieWithFiniteDifferences) {
  constexpr std::size_t kDim = 12;
  const auto comps = ThreeModes(kDim);
  auto policy = MixturePolicy::Create(comps, kDim);
  ASSERT_TRUE(policy.ok()) << policy.status().ToString();
  Rng rng(3);
  int checked = 0;
  for (double t : {0.95, 0.8, 0.6, 0.5, 0.3, 0.15, 0.05}) {
    for (int trial = 0; trial < 20; ++trial) {
      // Points on the path: A_t from a random mode, plus points between modes.
      const auto& k = comps[static_cast<std::size_t>(trial % 3)];
      std::vector<double> x(kDim);
      std::vector<float> xf(kDim);
      for (std::size_t i = 0; i < kDim; ++i) {
        const double a0 = k.mean[i] + k.stddev * rng.Normal();
        x[i] = t * rng.Normal() + (1 - t) * (trial < 15 ? a0 : 0.5 * a0);
        xf[i] = static_cast<float>(x[i]);
        x[i] = xf[i];  // the same point the float API sees
      }
      std::vector<float> v(kDim);
      ASSERT_TRUE(policy->Velocity(xf.data(), static_cast<float>(t), v.data()).ok());
      const std::vector<double> ref = TweedieVelocity(comps, x, static_cast<float>(t));
      for (std::size_t i = 0; i < kDim; ++i) {
        EXPECT_NEAR(v[i], ref[i], 2e-3 * (1.0 + std::abs(ref[i]))) << "t " << t << " dim " << i;
      }
      ++checked;
    }
  }
  EXPECT_EQ(checked, 140);
}

TEST(MixturePolicy, LimitsAtTheEndsOfThePath) {
  constexpr std::size_t kDim = 4;
  const auto comps = ThreeModes(kDim);
  auto policy = MixturePolicy::Create(comps, kDim);
  ASSERT_TRUE(policy.ok());
  // t = 1: v = A_1 − sum_k w_k mu_k (the posterior is the prior).
  std::vector<float> a = {0.3f, -1.0f, 2.0f, 0.0f}, v(kDim);
  ASSERT_TRUE(policy->Velocity(a.data(), 1.0f, v.data()).ok());
  for (std::size_t i = 0; i < kDim; ++i) {
    double mean = 0.0;
    for (std::size_t k = 0; k < 3; ++k) mean += policy->component(k).weight * comps[k].mean[i];
    EXPECT_NEAR(v[i], a[i] - mean, 1e-5);
  }
  // t = 0 stays finite thanks to s_k > 0, and an extreme point gets a one-hot posterior.
  ASSERT_TRUE(policy->Velocity(a.data(), 0.0f, v.data()).ok());
  for (float x : v) EXPECT_TRUE(std::isfinite(x));
  std::vector<float> far(kDim, 1e4f);
  std::vector<double> r(3);
  ASSERT_TRUE(policy->Posterior(far.data(), 0.01f, r.data()).ok());
  EXPECT_NEAR(r[0] + r[1] + r[2], 1.0, 1e-12);
}

TEST(MixturePolicy, RejectsBadInput) {
  EXPECT_EQ(MixturePolicy::Create({}, 3).status().code(), StatusCode::kInvalidArgument);
  MixtureComponent c;
  c.mean = {0.0f, 0.0f};
  EXPECT_EQ(MixturePolicy::Create({c}, 3).status().code(), StatusCode::kInvalidArgument);
  c.mean = {0.0f, NAN, 0.0f};
  EXPECT_EQ(MixturePolicy::Create({c}, 3).status().code(), StatusCode::kInvalidArgument);
  c.mean = {0.0f, 0.0f, 0.0f};
  c.stddev = 0.0;
  EXPECT_EQ(MixturePolicy::Create({c}, 3).status().code(), StatusCode::kInvalidArgument);
  c.stddev = 0.1;
  c.weight = -1.0;
  EXPECT_EQ(MixturePolicy::Create({c}, 3).status().code(), StatusCode::kInvalidArgument);
  c.weight = 1.0;
  auto p = MixturePolicy::Create({c}, 3);
  ASSERT_TRUE(p.ok());
  std::vector<float> a = {0.0f, NAN, 0.0f}, v = {7.0f, 7.0f, 7.0f};
  EXPECT_EQ(p->Velocity(a.data(), 0.5f, v.data()).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(v[0], 7.0f);  // untouched
  a[1] = 0.0f;
  EXPECT_EQ(p->Velocity(a.data(), 1.5f, v.data()).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(p->Velocity(a.data(), NAN, v.data()).code(), StatusCode::kInvalidArgument);
}

// Samples the mixture with the Euler loop (no guidance) and checks the sample mean and the
// fraction of samples nearest to each mode.
void CheckSampling(int steps) {
  const guidance::ChunkShape shape{4, 3, 3};  // D = 12
  const std::size_t dim = shape.size();
  const auto comps = ThreeModes(dim);
  auto policy = MixturePolicy::Create(comps, dim);
  ASSERT_TRUE(policy.ok());
  guidance::GuidanceConfig config;
  config.steps = steps;
  auto sampler = guidance::EulerSampler::Create(config, shape);
  ASSERT_TRUE(sampler.ok());
  constexpr int kSamples = 4000;
  Rng rng(static_cast<std::uint64_t>(100 + steps));
  std::vector<float> noise(dim), out(dim);
  std::vector<double> sum(dim, 0.0), sum_sq(dim, 0.0);
  std::vector<int> nearest(3, 0);
  for (int s = 0; s < kSamples; ++s) {
    for (float& x : noise) x = static_cast<float>(rng.Normal());
    ASSERT_TRUE(sampler->Sample(policy->AsVelocityFn(), noise.data(), nullptr, out.data(), nullptr).ok());
    std::size_t best = 0;
    double best_d = std::numeric_limits<double>::infinity();
    for (std::size_t k = 0; k < 3; ++k) {
      double d = 0.0;
      for (std::size_t i = 0; i < dim; ++i) d += (out[i] - comps[k].mean[i]) * (out[i] - comps[k].mean[i]);
      if (d < best_d) {
        best_d = d;
        best = k;
      }
    }
    ++nearest[best];
    for (std::size_t i = 0; i < dim; ++i) {
      sum[i] += out[i];
      sum_sq[i] += static_cast<double>(out[i]) * out[i];
    }
  }
  // The mixture's mean and per-dimension variance (law of total variance).
  for (std::size_t i = 0; i < dim; ++i) {
    double mean = 0.0, second = 0.0;
    for (std::size_t k = 0; k < 3; ++k) {
      const double w = policy->component(k).weight;
      mean += w * comps[k].mean[i];
      second += w * (comps[k].mean[i] * comps[k].mean[i] + comps[k].stddev * comps[k].stddev);
    }
    const double se = std::sqrt((second - mean * mean) / kSamples);
    EXPECT_NEAR(sum[i] / kSamples, mean, 4.0 * se) << steps << " steps, dim " << i;
  }
  for (std::size_t k = 0; k < 3; ++k) {
    const double frac = static_cast<double>(nearest[k]) / kSamples;
    std::printf("%d Euler steps: mode %zu weight %.3f, sampled %.3f\n", steps, k, policy->component(k).weight,
                frac);
    EXPECT_NEAR(frac, policy->component(k).weight, 0.03) << steps << " steps, mode " << k;
  }
}

TEST(MixturePolicy, EulerSamplesMatchTheMixtureWith10Steps) { CheckSampling(10); }
TEST(MixturePolicy, EulerSamplesMatchTheMixtureWith50Steps) { CheckSampling(50); }

}  // namespace
}  // namespace traceflow::mock
