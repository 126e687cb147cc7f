#include "sim/packing_mock/vlm_features.h"

#include <cmath>
#include <numbers>

#include "sim/packing_mock/random.h"

namespace traceflow::mock {
namespace {

// Floats of the feature vector: ee (4), gripper (2), per fruit position (4), in box (2),
// held (2).
constexpr int kFeatureDim = 4 + 2 + kFruitCount * (4 + 2 + 2);

// Appends w·(cos θ, sin θ).
float* Angle(float* out, double theta, double w) {
  out[0] = static_cast<float>(w * std::cos(theta));
  out[1] = static_cast<float>(w * std::sin(theta));
  return out + 2;
}

// A flag as an angle: off = (w, 0), on = (0, w). Every flag has norm w either way.
float* Flag(float* out, bool on, double w) { return Angle(out, on ? std::numbers::pi / 2.0 : 0.0, w); }

}  // namespace

Result<VlmStateEncoder> VlmStateEncoder::Create(const VlmFeatureConfig& config) {
  if (config.state_dim < 1) return Status::InvalidArgument("VlmStateEncoder: state_dim must be >= 1");
  for (double w : {config.obs_noise, config.ee_weight, config.fruit_weight, config.flag_weight,
                   config.gripper_weight, config.ee_frequency, config.fruit_frequency}) {
    if (!std::isfinite(w) || w < 0.0) {
      return Status::InvalidArgument(
          "VlmStateEncoder: weights, frequencies and noise must be finite and >= 0");
    }
  }
  // Entries N(0, 1/state_dim): the projection keeps feature distances on average
  // (Johnson-Lindenstrauss), so the state's geometry is the features' geometry.
  Rng rng(DeriveSeed({config.projection_seed, 0x9E0u}));
  std::vector<float> projection(static_cast<std::size_t>(config.state_dim) * kFeatureDim);
  const double scale = 1.0 / std::sqrt(static_cast<double>(config.state_dim));
  for (float& x : projection) x = static_cast<float>(scale * rng.Normal());
  return VlmStateEncoder(config, kFeatureDim, std::move(projection));
}

void VlmStateEncoder::Features(const Observation& obs, float* f) const {
  const VlmFeatureConfig& c = config_;
  f = Angle(f, c.ee_frequency * obs.ee.x, c.ee_weight / std::numbers::sqrt2);
  f = Angle(f, c.ee_frequency * obs.ee.y, c.ee_weight / std::numbers::sqrt2);
  f = Flag(f, obs.gripper > 0.5, c.gripper_weight);
  for (int i = 0; i < kFruitCount; ++i) {
    f = Angle(f, c.fruit_frequency * obs.fruit[i].x, c.fruit_weight / std::numbers::sqrt2);
    f = Angle(f, c.fruit_frequency * obs.fruit[i].y, c.fruit_weight / std::numbers::sqrt2);
    f = Flag(f, obs.in_box[i], c.flag_weight);
    f = Flag(f, obs.held == i, c.flag_weight);
  }
}

void VlmStateEncoder::Encode(const Observation& obs, std::uint64_t noise_seed, float* state) const {
  float features[kFeatureDim];
  Features(obs, features);
  Rng rng(noise_seed);
  const double noise = config_.obs_noise / std::sqrt(static_cast<double>(config_.state_dim));
  for (int r = 0; r < config_.state_dim; ++r) {
    const float* row = projection_.data() + static_cast<std::size_t>(r) * kFeatureDim;
    double acc = 0.0;
    for (int j = 0; j < kFeatureDim; ++j) acc += static_cast<double>(row[j]) * features[j];
    state[r] = static_cast<float>(acc + noise * rng.Normal());
  }
}

}  // namespace traceflow::mock
