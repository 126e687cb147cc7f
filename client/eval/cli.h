// The command line shared by traceflow-eval and traceflow-demo: CLI11 flags onto
// EvalOptions, the seed splits, and the run itself (table on stdout, files under --out-dir).
//
// Thread safety: call from the main thread.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "client/eval/evaluation.h"

namespace traceflow::eval {

// The seed plan of the MuJoCo benchmark (docs/evaluation.md): settings are chosen on DEV run
// seeds, every reported figure comes from TEST run seeds.
inline constexpr std::uint64_t kDevSeedFirst = 3001, kDevSeedLast = 3099;
inline constexpr std::uint64_t kTestSeedFirst = 4001, kTestSeedLast = 4099;

// What the flags fill besides EvalOptions' own fields.
struct CliExtras {
  std::string seeds;  // "3001", "3001-3005" or "3001,3004"; "" = the split's first seed
  std::string arms;   // comma-separated subset of base,bounded,direct,stacking; "" = all
  // Guidance overrides for every TraceFlow arm (bounded, direct, stacking); -1 = the paper's
  // default (SPEC §2). For exploring settings on the DEV split; reported runs keep defaults.
  int k_pos = -1;
  int k_neg = -1;
  // A named guidance preset for every TraceFlow arm (guidance::GuidancePreset: reference,
  // realworld; each arm keeps its mode), then `guidance` key=value settings over it
  // (guidance::ApplyGuidanceSetting), then k_pos / k_neg. "" / empty = the paper's defaults.
  std::string preset{};
  std::vector<std::string> guidance{};
  // --retrieval-lag for every TraceFlow arm without a -lag0 / -lag1 suffix in --arms; -1 = 0.
  int retrieval_lag = -1;
  // --progress: auto, tty, plain or off (console::ParseProgressMode; auto looks at stderr).
  std::string progress = "auto";
};

// Adds the evaluator's flags bound to `options` and `extras`; the current values are the
// defaults shown by --help.
void AddEvalFlags(CLI::App& app, EvalOptions* options, CliExtras* extras);

// Parses a seed list ("3001", "3001-3005", "3001,3004-3006"); INVALID_ARGUMENT if malformed.
Result<std::vector<std::uint64_t>> ParseSeedList(const std::string& text);

// Fills options->run_seeds from `extras` and checks them against options->split ("dev" ->
// 3001..3099, "test" -> 4001..4099; "" = any seeds, and for the MuJoCo task "dev"); selects
// the arms; sets options->progress from extras.progress. INVALID_ARGUMENT on a seed outside
// its split or an unknown arm name.
Status ResolveCommandLine(const CliExtras& extras, EvalOptions* options);

// Runs the evaluation, prints progress to stderr and the table to stdout, writes the files
// when out_dir is set. Returns the process exit code: 0, or 1 on an error (printed).
int RunFromCommandLine(const EvalOptions& options);
// The same, returning the report (the error, already printed, when it failed).
Result<EvalReport> RunAndPrint(const EvalOptions& options);

}  // namespace traceflow::eval
