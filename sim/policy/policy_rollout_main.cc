// traceflow-policy-rollout: runs the frozen flow-matching policy (FlowPolicy, the C++ net)
// closed-loop in the MuJoCo packing scene, without guidance, and prints its competence and
// order statistics as JSON (docs/mujoco-policy.md, "Measured in the scene"). Episode e of
// run --seed uses the demo writer's layout and observation seeds, so a seed range that the
// training demos did not use gives held-out layouts.
#include <algorithm>
#include <array>
#include <chrono>
#include <cstdio>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "guidance/euler_sampler.h"
#include "sim/mujoco_packing/demo_writer.h"
#include "sim/mujoco_packing/observation_model.h"
#include "sim/mujoco_packing/packing_env.h"
#include "sim/policy/flow_policy.h"
#include "tests/support/mock/random.h"

namespace {

namespace ts = traceflow::sim;
using traceflow::Status;

constexpr std::uint64_t kNoiseStream = 0x504F4C4E;  // "POLN": the policy's flow noise

int Fail(const std::string& what, const Status& st) {
  std::fprintf(stderr, "traceflow-policy-rollout: %s: %s\n", what.c_str(), st.ToString().c_str());
  return 1;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"traceflow-policy-rollout: the frozen flow-matching policy, closed loop in the MuJoCo packing scene"};
  std::string weights, task = "0123";
  int episodes = 20, n_exec = 5, steps = 10, max_steps = 300;
  std::uint64_t seed = 900001;
  bool per_episode = false;
  int trace = -1;
  bool rel_objects = false;
  bool binarize_gripper = false;
  app.add_option("--weights", weights, "policy safetensors file")->required();
  app.add_option("--episodes", episodes, "episodes to run")->capture_default_str();
  app.add_option("--seed", seed, "run seed (layouts and noise); use one the training demos did not")
      ->capture_default_str();
  app.add_option("--task", task, "order the episodes are scored against (WS, TSR), e.g. 0123")->capture_default_str();
  app.add_option("--n-exec", n_exec, "actions executed per query")->capture_default_str();
  app.add_option("--steps", steps, "Euler steps per query")->capture_default_str();
  app.add_option("--max-steps", max_steps, "control steps per episode")->capture_default_str();
  app.add_flag("--per-episode", per_episode, "also list every episode's outcome");
  app.add_flag("--rel-objects", rel_objects,
               "the policy was trained with --rel-objects (object positions relative to the gripper follow the observation)");
  app.add_flag("--binarize-gripper", binarize_gripper, "execute g > 0.5 as 1, else 0 (the expert's commands)");
  app.add_option("--trace", trace, "print this episode's state and first action per query to stderr");
  CLI11_PARSE(app, argc, argv);

  traceflow::Result<ts::FlowPolicy> policy = ts::FlowPolicy::Load(weights);
  if (!policy.ok()) return Fail("load " + weights, policy.status());
  traceflow::Result<ts::Order> order = ts::ParseOrder(task);
  if (!order.ok()) return Fail("--task", order.status());
  const ts::FlowPolicyArch& arch = policy->arch();
  // A policy trained with --prev-action reads the previous executed action after the observation.
  constexpr int kRel = 3 * ts::kNumObjects;
  const int base_dim = ts::kPolicyObsDim + (rel_objects ? kRel : 0);
  const bool prev_action = arch.obs_dim == base_dim + ts::kActionDim;
  if ((arch.obs_dim != base_dim && !prev_action) || arch.action_dim != ts::kActionDim || n_exec < 1 ||
      n_exec > arch.horizon) {
    std::fprintf(stderr, "traceflow-policy-rollout: policy shape obs %d, d %d, H %d does not fit the scene "
                 "(obs %d, d %d) or --n-exec %d\n", arch.obs_dim, arch.action_dim, arch.horizon,
                 ts::kPolicyObsDim, ts::kActionDim, n_exec);
    return 1;
  }
  ts::PackingEnvConfig env_config;
  env_config.max_steps = max_steps;
  traceflow::Result<std::unique_ptr<ts::PackingEnv>> env = ts::PackingEnv::Create(env_config);
  if (!env.ok()) return Fail("scene", env.status());
  ts::ObservationConfig obs_config;
  obs_config.max_steps = max_steps;
  ts::ObservationModel observer(obs_config);
  traceflow::guidance::GuidanceConfig gconfig;
  gconfig.steps = steps;
  traceflow::Result<traceflow::guidance::EulerSampler> sampler =
      traceflow::guidance::EulerSampler::Create(gconfig, {arch.horizon, arch.action_dim, arch.action_dim});
  if (!sampler.ok()) return Fail("sampler", sampler.status());

