// The shipped base policy is competent and order-indifferent in the MuJoCo scene (issue 13,
// "Must show"): closed-loop episodes on the held-out run seed 900001 (docs/evaluation.md,
// seeds), Base chunks (no guidance). The figures are deterministic for a build; the bars
// leave room below the measured ones (CSR 95 %, every object among the first picks, on
// 40 episodes in docs/mujoco-policy.md), so a retrained policy that is merely as good passes
// and one that is not competent, or always starts with the same object, fails.
#include "sim/policy/packing_rollout.h"

#ifdef TRACEFLOW_HAVE_MUJOCO

#include <set>
#include <string>

#include <gtest/gtest.h>

namespace traceflow::sim {
namespace {

const std::string kPolicy = std::string(TRACEFLOW_SOURCE_DIR) + "/sim/policy/weights/base_policy.safetensors";

TEST(BasePolicyCompetence, PlacesAtLeast80PercentAndStartsWithDifferentObjects) {
  Result<FlowPolicy> policy = FlowPolicy::Load(kPolicy);
  ASSERT_TRUE(policy.ok()) << policy.status().ToString();
  Result<PackingRollout> rollout = PackingRollout::Create(*policy);
  ASSERT_TRUE(rollout.ok()) << rollout.status().ToString();
  Result<guidance::EulerSampler> sampler = MakeBaseSampler(*policy);
  ASSERT_TRUE(sampler.ok()) << sampler.status().ToString();
  Result<Order> order = ParseOrder("0123");
  ASSERT_TRUE(order.ok());

  constexpr int kEpisodes = 12;
  int placed = 0;
  std::set<int> first_placed;
  for (int e = 0; e < kEpisodes; ++e) {
    Result<RolloutResult> r =
        rollout->Run(900001, static_cast<std::uint64_t>(e), *order, BaseChunkSource(&*sampler));
    ASSERT_TRUE(r.ok()) << "episode " << e << ": " << r.status().ToString();
    placed += r->score.placed;
    if (!r->final_state.entry_order.empty()) first_placed.insert(r->final_state.entry_order.front());
  }
  EXPECT_GE(placed, (kEpisodes * kNumObjects * 8) / 10)
      << placed << " of " << kEpisodes * kNumObjects << " placed";
  // Order-indifferent: the demos packed in uniformly random order, so the policy starts
  // with different objects on different layouts and noises.
  EXPECT_GE(first_placed.size(), 3u);
}

}  // namespace
}  // namespace traceflow::sim

#endif  // TRACEFLOW_HAVE_MUJOCO
