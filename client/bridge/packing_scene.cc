#include "client/bridge/packing_scene.h"

#include <algorithm>
#include <cmath>
#include <utility>

namespace traceflow::bridge {

PackingScene::PackingScene(SimArm* arm, const mock::PackingTaskConfig& task, std::string prompt)
    : arm_(arm), task_(task), prompt_(std::move(prompt)) {
  mock::VlmFeatureConfig features;
  features.obs_noise = 0.0;  // the file's head inputs are the clean states
  if (Result<mock::VlmStateEncoder> e = mock::VlmStateEncoder::Create(features); e.ok()) encoder_.emplace(std::move(*e));
}

SimArmConfig PackingScene::ArmConfig(const mock::PackingTaskConfig& task) {
  SimArmConfig config;
  config.dof = 2;
  for (int j = 0; j < 2; ++j) {
    config.position_min[j] = -1.0f;
    config.position_max[j] = 1.0f;
    // Twice what a tick of max_speed at 50 Hz needs, so the limit never shapes a normal move.
    config.velocity_max[j] = static_cast<float>(task.max_speed * 50.0 * 2.0);
  }
  config.time_constant_s = 0.003;
  return config;
}

SafetyLimits PackingScene::Limits(const mock::PackingTaskConfig& task) {
  SafetyLimits limits;
  limits.dof = 2;
  limits.mode = ActionMode::kDelta;
  for (int j = 0; j < 2; ++j) {
    limits.position_min[j] = -1.0f;
    limits.position_max[j] = 1.0f;
    limits.max_delta[j] = static_cast<float>(task.max_speed);
  }
  return limits;
}

Status PackingScene::Reset(std::uint64_t seed) {
  if (arm_ == nullptr || arm_->dof() != 2) return Status::InvalidArgument("packing scene: needs a 2-joint SimArm");
  if (Status s = task_.Validate(); !s.ok()) return s;
  const mock::Layout layout = mock::MakeLayout(task_, seed);
  env_ = std::make_unique<mock::PackingEnv>(task_, layout);
  JointVector start{};
  start[0] = static_cast<float>(layout.start.x);
  start[1] = static_cast<float>(layout.start.y);
  arm_->Teleport(start, 0.0f);
  last_position_ = arm_->TrueState().position;
  head_inputs_.clear();
  if (encoder_) head_inputs_.reserve(static_cast<std::size_t>(task_.max_steps + 1) * encoder_->state_dim());
  return Status::Ok();
}

Status PackingScene::Fill(const ArmState& /*arm*/, Observation* observation) {
  if (!env_) return Status::FailedPrecondition("packing scene: Reset first");
  const mock::Observation o = env_->Observe();
  using D = ObservationArray::Dtype;
  auto put2 = [observation](const char* key, mock::Vec2 v) {
    float* p = observation->Array(key, D::kFloat32, {2}).f32.data();
    p[0] = static_cast<float>(v.x);
    p[1] = static_cast<float>(v.y);
  };
  put2("observation/ee", o.ee);
  observation->Array("observation/gripper", D::kFloat32, {1}).f32[0] = static_cast<float>(o.gripper);
  observation->SetInt("observation/held", o.held);
  float* fruit = observation->Array("observation/fruit", D::kFloat32, {mock::kFruitCount, 2}).f32.data();
  float* in_box = observation->Array("observation/in_box", D::kFloat32, {mock::kFruitCount}).f32.data();
  for (int f = 0; f < mock::kFruitCount; ++f) {
    fruit[2 * f] = static_cast<float>(o.fruit[f].x);
    fruit[2 * f + 1] = static_cast<float>(o.fruit[f].y);
    in_box[f] = o.in_box[f] ? 1.0f : 0.0f;
  }
  put2("observation/box", o.box);
  put2("observation/last_move", o.last_move);
  observation->SetInt("observation/step", o.step);
  observation->SetString("prompt", prompt_);
  return Status::Ok();
}

Status PackingScene::AfterTick(const ArmState& /*arm*/, bool row_sent) {
  if (!env_) return Status::FailedPrecondition("packing scene: Reset first");
  if (env_->done()) return Status::Ok();
  if (row_sent && encoder_) {
    const std::size_t at = head_inputs_.size();
    head_inputs_.resize(at + static_cast<std::size_t>(encoder_->state_dim()));  // within the reserve
    encoder_->Encode(env_->Observe(), 0, head_inputs_.data() + at);
  }
  // The scene reads the true arm (a camera would see it), not the possibly stale reading.
  const ArmState truth = arm_->TrueState();
  const float action[mock::kPackingActionDim] = {truth.position[0] - last_position_[0],
                                                 truth.position[1] - last_position_[1], truth.gripper};
  last_position_ = truth.position;
  return env_->Step(action);
}

bool PackingScene::done() const { return env_ && env_->done(); }

mock::EpisodeOutcome PackingScene::outcome() const { return env_ ? env_->Outcome() : mock::EpisodeOutcome{}; }

}  // namespace traceflow::bridge

