#include "client/bridge/packing_scene.h"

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
