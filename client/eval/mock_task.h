// The ordered-packing mock (sim/packing_mock/, docs/mock-policy.md) as an EvalTask: three
// fruits, a Gaussian-mixture base policy good at geometry and bad at order, a random VLM
// projection as the head input and a random retrieval head. The fast integration-test task.
//
// Thread safety: as EvalTask.
#pragma once

#include <cstdint>
#include <memory>
#include <string>

#include "client/eval/eval_task.h"
#include "sim/packing_mock/packing_policy.h"
#include "sim/packing_mock/packing_task.h"
#include "sim/packing_mock/vlm_features.h"

namespace traceflow::eval {

struct MockTaskConfig {
  std::uint64_t demo_seed = 1;               // the demonstrations' seed stream (the run's --seed)
  std::string task_name = "pack_fruits";     // the bank's task id
  mock::PackingTaskConfig task;
  mock::BasePolicyConfig policy;
  mock::ExpertConfig expert;
  mock::VlmFeatureConfig features;
  mock::RandomHeadConfig head;               // in_dim is set from features.state_dim
};

// INVALID_ARGUMENT when the task or the features are invalid.
Result<std::unique_ptr<EvalTask>> MakeMockTask(const MockTaskConfig& config);

}  // namespace traceflow::eval
