#include "sim/packing_mock/packing_policy.h"

#include <algorithm>
#include <cmath>

#include "sim/packing_mock/random.h"

namespace traceflow::mock {

guidance::NormStats PackingNormStats(const PackingTaskConfig& config) {
  guidance::NormStats stats;
  const float v = static_cast<float>(config.max_speed);
  stats.mean = {0.0f, 0.0f, 0.5f};
  stats.std = {v, v, 0.5f};
  return stats;
}

Result<guidance::Normalizer> PackingNormalizer(const PackingTaskConfig& config) {
  const guidance::NormStats stats = PackingNormStats(config);
  return guidance::Normalizer::ZScore(stats.mean, stats.std, kPackingActionDim);
}

void PlanCarry(const PackingTaskConfig& config, Vec2 from, Vec2 to, float before, float after, float* chunk) {
  Vec2 p = from;
  bool arrived = false;
  for (int i = 0; i < config.horizon; ++i) {
    float* a = chunk + static_cast<std::size_t>(i) * kPackingActionDim;
    const double dx = to.x - p.x;
    const double dy = to.y - p.y;
    const double dist = std::hypot(dx, dy);
    const double scale = dist > config.max_speed ? config.max_speed / dist : 1.0;
    a[0] = static_cast<float>(dx * scale);
    a[1] = static_cast<float>(dy * scale);
    p = {p.x + dx * scale, p.y + dy * scale};
    arrived = arrived || scale == 1.0;
    a[2] = arrived ? after : before;
  }
}

Result<MixturePolicy> BasePolicyAt(const PackingTaskConfig& config, const BasePolicyConfig& policy,
                                   const Observation& obs, const guidance::Normalizer& normalizer) {
  const int h = config.horizon;
  std::vector<MixtureComponent> components;
  std::vector<float> plan(static_cast<std::size_t>(h) * kPackingActionDim);
  const auto add = [&](double weight) -> Status {
    MixtureComponent c;
    c.mean.resize(plan.size());
    TF_RETURN_IF_ERROR(normalizer.Normalize(plan.data(), static_cast<std::size_t>(h), c.mean.data()));
    c.weight = weight;
    c.stddev = policy.component_std;
    components.push_back(std::move(c));
    return Status::Ok();
  };
  if (obs.held >= 0) {
    PlanCarry(config, obs.ee, obs.box, 1.0f, 0.0f, plan.data());
    TF_RETURN_IF_ERROR(add(1.0));
  } else {
    const double speed = std::hypot(obs.last_move.x, obs.last_move.y);
    const bool moving = speed > policy.moving_threshold * config.max_speed;
    // Log-weights first, so that a large gain cannot overflow.
    std::vector<double> logw;
    std::vector<int> fruits;
    for (int f = 0; f < kFruitCount; ++f) {
      if (obs.in_box[f]) continue;
      double lw = 0.0;
      if (policy.distance_scale > 0.0) {
        lw -= std::hypot(obs.fruit[f].x - obs.ee.x, obs.fruit[f].y - obs.ee.y) / policy.distance_scale;
      }
      if (moving) {
        const double dx = obs.fruit[f].x - obs.ee.x;
        const double dy = obs.fruit[f].y - obs.ee.y;
        const double dist = std::hypot(dx, dy);
        const double cosine =
            dist > 1e-9 ? (dx * obs.last_move.x + dy * obs.last_move.y) / (dist * speed) : 1.0;
        lw += policy.heading_gain * cosine;
      }
      logw.push_back(lw);
      fruits.push_back(f);
    }
    if (fruits.empty()) return Status::FailedPrecondition("BasePolicyAt: every fruit is in the box");
    const double top = *std::max_element(logw.begin(), logw.end());
    for (std::size_t i = 0; i < fruits.size(); ++i) {
      PlanCarry(config, obs.ee, obs.fruit[fruits[i]], 0.0f, 1.0f, plan.data());
      TF_RETURN_IF_ERROR(add(std::exp(logw[i] - top)));
    }
  }
  return MixturePolicy::Create(std::move(components), plan.size());
}

Result<Demonstration> RunExpert(const PackingTaskConfig& config, const ExpertConfig& expert,
                                const Layout& layout, const VlmStateEncoder& encoder, std::uint64_t seed) {
  TF_RETURN_IF_ERROR(config.Validate());
  PackingEnv env(config, layout);
  Demonstration demo;
  demo.layout = layout;
  Rng rng(DeriveSeed({seed, 0xE7u}));
  std::vector<float> plan(static_cast<std::size_t>(config.horizon) * kPackingActionDim);
  std::vector<float> state(static_cast<std::size_t>(encoder.state_dim()));
  while (!env.done()) {
    const Observation obs = env.Observe();
    encoder.Encode(obs, DeriveSeed({seed, 0x0B5u, static_cast<std::uint64_t>(obs.step)}), state.data());
    if (obs.held >= 0) {
      PlanCarry(config, obs.ee, obs.box, 1.0f, 0.0f, plan.data());
    } else {
      const int next = NextFruitInCorrectOrder(obs.in_box);
      PlanCarry(config, obs.ee, obs.fruit[next], 0.0f, 1.0f, plan.data());
    }
    const double v = config.max_speed;
    float action[kPackingActionDim] = {
        static_cast<float>(std::clamp(plan[0] + expert.action_noise * v * rng.Normal(), -v, v)),
        static_cast<float>(std::clamp(plan[1] + expert.action_noise * v * rng.Normal(), -v, v)), plan[2]};
    TF_RETURN_IF_ERROR(env.Step(action));
    demo.states.insert(demo.states.end(), state.begin(), state.end());
    demo.actions.insert(demo.actions.end(), action, action + kPackingActionDim);
    demo.gripper.push_back(action[2]);
  }
  demo.outcome = env.Outcome();
  return demo;
}

}  // namespace traceflow::mock
