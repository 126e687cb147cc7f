// The command line shared by traceflow-eval and traceflow-demo: CLI11 flags onto
// EvalOptions, and the run itself (table on stdout, files under --out-dir).
//
// Thread safety: call from the main thread.
#pragma once

#include <CLI/CLI.hpp>

#include "client/eval/evaluation.h"

namespace traceflow::eval {

// Adds the evaluator's flags (--seed, --episodes, --demos, --workdir, --server-binary,
// --connect, --out-dir, --rounds, --threads, --deadline-ms) bound to `options`, whose
// current values are the defaults shown by --help.
void AddEvalFlags(CLI::App& app, EvalOptions* options);

// Runs the evaluation, prints progress to stderr and the table to stdout, writes the files
// when out_dir is set. Returns the process exit code: 0, or 1 on an error (printed).
int RunFromCommandLine(const EvalOptions& options);

}  // namespace traceflow::eval
