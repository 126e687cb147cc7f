// traceflow-sim-demos: writes scripted episodes of the MuJoCo packing task to an HDF5 demo
// file (docs/mujoco-packing.md). Random order for the base policy's training demos, the
// task's order (optionally with an embodiment offset) for the bank's round-0 demos.
#include <CLI/CLI.hpp>

#include <algorithm>
#include <cstdio>
#include <string>
#include <vector>

#include "sim/mujoco_packing/demo_writer.h"

int main(int argc, char** argv) {
  using namespace traceflow::sim;
  CLI::App app{"Write scripted episodes of the MuJoCo ordered-packing task to HDF5 (robomimic layout; "
               "docs/mujoco-packing.md)."};
  std::string out;
  DemoOptions o;
  std::string order = "random";
  std::vector<double> offset;
  app.add_option("--out", out, "output .hdf5 file")->required();
  app.add_option("--episodes", o.episodes, "episodes to write")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--seed", o.seed, "run seed (layouts, orders, noise of every episode)")->capture_default_str();
  app.add_option("--order", order,
                 "'random' (a uniformly random order per episode) or the task's order, e.g. 0213 or pack-0213")
      ->capture_default_str();
  std::string layout = "continuous", nominal;
  double jitter = 0.03;
  app.add_option("--layout", layout,
                 "layout regime: continuous (a fresh scene per episode) or regions (the task's nominal scene, "
                 "each object jittered by +-J)")
      ->check(CLI::IsMember({"continuous", "regions"}))
      ->capture_default_str();
  app.add_option("--jitter", jitter, "regions: J, uniform +- per axis on each object, m")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 0.1));
  app.add_option("--nominal", nominal,
                 "regions: the task whose nominal scene is used (default: --order; required with --order random)");
  app.add_option("--swap-fraction", o.swap_fraction,
                 "share of episodes whose demonstrator swaps stages 2 and 3 of --order (inconsistent teleoperation)")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1.0));
  app.add_option("--gain", o.env.action_map.gain, "embodiment action map: target += gain*delta + offset")
      ->capture_default_str();
  app.add_option("--offset", offset, "embodiment offset per step, 3 floats in metres (e.g. 0.001,0,0)")
      ->delimiter(',')
      ->expected(3);
  app.add_option("--action-noise", o.expert.action_noise, "expert action noise std, m")->capture_default_str();
  app.add_option("--expert-gain", o.expert.gain,
                 "expert's proportional gain: (dx, dy, dz) = clip(gain * (goal - target), +-0.03)")
      ->capture_default_str();
  app.add_option("--dart-noise", o.perturb.std,
                 "DART: std (m) of the noise added to the EXECUTED dx, dy, dz; the recorded label stays the expert's")
      ->capture_default_str();
  app.add_option("--dart-correlation", o.perturb.correlation, "DART: AR(1) correlation of that noise, [0, 1)")
      ->capture_default_str();
  app.add_option("--max-steps", o.env.max_steps, "control steps per episode")->capture_default_str();
  app.add_option("--model", o.env.model_path, "MJCF file (default: assets/packing.xml beside the binary)");
  app.add_flag("--overwrite", o.overwrite, "replace an existing output file");
  CLI11_PARSE(app, argc, argv);

  if (order != "random") {
    auto parsed = ParseOrder(order);
    if (!parsed.ok()) {
      std::fprintf(stderr, "traceflow-sim-demos: %s\n", parsed.status().ToString().c_str());
      return 2;
    }
    o.random_order = false;
    o.order = *parsed;
  }
  if (layout == "regions") {
    if (nominal.empty() && order == "random") {
      std::fprintf(stderr, "traceflow-sim-demos: --layout regions with --order random needs --nominal ORDER\n");
      return 2;
    }
    auto task = ParseOrder(nominal.empty() ? order : nominal);
    if (!task.ok()) {
      std::fprintf(stderr, "traceflow-sim-demos: --nominal: %s\n", task.status().ToString().c_str());
      return 2;
    }
    o.layout = RegionsLayout(*task, jitter);
  }
  if (o.swap_fraction > 0.0 && o.random_order) {
    std::fprintf(stderr, "traceflow-sim-demos: --swap-fraction needs the task's --order\n");
    return 2;
  }
  if (!offset.empty()) o.env.action_map.offset = {offset[0], offset[1], offset[2]};
  auto summary = WriteDemoFile(out, o);
  if (!summary.ok()) {
    std::fprintf(stderr, "traceflow-sim-demos: %s\n", summary.status().ToString().c_str());
    return 1;
  }
  const DemoSummary& s = *summary;
  std::printf("%s: %d episodes, %d successful (%.1f %%), %d/%d objects placed, %lld steps, %.2f s simulated wall "
              "(%.1f episodes/s)\n",
              out.c_str(), s.episodes, s.successes, 100.0 * s.successes / s.episodes, s.placed,
              s.episodes * kNumObjects, s.steps, s.seconds, s.episodes / std::max(1e-9, s.seconds));
  return 0;
}