  const auto chunk_size = static_cast<std::size_t>(arch.chunk_size());
  std::vector<float> noise(chunk_size), chunk(chunk_size), robot(chunk_size);
  std::vector<float> policy_obs(static_cast<std::size_t>(arch.obs_dim));
  int successes = 0, wrong_order = 0, complete = 0, placed_total = 0;
  long long control_steps = 0, queries = 0;
  double query_seconds = 0.0;
  std::array<int, ts::kNumObjects> first_pick{};
  nlohmann::json listing = nlohmann::json::array();
  const auto start = std::chrono::steady_clock::now();
  for (int e = 0; e < episodes; ++e) {
    const auto ee = static_cast<std::uint64_t>(e);
    const ts::Layout layout = ts::SampleLayout(ts::LayoutSeed(seed, ee));
    if (Status st = (*env)->Reset(layout); !st.ok()) return Fail("reset", st);
    observer.Reset();
    std::fill(policy_obs.begin(), policy_obs.end(), 0.0f);  // no previous action at the start
    for (std::uint64_t q = 0; !(*env)->Done(); ++q) {
      const ts::PackingState& s = (*env)->state();
      const ts::Observation obs = observer.Observe(s, ts::ObservationSeed(seed, ee, static_cast<std::uint64_t>(s.step)));
      traceflow::mock::Rng rng(traceflow::mock::DeriveSeed({seed, kNoiseStream, ee, q}));
      for (float& x : noise) x = static_cast<float>(rng.Normal());
      const auto q0 = std::chrono::steady_clock::now();
      std::copy(obs.policy.begin(), obs.policy.end(), policy_obs.begin());
      if (rel_objects) {  // as train_policy.relative_objects
        for (int k = 0; k < ts::kNumObjects; ++k) {
          for (int j = 0; j < 3; ++j) {
            policy_obs[static_cast<std::size_t>(ts::kPolicyObsDim + 3 * k + j)] =
                obs.policy[static_cast<std::size_t>(ts::kObsObjects + ts::kObsPerObject * k + j)] -
                obs.policy[static_cast<std::size_t>(ts::kObsEe + j)];
          }
        }
      }
      traceflow::Result<traceflow::guidance::VelocityFn> fn = policy->VelocityAt(policy_obs.data());
      if (!fn.ok()) return Fail("observation", fn.status());
      if (Status st = sampler->Sample(*fn, noise.data(), nullptr, chunk.data(), nullptr); !st.ok()) {
        return Fail("sample", st);
      }
      query_seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - q0).count();
      ++queries;
      if (Status st = policy->action_normalizer().Unnormalize(chunk.data(), static_cast<std::size_t>(arch.horizon),
                                                              robot.data());
          !st.ok()) {
        return Fail("unnormalize", st);
      }
      if (e == trace) {
        std::fprintf(stderr, "step %3d ee %+.3f %+.3f %+.3f gap %.3f g %.2f | a0 %+.3f %+.3f %+.3f %.2f | held",
                     s.step, s.ee[0], s.ee[1], s.ee[2], s.finger_gap, s.grip_cmd, robot[0], robot[1], robot[2],
                     robot[3]);
        for (int k = 0; k < ts::kNumObjects; ++k) {
          std::fprintf(stderr, " %d:%+.3f,%+.3f,%+.3f%s%s", k, s.obj[static_cast<std::size_t>(k)][0],
                       s.obj[static_cast<std::size_t>(k)][1], s.obj[static_cast<std::size_t>(k)][2],
                       s.held[static_cast<std::size_t>(k)] ? "H" : "", s.in_box[static_cast<std::size_t>(k)] ? "B" : "");
        }
        std::fprintf(stderr, "\n");
      }
      for (int i = 0; i < n_exec && !(*env)->Done(); ++i) {
        float* action = robot.data() + static_cast<std::size_t>(i) * ts::kActionDim;
        if (binarize_gripper) action[3] = action[3] > 0.5f ? 1.0f : 0.0f;
        if (Status st = (*env)->Step(action); !st.ok()) return Fail("step", st);
        if (prev_action) std::copy(action, action + ts::kActionDim, policy_obs.begin() + base_dim);
      }
    }
    const ts::PackingState& final_state = (*env)->state();
    const ts::EpisodeScore score = ts::ScoreEpisode(final_state, *order);
    successes += score.success ? 1 : 0;
    wrong_order += score.wrong_order ? 1 : 0;
    complete += score.placed == ts::kNumObjects ? 1 : 0;
    placed_total += score.placed;
    control_steps += final_state.step;
    if (!final_state.entry_order.empty()) ++first_pick[static_cast<std::size_t>(final_state.entry_order[0])];
    if (per_episode) {
      listing.push_back({{"episode", e}, {"placed", score.placed}, {"steps", final_state.step},
                         {"entry_order", final_state.entry_order}, {"success", score.success},
                         {"wrong_order", score.wrong_order}});
    }
  }
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  nlohmann::json out = {
      {"weights_sha256", policy->fingerprint()},
      {"episodes", episodes},
      {"seed", seed},
      {"task", ts::TaskName(*order)},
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
