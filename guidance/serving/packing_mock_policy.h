// PackingMockPolicy: the packing task's mock base policy (sim/packing_mock,
// docs/mock-policy.md) as a ServedPolicy, the default policy of traceflow-policy-server
// (demos and tests). It reads the task's observation from the request (keys below, the
// fields of mock::Observation), makes the VLM state with the mock's fixed encoder (the
// head input) and the base policy's exact mixture velocity, and draws the flow noise and
// the observation noise from seeds derived per (episode, query), like the evaluator does.
//
// Observation keys (float32 unless noted; other numeric dtypes and lists are accepted):
//   observation/ee [2], observation/gripper [1] or scalar, observation/held int (-1 none),
//   observation/fruit [3, 2], observation/in_box [3] (0/1 or bool), observation/box [2],
//   observation/last_move [2], observation/step int; optional prompt (str).
// NaN/Inf anywhere is INVALID_ARGUMENT naming the key. When every fruit is in the box, the
// policy holds still with the gripper open.
//
// Thread safety: as ServedPolicy (one serving thread).
#pragma once

#include <cstdint>
#include <memory>

#include "guidance/serving/served_policy.h"
#include "sim/packing_mock/packing_policy.h"
#include "sim/packing_mock/packing_task.h"
#include "sim/packing_mock/vlm_features.h"

namespace traceflow::serving {

struct PackingMockOptions {
  mock::PackingTaskConfig task;       // H = horizon, replan interval = n_exec
  mock::BasePolicyConfig policy;
  mock::VlmFeatureConfig features;    // must match the bank's head input (state_dim)
  std::uint64_t seed = 1;             // seeds the flow and observation noise
  std::string task_name = "packing";  // the default task of an episode
};

// The observation keys, in the order above.
inline constexpr const char* kPackingObservationKeys[] = {
    "observation/ee",  "observation/gripper", "observation/held",      "observation/fruit",
    "observation/in_box", "observation/box", "observation/last_move", "observation/step"};

class PackingMockPolicy final : public ServedPolicy {
 public:
  // INVALID_ARGUMENT when the task or feature config is invalid.
  static Result<std::unique_ptr<PackingMockPolicy>> Create(const PackingMockOptions& options);

  const PolicyInfo& info() const override { return info_; }
  Result<PreparedQuery> Prepare(const openpi::Value& observation, const EpisodeContext& context) override;

  // Parses the observation keys into the task's Observation (for tests and the bridge's
  // scene). INVALID_ARGUMENT naming a missing, malformed or non-finite key.
  static Result<mock::Observation> ParseObservation(const openpi::Value& observation);
  // The request map of `obs` (the inverse of ParseObservation).
  static openpi::Value ObservationToValue(const mock::Observation& obs);

 private:
  PackingMockPolicy(const PackingMockOptions& options, mock::VlmStateEncoder encoder, guidance::Normalizer normalizer);

  PackingMockOptions options_;
  mock::VlmStateEncoder encoder_;
  guidance::Normalizer normalizer_;
  PolicyInfo info_;
};

}  // namespace traceflow::serving
