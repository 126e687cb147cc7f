// PackingRollout: one closed-loop episode of the frozen flow-matching policy (FlowPolicy) in
// the MuJoCo packing scene, with the action chunk of every query taken from a caller-given
// ChunkSource (the Base arm's Euler sampler, or TraceFlow's guided sampler through the
// sidecar). traceflow-policy-rollout and the evaluator both run episodes through it, so they
// cannot disagree (docs/mujoco-policy.md, "Rollouts").
//
// Pairing: episode e of run seed S uses layout SampleLayout(LayoutSeed(S, e), config.layout), observation
// noise ObservationSeed(S, e, step) and flow noise DeriveSeed({S, "POLN", e, query}), so two
// arms that run the same (S, e) see the same scene and noise until their actions differ.
//
// The policy's input: the Observation's policy floats, followed by the extra inputs the
// policy was trained with, recognised from its obs_dim (train_policy.py's flags):
//   32 plain, 36 = + previous executed action (--prev-action), 44 = + object positions
//   relative to the gripper (--rel-objects), 48 = both (rel first, then the action).
//
// Thread safety: a PackingRollout owns a PackingEnv and an ObservationModel: one per thread.
// The FlowPolicy it was created with must outlive it and not move.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <vector>

#include "common/status.h"
#include "guidance/euler_sampler.h"
#include "sim/mujoco_packing/observation_model.h"
#include "sim/mujoco_packing/packing_env.h"
#include "sim/policy/flow_policy.h"

namespace traceflow::sim {

struct RolloutConfig {
  int n_exec = 5;                 // rows executed per query (1..H)
  PackingEnvConfig env;           // max_steps etc.
  ObservationConfig observation;  // noise model (its max_steps is set from env.max_steps)
  LayoutConfig layout;            // the scenes of Run (continuous, or the task's regions)
  bool binarize_gripper = false;  // execute g > 0.5 as 1, else 0
  int euler_steps = 10;           // Euler steps of BaseChunkSource's sampler (MakeBaseSampler)
};

// What a chunk source sees at one query.
struct RolloutQuery {
  std::uint64_t episode = 0;      // episode index e
  std::uint64_t query = 0;        // query index within the episode
  int step = 0;                   // control step of the observation
  int executed = 0;               // rows of the previous chunk actually executed (0 at the first query)
  const Observation* observation = nullptr;  // policy obs + observation->vlm (the VLM state = head input)
  guidance::VelocityFn velocity;  // the frozen policy's velocity at this observation (normalized coords)
  const float* noise = nullptr;   // H*d floats of N(0,1), derived from (run_seed, e, query): paired across arms
};

// Writes the H*d NORMALIZED chunk (the flow's coordinates) into `chunk`. The Base source runs
// guidance::EulerSampler without a field; a TraceFlow source calls sidecar::Sidecar::Query
// with head_input = observation->vlm, n_exec = executed. A non-OK status ends the episode and
// is returned by Run; a chunk holding NaN/Inf is refused (INVALID_ARGUMENT, nothing stepped).
using ChunkSource = std::function<Status(const RolloutQuery&, float* chunk)>;

// Called after each query with the true state before the chunk runs and the chunk in robot
// units (H*d floats, before binarizing); for traces. Optional.
using QueryHook = std::function<void(const RolloutQuery&, const PackingState&, const float* robot_chunk)>;

struct RolloutResult {
  EpisodeScore score;              // vs the order passed to Run
  PackingState final_state;        // entry_order etc.
  int queries = 0;
  int executed_last = 0;           // rows of the last chunk executed (for Sidecar::EndEpisode)
  double source_seconds = 0.0;     // wall time spent in the chunk source (the query time)
};

// The extra policy inputs of a policy with this obs_dim (see the header comment).
struct PolicyInputLayout {
  bool rel_objects = false;
  bool prev_action = false;
};
// INVALID_ARGUMENT unless obs_dim is one of the layouts above.
Result<PolicyInputLayout> PolicyInputLayoutFor(int obs_dim);

class PackingRollout {
 public:
  // Validates that the policy's shapes fit the scene (d = kActionDim, an obs_dim of a known
  // layout, 1 <= n_exec <= H); builds the PackingEnv (its errors) and ObservationModel.
  static Result<PackingRollout> Create(const FlowPolicy& policy, const RolloutConfig& config = {});

  // One episode on SampleLayout(LayoutSeed(run_seed, e), config.layout), scored against `order`.
  Result<RolloutResult> Run(std::uint64_t run_seed, std::uint64_t e, const Order& order,
                            const ChunkSource& source);
  // The same on an explicit layout.
  Result<RolloutResult> RunLayout(const Layout& layout, std::uint64_t run_seed, std::uint64_t e,
                                  const Order& order, const ChunkSource& source);

  // Called after every query (nullptr: none).
  void set_query_hook(QueryHook hook) { hook_ = std::move(hook); }

  const RolloutConfig& config() const { return config_; }
  const FlowPolicy& policy() const { return *policy_; }
  const PolicyInputLayout& input_layout() const { return layout_; }
  // The scene's true state now (after the last Run: where it ended or stopped).
  const PackingState& state() const { return env_->state(); }

 private:
  PackingRollout(const FlowPolicy& policy, const RolloutConfig& config, PolicyInputLayout layout,
                 std::unique_ptr<PackingEnv> env);
  // Fills input_ from the observation and the previous executed action.
  void BuildInput(const Observation& obs);

  const FlowPolicy* policy_;
  RolloutConfig config_;
  PolicyInputLayout layout_;
  std::unique_ptr<PackingEnv> env_;
  ObservationModel observer_;
  QueryHook hook_;
  std::vector<float> input_, prev_action_, noise_, chunk_, robot_;
};

// The Base arm's sampler for `policy` with config.euler_steps steps.
Result<guidance::EulerSampler> MakeBaseSampler(const FlowPolicy& policy, const RolloutConfig& config = {});

// Convenience: the Base arm's source (EulerSampler, no field). `sampler` must outlive it.
ChunkSource BaseChunkSource(guidance::EulerSampler* sampler);

}  // namespace traceflow::sim
