// Tests of the simulated ordered-packing task: the scripted expert, the base policy's
// order errors, determinism, and that retrieval over the expert's keys finds traces of the
// same stage and target slot.
#include "sim/packing_mock/packing_task.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <map>
#include <numeric>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "bank/retrieval_head.h"
#include "guidance/euler_sampler.h"
#include "sim/packing_mock/packing_policy.h"
#include "sim/packing_mock/random.h"
#include "sim/packing_mock/vlm_features.h"

namespace traceflow::mock {
namespace {

VlmStateEncoder Encoder() {
  auto e = VlmStateEncoder::Create(VlmFeatureConfig{});
  EXPECT_TRUE(e.ok()) << e.status().ToString();
  return std::move(e).value();
}

// Runs the base policy (unguided Euler sampling) for one episode.
EpisodeOutcome RunBase(const PackingTaskConfig& task, std::uint64_t seed) {
  const Layout layout = MakeLayout(task, seed);
  PackingEnv env(task, layout);
  auto normalizer = PackingNormalizer(task);
  EXPECT_TRUE(normalizer.ok());
  const guidance::ChunkShape shape{task.horizon, kPackingActionDim, kPackingActionDim};
  auto sampler = guidance::EulerSampler::Create(guidance::GuidanceConfig{}, shape);
  EXPECT_TRUE(sampler.ok());
  std::vector<float> noise(shape.size()), chunk(shape.size()), robot(shape.size());
  for (std::uint64_t q = 0; !env.done(); ++q) {
    auto policy = BasePolicyAt(task, BasePolicyConfig{}, env.Observe(), *normalizer);
    EXPECT_TRUE(policy.ok()) << policy.status().ToString();
    Rng rng(DeriveSeed({seed, q}));
    for (float& x : noise) x = static_cast<float>(rng.Normal());
    EXPECT_TRUE(sampler->Sample(policy->AsVelocityFn(), noise.data(), nullptr, chunk.data(), nullptr).ok());
    EXPECT_TRUE(
        normalizer->Unnormalize(chunk.data(), static_cast<std::size_t>(task.horizon), robot.data()).ok());
    for (int i = 0; i < task.n_exec && !env.done(); ++i) {
      EXPECT_TRUE(env.Step(robot.data() + i * kPackingActionDim).ok());
    }
  }
  return env.Outcome();
}

TEST(PackingTask, ScoreEpisodeFollowsThePaperMetrics) {
  EXPECT_TRUE(ScoreEpisode({0, 1, 2}, 80).success);
  EXPECT_FALSE(ScoreEpisode({0, 1, 2}, 80).wrong_sequence);
  EXPECT_FALSE(ScoreEpisode({0, 1}, 120).success);  // timed out, no error so far
  EXPECT_FALSE(ScoreEpisode({0, 1}, 120).wrong_sequence);
  EXPECT_EQ(ScoreEpisode({0, 1}, 120).stages, 2);
  EXPECT_TRUE(ScoreEpisode({1}, 120).wrong_sequence);
  EXPECT_TRUE(ScoreEpisode({0, 2, 1}, 90).wrong_sequence);
  EXPECT_EQ(ScoreEpisode({0, 2, 1}, 90).stages, 3);  // CSR is order-insensitive
  EXPECT_FALSE(ScoreEpisode({}, 120).wrong_sequence);
}

TEST(PackingTask, LayoutsCoverEveryPermutationAndAreDeterministic) {
  const PackingTaskConfig task;
  std::map<int, int> count;
  for (std::uint64_t s = 0; s < 600; ++s) {
    const Layout a = MakeLayout(task, s);
    const Layout b = MakeLayout(task, s);
    EXPECT_EQ(a.slot_of_fruit, b.slot_of_fruit);
    EXPECT_EQ(a.fruit[0].x, b.fruit[0].x);
    ++count[PermutationIndex(a)];
  }
  ASSERT_EQ(count.size(), 6u);
  for (const auto& [perm, n] : count) EXPECT_GT(n, 60) << "permutation " << perm;
}

TEST(PackingTask, GraspReleaseAndDrop) {
  PackingTaskConfig task;
  const Layout layout = MakeLayout(task, 3);
  PackingEnv env(task, layout);
  // Walk to fruit 2 (any fruit: the env itself does not care about the order) and grasp.
  std::vector<float> plan(static_cast<std::size_t>(task.horizon) * kPackingActionDim);
  for (int guard = 0; env.Observe().held < 0 && guard < 40; ++guard) {
    PlanCarry(task, env.Observe().ee, env.Observe().fruit[2], 0.0f, 1.0f, plan.data());
    ASSERT_TRUE(env.Step(plan.data()).ok());
  }
  ASSERT_EQ(env.Observe().held, 2);
  // Release outside the box: the fruit drops where it is, not into the box.
  const float open[3] = {0.0f, 0.0f, 0.0f};
  ASSERT_TRUE(env.Step(open).ok());
  EXPECT_EQ(env.Observe().held, -1);
  EXPECT_FALSE(env.Observe().in_box[2]);
  EXPECT_TRUE(env.Outcome().packed.empty());
  const float bad[3] = {NAN, 0.0f, 0.0f};
  EXPECT_EQ(env.Step(bad).code(), StatusCode::kInvalidArgument);
}

TEST(PackingTask, ExpertAlwaysSucceedsOn50Seeds) {
  const PackingTaskConfig task;
  const VlmStateEncoder encoder = Encoder();
  for (std::uint64_t s = 0; s < 50; ++s) {
    auto demo = RunExpert(task, ExpertConfig{}, MakeLayout(task, s), encoder, s);
    ASSERT_TRUE(demo.ok()) << demo.status().ToString();
    EXPECT_TRUE(demo->outcome.success) << "seed " << s;
    EXPECT_FALSE(demo->outcome.wrong_sequence);
    EXPECT_LT(demo->length(), task.max_steps);
    EXPECT_EQ(demo->states.size(), static_cast<std::size_t>(demo->length() * encoder.state_dim()));
    EXPECT_EQ(demo->actions.size(), static_cast<std::size_t>(demo->length() * kPackingActionDim));
  }
}

TEST(PackingTask, BasePolicyIsGoodAtGeometryAndBadAtOrder) {
  const PackingTaskConfig task;
  int ws = 0, tsr = 0, stages = 0;
  constexpr int kEpisodes = 200;
  for (int e = 0; e < kEpisodes; ++e) {
    const EpisodeOutcome out = RunBase(task, 1000 + e);
    ws += out.wrong_sequence ? 1 : 0;
    tsr += out.success ? 1 : 0;
    stages += out.stages;
  }
  std::printf("base policy over %d episodes: TSR %d, WS %d, CSR %d/%d\n", kEpisodes, tsr, ws, stages,
              3 * kEpisodes);
  // Uniform at the two ordering decisions: P(in order) = 1/3 · 1/2.
  EXPECT_GT(ws, kEpisodes / 2);
  EXPECT_GT(tsr, kEpisodes / 20);
  EXPECT_GT(stages, 3 * kEpisodes * 9 / 10);  // it packs nearly everything, in some order
}

TEST(PackingTask, BasePolicyWeightsIgnoreTheOrder) {
  // At a decision (standing still) the modes are equally likely whatever the layout.
  const PackingTaskConfig task;
  auto normalizer = PackingNormalizer(task);
  ASSERT_TRUE(normalizer.ok());
  for (std::uint64_t s = 0; s < 20; ++s) {
    PackingEnv env(task, MakeLayout(task, s));
    auto policy = BasePolicyAt(task, BasePolicyConfig{}, env.Observe(), *normalizer);
    ASSERT_TRUE(policy.ok());
    ASSERT_EQ(policy->size(), 3u);
    for (std::size_t k = 0; k < 3; ++k) EXPECT_NEAR(policy->component(k).weight, 1.0 / 3.0, 1e-12);
  }
}

TEST(PackingTask, EpisodesAreDeterministicPerSeed) {
  const PackingTaskConfig task;
  for (std::uint64_t s : {5u, 6u, 7u}) {
    const EpisodeOutcome a = RunBase(task, s);
    const EpisodeOutcome b = RunBase(task, s);
    EXPECT_EQ(a.packed, b.packed);
    EXPECT_EQ(a.steps, b.steps);
  }
  const VlmStateEncoder encoder = Encoder();
  auto d1 = RunExpert(task, ExpertConfig{}, MakeLayout(task, 9), encoder, 9);
  auto d2 = RunExpert(task, ExpertConfig{}, MakeLayout(task, 9), encoder, 9);
  ASSERT_TRUE(d1.ok() && d2.ok());
  EXPECT_EQ(d1->actions, d2->actions);
  EXPECT_EQ(d1->states, d2->states);
}

// The stage of an observation: 2 per packed fruit, +1 while holding.
int Stage(const Observation& o) {
  int packed = 0;
  for (bool b : o.in_box) packed += b ? 1 : 0;
  return 2 * packed + (o.held >= 0 ? 1 : 0);
}

// Where the correct next move goes: the box (-1) while holding, else the slot of the next
// fruit in order. Two states with the same target call for the same window direction.
int Target(const Observation& o, const Layout& layout) {
  if (o.held >= 0) return -1;
  const int next = NextFruitInCorrectOrder(o.in_box);
  return next < 0 ? -2 : layout.slot_of_fruit[next];
}

TEST(PackingTask, RetrievalFindsTracesOfTheSameTargetAndStage) {
  const PackingTaskConfig task;
  const VlmStateEncoder encoder = Encoder();
  const std::string path =
      (std::filesystem::temp_directory_path() / "traceflow_mock_head_test.safetensors").string();
  ASSERT_TRUE(WriteRandomHead(path, RandomHeadConfig{}).ok());
  auto head = bank::RetrievalHead::Load(path);
  ASSERT_TRUE(head.ok()) << head.status().ToString();
  std::filesystem::remove(path);
  const int key_dim = head->output_dim();

  // 120 expert traces: tokens of every step, with the permutation and stage of each step.
  struct Step {
    std::vector<float> key;
    int stage;
    int target;
  };
  std::vector<std::vector<Step>> traces;
  std::vector<int> perm;
  for (std::uint64_t s = 0; s < 120; ++s) {
    const Layout layout = MakeLayout(task, 5000 + s);
    auto demo = RunExpert(task, ExpertConfig{}, layout, encoder, 5000 + s);
    ASSERT_TRUE(demo.ok());
    // Replay to know the stage of each step (the test may look; the evaluator does not).
    PackingEnv env(task, layout);
    std::vector<Step> steps;
    for (int i = 0; i < demo->length(); ++i) {
      Step st;
      st.key.resize(static_cast<std::size_t>(key_dim));
      ASSERT_TRUE(
          head->Apply(demo->states.data() + static_cast<std::size_t>(i) * encoder.state_dim(), st.key.data())
              .ok());
      st.stage = Stage(env.Observe());
      st.target = Target(env.Observe(), layout);
      ASSERT_TRUE(env.Step(demo->actions.data() + i * kPackingActionDim).ok());
      steps.push_back(std::move(st));
    }
    traces.push_back(std::move(steps));
    perm.push_back(PermutationIndex(layout));
  }
  // Queries: decision states of fresh layouts (start, and after each packed fruit).
  int same = 0, same_perm = 0, total = 0;
  std::vector<float> state(static_cast<std::size_t>(encoder.state_dim())),
      token(static_cast<std::size_t>(key_dim));
  for (std::uint64_t s = 0; s < 60; ++s) {
    const Layout layout = MakeLayout(task, 9000 + s);
    auto demo = RunExpert(task, ExpertConfig{}, layout, encoder, 9000 + s);
    ASSERT_TRUE(demo.ok());
    PackingEnv env(task, layout);
    for (int i = 0; i < demo->length(); i += 7) {
      while (env.steps() < i)
        ASSERT_TRUE(env.Step(demo->actions.data() + env.steps() * kPackingActionDim).ok());
      const Observation obs = env.Observe();
      encoder.Encode(obs, DeriveSeed({s, static_cast<std::uint64_t>(i), 77}), state.data());
      ASSERT_TRUE(head->Apply(state.data(), token.data()).ok());
      // Best anchor (every 5th step) per trace, then the top 16 traces.
      std::vector<std::pair<float, std::size_t>> best;  // similarity, trace
      std::vector<int> best_stage(traces.size()), best_target(traces.size());
      for (std::size_t t = 0; t < traces.size(); ++t) {
        float top = -2.0f;
        for (std::size_t k = 0; k < traces[t].size(); k += 5) {
          const float sim = std::inner_product(token.begin(), token.end(), traces[t][k].key.begin(), 0.0f);
          if (sim > top) {
            top = sim;
            best_stage[t] = traces[t][k].stage;
            best_target[t] = traces[t][k].target;
          }
        }
        best.push_back({top, t});
      }
      std::partial_sort(best.begin(), best.begin() + 16, best.end(), std::greater<>());
      for (int k = 0; k < 16; ++k) {
        const std::size_t t = best[static_cast<std::size_t>(k)].second;
        same += best_target[t] == Target(obs, layout) && best_stage[t] == Stage(obs) ? 1 : 0;
        same_perm += perm[t] == PermutationIndex(layout) ? 1 : 0;
        ++total;
      }
    }
  }
  const double purity = static_cast<double>(same) / total;
  std::printf(
      "retrieval purity among the top 16: %.3f same stage and target slot, %.3f same permutation (%d)\n",
      purity, static_cast<double>(same_perm) / total, total);
  EXPECT_GT(purity, 0.9);
}

}  // namespace
}  // namespace traceflow::mock