namespace traceflow::bridge {

Status PackingSceneCamera::Capture(Image* image) {
  if (height_ < 1 || width_ < 1) return Status::InvalidArgument("scene camera: size must be >= 1");
  const mock::PackingEnv* env = scene_->env();
  if (env == nullptr) return Status::Unavailable("scene camera: the scene has no episode yet (Reset first)");
  const mock::Observation o = env->Observe();
  const mock::PackingTaskConfig& task = scene_->task();
  image->height = height_;
  image->width = width_;
  image->channels = 3;
  image->pixels.assign(static_cast<std::size_t>(height_) * width_ * 3, 60);  // the table: dark grey
  // Table units → pixels: [−1, 1] spans the height; y points up.
  const double scale = 0.5 * height_;
  const double cx = 0.5 * width_, cy = 0.5 * height_;
  auto put = [&](int px, int py, std::uint8_t r, std::uint8_t g, std::uint8_t b) {
    if (px < 0 || py < 0 || px >= width_ || py >= height_) return;
    std::uint8_t* p = &image->pixels[(static_cast<std::size_t>(py) * width_ + px) * 3];
    p[0] = r;
    p[1] = g;
    p[2] = b;
  };
  // Fills the pixels whose centre is within [r_in, r_out] of (x, y) (square: max norm).
  auto shape = [&](double x, double y, double r_in, double r_out, bool square, std::uint8_t r, std::uint8_t g,
                   std::uint8_t b) {
    const double px = cx + x * scale, py = cy - y * scale, ro = r_out * scale, ri = r_in * scale;
    for (int yy = static_cast<int>(py - ro) - 1; yy <= static_cast<int>(py + ro) + 1; ++yy) {
      for (int xx = static_cast<int>(px - ro) - 1; xx <= static_cast<int>(px + ro) + 1; ++xx) {
        const double dx = xx + 0.5 - px, dy = yy + 0.5 - py;
        const double d = square ? std::max(std::fabs(dx), std::fabs(dy)) : std::sqrt(dx * dx + dy * dy);
        if (d <= ro && d >= ri) put(xx, yy, r, g, b);
      }
    }
  };
  shape(o.box.x, o.box.y, 0.0, task.box_radius, true, 40, 70, 200);
  static constexpr std::uint8_t kFruitColour[mock::kFruitCount][3] = {{220, 40, 40}, {40, 200, 60}, {230, 210, 40}};
  const double fruit_r = std::max(0.03, 0.75 * task.grasp_radius);
  for (int i = 0; i < mock::kFruitCount; ++i) {
    const auto& c = kFruitColour[i];
    const mock::Vec2 at = o.held == i ? o.ee : o.fruit[static_cast<std::size_t>(i)];
    shape(at.x, at.y, 0.0, fruit_r, false, c[0], c[1], c[2]);
  }
  const bool closed = o.gripper > 0.5;
  shape(o.ee.x, o.ee.y, closed ? 0.0 : 0.035, 0.05, false, 250, 250, 250);
  return Status::Ok();
}

}  // namespace traceflow::bridge
