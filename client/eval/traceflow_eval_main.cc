// traceflow-eval: the TraceFlow evaluation on the simulated ordered-packing task
// (docs/evaluation.md): Base, TraceFlow bounded, TraceFlow direct and the stacking arm on
// paired episodes through a real tracebank-server; prints a Table III-style table.
//   traceflow-eval --seed 7 --episodes 500 --out-dir results/
#include <CLI/CLI.hpp>

#include "client/eval/cli.h"

int main(int argc, char** argv) {
  traceflow::eval::EvalOptions options;
  CLI::App app{"TraceFlow evaluator: the ordered-packing mock task, paired arms, exact McNemar tests"};
  traceflow::eval::AddEvalFlags(app, &options);
  CLI11_PARSE(app, argc, argv);
  return traceflow::eval::RunFromCommandLine(options);
}
