// Options of the MuJoCo packing task of the evaluator (client/eval/mujoco/mujoco_task.h,
// docs/evaluation.md). Plain values, kept apart from the task so that the evaluator's
// options and CLI exist in builds without MuJoCo.
#pragma once

#include <array>
#include <cstdint>
#include <string>

namespace traceflow::eval {

struct MujocoTaskOptions {
  std::string policy_path;        // "" = the shipped sim/policy/weights/base_policy.safetensors
  std::string head_path;          // "" = the shipped sim/policy/weights/retrieval_head.safetensors
  std::string head = "trained";   // "trained" (head_path) or "random" (ablation: a frozen random MLP)
  std::string order = "0123";     // the task's order; the bank's task id is pack-<order>
  int n_exec = 0;                 // rows executed per query; 0 = the rollout's validated default
  int max_steps = 0;              // control steps per episode; 0 = the rollout's default
  // Round-0 bank: scripted expert demonstrations, demo i on layout SampleLayout(LayoutSeed(
  // bank_seed, i)) with expert/observation seeds of (bank_seed, i). 5001.. by the seed plan.
  std::uint64_t bank_seed = 5001;
  // The demonstrators' embodiment: their target moves by gain * delta + offset per step
  // (sim::ActionMap). Default: a slightly different embodiment, so windows are near, not on,
  // the robot's own modes. Large values make a bank that does not fit the scene (harm arm).
  double bank_gain = 1.05;
  std::array<double, 3> bank_offset{0.0005, -0.0005, 0.0};  // m per step
  // What the bank's demos do wrong on purpose (harm detection):
  //   "none"   the task's order on their own layouts;
  //   "order"  packed in bank_order (another task's order) but imported as this task's;
  //   "layout" each demo's actions are paired with the head inputs of another demo's
  //            layout (demo i's keys, demo i+1's actions): windows retrieved for a scene
  //            carry the motions of another scene.
  std::string bank_mismatch = "none";
  std::string bank_order = "3210";  // for bank_mismatch = "order"
};

}  // namespace traceflow::eval
