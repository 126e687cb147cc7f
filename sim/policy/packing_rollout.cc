#include "sim/policy/packing_rollout.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <string>
#include <utility>

#include "sim/mujoco_packing/demo_writer.h"
#include "sim/packing_mock/random.h"

namespace traceflow::sim {
namespace {

constexpr std::uint64_t kNoiseStream = 0x504F4C4E;  // "POLN": the policy's flow noise
constexpr int kRelDim = 3 * kNumObjects;

}  // namespace

Result<PolicyInputLayout> PolicyInputLayoutFor(int obs_dim) {
  for (bool rel : {false, true}) {
    for (bool prev : {false, true}) {
      if (obs_dim == kPolicyObsDim + (rel ? kRelDim : 0) + (prev ? kActionDim : 0)) return PolicyInputLayout{rel, prev};
    }
  }
  return Status::InvalidArgument("policy obs_dim " + std::to_string(obs_dim) + " is none of the scene's inputs (" +
                                 std::to_string(kPolicyObsDim) + " + optional 12 relative positions + optional " +
                                 std::to_string(kActionDim) + " previous action)");
}

Result<PackingRollout> PackingRollout::Create(const FlowPolicy& policy, const RolloutConfig& config) {
  const FlowPolicyArch& arch = policy.arch();
  TF_ASSIGN_OR_RETURN(PolicyInputLayout layout, PolicyInputLayoutFor(arch.obs_dim));
  if (arch.action_dim != kActionDim) {
    return Status::InvalidArgument("policy action_dim " + std::to_string(arch.action_dim) + ", the scene's is " +
                                   std::to_string(kActionDim));
  }
  if (config.n_exec < 1 || config.n_exec > arch.horizon) {
    return Status::InvalidArgument("n_exec " + std::to_string(config.n_exec) + " outside 1.." +
                                   std::to_string(arch.horizon));
  }
  if (config.euler_steps < 1) return Status::InvalidArgument("euler_steps must be >= 1");
  TF_RETURN_IF_ERROR(ValidateLayoutConfig(config.layout));
  TF_ASSIGN_OR_RETURN(std::unique_ptr<PackingEnv> env, PackingEnv::Create(config.env));
  return PackingRollout(policy, config, layout, std::move(env));
}

PackingRollout::PackingRollout(const FlowPolicy& policy, const RolloutConfig& config, PolicyInputLayout layout,
                               std::unique_ptr<PackingEnv> env)
    : policy_(&policy),
      config_(config),
      layout_(layout),
      env_(std::move(env)),
      observer_([&config] {
        ObservationConfig c = config.observation;
        c.max_steps = config.env.max_steps;
        return c;
      }()) {
  config_.observation.max_steps = config_.env.max_steps;
  const auto chunk = static_cast<std::size_t>(policy.arch().chunk_size());
  input_.assign(static_cast<std::size_t>(policy.arch().obs_dim), 0.0f);
  prev_action_.assign(kActionDim, 0.0f);
  noise_.resize(chunk);
  chunk_.resize(chunk);
  robot_.resize(chunk);
}

void PackingRollout::BuildInput(const Observation& obs) {
  std::copy(obs.policy.begin(), obs.policy.end(), input_.begin());
  std::size_t at = kPolicyObsDim;
  if (layout_.rel_objects) {  // as train_policy.relative_objects
    for (int k = 0; k < kNumObjects; ++k) {
      for (int j = 0; j < 3; ++j) {
        input_[at++] = obs.policy[static_cast<std::size_t>(kObsObjects + kObsPerObject * k + j)] -
                       obs.policy[static_cast<std::size_t>(kObsEe + j)];
      }
    }
  }
  if (layout_.prev_action) std::copy(prev_action_.begin(), prev_action_.end(), input_.begin() + static_cast<long>(at));
}

Result<RolloutResult> PackingRollout::Run(std::uint64_t run_seed, std::uint64_t e, const Order& order,
                                          const ChunkSource& source) {
  return RunLayout(SampleLayout(LayoutSeed(run_seed, e), config_.layout), run_seed, e, order, source);
}

Result<RolloutResult> PackingRollout::RunLayout(const Layout& layout, std::uint64_t run_seed, std::uint64_t e,
                                                const Order& order, const ChunkSource& source) {
  if (!source) return Status::InvalidArgument("no chunk source");
  TF_RETURN_IF_ERROR(env_->Reset(layout));
  observer_.Reset();
  std::fill(prev_action_.begin(), prev_action_.end(), 0.0f);  // no previous action at the start
  const FlowPolicyArch& arch = policy_->arch();
  RolloutResult result;
  int executed = 0;
  for (std::uint64_t q = 0; !env_->Done(); ++q) {
    const PackingState& s = env_->state();
    const Observation obs = observer_.Observe(s, ObservationSeed(run_seed, e, static_cast<std::uint64_t>(s.step)));
    mock::Rng rng(mock::DeriveSeed({run_seed, kNoiseStream, e, q}));
    for (float& x : noise_) x = static_cast<float>(rng.Normal());
    BuildInput(obs);
    TF_ASSIGN_OR_RETURN(guidance::VelocityFn velocity, policy_->VelocityAt(input_.data()));
    RolloutQuery query;
    query.episode = e;
    query.query = q;
    query.step = s.step;
    query.executed = executed;
    query.observation = &obs;
    query.velocity = std::move(velocity);
    query.noise = noise_.data();
    const auto t0 = std::chrono::steady_clock::now();
    Status st = source(query, chunk_.data());
    result.source_seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (!st.ok()) return st.WithContext("chunk source, episode " + std::to_string(e) + " query " + std::to_string(q));
    if (!std::all_of(chunk_.begin(), chunk_.end(), [](float x) { return std::isfinite(x); })) {
      return Status::InvalidArgument("chunk source returned NaN/Inf (episode " + std::to_string(e) + " query " +
                                     std::to_string(q) + "); nothing executed");
    }
    ++result.queries;
    TF_RETURN_IF_ERROR(policy_->action_normalizer().Unnormalize(chunk_.data(), static_cast<std::size_t>(arch.horizon),
                                                                robot_.data()));
    if (hook_) hook_(query, s, robot_.data());
    executed = 0;
    for (int i = 0; i < config_.n_exec && !env_->Done(); ++i) {
      float* action = robot_.data() + static_cast<std::size_t>(i) * kActionDim;
      if (config_.binarize_gripper) action[3] = action[3] > 0.5f ? 1.0f : 0.0f;
      st = env_->Step(action);
      if (st.code() == StatusCode::kInternal) break;  // the physics diverged: the episode ends (Done())
      TF_RETURN_IF_ERROR(st);
      ++executed;
      std::copy(action, action + kActionDim, prev_action_.begin());
    }
  }
  result.final_state = env_->state();
  result.score = ScoreEpisode(result.final_state, order);
  result.executed_last = executed;
  return result;
}

Result<guidance::EulerSampler> MakeBaseSampler(const FlowPolicy& policy, const RolloutConfig& config) {
  guidance::GuidanceConfig gconfig;
  gconfig.steps = config.euler_steps;
  const FlowPolicyArch& arch = policy.arch();
  return guidance::EulerSampler::Create(gconfig, {arch.horizon, arch.action_dim, arch.action_dim});
}

ChunkSource BaseChunkSource(guidance::EulerSampler* sampler) {
  return [sampler](const RolloutQuery& q, float* chunk) {
    if (sampler == nullptr) return Status::InvalidArgument("no sampler");
    return sampler->Sample(q.velocity, q.noise, nullptr, chunk, nullptr);
  };
}

}  // namespace traceflow::sim
