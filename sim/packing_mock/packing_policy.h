// The packing task's two actors (docs/mock-policy.md):
//  - the frozen base policy: at each query a MixturePolicy built from the CURRENT
//    observation. Not holding: one mode per loose fruit, "carry toward fruit k and close
//    the gripper on arrival"; holding: one mode, "carry to the box and release". Its
//    weights know geometry, not order: uniform over the loose fruits when the end effector
//    stands still (an ordering decision), and a function of the heading (the previous
//    step's motion, i.e. proprioception) while it moves, so that a started carry is
//    continued. Good at geometry, bad at order: at a decision the wrong fruits keep 1/2 or
//    2/3 of the weight.
//  - the scripted expert: packs in the correct order with small action noise and records
//    the per-step VLM states, executed actions and gripper values (the round-0 traces).
// Chunks live in the policy's normalized coordinates: a z-score with mean (0, 0, 0.5) and
// std (max_speed, max_speed, 0.5), so that dx, dy and the gripper all span [−1, 1].
//
// Thread safety: pure functions of their arguments; safe to call concurrently.
#pragma once

#include <cstdint>
#include <vector>

#include "common/status.h"
#include "guidance/normalizer.h"
#include "sim/packing_mock/mixture_policy.h"
#include "sim/packing_mock/packing_task.h"
#include "sim/packing_mock/vlm_features.h"

namespace traceflow::mock {

struct BasePolicyConfig {
  double component_std = 0.03;    // s_k of every mode, normalized action units
  double heading_gain = 6.0;      // κ: weight ∝ exp(κ cos θ_k), θ_k = heading vs direction to fruit k
  double moving_threshold = 0.3;  // the EE counts as moving above this fraction of max_speed
  double distance_scale = 0.0;    // τ: weights also ∝ exp(−dist_k / τ), table units; 0 = off
};

// The normalizer's statistics (openpi's norm_stats "actions" entry) of the task's actions.
guidance::NormStats PackingNormStats(const PackingTaskConfig& config);
// The z-score normalizer over the kPackingActionDim columns built from PackingNormStats.
Result<guidance::Normalizer> PackingNormalizer(const PackingTaskConfig& config);

// Plans the H-step straight carry from `from` to `to` in robot units (H × 3, row-major):
// steps of max_speed along the line (the last one lands on `to`), then holding still.
// The gripper column is `before` until the step that arrives and `after` from then on
// (carry to a fruit: 0 then 1; carry to the box: 1 then 0).
void PlanCarry(const PackingTaskConfig& config, Vec2 from, Vec2 to, float before, float after, float* chunk);

// The base policy's action distribution at `obs` (normalized coordinates, H × 3).
// FAILED_PRECONDITION when nothing is left to do (every fruit is in the box).
Result<MixturePolicy> BasePolicyAt(const PackingTaskConfig& config, const BasePolicyConfig& policy,
                                   const Observation& obs, const guidance::Normalizer& normalizer);

struct ExpertConfig {
  double action_noise = 0.1;  // std of the noise on dx, dy, as a fraction of max_speed
};

// One scripted demonstration: L steps.
struct Demonstration {
  Layout layout;
  std::vector<float> states;   // L × state_dim VLM states (the head inputs), before each action
  std::vector<float> actions;  // L × 3 executed actions, robot units (after clipping)
  std::vector<float> gripper;  // L gripper values executed
  EpisodeOutcome outcome;
  int length() const { return static_cast<int>(gripper.size()); }
};

// Runs the scripted expert on `layout` until the episode is done. `seed` drives the action
// and observation noise. The expert closes the loop every step (no chunking).
Result<Demonstration> RunExpert(const PackingTaskConfig& config, const ExpertConfig& expert,
                                const Layout& layout, const VlmStateEncoder& encoder, std::uint64_t seed);

}  // namespace traceflow::mock
