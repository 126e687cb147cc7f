// Scripted episodes of the MuJoCo packing task and the demo file they are written to
// (docs/mujoco-packing.md): HDF5 in the robomimic layout of docs/trace-files.md, written by
// admin::WriteHdf5Traces (actions, obs/head_inputs = VLM state, progress, gripper, task,
// success, metadata_json) plus the datasets a policy trains on (obs/policy_obs,
// obs/object_pos, obs/stage). `tracebank-admin import --head-inputs obs/head_inputs` reads it.
//
// Thread safety: free functions; RunExpertEpisode uses only the env and model it is given.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "sim/mujoco_packing/observation_model.h"
#include "sim/mujoco_packing/packing_env.h"
#include "sim/mujoco_packing/packing_expert.h"

namespace traceflow::sim {

// One recorded episode: row t holds the observation before action t.
struct EpisodeRecord {
  std::uint64_t seed = 0;
  Order order{};                 // the order the expert packed in
  int length = 0;                // L control steps
  std::vector<float> actions;      // L x kActionDim
  std::vector<float> policy_obs;   // L x kPolicyObsDim
  std::vector<float> vlm;          // L x vlm_dim
  std::vector<float> object_pos;   // L x 3*kNumObjects, true positions
  std::vector<float> stage;        // L: objects in the box before the step
  std::vector<float> gripper;      // L: g of the action
  std::vector<float> executed;     // L x kActionDim: what ran (actions + the execution noise)
  PackingState final_state;
  EpisodeScore score;            // against `order`
  int failed_grasps = 0;
  bool diverged = false;         // the physics diverged (the episode ended there, failed)
};

// Seeds of episode `episode` of a run with `seed` (one stream each).
std::uint64_t LayoutSeed(std::uint64_t seed, std::uint64_t episode);
std::uint64_t OrderSeed(std::uint64_t seed, std::uint64_t episode);
std::uint64_t ExpertSeed(std::uint64_t seed, std::uint64_t episode);
std::uint64_t ObservationSeed(std::uint64_t seed, std::uint64_t episode, std::uint64_t step);

// DART-style noise injection (Laskey et al. 2017): the env EXECUTES the expert's action plus
// this noise on (dx, dy, dz), while the recorded label stays the expert's own action; the
// expert is closed-loop on the true state, so its labels correct the drift the noise causes.
// The noise is AR(1) per axis: n_t = rho n_{t-1} + sqrt(1 - rho^2) std xi_t.
struct ExecutionNoise {
  double std = 0.0;          // m per step; 0 = none (the executed action is the label)
  double correlation = 0.0;  // rho in [0, 1)
};
// Seed of episode `episode`'s execution noise.
std::uint64_t ExecutionNoiseSeed(std::uint64_t seed, std::uint64_t episode);

// Runs the scripted expert on `layout` in `order` until the env is done, recording every
// step. Errors only from the env (never for valid inputs).
Result<EpisodeRecord> RunExpertEpisode(PackingEnv& env, ObservationModel& observer, const ExpertConfig& expert,
                                       const Layout& layout, const Order& order, std::uint64_t seed,
                                       std::uint64_t episode, const ExecutionNoise& perturb = {});

struct DemoOptions {
  int episodes = 100;
  std::uint64_t seed = 1;
  bool random_order = true;   // true: a uniformly random order per episode; false: `order`
  Order order{0, 1, 2, 3};    // the task's order when !random_order
  // !random_order: the share of episodes (drawn per episode from OrderSeed) whose
  // demonstrator swaps stages 2 and 3 of `order` (order[1] and order[2]), as inconsistent
  // teleoperation would; 0 = none.
  double swap_fraction = 0.0;
  PackingEnvConfig env;       // includes the embodiment's action map
  ExpertConfig expert;
  ExecutionNoise perturb;     // DART noise on the executed actions (labels stay clean)
  ObservationConfig observation;
  LayoutConfig layout;
  bool overwrite = false;
};

struct DemoSummary {
  int episodes = 0;
  int successes = 0;      // TSR against each episode's own order
  int placed = 0;         // objects in the box at the end, summed
  long long steps = 0;    // control steps, summed
  double seconds = 0.0;   // wall time of the simulation (not the file)
};

// The order episode `episode` of a run is packed in: RandomOrder(OrderSeed(seed, e)), or
// options.order with stages 2 and 3 swapped in a swap_fraction share of the episodes.
Order DemoOrder(const DemoOptions& options, std::uint64_t episode);

// Runs options.episodes episodes (episode e: SampleLayout(LayoutSeed(seed, e), layout), order
// DemoOrder(options, e)) and writes them to `path` as demo_0 ..
// demo_{N-1}. Failed episodes are written too, with success = 0. Beside the labels
// (`actions`) each demo holds `executed_actions` (what ran; equal without options.perturb).
Result<DemoSummary> WriteDemoFile(const std::string& path, const DemoOptions& options);

}  // namespace traceflow::sim
