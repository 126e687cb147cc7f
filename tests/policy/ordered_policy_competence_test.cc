// The shipped mostly-ordered base policy (sim/training/make_ordered_weights.sh) does what the
// paper's regime needs (issue 24): in the regions layouts it was trained in, it is
// competent, it packs in the task's order in a good share of the episodes, and its wrong
// orders include the demonstrators' swap of stages 2 and 3 (0213). Closed-loop Base
// episodes on the held-out run seed 900001, regions J = 3 cm around pack-0123's nominal
// scene. Measured here (RelWithDebInfo): 53 of 64 placed, 11 in order, 2 swapped; the bars
// leave room below that (the sanitizer build's arithmetic may take other paths), and an
// order-indifferent policy (in order ~1 time in 24) or an always-ordered one fails them.
#include "sim/policy/packing_rollout.h"

#ifdef TRACEFLOW_HAVE_MUJOCO

#include <cstdio>
#include <string>

#include <gtest/gtest.h>

namespace traceflow::sim {
namespace {

const std::string kPolicy = std::string(TRACEFLOW_SOURCE_DIR) + "/sim/policy/weights/ordered_policy.safetensors";

TEST(OrderedPolicyCompetence, PacksMostlyInOrderAndErrsBySwappingStagesTwoAndThree) {
  Result<FlowPolicy> policy = FlowPolicy::Load(kPolicy);
  ASSERT_TRUE(policy.ok()) << policy.status().ToString();
  const Order task{0, 1, 2, 3};
  RolloutConfig config;
  config.layout = RegionsLayout(task, 0.03);
  Result<PackingRollout> rollout = PackingRollout::Create(*policy, config);
  ASSERT_TRUE(rollout.ok()) << rollout.status().ToString();
  Result<guidance::EulerSampler> sampler = MakeBaseSampler(*policy, config);
  ASSERT_TRUE(sampler.ok()) << sampler.status().ToString();

  constexpr int kEpisodes = 16;
  int placed = 0, in_order = 0, swapped = 0;
  for (int e = 0; e < kEpisodes; ++e) {
    Result<RolloutResult> r = rollout->Run(900001, static_cast<std::uint64_t>(e), task, BaseChunkSource(&*sampler));
    ASSERT_TRUE(r.ok()) << "episode " << e << ": " << r.status().ToString();
    placed += r->score.placed;
    const std::vector<int>& entry = r->final_state.entry_order;
    if (r->score.success) ++in_order;
    // The swap: the task's first object, then its third (0213 and its unfinished prefixes).
    if (entry.size() >= 2 && entry[0] == 0 && entry[1] == 2) ++swapped;
  }
  EXPECT_GE(placed, (kEpisodes * kNumObjects * 7) / 10) << placed << " of " << kEpisodes * kNumObjects << " placed";
  // Mostly ordered, but not always: guidance has wrong orders to fix.
  EXPECT_GE(in_order, kEpisodes / 4) << in_order << " of " << kEpisodes << " in order";
  EXPECT_LE(in_order, kEpisodes - 2) << in_order << " of " << kEpisodes << " in order";
  // The demonstrators' swap is among its errors (on 60 DEV episodes it is 15 of the 22 wrong
  // orders, docs/mujoco-policy.md; 16 episodes are too few to bound the share tightly).
  EXPECT_GE(swapped, 1) << swapped << " swaps";
  std::printf("ordered base on run seed 900001: %d of %d placed, %d in order, %d swapped\n", placed,
              kEpisodes * kNumObjects, in_order, swapped);
}

}  // namespace
}  // namespace traceflow::sim

#endif  // TRACEFLOW_HAVE_MUJOCO
