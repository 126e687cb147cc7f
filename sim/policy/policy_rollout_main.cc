// traceflow-policy-rollout: runs the frozen flow-matching policy (FlowPolicy, the C++ net)
// closed-loop in the MuJoCo packing scene, without guidance, and prints its competence and
// order statistics as JSON (docs/mujoco-policy.md, "Measured in the scene"). The episodes run
// through PackingRollout with the Base arm's chunk source, as the evaluator's Base arm: episode
// e of run --seed uses the demo writer's layout and observation seeds, so a seed range that the
// training demos did not use gives held-out layouts.
#include <algorithm>
#include <array>
#include <chrono>
#include <cstdio>
#include <string>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "sim/policy/flow_policy.h"
#include "sim/policy/packing_rollout.h"

namespace {

namespace ts = traceflow::sim;
using traceflow::Status;

int Fail(const std::string& what, const Status& st) {
  std::fprintf(stderr, "traceflow-policy-rollout: %s: %s\n", what.c_str(), st.ToString().c_str());
  return 1;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"traceflow-policy-rollout: the frozen flow-matching policy, closed loop in the MuJoCo packing scene"};
  std::string weights, task = "0123";
  int episodes = 20;
  std::uint64_t seed = 900001;
  bool per_episode = false;
  int trace = -1;
  bool rel_objects = false;
  ts::RolloutConfig config;
  app.add_option("--weights", weights, "policy safetensors file")->required();
  app.add_option("--episodes", episodes, "episodes to run")->capture_default_str();
  app.add_option("--seed", seed, "run seed (layouts and noise); use one the training demos did not")
      ->capture_default_str();
  app.add_option("--task", task, "order the episodes are scored against (WS, TSR), e.g. 0123")->capture_default_str();
  app.add_option("--n-exec", config.n_exec, "actions executed per query")->capture_default_str();
  app.add_option("--steps", config.euler_steps, "Euler steps per query")->capture_default_str();
  app.add_option("--max-steps", config.env.max_steps, "control steps per episode")->capture_default_str();
  app.add_flag("--per-episode", per_episode, "also list every episode's outcome");
  app.add_flag("--rel-objects", rel_objects,
               "require a policy trained with --rel-objects (its inputs are recognised from obs_dim anyway)");
  app.add_flag("--binarize-gripper", config.binarize_gripper, "execute g > 0.5 as 1, else 0 (the expert's commands)");
  app.add_option("--trace", trace, "print this episode's state and first action per query to stderr");
  CLI11_PARSE(app, argc, argv);

  traceflow::Result<ts::FlowPolicy> policy = ts::FlowPolicy::Load(weights);
  if (!policy.ok()) return Fail("load " + weights, policy.status());
  traceflow::Result<ts::Order> order = ts::ParseOrder(task);
  if (!order.ok()) return Fail("--task", order.status());
  traceflow::Result<ts::PackingRollout> rollout = ts::PackingRollout::Create(*policy, config);
  if (!rollout.ok()) return Fail("policy " + weights, rollout.status());
  if (rel_objects && !rollout->input_layout().rel_objects) {
    return Fail("--rel-objects", Status::InvalidArgument("the policy's obs_dim has no relative object positions"));
  }
  traceflow::Result<traceflow::guidance::EulerSampler> sampler = ts::MakeBaseSampler(*policy, config);
  if (!sampler.ok()) return Fail("sampler", sampler.status());
  const ts::ChunkSource source = ts::BaseChunkSource(&*sampler);
  if (trace >= 0) {
    rollout->set_query_hook([trace](const ts::RolloutQuery& q, const ts::PackingState& s, const float* robot) {
      if (q.episode != static_cast<std::uint64_t>(trace)) return;
      std::fprintf(stderr, "step %3d ee %+.3f %+.3f %+.3f gap %.3f g %.2f | a0 %+.3f %+.3f %+.3f %.2f | held", s.step,
                   s.ee[0], s.ee[1], s.ee[2], s.finger_gap, s.grip_cmd, robot[0], robot[1], robot[2], robot[3]);
      for (int k = 0; k < ts::kNumObjects; ++k) {
        const auto kk = static_cast<std::size_t>(k);
        std::fprintf(stderr, " %d:%+.3f,%+.3f,%+.3f%s%s", k, s.obj[kk][0], s.obj[kk][1], s.obj[kk][2],
                     s.held[kk] ? "H" : "", s.in_box[kk] ? "B" : "");
      }
      std::fprintf(stderr, "\n");
    });
  }

  int successes = 0, wrong_order = 0, complete = 0, placed_total = 0;
  long long control_steps = 0, queries = 0;
  double query_seconds = 0.0;
  std::array<int, ts::kNumObjects> first_pick{};
  nlohmann::json listing = nlohmann::json::array();
  const auto start = std::chrono::steady_clock::now();
  for (int e = 0; e < episodes; ++e) {
    traceflow::Result<ts::RolloutResult> r = rollout->Run(seed, static_cast<std::uint64_t>(e), *order, source);
    if (!r.ok()) return Fail("episode " + std::to_string(e), r.status());
    const ts::EpisodeScore& score = r->score;
    successes += score.success ? 1 : 0;
    wrong_order += score.wrong_order ? 1 : 0;
    complete += score.placed == ts::kNumObjects ? 1 : 0;
    placed_total += score.placed;
    control_steps += r->final_state.step;
    queries += r->queries;
    query_seconds += r->source_seconds;
    if (!r->final_state.entry_order.empty()) ++first_pick[static_cast<std::size_t>(r->final_state.entry_order[0])];
    if (per_episode) {
      listing.push_back({{"episode", e}, {"placed", score.placed}, {"steps", r->final_state.step},
                         {"entry_order", r->final_state.entry_order}, {"success", score.success},
                         {"wrong_order", score.wrong_order}});
    }
  }
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  nlohmann::json out = {
      {"weights_sha256", policy->fingerprint()},
      {"episodes", episodes},
      {"seed", seed},
      {"task", ts::TaskName(*order)},
      {"n_exec", config.n_exec},
      {"csr", static_cast<double>(placed_total) / (ts::kNumObjects * std::max(episodes, 1))},
      {"complete_rate", static_cast<double>(complete) / std::max(episodes, 1)},
      {"tsr", static_cast<double>(successes) / std::max(episodes, 1)},
      {"ws", static_cast<double>(wrong_order) / std::max(episodes, 1)},
      {"first_pick_counts", first_pick},
      {"mean_steps", static_cast<double>(control_steps) / std::max(episodes, 1)},
      {"ms_per_query", 1e3 * query_seconds / static_cast<double>(std::max<long long>(queries, 1))},
      {"episodes_per_second", episodes / seconds},
  };
  if (per_episode) out["per_episode"] = listing;
  std::printf("%s\n", out.dump().c_str());
  return 0;
}
