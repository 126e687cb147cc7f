// Running one arm of an evaluation (docs/evaluation.md): the paired episodes on worker
// threads (one Sidecar or Base sampler each) and the stacking arm's rounds. Internal to
// traceflow_eval; RunEvaluation (evaluation.h) is the entry point.
//
// Thread safety: RunEpisodes runs its own threads; the context is read-only meanwhile.
#pragma once

#include <cstddef>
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

// The head input each query of one episode retrieves with, under ArmSpec::retrieval_lag.
// Lag 0: the query's own. Lag 1: the previous query's of the same episode (a copy); the
// first query after BeginEpisode has none and gets its own, as
// TraceFlowPolicy(vlm_timing="lag") retrieves an episode's first query in the loop.
// One per worker thread.
class RetrievalLag {
 public:
  explicit RetrievalLag(int lag) : lag_(lag) {}
  // Forgets the previous query: states never cross episodes.
  void BeginEpisode() { previous_.clear(); }
  // The `size` floats this query retrieves with, given its own `current`; valid until the
  // next call. Remembers `current` for the next query.
  const float* Key(const float* current, std::size_t size);
  // Queries since construction that retrieved with an earlier query's head input.
  std::uint64_t lagged() const { return lagged_; }

 private:
  int lag_ = 0;
  std::vector<float> previous_;
  std::vector<float> sent_;
  std::uint64_t lagged_ = 0;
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
