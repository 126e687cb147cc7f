// traceflow-eval: the TraceFlow evaluation (docs/evaluation.md): Base, TraceFlow bounded,
// TraceFlow direct and the stacking arm on paired episodes through a real tracebank-server,
// on the packing mock or the MuJoCo packing scene; prints a Table III-style table.
//   traceflow-eval --seed 7 --episodes 500 --out-dir results/
//   traceflow-eval --task mujoco --split test --seeds 4001-4010 --episodes 20 --out-dir results/
#include <CLI/CLI.hpp>
#include <iostream>

#include "client/eval/cli.h"

int main(int argc, char** argv) {
  traceflow::eval::EvalOptions options;
  traceflow::eval::CliExtras extras;
  CLI::App app{"TraceFlow evaluator: paired arms on the packing mock or the MuJoCo packing scene, exact paired tests"};
  traceflow::eval::AddEvalFlags(app, &options, &extras);
  CLI11_PARSE(app, argc, argv);
  if (const traceflow::Status s = traceflow::eval::ResolveCommandLine(extras, &options); !s.ok()) {
    std::cerr << "traceflow-eval: " << s.ToString() << "\n";
    return 1;
  }
  return traceflow::eval::RunFromCommandLine(options);
}
