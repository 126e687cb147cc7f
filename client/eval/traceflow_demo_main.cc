// traceflow-demo: the README's main job. The same evaluation as traceflow-eval with
// moderate sizes and the table on stdout. The mock (default): 400 paired episodes, 150
// demos, about 30 s on 2 cores. --task mujoco: a short MuJoCo run (DEV run seed 3001, 30
// episodes, 30 demos, Base / bounded / direct; about 2 minutes on 2 cores).
//   traceflow-demo [--task mujoco] [--out-dir demo-results/]
#include <CLI/CLI.hpp>
#include <iostream>

#include "client/eval/cli.h"

int main(int argc, char** argv) {
  traceflow::eval::EvalOptions options;
  traceflow::eval::CliExtras extras;
  options.episodes = 0;  // 0 = the task's demo default below
  options.demos = -1;
  CLI::App app{"TraceFlow demo: frozen policy vs retrieval-guided policy on the packing mock or the MuJoCo scene"};
  traceflow::eval::AddEvalFlags(app, &options, &extras);
  app.get_option("--episodes")->description("Paired episodes per arm (0 = the demo's: 400 mock, 30 mujoco)");
  app.get_option("--demos")->description("Demonstrations in round 0 (-1 = the demo's: 150 mock, 30 mujoco)");
  CLI11_PARSE(app, argc, argv);
  const bool mujoco = options.task == "mujoco";
  if (options.episodes == 0) options.episodes = mujoco ? 30 : 400;
  if (options.demos < 0) options.demos = mujoco ? 30 : 150;
  if (mujoco && extras.arms.empty()) extras.arms = "base,bounded,direct";
  if (const traceflow::Status s = traceflow::eval::ResolveCommandLine(extras, &options); !s.ok()) {
    std::cerr << "traceflow-demo: " << s.ToString() << "\n";
    return 1;
  }
  return traceflow::eval::RunFromCommandLine(options);
}
