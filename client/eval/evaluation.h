// The TraceFlow evaluator (docs/evaluation.md): a benchmark task (client/eval/eval_task.h:
// the packing mock, or the MuJoCo packing scene) run under several arms with PAIRED seeds,
// through a real tracebank-server and the Sidecar, scored like the paper's Table III (TSR,
// WS, CSR) with Wilson intervals and exact paired tests against Base.
//
// One evaluation: start (or connect to) a server, write the task's retrieval head, create a
// bank (head, the task's action_dim, anchor stride 5), import the task's demonstrations as
// round 0, then run every arm on the same episodes: episode (s, e) of every arm has the
// same layout and, query by query, the same flow noise and observation noise, all derived
// from (run seed s, e, query). Results are deterministic given the options (the deadline is
// generous so that timing never turns a query unguided; misses are counted and reported).
//
// Nothing here reads the correct order or the bank's labels: the policy sees observations,
// the bank returns windows, and only the task's scoring judges the outcome.
//
// Thread safety: RunEvaluation is reentrant (each call owns its server, clients and
// threads); it runs `threads` worker threads itself, one Sidecar each.
#pragma once

#include <chrono>
#include <cstdint>
#include <iosfwd>
#include <memory>
#include <string>
#include <vector>

#include "client/eval/eval_task.h"
#include "client/eval/mock_task.h"
#include "client/eval/mujoco_options.h"
#include "common/console/progress_line.h"
#include "common/status.h"
#include "guidance/guidance_config.h"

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
  // Beyond the paper: the similarity-scaled caps (GuidanceConfig::trust_gain) with the
  // settings chosen on DEV (kSimilarityCapsGain / kSimilarityCapsThreshold), applied over
  // any preset (docs/evaluation.md, "Beyond the paper").
  bool similarity_caps = false;
  // kTraceFlow / kStacking: which query's head input each query retrieves with
  // (docs/evaluation.md, "Retrieval lag"). 0 = its own (today's evaluator, the in-loop
  // retrieval of TraceFlowPolicy(vlm_timing="first_step")); 1 = the previous query's of the
  // same episode, as TraceFlowPolicy(vlm_timing="lag") does with a real VLA's prefix pass:
  // an episode's first query has no previous state and uses its own. The sidecar records
  // what it retrieved with, as the Python runtime does.
  int retrieval_lag = 0;
};

// The similarity-scaled caps' settings, chosen on the DEV split (docs/evaluation.md): the
// caps may open up to 10x when the success windows' mean similarity approaches 1, from 0.9.
inline constexpr float kSimilarityCapsGain = 9.0f;
inline constexpr float kSimilarityCapsThreshold = 0.9f;

// `arm` retrieving with the head input of `lag` queries earlier; a lag > 0 is named in the
// arm's name ("TraceFlow (bounded, lag 1)") so that lagged arms sit beside their lag-0 twins.
ArmSpec WithRetrievalLag(ArmSpec arm, int lag);

// A bounded TraceFlow arm with the similarity-scaled caps ("TraceFlow (bounded, sim. caps)").
ArmSpec SimilarityCapsArm();

// The paper's arms: Base, TraceFlow (bounded), TraceFlow (direct), and TraceFlow after
// stacking: one joint round (rounds = 1), or `rounds` rounds of each admission rule.
// With `admission` set, the stacking arm is that one rule only (R rounds).
std::vector<ArmSpec> DefaultArms(int rounds = 1, const std::string& admission = "");

struct EvalOptions {
  std::string task = "mock";  // "mock" or "mujoco" (MakeTask)
  std::uint64_t seed = 1;     // mock: the run seed and the demos' seed
  // Run seeds of the paired episodes: episode (s, e) for every s here and e < episodes.
  // Empty = {seed}. The MuJoCo CLI fills them from --split / --seeds.
  std::vector<std::uint64_t> run_seeds;
  std::string split;          // "dev", "test" or "" (a label for the report; --split checks the range)
  int episodes = 200;         // paired episodes per arm and run seed
  int demos = 150;            // demonstrations imported as round 0 (0 = an empty bank)
  int threads = 2;            // worker threads (one Sidecar each); results do not depend on it
  int rounds = 1;             // stacking rounds of the stacking arm(s) (DefaultArms)
  std::string admission;      // "" = DefaultArms' rules; else the one rule of the stacking arm
  std::string workdir;        // the server's database, the head file, logs; "" = a temp dir, removed after
  std::string server_binary;  // "" = FindServerBinary()
  std::string connect;        // an endpoint to use instead of starting a server; the server
                              // must be able to read the head file under `workdir`
  std::string out_dir;        // CSV, JSON and PNG go here; "" = no files
  std::chrono::milliseconds deadline{200};           // the Sidecar's per-query retrieval budget
  std::chrono::milliseconds session_deadline{2000};  // Open/CloseSession
  // Guidance diagnostics of the TraceFlow arms (ArmResult::diagnostics): per active step the
  // effective windows (one more pass over the windows), and per guided query the unguided
  // chunk of the same noise sampled beside it. Results do not depend on it.
  bool diagnostics = true;
  int server_threads = 2;                            // --threads of a started server
  // Progress of each arm (episodes done, rate, ETA) and of the round-0 demonstrations on
  // stderr (common/console/progress_line.h); the table and `log` are not affected. Off in
  // the library; the command line's --progress defaults to auto.
  console::ProgressMode progress = console::ProgressMode::kOff;
  std::chrono::milliseconds progress_interval{10000};  // kPlain: at most one line per interval
  MockTaskConfig mock;                               // task = "mock" (demo_seed is set from `seed`)
  MujocoTaskOptions mujoco;                          // task = "mujoco"
  std::vector<ArmSpec> arms;                         // empty = DefaultArms(rounds)

