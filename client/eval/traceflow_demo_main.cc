// traceflow-demo: the README's main job. The same evaluation as traceflow-eval with
// moderate sizes and the tables on stdout. The MuJoCo packing benchmark (default) runs two
// regimes side by side on DEV run seeds 3001..3005, 20 episodes each, 50 demos in round 0
// (docs/evaluation.md, "Where TraceFlow helps"):
//   paper       the regime of the paper's gains: scenes that repeat (regions, J = 3 cm) and a
//               base that errs on order (the mostly-ordered base), the paper's real-world
//               settings (realworld preset, T-Dense5 head); Base / bounded / direct / one
//               joint stacking round, and bounded with the similarity-scaled caps (beyond the
//               paper, settings chosen on DEV);
//   continuous  today's benchmark: a fresh layout per episode, the order-indifferent base,
//               the reference settings; Base / bounded.
// Then two sentences computed from the two tables: where TraceFlow helped and where not.
// --regime paper|continuous runs one of them; flags given on the command line (--layout,
// --base, --head, --preset, ...) override the regime's own. --task mock: the fast packing
// mock (400 paired episodes, 150 demos, about 30 s).
//   traceflow-demo [--task mock] [--regime both|paper|continuous] [--out-dir demo-results/]
#include <cstdio>
#include <iostream>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "client/eval/cli.h"

namespace {

using traceflow::eval::ArmKind;
using traceflow::eval::ArmResult;
using traceflow::eval::CliExtras;
using traceflow::eval::EvalOptions;
using traceflow::eval::EvalReport;

// One regime's options: the command line's, with the regime's own values where the user
// gave none.
struct Regime {
  std::string name;
  std::string label;  // for the summary sentence
  EvalOptions options;
  CliExtras extras;
};

const ArmResult* FindArm(const EvalReport& r, ArmKind kind, bool direct = false, bool similarity_caps = false) {
  for (const ArmResult& a : r.arms) {
    if (!a.ran || a.spec.kind != kind || a.spec.similarity_caps != similarity_caps) continue;
    if (kind == ArmKind::kTraceFlow &&
        (a.spec.guidance.mode == traceflow::guidance::GuidanceMode::kDirect) != direct) {
      continue;
    }
    return &a;
  }
  return nullptr;
}

// "raised TSR from 21/100 to 39/100 (p = 0.003)" or "did not change TSR significantly (...)".
std::string Change(const char* metric, int from, int to, int n, double p) {
  char text[200];
  const char* verb = p < 0.05 ? (to > from ? "raised" : "lowered") : "did not change significantly";
  std::snprintf(text, sizeof text, "%s %s (%d/%d -> %d/%d, p = %.2g)", verb, metric, from, n, to, n, p);
  return text;
}

// One sentence on the bounded arm (and the stacking arm when it ran) against Base.
std::string Sentence(const Regime& regime, const EvalReport& report) {
  const ArmResult* base = FindArm(report, ArmKind::kBase);
  const ArmResult* bounded = FindArm(report, ArmKind::kTraceFlow);
  if (base == nullptr || bounded == nullptr) return "";
  std::string s = "In " + regime.label + ", bounded TraceFlow " +
                  Change("TSR", base->tsr, bounded->tsr, bounded->n, bounded->p_tsr) + " and " +
                  Change("WS", base->ws, bounded->ws, bounded->n, bounded->p_ws);
  if (const ArmResult* stacked = FindArm(report, ArmKind::kStacking); stacked != nullptr) {
    s += "; after one joint stacking round it " + Change("TSR", base->tsr, stacked->tsr, stacked->n, stacked->p_tsr);
  }
  if (const ArmResult* caps = FindArm(report, ArmKind::kTraceFlow, false, true); caps != nullptr) {
    s += "; with the similarity-scaled caps (beyond the paper) it " +
         Change("TSR", base->tsr, caps->tsr, caps->n, caps->p_tsr) + " and " +
         Change("WS", base->ws, caps->ws, caps->n, caps->p_ws);
  }
  return s + ".";
}

}  // namespace

int main(int argc, char** argv) {
  EvalOptions options;
  CliExtras extras;
  options.task = "mujoco";
  options.episodes = 0;  // 0 = the task's demo default below
  options.demos = -1;
  std::string regime_flag = "both";
  CLI::App app{
      "TraceFlow demo: frozen policy vs retrieval-guided policy on the packing mock or the MuJoCo scene, in the "
      "paper's regime and in continuous layouts"};
  traceflow::eval::AddEvalFlags(app, &options, &extras);
  app.get_option("--episodes")
      ->description("Paired episodes per arm and run seed (0 = the demo's: 20 mujoco, 400 mock)");
  app.get_option("--demos")->description("Demonstrations in round 0 (-1 = the demo's: 50 mujoco, 150 mock)");
  app.get_option("--task")->default_str("mujoco");
  app.add_option("--regime", regime_flag,
                 "MuJoCo: paper (regions J = 3 cm, the mostly-ordered base, realworld preset, T-Dense5 head), "
                 "continuous (a fresh layout each, the order-indifferent base, reference settings) or both")
      ->check(CLI::IsMember({"both", "paper", "continuous"}))
      ->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  const bool mujoco = options.task == "mujoco";
  if (options.episodes == 0) options.episodes = mujoco ? 20 : 400;
  if (options.demos < 0) options.demos = mujoco ? 50 : 150;
  if (mujoco && extras.seeds.empty()) extras.seeds = "3001-3005";

  std::vector<Regime> regimes;
  const auto given = [&app](const char* flag) { return app.count(flag) > 0; };
  if (!mujoco) {
    regimes.push_back({"mock", "the mock", options, extras});
  } else {
    if (regime_flag != "continuous") {
      Regime r{"paper", "the paper's regime (scenes that repeat, a base that errs on order)", options, extras};
      if (!given("--layout")) r.options.mujoco.layout = "regions";
      if (!given("--base")) r.options.mujoco.base = "ordered";
      if (!given("--head")) r.options.mujoco.head = "t-dense5";
      if (!given("--preset")) r.extras.preset = "realworld";
      if (!given("--arms")) r.extras.arms = "base,bounded,direct,stacking,simcaps";
      regimes.push_back(std::move(r));
    }
    if (regime_flag != "paper") {
      Regime r{"continuous", "continuous layouts with the order-indifferent base", options, extras};
      if (!given("--arms")) r.extras.arms = "base,bounded";
      regimes.push_back(std::move(r));
    }
  }
  std::vector<std::string> sentences;
  for (Regime& r : regimes) {
    if (const traceflow::Status s = traceflow::eval::ResolveCommandLine(r.extras, &r.options); !s.ok()) {
      std::cerr << "traceflow-demo: " << s.ToString() << "\n";
      return 1;
    }
    if (regimes.size() > 1) {
      std::cout << "== " << r.name << " regime ==\n" << std::flush;
      if (!r.options.out_dir.empty()) r.options.out_dir += "/" + r.name;
    }
    traceflow::Result<EvalReport> report = traceflow::eval::RunAndPrint(r.options);
    if (!report.ok()) return 1;
    if (mujoco) sentences.push_back(Sentence(r, *report));
  }
  if (!sentences.empty()) {
    std::cout << "\nWhere TraceFlow helped on these DEV episodes (from the tables above):\n";
    for (const std::string& s : sentences) std::cout << "  " << s << "\n";
  }
  return 0;
}
