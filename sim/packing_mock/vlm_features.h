// The mock "VLM state" of the packing task and its retrieval head (docs/mock-policy.md).
//
// A real VLA's VLM encodes the image and the proprioception into a state u; here u is made
// from the observation: decision-relevant features (end-effector position, gripper, held
// fruit, fruit positions, which fruits are in the box), each encoded as (cos, sin) pairs
// so that the feature vector has the same norm in every state, mapped through a FIXED
// random projection (seeded) to state_dim floats, plus Gaussian observation noise. The
// features never include the task's order. The retrieval head is a FIXED random MLP
// (SPEC §8 architecture) written as a safetensors head file, which the bank applies.
//
// Thread safety: a VlmStateEncoder is immutable after Create; Encode is const and may run
// concurrently. WriteRandomHead is a free function (concurrent writers of one path race).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "common/status.h"
#include "sim/packing_mock/packing_task.h"

namespace traceflow::mock {

struct VlmFeatureConfig {
  int state_dim = 256;                 // floats per VLM state (the head's S input)
  double obs_noise = 0.05;             // std of the Gaussian noise on the whole state (L2 norm units)
  std::uint64_t projection_seed = 17;  // seed of the fixed random projection
  double ee_weight = 1.0;              // weight of the end-effector block
  double fruit_weight = 1.5;           // weight of each fruit's position block
  double flag_weight = 1.0;            // weight of the in-box and held flags
  double gripper_weight = 0.5;         // weight of the gripper flag
  double ee_frequency = 3.0;           // rad per table unit of the end-effector encoding
  double fruit_frequency = 2.0;        // rad per table unit of the fruit encoding
};

class VlmStateEncoder {
 public:
  // Builds the projection. INVALID_ARGUMENT when state_dim < 1 or a weight/noise is negative
  // or not finite.
  static Result<VlmStateEncoder> Create(const VlmFeatureConfig& config);

  // Floats of the raw feature vector.
  int feature_dim() const { return feature_dim_; }
  // Floats of the VLM state.
  int state_dim() const { return config_.state_dim; }
  const VlmFeatureConfig& config() const { return config_; }

  // Writes the raw features of `obs` (feature_dim() floats; constant L2 norm).
  void Features(const Observation& obs, float* features) const;
  // Writes the VLM state of `obs` (state_dim() floats): projection of the features plus
  // observation noise drawn from `noise_seed` (the same seed gives the same state).
  void Encode(const Observation& obs, std::uint64_t noise_seed, float* state) const;

 private:
  VlmStateEncoder(const VlmFeatureConfig& config, int feature_dim, std::vector<float> projection)
      : config_(config), feature_dim_(feature_dim), projection_(std::move(projection)) {}

  VlmFeatureConfig config_;
  int feature_dim_ = 0;
  std::vector<float> projection_;  // state_dim × feature_dim, row-major
};

struct RandomHeadConfig {
  int in_dim = 256;         // the VLM state's size (S input)
  int hidden_dim = 256;     // hidden width of both hidden layers
  int out_dim = 128;        // token dimension
  std::uint64_t seed = 29;  // seed of the fixed random weights
  double gain = 1.0;        // weights ~ N(0, gain² / fan_in); biases 0
};

// Writes a frozen random MLP head (fc1..fc3 weights and biases, HeadMetadata of an S head,
// erf GELU) to `path` with WriteSafetensors. Deterministic: the same config gives the same
// bytes, hence the same fingerprint. INVALID_ARGUMENT on non-positive sizes; I/O errors as
// WriteSafetensors.
Status WriteRandomHead(const std::string& path, const RandomHeadConfig& config);

}  // namespace traceflow::mock
