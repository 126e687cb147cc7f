// The MuJoCo ordered-packing benchmark (docs/evaluation.md, docs/mujoco-packing.md) as an
// EvalTask: the frozen flow-matching policy (sim::FlowPolicy, shipped weights) closed-loop
// in the scene through sim::PackingRollout, the VLM state (Observation::vlm) as the head
// input, the trained retrieval head or a random one (ablation), and round 0 = scripted
// expert demonstrations in the task's order from a slightly different embodiment (options
// in client/eval/mujoco_options.h, including banks that do not fit the scene on purpose).
//
// Thread safety: as EvalTask (one PackingRollout, hence one MuJoCo model, per runner).
#pragma once

#include <memory>
#include <string>

#include "client/eval/eval_task.h"
#include "client/eval/mujoco_options.h"

namespace traceflow::eval {

// Loads the policy and checks the options. NOT_FOUND / INVALID_ARGUMENT from the weights
// file or the scene; INVALID_ARGUMENT for a bad order, head or mismatch option.
Result<std::unique_ptr<EvalTask>> MakeMujocoTask(const MujocoTaskOptions& options);

// The base policy file the options name: policy_path, else the shipped weights of `base`.
std::string MujocoPolicyPath(const MujocoTaskOptions& options);

}  // namespace traceflow::eval
