#include "client/bridge/sim_arm.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <string>

namespace traceflow::bridge {

double SteadySeconds() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

Status SimArmConfig::Validate() const {
  if (dof < 1 || dof > kMaxJoints) return Status::InvalidArgument("sim arm: dof out of range: " + std::to_string(dof));
  for (int j = 0; j < dof; ++j) {
    const std::string joint = "sim arm: joint " + std::to_string(j);
    if (!std::isfinite(position_min[j]) || !std::isfinite(position_max[j]) || !std::isfinite(velocity_max[j]) ||
        !std::isfinite(home[j])) {
      return Status::InvalidArgument(joint + ": values must be finite");
    }
    if (!(position_min[j] < position_max[j])) return Status::InvalidArgument(joint + ": position_min >= position_max");
    if (!(velocity_max[j] > 0.0f)) return Status::InvalidArgument(joint + ": velocity_max must be > 0");
    if (home[j] < position_min[j] || home[j] > position_max[j]) return Status::InvalidArgument(joint + ": home out of limits");
  }
  if (!(time_constant_s > 0.0) || !(command_latency_s >= 0.0) || !(gripper_velocity_max > 0.0)) {
    return Status::InvalidArgument("sim arm: time_constant_s and gripper_velocity_max must be > 0, latency >= 0");
  }
  return Status::Ok();
}

Result<std::unique_ptr<SimArm>> SimArm::Create(const SimArmConfig& config, SimClock clock) {
  if (Status s = config.Validate(); !s.ok()) return s;
  return std::make_unique<SimArm>(config, std::move(clock));
}

SimArm::SimArm(const SimArmConfig& config, SimClock clock)
    : config_(config), clock_(std::move(clock)), rng_(faults_.seed) {
  time_ = clock_();
  state_.position = config_.home;
  state_.timestamp_s = time_;
  target_.position = config_.home;
}

void SimArm::AdvanceLocked(double now) {
  constexpr double kMaxStep = 0.001;
  while (time_ < now) {
    const double dt = std::min(kMaxStep, now - time_);
    const double t_end = time_ + dt;
    if (pending_at_ >= 0.0 && pending_at_ <= t_end) {
      target_ = pending_;
      pending_at_ = -1.0;
    }
    const double gain = 1.0 - std::exp(-dt / config_.time_constant_s);
    for (int j = 0; j < config_.dof; ++j) {
      float step = 0.0f;
      if (!damping_ && j != faults_.stuck_joint) {
        step = static_cast<float>((target_.position[j] - state_.position[j]) * gain);
        const float vmax = static_cast<float>(config_.velocity_max[j] * dt);
        step = std::clamp(step, -vmax, vmax);
      }
      const float next = std::clamp(state_.position[j] + step, config_.position_min[j], config_.position_max[j]);
      state_.velocity[j] = static_cast<float>((next - state_.position[j]) / dt);
      state_.position[j] = next;
    }
    if (!damping_) {
      float step = static_cast<float>((target_.gripper - state_.gripper) * gain);
      const float gmax = static_cast<float>(config_.gripper_velocity_max * dt);
      state_.gripper = std::clamp(state_.gripper + std::clamp(step, -gmax, gmax), 0.0f, 1.0f);
    }
    time_ = t_end;
  }
  state_.timestamp_s = time_;
}

Status SimArm::ReadState(ArmState* state) {
  std::lock_guard<std::mutex> lock(mu_);
  AdvanceLocked(clock_());
  if (faults_.stale_state) {
    if (!stale_captured_) {
      stale_reading_ = state_;
      stale_captured_ = true;
    }
    *state = stale_reading_;
  } else {
    *state = state_;
  }
  return Status::Ok();
}

Status SimArm::SendCommand(const JointCommand& command) {
  std::lock_guard<std::mutex> lock(mu_);
  const double now = clock_();
  AdvanceLocked(now);
  if (damping_) return Status::FailedPrecondition("sim arm: damping; GoHome first");
  ++received_;
  if (faults_.drop_command_probability > 0.0 &&
      std::uniform_real_distribution<double>(0.0, 1.0)(rng_) < faults_.drop_command_probability) {
    ++dropped_;
    return Status::Ok();  // lost on the bus: the sender cannot tell
  }
  if (config_.command_latency_s <= 0.0) {
    target_ = command;
  } else {
    pending_ = command;
    pending_at_ = now + config_.command_latency_s;
  }
  return Status::Ok();
}

Status SimArm::Hold() {
  std::lock_guard<std::mutex> lock(mu_);
  AdvanceLocked(clock_());
  if (damping_) return Status::FailedPrecondition("sim arm: damping; GoHome first");
  return Status::Ok();  // the target stays: the arm converges to it and stays there
}

Status SimArm::Damp() {
  std::lock_guard<std::mutex> lock(mu_);
  AdvanceLocked(clock_());
  damping_ = true;
  pending_at_ = -1.0;
  return Status::Ok();
}

Status SimArm::GoHome() {
  std::lock_guard<std::mutex> lock(mu_);
  AdvanceLocked(clock_());
  damping_ = false;
  pending_at_ = -1.0;
  target_.position = config_.home;
  target_.gripper = 0.0f;
  return Status::Ok();
}

void SimArm::Teleport(const JointVector& position, float gripper) {
  std::lock_guard<std::mutex> lock(mu_);
  AdvanceLocked(clock_());
  for (int j = 0; j < config_.dof; ++j) {
    state_.position[j] = std::clamp(position[j], config_.position_min[j], config_.position_max[j]);
    state_.velocity[j] = 0.0f;
  }
  state_.gripper = std::clamp(gripper, 0.0f, 1.0f);
  target_.position = state_.position;
  target_.gripper = state_.gripper;
  pending_at_ = -1.0;
  damping_ = false;
  stale_captured_ = false;
}

void SimArm::SetFaults(const SimFaults& faults) {
  std::lock_guard<std::mutex> lock(mu_);
  AdvanceLocked(clock_());
  if (faults.seed != faults_.seed) rng_.seed(faults.seed);
  faults_ = faults;
  if (!faults_.stale_state) stale_captured_ = false;
}

bool SimArm::damping() const {
  std::lock_guard<std::mutex> lock(mu_);
  return damping_;
}
std::int64_t SimArm::commands_received() const {
  std::lock_guard<std::mutex> lock(mu_);
  return received_;
}
std::int64_t SimArm::commands_dropped() const {
  std::lock_guard<std::mutex> lock(mu_);
  return dropped_;
}

ArmState SimArm::TrueState() {
  std::lock_guard<std::mutex> lock(mu_);
  AdvanceLocked(clock_());
  return state_;
}

}  // namespace traceflow::bridge
