#include "client/eval/cli.h"

#include <cmath>
#include <iostream>
#include <sstream>

namespace traceflow::eval {

void AddEvalFlags(CLI::App& app, EvalOptions* o, CliExtras* x) {
  app.add_option("--task", o->task,
                 "Benchmark task: mock (the fast packing mock) or mujoco (the MuJoCo packing scene)")
      ->check(CLI::IsMember({"mock", "mujoco"}))
      ->capture_default_str();
  app.add_option("--seed", o->seed,
                 "Mock task: seed of every layout and noise (paired across arms) and of the demos")
      ->capture_default_str();
  app.add_option(
         "--split", o->split,
         "Seed split: dev (run seeds 3001..3099, for choosing settings) or test (4001..4099, for reported "
         "figures); the MuJoCo task defaults to dev")
      ->check(CLI::IsMember({"", "dev", "test"}));
  app.add_option(
      "--seeds", x->seeds,
      "Run seeds of the paired episodes, e.g. 3001, 3001-3005 or 3001,3004 (default: the split's first)");
  app.add_option("--episodes", o->episodes, "Paired episodes per arm and run seed")->capture_default_str();
  app.add_option("--demos", o->demos, "Demonstrations imported as round 0 (0 = stack from an empty bank)")
      ->capture_default_str();
  app.add_option("--arms", x->arms,
                 "Arms to run, a subset of base,bounded,direct,stacking,simcaps (default: the paper's four; simcaps: "
                 "bounded with the similarity-scaled caps, beyond the paper)");
  app.add_option("--retrieval-lag", x->retrieval_lag,
                 "Which query's head input every TraceFlow arm retrieves with: 0 = its own (the default), 1 = the "
                 "previous query's of the same episode, as TraceFlowPolicy(vlm_timing=\"lag\") with a real VLA (an "
                 "episode's first query uses its own). One arm alone: an --arms name with -lag0 or -lag1, e.g. "
                 "--arms base,bounded,bounded-lag1 (docs/evaluation.md, \"Retrieval lag\")")
      ->check(CLI::Range(0, 1));
  app.add_option("--rounds", o->rounds,
                 "Stacking rounds: 1 = one joint round; R > 1 = R rounds of each admission rule")
      ->capture_default_str();
  app.add_option("--admission", o->admission,
                 "Only this admission rule for the stacking arm (success, failure, joint)")
      ->check(CLI::IsMember({"", "success", "failure", "joint"}));
  app.add_option(
      "--workdir", o->workdir,
      "Directory for the server's database, the head file and logs (default: a temporary one, removed)");
  app.add_option("--server-binary", o->server_binary,
                 "tracebank-server to start (default: next to this program, then ../server/, ../../server/)");
  app.add_option("--connect", o->connect,
                 "Use the server at this endpoint instead of starting one (it must read --workdir)");
  app.add_option("--out-dir", o->out_dir,
                 "Write results.csv, results.json, rounds.csv and tsr_rounds.png here");
  app.add_option("--threads", o->threads, "Worker threads, one Sidecar each (results do not depend on it)")
      ->capture_default_str();
  app.add_option_function<int>(
         "--deadline-ms", [o](int ms) { o->deadline = std::chrono::milliseconds(ms); },
         "Per-query retrieval budget of the Sidecar (generous, so timing never changes results)")
      ->default_val(o->deadline.count());
  app.add_option(
         "--k-pos", x->k_pos,
         "Success windows K+ of every TraceFlow arm (default: the paper's 16; for exploring settings on DEV)")
      ->check(CLI::Range(0, 256));
  app.add_option(
         "--k-neg", x->k_neg,
         "Failure windows K- of every TraceFlow arm (default: the paper's 8; for exploring settings on DEV)")
      ->check(CLI::Range(0, 256));

  app.add_option("--preset", x->preset,
                 "Guidance preset of every TraceFlow arm: reference (the paper's reference bounded configuration, "
                 "the default) or realworld (K+/K- 8/8, total cap 0.10; use with --head t-dense5)")
      ->check(CLI::IsMember({"", "reference", "realworld"}));
  app.add_option("--guidance", x->guidance,
                 "key=value over the preset for every TraceFlow arm, repeatable (any GuidanceConfig field, e.g. "
                 "c_total=0.5; for exploring settings on DEV)");

  app.add_option_function<std::string>(
         "--diagnostics", [o](const std::string& v) { o->diagnostics = v == "on"; },
         "Guidance diagnostics of the TraceFlow arms (on: effective windows per step and the unguided chunk of "
         "the same noise per query; results do not depend on it)")
      ->check(CLI::IsMember({"on", "off"}))
      ->default_str("on");

  app.add_option("--progress", x->progress,
                 "Progress on stderr (each arm's episodes done, rate and ETA; the round-0 demos; stacking rounds): "
                 "auto (tty when stderr is a terminal, else plain), tty (one line updated in place), plain (a line "
                 "every --progress-interval seconds and a final one) or off. The table on stdout is the same in "
                 "every mode")
      ->check(CLI::IsMember({"auto", "tty", "plain", "off"}))
      ->capture_default_str();
  app.add_option_function<double>(
         "--progress-interval",
         [o](double s) { o->progress_interval = std::chrono::milliseconds(std::llround(s * 1000.0)); },
         "Seconds between plain progress lines")
      ->check(CLI::Range(0.1, 3600.0))
      ->default_val(10);

  MujocoTaskOptions* m = &o->mujoco;
  app.add_option("--base", m->base,
                 "MuJoCo: the frozen base policy: indifferent (trained in random order) or ordered (trained on "
                 "pack-0123's demos in regions, mostly in order, some with stages 2 and 3 swapped)")
      ->check(CLI::IsMember({"indifferent", "ordered"}))
      ->capture_default_str();
  app.add_option("--layout", m->layout,
                 "MuJoCo: layout regime of the demos and the episodes: continuous (a fresh scene each) or regions "
                 "(the task's nominal scene, each object jittered by +-J)")
      ->check(CLI::IsMember({"continuous", "regions"}))
      ->capture_default_str();
  app.add_option("--jitter", m->jitter, "MuJoCo: regions: J, uniform +- per axis on each object, m")
      ->check(CLI::Range(0.0, 0.1))
      ->capture_default_str();
  app.add_option("--order", m->order,
                 "MuJoCo: the task's order, e.g. 0123 or pack-2031 (the bank's task scope)")
      ->capture_default_str();
  app.add_option("--policy", m->policy_path,
                 "MuJoCo: base policy safetensors (default: the shipped weights)");
  app.add_option("--head", m->head,
                 "MuJoCo: retrieval head: trained (the shipped S head), t-dense5 (the shipped T head for pack-0123, "
                 "three causal states) or random (ablation)")
      ->check(CLI::IsMember({"trained", "t-dense5", "random"}))
      ->capture_default_str();
  app.add_option("--head-path", m->head_path, "MuJoCo: trained head safetensors (default: the shipped head)");
  app.add_option("--n-exec", m->n_exec, "MuJoCo: rows executed per query (0 = the rollout's default)")
      ->capture_default_str();
  app.add_option("--max-steps", m->max_steps, "MuJoCo: control steps per episode (0 = the rollout's default)")
      ->capture_default_str();
  app.add_option("--bank-seed", m->bank_seed, "MuJoCo: run seed of the round-0 demonstrations (5001..)")
      ->capture_default_str();
  app.add_option("--bank-gain", m->bank_gain,
                 "MuJoCo: the demonstrators' action-map gain (1 = the robot's own embodiment)")
      ->capture_default_str();
  app.add_option("--bank-offset", m->bank_offset,
                 "MuJoCo: the demonstrators' action-map offset, x y z in m per step")
      ->capture_default_str();
  app.add_option("--bank-mismatch", m->bank_mismatch,
                 "MuJoCo: windows that do not fit the scene on purpose: none, order (demos of --bank-order), "
                 "layout (demo i's keys with demo i+1's actions)")
      ->check(CLI::IsMember({"none", "order", "layout"}))
      ->capture_default_str();
  app.add_option("--bank-order", m->bank_order, "MuJoCo: the demos' order for --bank-mismatch order")
      ->capture_default_str();
}

Result<std::vector<std::uint64_t>> ParseSeedList(const std::string& text) {
  std::vector<std::uint64_t> out;
  std::stringstream ss(text);
  std::string item;
  const auto number = [](const std::string& s) -> Result<std::uint64_t> {
    if (s.empty() || s.find_first_not_of("0123456789") != std::string::npos || s.size() > 18) {
      return Status::InvalidArgument("not a seed: '" + s + "'");
    }
    return static_cast<std::uint64_t>(std::stoull(s));
  };
  while (std::getline(ss, item, ',')) {
    const std::size_t dash = item.find('-');
    if (dash == std::string::npos) {
      TF_ASSIGN_OR_RETURN(const std::uint64_t s, number(item));
      out.push_back(s);
      continue;
    }
    TF_ASSIGN_OR_RETURN(const std::uint64_t a, number(item.substr(0, dash)));
    TF_ASSIGN_OR_RETURN(const std::uint64_t b, number(item.substr(dash + 1)));
    if (b < a || b - a >= 100000) return Status::InvalidArgument("bad seed range '" + item + "'");
    for (std::uint64_t s = a; s <= b; ++s) out.push_back(s);
  }
  if (out.empty()) return Status::InvalidArgument("empty seed list '" + text + "'");
  return out;
}

Status ResolveCommandLine(const CliExtras& x, EvalOptions* o) {
  const Result<console::ProgressMode> progress = console::ParseProgressMode(x.progress);
  if (!progress.ok()) return progress.status().WithContext("--progress");
  o->progress = *progress;
  if (o->split.empty() && o->task == "mujoco") o->split = "dev";
  if (!x.seeds.empty()) {
    TF_ASSIGN_OR_RETURN(o->run_seeds, ParseSeedList(x.seeds));
  } else if (o->split == "dev") {
    o->run_seeds = {kDevSeedFirst};
  } else if (o->split == "test") {
    o->run_seeds = {kTestSeedFirst};
  }
  if (!o->split.empty()) {
    const bool dev = o->split == "dev";
    const std::uint64_t lo = dev ? kDevSeedFirst : kTestSeedFirst, hi = dev ? kDevSeedLast : kTestSeedLast;
    for (const std::uint64_t s : o->run_seeds) {
      if (s < lo || s > hi) {
        return Status::InvalidArgument("run seed " + std::to_string(s) + " is not in the " + o->split +
                                       " split (" + std::to_string(lo) + ".." + std::to_string(hi) + ")");
      }
    }
  }
  if (!x.arms.empty()) {
    const std::vector<ArmSpec> all = DefaultArms(o->rounds, o->admission);
    std::vector<ArmSpec> chosen;
    std::stringstream ss(x.arms);
    std::string name;
    while (std::getline(ss, name, ',')) {
      // A -lag0 / -lag1 suffix: that arm's retrieval lag (over --retrieval-lag).
      int lag = x.retrieval_lag < 0 ? 0 : x.retrieval_lag;
      bool lag_given = false;
      for (int l : {0, 1}) {
        const std::string suffix = "-lag" + std::to_string(l);
        if (name.size() > suffix.size() && name.compare(name.size() - suffix.size(), suffix.size(), suffix) == 0) {
          name.resize(name.size() - suffix.size());
          lag = l;
          lag_given = true;
        }
      }
      if (name == "base" && lag_given) {
        return Status::InvalidArgument("--arms: base does not retrieve, so it takes no -lag suffix");
      }
      if (name == "simcaps") {
        chosen.push_back(WithRetrievalLag(SimilarityCapsArm(), lag));
        continue;
      }
      bool found = false;
      for (const ArmSpec& a : all) {
        const bool match = (name == "base" && a.kind == ArmKind::kBase) ||
                           (name == "bounded" && a.kind == ArmKind::kTraceFlow &&
                            a.guidance.mode == guidance::GuidanceMode::kBounded) ||
                           (name == "direct" && a.kind == ArmKind::kTraceFlow &&
                            a.guidance.mode == guidance::GuidanceMode::kDirect) ||
                           (name == "stacking" && a.kind == ArmKind::kStacking);
        if (match) {
          chosen.push_back(a.kind == ArmKind::kBase ? a : WithRetrievalLag(a, lag));
          found = true;
        }
      }
      if (!found)
        return Status::InvalidArgument("--arms: unknown arm '" + name +
                                       "' (base, bounded, direct, stacking, simcaps; the TraceFlow arms with an "
                                       "optional -lag0 or -lag1)");
    }
    o->arms = std::move(chosen);
  } else if (x.retrieval_lag > 0) {
    if (o->arms.empty()) o->arms = DefaultArms(o->rounds, o->admission);
    for (ArmSpec& a : o->arms) {
      if (a.kind != ArmKind::kBase) a = WithRetrievalLag(a, x.retrieval_lag);
    }
  }
  if (!x.preset.empty() || !x.guidance.empty() || x.k_pos >= 0 || x.k_neg >= 0) {
    if (o->arms.empty()) o->arms = DefaultArms(o->rounds, o->admission);
    for (ArmSpec& a : o->arms) {
      if (a.kind == ArmKind::kBase) continue;
      if (!x.preset.empty()) {
        const guidance::GuidanceMode mode = a.guidance.mode;
        TF_ASSIGN_OR_RETURN(a.guidance, guidance::GuidancePreset(x.preset));
        a.guidance.mode = mode;
      }
      if (a.similarity_caps) {
        a.guidance.trust_gain = kSimilarityCapsGain;
        a.guidance.trust_similarity = kSimilarityCapsThreshold;
      }
      for (const std::string& setting : x.guidance) {
        TF_RETURN_IF_ERROR(guidance::ApplyGuidanceSetting(setting, &a.guidance).WithContext("--guidance"));
      }
      if (x.k_pos >= 0) a.guidance.k_pos = x.k_pos;
      if (x.k_neg >= 0) a.guidance.k_neg = x.k_neg;
      TF_RETURN_IF_ERROR(a.guidance.Validate().WithContext("--guidance"));
    }
  }
  return Status::Ok();
}

Result<EvalReport> RunAndPrint(const EvalOptions& options) {
  Result<EvalReport> report = RunEvaluation(options, &std::cerr);
  if (!report.ok()) {
    std::cerr << "evaluation failed: " << report.status().ToString() << "\n";
    return report.status();
  }
  std::cout << FormatTable(*report);
  std::cout << "total " << report->seconds << " s\n" << std::flush;
  if (!options.out_dir.empty()) {
    const Status s = WriteReportFiles(*report, options.out_dir, &std::cerr);
    if (!s.ok()) {
      std::cerr << "writing results failed: " << s.ToString() << "\n";
      return s;
    }
    std::cerr << "results in " << options.out_dir << "\n";
  }
  return report;
}

int RunFromCommandLine(const EvalOptions& options) { return RunAndPrint(options).ok() ? 0 : 1; }

}  // namespace traceflow::eval
