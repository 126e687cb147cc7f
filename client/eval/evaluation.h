// The TraceFlow evaluator (docs/evaluation.md): the simulated ordered-packing task
// (tests/support/mock/) run under several arms with PAIRED seeds, through a real
// tracebank-server and the Sidecar, scored like the paper's Table III (TSR, WS, CSR) with
// exact McNemar tests against Base.
//
// One evaluation: start (or connect to) a server, write the random retrieval head, create a
// bank (head, action_dim 3, anchor stride 5), import the scripted expert's demonstrations as
// round 0, then run every arm on the same episodes: episode e of every arm has the same
// layout and, query by query, the same flow noise and observation noise, all derived from
// (seed, e, query). Results are deterministic given the options (the deadline is generous
// so that timing never turns a query unguided; misses are counted and reported).
//
// Nothing here reads the correct order or the bank's labels: the policy sees observations,
// the bank returns windows, and only the task's ScoreEpisode judges the outcome.
//
// Thread safety: RunEvaluation is reentrant (each call owns its server, clients and
// threads); it runs `threads` worker threads itself, one Sidecar each.
#pragma once

#include <chrono>
#include <cstdint>
#include <iosfwd>
#include <string>
#include <vector>

#include "common/status.h"
#include "guidance/guidance_config.h"
#include "tests/support/mock/packing_policy.h"
#include "tests/support/mock/packing_task.h"
#include "tests/support/mock/vlm_features.h"

namespace traceflow::eval {

// How an arm produces its chunks.
enum class ArmKind {
  kBase,       // the frozen policy alone (the EulerSampler without a field; no retrieval)
  kTraceFlow,  // the Sidecar: retrieve once per query, guide the Euler loop (spec.guidance)
  kStacking,   // TraceFlow after `rounds` rounds of trace stacking (RunStackingArm)
};

// One arm of the table. Arms are data: add one to EvalOptions::arms to run it.
struct ArmSpec {
  std::string name;  // label in the table and the files
  ArmKind kind = ArmKind::kBase;
  guidance::GuidanceConfig guidance;  // kTraceFlow / kStacking: paper defaults unless changed
  std::string admission = "joint";    // kStacking: the admission rule (success, failure, joint)
  int rounds = 1;                     // kStacking: rounds of stacking before the evaluation
};

// The paper's arms: Base, TraceFlow (bounded), TraceFlow (direct), and TraceFlow after
// stacking: one joint round (rounds = 1), or `rounds` rounds of each admission rule.
std::vector<ArmSpec> DefaultArms(int rounds = 1);

struct EvalOptions {
  std::uint64_t seed = 1;     // every layout and noise derives from it
  int episodes = 200;         // paired episodes per arm
  int demos = 150;            // scripted expert demonstrations imported as round 0
  int threads = 2;            // worker threads (one Sidecar each); results do not depend on it
  int rounds = 1;             // stacking rounds of the stacking arm(s) (DefaultArms)
  std::string workdir;        // the server's database, the head file, logs; "" = a temp dir, removed after
  std::string server_binary;  // "" = FindServerBinary()
  std::string connect;        // an endpoint to use instead of starting a server; the server
                              // must be able to read the head file under `workdir`
  std::string out_dir;        // CSV, JSON and PNG go here; "" = no files
  std::string task_name = "pack_fruits";             // the bank's task id
  std::chrono::milliseconds deadline{200};           // the Sidecar's per-query retrieval budget
  std::chrono::milliseconds session_deadline{2000};  // Open/CloseSession
  int server_threads = 2;                            // --threads of a started server
  mock::PackingTaskConfig task;
  mock::BasePolicyConfig policy;
  mock::ExpertConfig expert;
  mock::VlmFeatureConfig features;
  mock::RandomHeadConfig head;
  std::vector<ArmSpec> arms;  // empty = DefaultArms(rounds)

  // OK when the sizes are positive and the task/arms are valid.
  Status Validate() const;
};

// A point of the TSR-per-round plot.
struct RoundPoint {
  int round = 0;
  int success = 0;
  int episodes = 0;
};

// The measured outcome of one arm.
struct ArmResult {
  ArmSpec spec;
  bool ran = false;
  std::string not_run_reason;                  // when !ran
  std::vector<mock::EpisodeOutcome> episodes;  // by episode index: episode e is paired across arms
  int n = 0;
  int tsr = 0;     // episodes with every stage in order
  int ws = 0;      // wrong-sequence episodes
  int stages = 0;  // stages done, summed (CSR numerator; denominator 3n)
  // Exact McNemar vs Base over the paired episodes (1 for Base itself and arms not run).
  std::int64_t tsr_b = 0, tsr_c = 0;  // discordant: arm only / Base only
  std::int64_t ws_b = 0, ws_c = 0;
  double p_tsr = 1.0;
  double p_ws = 1.0;
  // Sidecar counters over the arm (0 for Base).
  std::uint64_t queries = 0;
  std::uint64_t guided = 0;
  std::uint64_t misses = 0;
  std::uint64_t session_errors = 0;  // BeginEpisode/EndEpisode that failed
  std::chrono::microseconds max_retrieval_latency{0};
  std::vector<RoundPoint> rounds;  // TSR per round (round 0 for arms without stacking)
  struct StackedRound {
    int round = 0;
    int collected = 0;  // rollouts recorded for it
    int labeled = 0;    // labeled episodes the stack considered
    int admitted = 0;   // admitted by the arm's rule
  };
  std::vector<StackedRound> stacked;  // stacking arms: what each round's stack did
  double seconds = 0.0;
};

struct EvalReport {
  std::uint64_t seed = 0;
  int episodes = 0;
  int demos = 0;
  int demo_successes = 0;  // expert demonstrations that packed in order (all of them, normally)
  int demo_steps = 0;      // steps over all demonstrations
  std::string endpoint;
  std::string head_fingerprint;
  std::string bank;
  std::vector<ArmResult> arms;
  double seconds = 0.0;
};

// Runs the whole evaluation. Progress lines go to `log` (may be null). Errors: the
// server's or the bank's (UNAVAILABLE, ...), INVALID_ARGUMENT for bad options. An arm
// that cannot run (the stacking arm, for now) is reported as not run, not as an error.
// The server it started is stopped on every path.
Result<EvalReport> RunEvaluation(const EvalOptions& options, std::ostream* log);

// The stacking arm: forks the round-0 bank into a branch of its own, then for r =
// 1..spec.rounds collects `episodes` TraceFlow rollouts on collection seeds (never the
// evaluation's), recorded by the Sidecar and labeled by the task's success check, stacks
// them into round r by spec.admission, and evaluates the paired episodes at round r,
// filling result->rounds, result->stacked and, after the last round, result->episodes.
struct EvalContext;
Status RunStackingArm(const ArmSpec& spec, EvalContext& context, ArmResult* result);

// The Table III-style text table (one row per arm; "not run" rows say why).
std::string FormatTable(const EvalReport& report);

// Writes results.csv, results.json, rounds.csv and (if gnuplot is on PATH) tsr_rounds.png
// into `out_dir` (created if missing). A missing gnuplot is reported on `log` and skipped;
// UNAVAILABLE on I/O errors.
Status WriteReportFiles(const EvalReport& report, const std::string& out_dir, std::ostream* log);

}  // namespace traceflow::eval
