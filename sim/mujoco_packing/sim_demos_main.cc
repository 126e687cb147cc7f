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
