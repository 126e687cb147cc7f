// Options of the MuJoCo packing task of the evaluator (client/eval/mujoco/mujoco_task.h,
// docs/evaluation.md). Plain values, kept apart from the task so that the evaluator's
// options and CLI exist in builds without MuJoCo.
#pragma once

#include <array>
#include <cstdint>
#include <string>

namespace traceflow::eval {

struct MujocoTaskOptions {
  // The frozen base policy when policy_path is "": "indifferent" (the shipped
  // base_policy.safetensors: trained on demos in random order, indifferent to order) or
  // "ordered" (ordered_policy.safetensors: trained on pack-0123's own demos in regions, a share
  // of which swap stages 2 and 3: mostly ordered, errs by that swap; docs/mujoco-policy.md).
  std::string base = "indifferent";
  std::string policy_path;        // a policy file instead of `base`'s shipped one
  std::string head_path;          // "" = the shipped head of `head`
  // "trained" (the shipped S head: one VLM state), "t-dense5" (the shipped T head for
  // pack-0123: the states at frame offsets -20, -10, 0; the paper's real-world head) or
  // "random" (ablation: a frozen random MLP on one state).
  std::string head = "trained";
  // Where the scenes come from (sim::LayoutRegime): "continuous" (a fresh scene per episode)
  // or "regions" (the task's nominal scene, each object jittered by +-jitter, the box by
  // +-1 cm), for the round-0 demos and the evaluation episodes alike.
  std::string layout = "continuous";
  double jitter = 0.03;           // regions: J, m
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
