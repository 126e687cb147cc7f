#include "client/eval/cli.h"

#include <iostream>

namespace traceflow::eval {

void AddEvalFlags(CLI::App& app, EvalOptions* o) {
  app.add_option("--seed", o->seed, "Seed of every layout and noise (paired across arms)")
      ->capture_default_str();
  app.add_option("--episodes", o->episodes, "Paired episodes per arm")->capture_default_str();
  app.add_option("--demos", o->demos, "Scripted expert demonstrations imported as round 0")
      ->capture_default_str();
  app.add_option(
      "--workdir", o->workdir,
      "Directory for the server's database, the head file and logs (default: a temporary one, removed)");
  app.add_option("--server-binary", o->server_binary,
                 "tracebank-server to start (default: next to this program, then ../server/, ../../server/)");
  app.add_option("--connect", o->connect,
                 "Use the server at this endpoint instead of starting one (it must read --workdir)");
  app.add_option("--out-dir", o->out_dir,
                 "Write results.csv, results.json, rounds.csv and tsr_rounds.png here");
  app.add_option("--rounds", o->rounds, "Stacking rounds: 1 = one joint round; R > 1 = R rounds of each admission rule")
      ->capture_default_str();
  app.add_option("--threads", o->threads, "Worker threads, one Sidecar each (results do not depend on it)")
      ->capture_default_str();
  app.add_option_function<int>(
         "--deadline-ms", [o](int ms) { o->deadline = std::chrono::milliseconds(ms); },
         "Per-query retrieval budget of the Sidecar (generous, so timing never changes results)")
      ->default_val(o->deadline.count());
}

int RunFromCommandLine(const EvalOptions& options) {
  Result<EvalReport> report = RunEvaluation(options, &std::cerr);
  if (!report.ok()) {
    std::cerr << "evaluation failed: " << report.status().ToString() << "\n";
    return 1;
  }
  std::cout << FormatTable(*report);
  std::cout << "total " << report->seconds << " s\n";
  if (!options.out_dir.empty()) {
    const Status s = WriteReportFiles(*report, options.out_dir, &std::cerr);
    if (!s.ok()) {
      std::cerr << "writing results failed: " << s.ToString() << "\n";
      return 1;
    }
    std::cerr << "results in " << options.out_dir << "\n";
  }
  return 0;
}

}  // namespace traceflow::eval
