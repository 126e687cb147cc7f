// Tests of the guided Euler sampler around analytic velocity fields.
#include "guidance/euler_sampler.h"

#include <cmath>
#include <cstdio>
#include <limits>
#include <random>
#include <vector>

#include <gtest/gtest.h>

namespace traceflow::guidance {
namespace {

// The exact flow-matching velocity of a point mass at `target` for the linear path
// A_t = t·noise + (1−t)·target: v = (A_t − target)/t. Euler integrates it exactly.
VelocityFn PointMass(const std::vector<float>& target) {
  return [target](const float* a, float t, float* v) {
    for (std::size_t i = 0; i < target.size(); ++i) v[i] = (a[i] - target[i]) / t;
    return Status::Ok();
  };
}

double Distance(const std::vector<float>& x, const std::vector<float>& y) {
  double s = 0.0;
  for (std::size_t i = 0; i < x.size(); ++i) s += (x[i] - y[i]) * (x[i] - y[i]);
  return std::sqrt(s);
}

TEST(EulerSampler, UnguidedReachesTheTargetOfAStraightFlow) {
  const ChunkShape shape{10, 7, 7};
  std::mt19937 rng(1);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::vector<float> target(shape.size()), noise(shape.size()), out(shape.size());
  for (float& x : target) x = normal(rng);
  for (float& x : noise) x = normal(rng);
  auto sampler = EulerSampler::Create(GuidanceConfig{}, shape);
  ASSERT_TRUE(sampler.ok());
  std::vector<StepRecord> records;
  ASSERT_TRUE(sampler->Sample(PointMass(target), noise.data(), nullptr, out.data(), &records).ok());
  EXPECT_LT(Distance(out, target), 1e-4);
  ASSERT_EQ(records.size(), 10u);
  for (int k = 0; k < 10; ++k) {
    EXPECT_FLOAT_EQ(records[k].t, static_cast<float>(10 - k) / 10.0f);
    EXPECT_EQ(records[k].g_norm, 0.0f);
    EXPECT_GT(records[k].v_norm, 0.0f);
  }
}

// The exact velocity of an equal mixture of point masses m_k for the same path:
// v = (A_t − E[A_0 | A_t]) / t with posterior weights ∝ exp(−‖A_t − (1−t) m_k‖² / 2t²).
// Its end point depends on the whole trajectory, so early guidance can change the mode.
VelocityFn PointMixture(const std::vector<std::vector<float>>& modes) {
  return [modes](const float* a, float t, float* v) {
    const std::size_t n = modes[0].size();
    std::vector<double> logit(modes.size());
    double max_logit = -INFINITY;
    for (std::size_t k = 0; k < modes.size(); ++k) {
      double sq = 0.0;
      for (std::size_t i = 0; i < n; ++i) {
        const double d = a[i] - (1.0 - t) * modes[k][i];
        sq += d * d;
      }
      logit[k] = -sq / (2.0 * t * t);
      max_logit = std::max(max_logit, logit[k]);
    }
    double z = 0.0;
    for (double& l : logit) z += (l = std::exp(l - max_logit));
    for (std::size_t i = 0; i < n; ++i) {
      double mean = 0.0;
      for (std::size_t k = 0; k < modes.size(); ++k) mean += logit[k] / z * modes[k][i];
      v[i] = static_cast<float>((a[i] - mean) / t);
    }
    return Status::Ok();
  };
}

TEST(EulerSampler, GuidanceSteersTowardTheSuccessModeAndOnlyEarly) {
  const ChunkShape shape{10, 8, 7};
  std::mt19937 rng(2);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::vector<float> good(shape.size()), bad(shape.size()), window(shape.size());
  for (std::size_t i = 0; i < good.size(); ++i) {
    good[i] = 0.4f * normal(rng);
    bad[i] = 0.4f * normal(rng);
    window[i] = good[i] + 0.05f * normal(rng);  // a retrieved success near the good mode
  }
  const float sim = 0.9f;
  GuidanceConfig cfg;
  auto field = GuidanceField::Create(cfg, shape, {window.data(), &sim, 1}, {});
  ASSERT_TRUE(field.ok());
  auto sampler = EulerSampler::Create(cfg, shape);
  ASSERT_TRUE(sampler.ok());
  const VelocityFn velocity = PointMixture({good, bad});

  int good_base = 0, good_guided = 0, active = 0;
  std::vector<float> noise(shape.size()), base(shape.size()), guided(shape.size());
  std::vector<StepRecord> records;
  for (int trial = 0; trial < 200; ++trial) {
    for (float& x : noise) x = normal(rng);
    ASSERT_TRUE(sampler->Sample(velocity, noise.data(), nullptr, base.data(), nullptr).ok());
    ASSERT_TRUE(sampler->Sample(velocity, noise.data(), &*field, guided.data(), &records).ok());
    good_base += Distance(base, good) < Distance(base, bad);
    good_guided += Distance(guided, good) < Distance(guided, bad);
    for (const StepRecord& r : records) {
      if (r.t > cfg.t_cut) {
        EXPECT_GT(r.g_norm, 0.0f) << "t=" << r.t;
        EXPECT_LE(r.g_norm, cfg.c_total * r.v_norm * (1.0f + 1e-5f));
        ++active;
      } else {
        EXPECT_EQ(r.g_norm, 0.0f) << "t=" << r.t;
        EXPECT_EQ(r.lambda, 0.0f);
      }
    }
  }
  EXPECT_EQ(active, 200 * 7);  // t = 1.0 … 0.4 in every sample
  std::printf("mode hits over 200 noises: base %d, guided %d\n", good_base, good_guided);
  EXPECT_GT(good_guided, good_base + 10) << "base " << good_base << " guided " << good_guided;
}

TEST(EulerSampler, RejectsNonFiniteVelocityAndNoiseWithoutWritingOutput) {
  const ChunkShape shape{4, 2, 2};
  auto sampler = EulerSampler::Create(GuidanceConfig{}, shape);
  ASSERT_TRUE(sampler.ok());
  std::vector<float> noise(shape.size(), 0.5f), out(shape.size(), 7.0f);
  const VelocityFn nan_at_half = [](const float*, float t, float* v) {
    for (int i = 0; i < 8; ++i) v[i] = t < 0.55f ? std::numeric_limits<float>::quiet_NaN() : 1.0f;
    return Status::Ok();
  };
  Status s = sampler->Sample(nan_at_half, noise.data(), nullptr, out.data(), nullptr);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("base velocity"), std::string::npos);
  for (float x : out) EXPECT_EQ(x, 7.0f);

