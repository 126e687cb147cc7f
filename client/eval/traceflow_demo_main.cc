// traceflow-demo: the README's main job. The same evaluation as traceflow-eval with
// moderate sizes and the table on stdout. The MuJoCo packing benchmark (default): DEV run
// seeds 3001..3005, 20 episodes each, 50 demos, Base / bounded / direct / one joint
// stacking round, the shipped frozen policy and head; about 2 minutes on 2 cores.
// --task mock: the fast packing mock (400 paired episodes, 150 demos, about 30 s).
//   traceflow-demo [--task mock] [--out-dir demo-results/]
#include <iostream>

#include <CLI/CLI.hpp>

#include "client/eval/cli.h"

int main(int argc, char** argv) {
  traceflow::eval::EvalOptions options;
  traceflow::eval::CliExtras extras;
  options.task = "mujoco";
  options.episodes = 0;  // 0 = the task's demo default below
  options.demos = -1;
  CLI::App app{
      "TraceFlow demo: frozen policy vs retrieval-guided policy on the packing mock or the MuJoCo scene"};
  traceflow::eval::AddEvalFlags(app, &options, &extras);
  app.get_option("--episodes")
      ->description("Paired episodes per arm and run seed (0 = the demo's: 20 mujoco, 400 mock)");
  app.get_option("--demos")->description("Demonstrations in round 0 (-1 = the demo's: 50 mujoco, 150 mock)");
  app.get_option("--task")->default_str("mujoco");
  CLI11_PARSE(app, argc, argv);
  const bool mujoco = options.task == "mujoco";
  if (options.episodes == 0) options.episodes = mujoco ? 20 : 400;
  if (options.demos < 0) options.demos = mujoco ? 50 : 150;
  if (mujoco && extras.seeds.empty()) extras.seeds = "3001-3005";
  if (const traceflow::Status s = traceflow::eval::ResolveCommandLine(extras, &options); !s.ok()) {
    std::cerr << "traceflow-demo: " << s.ToString() << "\n";
    return 1;
  }
  return traceflow::eval::RunFromCommandLine(options);
}
