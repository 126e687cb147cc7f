// PackingRollout (sim/policy/packing_rollout.h): an episode of the shipped policy is a pure
// function of (run seed, episode, chunk source); the noise and observation a source sees are
// paired across rollouts; a chunk source's NaN/Inf or error ends the episode before anything
// moves; shapes that do not fit the scene are refused.
#include "sim/policy/packing_rollout.h"

#ifdef TRACEFLOW_HAVE_MUJOCO

#include <cmath>
#include <limits>
#include <string>
#include <vector>

#include <gtest/gtest.h>

namespace traceflow::sim {
namespace {

const std::string kPolicy = std::string(TRACEFLOW_SOURCE_DIR) + "/sim/policy/weights/base_policy.safetensors";

RolloutConfig ShortConfig() {
  RolloutConfig c;
  c.env.max_steps = 40;  // a few queries: enough to move, grasp attempts need not finish
  return c;
}

FlowPolicy LoadOrDie() {
  Result<FlowPolicy> p = FlowPolicy::Load(kPolicy);
  EXPECT_TRUE(p.ok()) << p.status().ToString();
  return std::move(*p);
}

TEST(PackingRollout, SameSeedAndEpisodeGiveTheSameEpisode) {
  const FlowPolicy policy = LoadOrDie();
  Result<PackingRollout> a = PackingRollout::Create(policy, ShortConfig());
  Result<PackingRollout> b = PackingRollout::Create(policy, ShortConfig());
  ASSERT_TRUE(a.ok() && b.ok());
  Result<guidance::EulerSampler> sa = MakeBaseSampler(policy), sb = MakeBaseSampler(policy);
  ASSERT_TRUE(sa.ok() && sb.ok());
  const Order order{0, 1, 2, 3};
  Result<RolloutResult> ra = a->Run(900001, 3, order, BaseChunkSource(&*sa));
  // b runs another episode first: nothing of it may leak into the next one.
  ASSERT_TRUE(b->Run(900001, 4, order, BaseChunkSource(&*sb)).ok());
  const PackingState other = b->state();
  Result<RolloutResult> rb = b->Run(900001, 3, order, BaseChunkSource(&*sb));
  ASSERT_TRUE(ra.ok()) << ra.status().ToString();
  ASSERT_TRUE(rb.ok()) << rb.status().ToString();
  EXPECT_EQ(ra->final_state.step, 40);
  EXPECT_EQ(ra->queries, 8);  // 40 steps at n_exec 5
  EXPECT_EQ(ra->executed_last, 5);
  EXPECT_EQ(rb->queries, ra->queries);
  EXPECT_EQ(rb->final_state.entry_order, ra->final_state.entry_order);
  bool differs_from_other = false;
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(rb->final_state.ee[i], ra->final_state.ee[i]);
    for (int k = 0; k < kNumObjects; ++k) {
      EXPECT_EQ(rb->final_state.obj[k][i], ra->final_state.obj[k][i]);
      differs_from_other |= other.obj[k][i] != ra->final_state.obj[k][i];
    }
  }
  EXPECT_TRUE(differs_from_other) << "episode 4 ended where episode 3 did";
  // The gantry moved: the policy's chunks were executed.
  const PackingEnvConfig env;
  EXPECT_GT(std::abs(ra->final_state.ee[0] - env.start[0]) + std::abs(ra->final_state.ee[1] - env.start[1]) +
                std::abs(ra->final_state.ee[2] - env.start[2]),
            0.01);
}

TEST(PackingRollout, SourcesSeePairedNoiseAndObservations) {
  const FlowPolicy policy = LoadOrDie();
  RolloutConfig config = ShortConfig();
  config.env.max_steps = 10;
  Result<PackingRollout> rollout = PackingRollout::Create(policy, config);
  ASSERT_TRUE(rollout.ok());
  const std::size_t chunk = static_cast<std::size_t>(policy.arch().chunk_size());
  struct Seen {
    std::vector<float> noise, obs;
    int step, executed;
  };
  auto recorder = [chunk](std::vector<Seen>* seen) {
    return [chunk, seen](const RolloutQuery& q, float* out) {
      seen->push_back({std::vector<float>(q.noise, q.noise + chunk),
                       std::vector<float>(q.observation->policy.begin(), q.observation->policy.end()), q.step,
                       q.executed});
      for (std::size_t i = 0; i < chunk; ++i) out[i] = 0.0f;  // the mean action
      return Status::Ok();
    };
  };
  std::vector<Seen> first, second, other;
  const Order order{3, 2, 1, 0};
  ASSERT_TRUE(rollout->Run(77, 0, order, recorder(&first)).ok());
  ASSERT_TRUE(rollout->Run(77, 1, order, recorder(&other)).ok());
  ASSERT_TRUE(rollout->Run(77, 0, order, recorder(&second)).ok());
  ASSERT_EQ(first.size(), 2u);
  ASSERT_EQ(second.size(), 2u);
  EXPECT_EQ(first[0].step, 0);
  EXPECT_EQ(first[0].executed, 0);
  EXPECT_EQ(first[1].step, 5);
  EXPECT_EQ(first[1].executed, 5);
  for (std::size_t q = 0; q < 2; ++q) {
    EXPECT_EQ(first[q].noise, second[q].noise);
    EXPECT_EQ(first[q].obs, second[q].obs);
  }
  EXPECT_NE(first[0].noise, first[1].noise);
  EXPECT_NE(first[0].noise, other[0].noise);
  EXPECT_NE(first[0].obs, other[0].obs);
}

TEST(PackingRollout, NonFiniteChunkIsRefusedAndNothingMoves) {
  const FlowPolicy policy = LoadOrDie();
  Result<PackingRollout> rollout = PackingRollout::Create(policy, ShortConfig());
  ASSERT_TRUE(rollout.ok());
  for (float bad : {std::numeric_limits<float>::quiet_NaN(), std::numeric_limits<float>::infinity()}) {
    int calls = 0;
    const int chunk = policy.arch().chunk_size();
    auto source = [&calls, bad, chunk](const RolloutQuery&, float* out) {
      ++calls;
      for (int i = 0; i < chunk; ++i) out[i] = 0.1f;
      out[chunk / 2 + 1] = bad;
      return Status::Ok();
    };
    Result<RolloutResult> r = rollout->Run(900001, 0, Order{0, 1, 2, 3}, source);
    ASSERT_FALSE(r.ok());
    EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument);
    EXPECT_NE(r.status().message().find("NaN/Inf"), std::string::npos) << r.status().ToString();
    EXPECT_EQ(calls, 1);
    EXPECT_EQ(rollout->state().step, 0);
    const PackingEnvConfig env;
    for (int i = 0; i < 3; ++i) EXPECT_EQ(rollout->state().target[i], env.start[i]);
  }
}