  // The run seeds in effect (run_seeds, or {seed}).
  std::vector<std::uint64_t> EffectiveRunSeeds() const;
  // OK when the sizes are positive and the task/arms are valid.
  Status Validate() const;
};

// Builds options.task (INVALID_ARGUMENT for an unknown name; FAILED_PRECONDITION for "mujoco"
// in a build without MuJoCo).
Result<std::unique_ptr<EvalTask>> MakeTask(const EvalOptions& options);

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
  std::string not_run_reason;         // when !ran
  std::vector<TaskOutcome> episodes;  // by paired episode index: paired across arms
  int n = 0;
  int tsr = 0;           // episodes with every stage in order
  int ws = 0;            // wrong-sequence episodes
  int stages = 0;        // stages done, summed (CSR numerator)
  int stages_total = 0;  // CSR denominator: the task's stages() * n
  int complete = 0;      // episodes with every stage done, any order
  // Exact paired tests vs Base (p = 1 for Base itself and arms not run); b: the arm only,
  // c: Base only. TSR, WS and "complete" by McNemar; the per-episode stage count by the
  // sign test (b: episodes where the arm placed more, c: fewer; ties dropped).
  std::int64_t tsr_b = 0, tsr_c = 0;
  std::int64_t ws_b = 0, ws_c = 0;
  std::int64_t complete_b = 0, complete_c = 0;
  std::int64_t csr_b = 0, csr_c = 0;
  double p_tsr = 1.0;
  double p_ws = 1.0;
  double p_complete = 1.0;
  double p_csr = 1.0;
  // Time spent producing chunks (Base: the network's Euler loop; TraceFlow: retrieval +
  // guided Euler loop), over chunk_queries queries.
  double query_seconds = 0.0;
  std::uint64_t chunk_queries = 0;
  // Sidecar counters over the arm (0 for Base).
  std::uint64_t queries = 0;
  std::uint64_t guided = 0;
  std::uint64_t misses = 0;
  std::uint64_t session_errors = 0;  // BeginEpisode/EndEpisode that failed
  std::chrono::microseconds max_retrieval_latency{0};
  // Guidance diagnostics over the arm's guided queries (docs/evaluation.md, "Diagnostics"):
  // sums, so that workers add up; the means divide by the counts.
  struct Diagnostics {
    std::uint64_t active_steps = 0;   // Euler steps with lambda > 0 of guided queries
    std::uint64_t capped_steps = 0;   // of them: a cap shortened g+, g- or g
    double g_over_v = 0.0;            // sum of |g| / |v| over active steps
    double eff_pos = 0.0;             // sum of the success kernel's effective windows over active steps
    double similarity = 0.0;          // sum of the success prior's mean similarity over active steps
    double cap_scale = 0.0;           // sum of the caps' similarity factor over active steps
    std::uint64_t progress_queries = 0;  // guided queries with a progress estimate
    double progress_spread = 0.0;     // sum of mean |p_i - p_session| over the success windows
    std::uint64_t compared = 0;       // guided queries with the unguided chunk of the same noise beside
    double chunk_shift = 0.0;         // sum of |A_guided - A_unguided| / |A_unguided| (flow coordinates)
    std::uint64_t targets = 0;        // compared queries where the task names both chunks' targets
    std::uint64_t target_changed = 0; // of them: the guided chunk heads for another target
    // Consecutive guided queries of one episode (the retrieval-lag diagnosis): pairs, pairs
    // whose success windows differ (compared by their stored start progress, in order), and
    // the sum of the two query tokens' cosine.
    std::uint64_t consecutive = 0;
    std::uint64_t windows_changed = 0;
    double token_cosine = 0.0;
    // Adds another worker's sums.
    void Add(const Diagnostics& o);
  } diagnostics;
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
  std::string task;         // options.task
  std::string title;        // EvalTask::title()
  std::string description;  // EvalTask::Describe()
  std::string setup_label;  // EvalTask::SetupLabel() (plot titles)
  std::string bank_task;    // the bank's task id
  int stages = 0;           // stages per episode
  std::string split;
  std::vector<std::uint64_t> run_seeds;
  std::uint64_t seed = 0;
  int episodes = 0;  // paired episodes per arm (all run seeds)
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
// The same with a task built by the caller (options.task is then only a label).
Result<EvalReport> RunEvaluation(const EvalOptions& options, const EvalTask& task, std::ostream* log);

// The Table III-style text table (one row per arm; "not run" rows say why), with 95 %
// Wilson intervals. Defined in report.cc.
std::string FormatTable(const EvalReport& report);

// One line of an arm's guidance diagnostics (ArmResult::diagnostics' means), "" for Base or
// an arm without guided steps. Defined in report.cc.
std::string DiagnosticsLine(const ArmResult& arm);

// Writes results.csv, results.json, rounds.csv and (if gnuplot is on PATH) tsr_rounds.png and
// arms.png (TSR / WS / CSR per arm with intervals)
// into `out_dir` (created if missing). A missing gnuplot is reported on `log` and skipped;
// UNAVAILABLE on I/O errors. Defined in report.cc.
Status WriteReportFiles(const EvalReport& report, const std::string& out_dir, std::ostream* log);

}  // namespace traceflow::eval
