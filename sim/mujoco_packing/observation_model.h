// A VLA-like observation model for the MuJoCo packing task (docs/mujoco-packing.md).
// From the true PackingState it makes one *perceived scene* per step: object positions with
// Gaussian noise, and perception errors (two objects' identities swapped, or one object
// occluded and reported where it was last seen). Two outputs are made from that scene:
//   - the policy observation (kPolicyObsDim floats: proprio, box, per-object pose + flags),
//   - the "VLM state" (the retrieval head's input): a fixed random-Fourier-feature projection
//     of the perceived scene plus Gaussian noise. It never contains the task order.
// The noise of a step is drawn from a caller-given seed, so arms can be paired step by step.
//
// Thread safety: an ObservationModel carries per-episode memory (last seen poses); use one
// per episode and thread. The projection is fixed by its seed and shared by copies.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <vector>

#include "sim/mujoco_packing/packing_env.h"

namespace traceflow::sim {

// Layout of the policy observation (float offsets).
inline constexpr int kObsEe = 0;          // 3: fingertip centre, m
inline constexpr int kObsTarget = 3;      // 3: position target, m
inline constexpr int kObsGap = 6;         // 1: finger gap, m
inline constexpr int kObsGrip = 7;        // 1: last gripper command
inline constexpr int kObsBox = 8;         // 2: perceived box centre, m
inline constexpr int kObsObjects = 10;    // 5 per object: x, y, z (m), in_box, visible
inline constexpr int kObsPerObject = 5;
inline constexpr int kObsTime = 30;       // 1: step / max_steps
inline constexpr int kObsBias = 31;       // 1: constant 1
inline constexpr int kPolicyObsDim = 32;
// Perceived-scene features the projection reads: ee xyz/0.1, g, per object xyz/0.1, in_box.
inline constexpr int kVlmInputDim = 4 + 4 * kNumObjects;

struct ObservationConfig {
  double pos_noise = 0.004;    // per-axis std of perceived object positions, m
  double box_noise = 0.003;    // per-axis std of the perceived box centre, m
  double p_swap = 0.03;        // per step: two objects' pose slots are exchanged
  double p_occlude = 0.05;     // per step: one object is not seen (last seen pose, visible 0)
  int vlm_dim = 128;           // VLM-state floats
  std::uint64_t projection_seed = 1313;  // fixes W and b of the random Fourier features
  double projection_scale = 1.0;  // std of W's entries (features are in 0.1 m units)
  double vlm_noise = 0.01;     // per-float std of the VLM state's noise
  int max_steps = 300;         // for the time feature
};

// What perception did at one step (for tests and analysis).
struct PerceptionEvents {
  int swapped_a = -1, swapped_b = -1;  // the exchanged objects, or -1
  int occluded = -1;                   // the unseen object, or -1
};

struct Observation {
  std::array<float, kPolicyObsDim> policy{};
  std::vector<float> vlm;  // vlm_dim floats
  PerceptionEvents events;
};

class ObservationModel {
 public:
  explicit ObservationModel(const ObservationConfig& config = {});

  // Forgets the last seen poses (call at the start of each episode).
  void Reset();

  // The observation of true state `s`, with the noise drawn from `noise_seed`.
  Observation Observe(const PackingState& s, std::uint64_t noise_seed);

  // The noise-free VLM state of a perceived-scene feature vector u (kVlmInputDim floats):
  // sqrt(2/D) cos(W u + b). Exposed for tests.
  std::vector<float> Project(const std::array<double, kVlmInputDim>& u) const;

  const ObservationConfig& config() const { return config_; }

 private:
  ObservationConfig config_;
  std::shared_ptr<const std::vector<double>> w_;  // vlm_dim x kVlmInputDim
  std::shared_ptr<const std::vector<double>> b_;  // vlm_dim
  std::array<Vec3, kNumObjects> last_seen_{};
  bool has_last_ = false;
};

}  // namespace traceflow::sim