TEST(PackingRollout, ChunkSourceErrorPropagates) {
  const FlowPolicy policy = LoadOrDie();
  Result<PackingRollout> rollout = PackingRollout::Create(policy, ShortConfig());
  ASSERT_TRUE(rollout.ok());
  int calls = 0;
  const int chunk = policy.arch().chunk_size();
  auto source = [&calls, chunk](const RolloutQuery&, float* out) {
    if (++calls == 3) return Status::Unavailable("sidecar went away");
    for (int i = 0; i < chunk; ++i) out[i] = 0.0f;
    return Status::Ok();
  };
  Result<RolloutResult> r = rollout->Run(900001, 0, Order{0, 1, 2, 3}, source);
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kUnavailable);
  EXPECT_NE(r.status().ToString().find("sidecar went away"), std::string::npos);
  EXPECT_EQ(calls, 3);
  EXPECT_EQ(rollout->state().step, 10);  // two chunks ran, the third never did
  EXPECT_FALSE(rollout->Run(900001, 0, Order{0, 1, 2, 3}, ChunkSource{}).ok());
}

TEST(PackingRollout, ShapesThatDoNotFitAreRefused) {
  const FlowPolicy policy = LoadOrDie();
  RolloutConfig config;
  config.n_exec = 0;
  EXPECT_EQ(PackingRollout::Create(policy, config).status().code(), StatusCode::kInvalidArgument);
  config.n_exec = policy.arch().horizon + 1;
  EXPECT_EQ(PackingRollout::Create(policy, config).status().code(), StatusCode::kInvalidArgument);
  config.n_exec = policy.arch().horizon;
  EXPECT_TRUE(PackingRollout::Create(policy, config).ok());
  config.euler_steps = 0;
  EXPECT_FALSE(PackingRollout::Create(policy, config).ok());

  EXPECT_FALSE(PolicyInputLayoutFor(33).ok());
  EXPECT_FALSE(PolicyInputLayoutFor(31).ok());
  Result<PolicyInputLayout> plain = PolicyInputLayoutFor(kPolicyObsDim);
  Result<PolicyInputLayout> prev = PolicyInputLayoutFor(kPolicyObsDim + kActionDim);
  Result<PolicyInputLayout> both = PolicyInputLayoutFor(kPolicyObsDim + 3 * kNumObjects + kActionDim);
  ASSERT_TRUE(plain.ok() && prev.ok() && both.ok());
  EXPECT_FALSE(plain->rel_objects || plain->prev_action);
  EXPECT_TRUE(prev->prev_action && !prev->rel_objects);
  EXPECT_TRUE(both->prev_action && both->rel_objects);
}

}  // namespace
}  // namespace traceflow::sim

#endif  // TRACEFLOW_HAVE_MUJOCO
