#include "sim/packing_mock/packing_task.h"

#include <algorithm>
#include <cmath>
#include <numbers>

#include "sim/packing_mock/random.h"

namespace traceflow::mock {
namespace {

// The order the task asks for. Read by ScoreEpisode and NextFruitInCorrectOrder only.
constexpr std::array<int, kFruitCount> kCorrectOrder = {0, 1, 2};

double Distance(Vec2 a, Vec2 b) { return std::hypot(a.x - b.x, a.y - b.y); }

}  // namespace

Status PackingTaskConfig::Validate() const {
  if (horizon < 1) return Status::InvalidArgument("packing task: horizon must be >= 1");
  if (n_exec < 1 || n_exec > horizon)
    return Status::InvalidArgument("packing task: n_exec must be in [1, horizon]");
  if (max_steps < 1) return Status::InvalidArgument("packing task: max_steps must be >= 1");
  if (!(max_speed > 0.0) || !(slot_radius > 0.0) || !(grasp_radius > 0.0) || !(box_radius > 0.0)) {
    return Status::InvalidArgument("packing task: speeds and radii must be > 0");
  }
  if (slot_jitter < 0.0 || box_jitter < 0.0 || start_jitter < 0.0) {
    return Status::InvalidArgument("packing task: jitters must be >= 0");
  }
  return Status::Ok();
}

Layout MakeLayout(const PackingTaskConfig& config, std::uint64_t seed) {
  Rng rng(DeriveSeed({seed, 0x1A7u}));
  Layout layout;
  const Vec2 nominal_box{0.0, -0.25};
  layout.box = {nominal_box.x + rng.Uniform(-config.box_jitter, config.box_jitter),
                nominal_box.y + rng.Uniform(-config.box_jitter, config.box_jitter)};
  std::array<int, kFruitCount> slot = {0, 1, 2};
  for (int i = kFruitCount - 1; i > 0; --i) std::swap(slot[i], slot[rng.UniformInt(i + 1)]);  // Fisher-Yates
  for (int f = 0; f < kFruitCount; ++f) {
    // Slot 0 is the leftmost: the largest angle.
    const double angle = config.slot_angles_deg[kFruitCount - 1 - slot[f]] * std::numbers::pi / 180.0;
    layout.slot_of_fruit[f] = slot[f];
    layout.fruit[f] = {nominal_box.x + config.slot_radius * std::cos(angle) +
                           rng.Uniform(-config.slot_jitter, config.slot_jitter),
                       nominal_box.y + config.slot_radius * std::sin(angle) +
                           rng.Uniform(-config.slot_jitter, config.slot_jitter)};
  }
  layout.start = {layout.box.x + rng.Uniform(-config.start_jitter, config.start_jitter),
                  layout.box.y + rng.Uniform(-config.start_jitter, config.start_jitter)};
  return layout;
}

int PermutationIndex(const Layout& layout) {
  // Lehmer code of slot_of_fruit.
  const auto& p = layout.slot_of_fruit;
  int index = 0;
  for (int i = 0; i < kFruitCount; ++i) {
    int smaller = 0;
    for (int j = i + 1; j < kFruitCount; ++j) smaller += p[j] < p[i] ? 1 : 0;
    index = index * (kFruitCount - i) + smaller;
  }
  return index;
}

EpisodeOutcome ScoreEpisode(const std::vector<int>& packed, int steps) {
  EpisodeOutcome out;
  out.packed = packed;
  out.steps = steps;
  out.stages = static_cast<int>(packed.size());
  bool in_order = true;
  for (std::size_t i = 0; i < packed.size(); ++i) in_order = in_order && packed[i] == kCorrectOrder[i];
  out.wrong_sequence = !in_order;
  out.success = in_order && packed.size() == kCorrectOrder.size();
  return out;
}

int NextFruitInCorrectOrder(const std::array<bool, kFruitCount>& in_box) {
  for (int f : kCorrectOrder) {
    if (!in_box[f]) return f;
  }
  return -1;
}

PackingEnv::PackingEnv(const PackingTaskConfig& config, const Layout& layout)
    : config_(config), layout_(layout), ee_(layout.start), fruit_(layout.fruit) {}

Observation PackingEnv::Observe() const {
  Observation o;
  o.ee = ee_;
  o.gripper = gripper_;
  o.held = held_;
  o.fruit = fruit_;
  o.in_box = in_box_;
  o.box = layout_.box;
  o.last_move = last_move_;
  o.step = steps_;
  return o;
}

bool PackingEnv::done() const {
  return steps_ >= config_.max_steps || std::all_of(in_box_.begin(), in_box_.end(), [](bool b) { return b; });
}

Status PackingEnv::Step(const float* action) {
  for (int i = 0; i < kPackingActionDim; ++i) {
    if (!std::isfinite(action[i])) return Status::InvalidArgument("PackingEnv: action holds NaN/Inf");
  }
  if (done()) return Status::FailedPrecondition("PackingEnv: the episode is done");
  const double v = config_.max_speed;
  const Vec2 move{std::clamp(static_cast<double>(action[0]), -v, v),
                  std::clamp(static_cast<double>(action[1]), -v, v)};
  ee_ = {std::clamp(ee_.x + move.x, -1.0, 1.0), std::clamp(ee_.y + move.y, -1.0, 1.0)};
  last_move_ = move;
  gripper_ = std::clamp(static_cast<double>(action[2]), 0.0, 1.0);
  const bool closed = gripper_ > 0.5;
  if (held_ >= 0) {
    fruit_[held_] = ee_;
    if (!closed) {
      if (Distance(ee_, layout_.box) <= config_.box_radius) {
        in_box_[held_] = true;
        fruit_[held_] = layout_.box;
        packed_.push_back(held_);
      }
      held_ = -1;  // released: into the box, or dropped where it is
    }
  } else if (closed) {
    int best = -1;
    double best_d = config_.grasp_radius;
    for (int f = 0; f < kFruitCount; ++f) {
      const double d = Distance(ee_, fruit_[f]);
      if (!in_box_[f] && d <= best_d) {
        best = f;
        best_d = d;
      }
    }
    if (best >= 0) {
      held_ = best;
      fruit_[best] = ee_;
    }
  }
  ++steps_;
  return Status::Ok();
}

}  // namespace traceflow::mock
