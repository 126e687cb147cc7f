// traceflow-demo: the README's main job. The same evaluation as traceflow-eval with
// moderate sizes (400 paired episodes, 150 demos: about 20 s on 2 cores, always under 3 minutes) and the
// table on stdout.
//   traceflow-demo [--out-dir demo-results/]
#include <CLI/CLI.hpp>

#include "client/eval/cli.h"

int main(int argc, char** argv) {
  traceflow::eval::EvalOptions options;
  options.episodes = 400;
  options.demos = 150;
  CLI::App app{"TraceFlow demo: frozen policy vs retrieval-guided policy on the ordered-packing mock task"};
  traceflow::eval::AddEvalFlags(app, &options);
  CLI11_PARSE(app, argc, argv);
  return traceflow::eval::RunFromCommandLine(options);
}