  noise[1] = std::numeric_limits<float>::infinity();
  s = sampler->Sample(PointMass(std::vector<float>(8, 0.0f)), noise.data(), nullptr, out.data(), nullptr);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);

  const VelocityFn failing = [](const float*, float, float*) { return Status::Unavailable("policy down"); };
  noise[1] = 0.0f;
  s = sampler->Sample(failing, noise.data(), nullptr, out.data(), nullptr);
  EXPECT_EQ(s.code(), StatusCode::kUnavailable);
  for (float x : out) EXPECT_EQ(x, 7.0f);
}

TEST(EulerSampler, RejectsAFieldOfAnotherShape) {
  auto sampler = EulerSampler::Create(GuidanceConfig{}, {4, 2, 2});
  auto field = GuidanceField::Create(GuidanceConfig{}, {4, 3, 2}, {}, {});
  ASSERT_TRUE(sampler.ok() && field.ok());
  std::vector<float> noise(8, 0.0f), out(8);
  EXPECT_EQ(sampler->Sample(PointMass(noise), noise.data(), &*field, out.data(), nullptr).code(),
            StatusCode::kInvalidArgument);
  GuidanceConfig bad;
  bad.steps = 0;
  EXPECT_FALSE(EulerSampler::Create(bad, {4, 2, 2}).ok());
}

}  // namespace
}  // namespace traceflow::guidance
