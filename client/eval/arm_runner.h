// Running one arm of an evaluation (docs/evaluation.md): the paired episodes on worker
// threads (one Sidecar or Base sampler each) and the stacking arm's rounds. Internal to
// traceflow_eval; RunEvaluation (evaluation.h) is the entry point.
//
// Thread safety: RunEpisodes runs its own threads; the context is read-only meanwhile.
#pragma once

#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "client/eval/eval_task.h"
#include "client/eval/evaluation.h"
#include "client/trace_bank_client.h"

namespace traceflow::eval {

// A paired episode: (run seed, episode index).
using EpisodeKey = std::pair<std::uint64_t, std::uint64_t>;

// What every arm of one evaluation shares.
struct EvalContext {
  EvalOptions options;
  const EvalTask* task = nullptr;
  std::vector<EpisodeKey> episodes;  // the paired evaluation episodes, in table order
  std::string endpoint;
  std::string bank;
  std::string head_fingerprint;
};

// Collection rollouts of stacking round r use episode indices from r * kCollectOffset on,
// so they never share a layout or a noise with the paired evaluation episodes.
inline constexpr std::uint64_t kCollectOffset = 10'000'000;

// Runs the paired episodes of `spec` on options.threads workers; fills episodes, counters
// and timing. `collect_round` > 0: instead, the collection rollouts of that stacking round,
// recorded into the bank by the Sidecar and labeled by the task's success check. Episodes
// done are shown on stderr under options.progress, as `label` ("" = "arm <name>").
Status RunEpisodes(const EvalContext& ctx, const ArmSpec& spec, ArmResult* result, int collect_round = 0,
                   const std::string& label = "");

// The ProgressOptions of options.progress for counting `unit` ("episodes", "demos").
console::ProgressOptions EvalProgress(const EvalOptions& options, const std::string& unit = "episodes");

// Imports `traces` of the task into `bank` with ImportTraces (rollout flags the robot's
// own rollouts). INTERNAL if the server returns fewer ids than traces.
Status ImportTaskTraces(client::TraceBankClient& client, const std::string& bank, const EvalTask& task,
                        const std::vector<TaskDemo>& traces, bool rollout);

// Fills n, tsr, ws, stages, stages_total and complete from result->episodes.
void Summarize(int stages_per_episode, ArmResult* result);

// The stacking arm: forks the round-0 bank into a branch of its own, then for r =
// 1..spec.rounds collects the episodes' TraceFlow rollouts on collection indices (never the
// evaluation's), recorded by the Sidecar and labeled by the task's success check, stacks
// them into round r by spec.admission, and evaluates the paired episodes at round r,
// filling result->rounds, result->stacked and, after the last round, result->episodes.
// From an empty round 0 the same calls apply: the bank's first stack admits the rollouts on
// the round-0 rule (docs/stacking.md, "Empty banks").
Status RunStackingArm(const ArmSpec& spec, EvalContext& context, ArmResult* result);

}  // namespace traceflow::eval
