#include "sim/mujoco_packing/observation_model.h"

#include <algorithm>
#include <cmath>
#include <numbers>

#include "sim/packing_mock/random.h"

namespace traceflow::sim {
namespace {

constexpr double kBoxInner = 0.09;  // as packing_env.cc: the box's inner half extent, m
constexpr double kBoxRim = 0.075;
constexpr double kFeatureUnit = 0.1;  // positions enter the projection in 0.1 m units

}  // namespace

ObservationModel::ObservationModel(const ObservationConfig& config) : config_(config) {
  if (config_.vlm_dim < 1) config_.vlm_dim = 1;
  mock::Rng rng(config_.projection_seed);
  auto w = std::make_shared<std::vector<double>>(static_cast<std::size_t>(config_.vlm_dim) * kVlmInputDim);
  auto b = std::make_shared<std::vector<double>>(static_cast<std::size_t>(config_.vlm_dim));
  for (double& x : *w) x = config_.projection_scale * rng.Normal();
  for (double& x : *b) x = rng.Uniform(0.0, 2.0 * std::numbers::pi);
  w_ = std::move(w);
  b_ = std::move(b);
}

void ObservationModel::Reset() { has_last_ = false; }

std::vector<float> ObservationModel::Project(const std::array<double, kVlmInputDim>& u) const {
  const auto d = static_cast<std::size_t>(config_.vlm_dim);
  std::vector<float> out(d);
  const double scale = std::sqrt(2.0 / static_cast<double>(d));
  for (std::size_t j = 0; j < d; ++j) {
    double z = (*b_)[j];
    const double* row = w_->data() + j * kVlmInputDim;
    for (int i = 0; i < kVlmInputDim; ++i) z += row[i] * u[static_cast<std::size_t>(i)];
    out[j] = static_cast<float>(scale * std::cos(z));
  }
  return out;
}

Observation ObservationModel::Observe(const PackingState& s, std::uint64_t noise_seed) {
  mock::Rng rng(noise_seed);
  Observation obs;
  // The perceived scene: noisy poses, then perception errors.
  std::array<Vec3, kNumObjects> seen{};
  std::array<bool, kNumObjects> visible{};
  for (int k = 0; k < kNumObjects; ++k) {
    const auto kk = static_cast<std::size_t>(k);
    for (int a = 0; a < 3; ++a) seen[kk][static_cast<std::size_t>(a)] = s.obj[kk][static_cast<std::size_t>(a)] + config_.pos_noise * rng.Normal();
    visible[kk] = true;
  }
  const double box_x = s.box[0] + config_.box_noise * rng.Normal();
  const double box_y = s.box[1] + config_.box_noise * rng.Normal();
  if (rng.Uniform() < config_.p_swap) {
    const int a = rng.UniformInt(kNumObjects);
    const int b = (a + 1 + rng.UniformInt(kNumObjects - 1)) % kNumObjects;
    std::swap(seen[static_cast<std::size_t>(a)], seen[static_cast<std::size_t>(b)]);
    obs.events.swapped_a = a;
    obs.events.swapped_b = b;
  }
  if (rng.Uniform() < config_.p_occlude) {
    const int k = rng.UniformInt(kNumObjects);
    const auto kk = static_cast<std::size_t>(k);
    obs.events.occluded = k;
    visible[kk] = false;
    seen[kk] = has_last_ ? last_seen_[kk] : Vec3{0.0, 0.0, 0.0};
  }
  for (int k = 0; k < kNumObjects; ++k) {
    const auto kk = static_cast<std::size_t>(k);
    if (visible[kk] || !has_last_) last_seen_[kk] = seen[kk];
  }
  has_last_ = true;

  // Policy observation.
  auto& p = obs.policy;
  for (int a = 0; a < 3; ++a) {
    p[static_cast<std::size_t>(kObsEe + a)] = static_cast<float>(s.ee[static_cast<std::size_t>(a)]);
    p[static_cast<std::size_t>(kObsTarget + a)] = static_cast<float>(s.target[static_cast<std::size_t>(a)]);
  }
  p[kObsGap] = static_cast<float>(s.finger_gap);
  p[kObsGrip] = static_cast<float>(s.grip_cmd);
  p[kObsBox] = static_cast<float>(box_x);
  p[kObsBox + 1] = static_cast<float>(box_y);
  std::array<double, kVlmInputDim> u{};
  for (int a = 0; a < 3; ++a) u[static_cast<std::size_t>(a)] = s.ee[static_cast<std::size_t>(a)] / kFeatureUnit;
  u[3] = s.grip_cmd;
  for (int k = 0; k < kNumObjects; ++k) {
    const auto kk = static_cast<std::size_t>(k);
    const Vec3& q = seen[kk];
    const bool in_box =
        std::abs(q[0] - box_x) < kBoxInner && std::abs(q[1] - box_y) < kBoxInner && q[2] < kBoxRim;
    const auto base = static_cast<std::size_t>(kObsObjects + kObsPerObject * k);
    for (std::size_t a = 0; a < 3; ++a) p[base + a] = static_cast<float>(q[a]);
    p[base + 3] = in_box ? 1.0f : 0.0f;
    p[base + 4] = visible[kk] ? 1.0f : 0.0f;
    const std::size_t ub = 4 + 4 * kk;
    for (std::size_t a = 0; a < 3; ++a) u[ub + a] = q[a] / kFeatureUnit;
    u[ub + 3] = in_box ? 1.0 : 0.0;
  }
  p[kObsTime] = static_cast<float>(static_cast<double>(s.step) / std::max(1, config_.max_steps));
  p[kObsBias] = 1.0f;

  // VLM state: the fixed projection of the perceived scene, plus noise.
  obs.vlm = Project(u);
  for (float& v : obs.vlm) v += static_cast<float>(config_.vlm_noise * rng.Normal());
  return obs;
}

}  // namespace traceflow::sim
