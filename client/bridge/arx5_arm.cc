#include "client/bridge/arx5_arm.h"

#include <algorithm>
#include <atomic>
#include <cctype>
#include <cmath>
#include <exception>
#include <mutex>

#include "app/joint_controller.h"  // arx5-sdk (or the test double)

namespace traceflow::bridge {

Status Arx5ArmConfig::Validate() const {
  if (model != "X5" && model != "L5") {
    return Status::InvalidArgument("arx5: model must be \"X5\" or \"L5\" (no default: a wrong model is dangerous), got \"" +
                                   model + "\"");
  }
  // Linux interface names: 1..15 characters, letters, digits, '-', '_', '.'.
  const bool name_ok = !interface.empty() && interface.size() <= 15 &&
                       std::all_of(interface.begin(), interface.end(), [](unsigned char c) {
                         return std::isalnum(c) || c == '-' || c == '_' || c == '.';
                       });
  if (!name_ok) return Status::InvalidArgument("arx5: the CAN interface (e.g. can0) is required, got \"" + interface + "\"");
  return Status::Ok();
}

float ToOpenpiGripper(double arx5_metres, double width_metres) {
  if (!(width_metres > 0.0) || !std::isfinite(arx5_metres)) return 0.0f;
  return static_cast<float>(std::clamp(1.0 - arx5_metres / width_metres, 0.0, 1.0));
}

double ToArx5Gripper(float openpi, double width_metres) {
  if (!(width_metres > 0.0) || !std::isfinite(openpi)) return width_metres > 0.0 ? width_metres : 0.0;  // open
  return (1.0 - std::clamp(static_cast<double>(openpi), 0.0, 1.0)) * width_metres;
}

struct Arx5Arm::Impl {
  std::unique_ptr<arx::Arx5JointController> controller;
  int dof = 0;
  double gripper_width = 0.0;
  JointVector pos_min{}, pos_max{}, vel_max{};
  std::mutex mu;  // serializes our calls into the controller
  JointCommand last;
  bool have_last = false;
  std::atomic<bool> damping{false};
};

namespace {
Status FromException(const char* what, const std::exception& e) {
  return Status::Unavailable(std::string("arx5: ") + what + ": " + e.what());
}
}  // namespace

Result<std::unique_ptr<Arx5Arm>> Arx5Arm::Create(const Arx5ArmConfig& config) {
  if (Status s = config.Validate(); !s.ok()) return s;
  auto impl = std::make_unique<Impl>();
  try {
    impl->controller = std::make_unique<arx::Arx5JointController>(config.model, config.interface);
    arx::RobotConfig robot = impl->controller->get_robot_config();
    if (robot.robot_model != config.model) {
      return Status::FailedPrecondition("arx5: asked for model " + config.model + ", the SDK opened " + robot.robot_model);
    }
    if (robot.joint_dof != 6 || robot.joint_pos_min.size() != 6 || robot.joint_pos_max.size() != 6 ||
        robot.joint_vel_max.size() != 6) {
      return Status::FailedPrecondition("arx5: expected 6 joints, the SDK reports " + std::to_string(robot.joint_dof));
    }
    if (!(robot.gripper_width > 0.0)) return Status::FailedPrecondition("arx5: the SDK reports no gripper width");
    impl->dof = robot.joint_dof;
    impl->gripper_width = robot.gripper_width;
    for (int j = 0; j < impl->dof; ++j) {
      impl->pos_min[j] = static_cast<float>(robot.joint_pos_min[j]);
      impl->pos_max[j] = static_cast<float>(robot.joint_pos_max[j]);
      impl->vel_max[j] = static_cast<float>(robot.joint_vel_max[j]);
    }
  } catch (const std::exception& e) {
    return FromException("opening the joint controller", e);
  }
  return std::unique_ptr<Arx5Arm>(new Arx5Arm(std::move(impl)));
}

Arx5Arm::Arx5Arm(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
Arx5Arm::~Arx5Arm() = default;  // the SDK's destructor damps the arm and stops its loop

int Arx5Arm::dof() const { return impl_->dof; }

Status Arx5Arm::ReadState(ArmState* state) {
  std::lock_guard<std::mutex> lock(impl_->mu);
  try {
    const arx::JointState s = impl_->controller->get_joint_state();
    if (s.pos.size() != impl_->dof || s.vel.size() != impl_->dof) return Status::Internal("arx5: state has the wrong size");
    *state = ArmState{};
    state->timestamp_s = s.timestamp;
    for (int j = 0; j < impl_->dof; ++j) {
      state->position[j] = static_cast<float>(s.pos[j]);
      state->velocity[j] = static_cast<float>(s.vel[j]);
    }
    state->gripper = ToOpenpiGripper(s.gripper_pos, impl_->gripper_width);
  } catch (const std::exception& e) {
    return FromException("reading the joint state", e);
  }
  return Status::Ok();
}

Status Arx5Arm::SendCommand(const JointCommand& command) {
  if (impl_->damping.load()) return Status::FailedPrecondition("arx5: damping; GoHome first");
  for (int j = 0; j < impl_->dof; ++j) {
    const float p = command.position[j];
    if (!std::isfinite(p)) return Status::InvalidArgument("arx5: joint " + std::to_string(j) + " is not finite");
    if (p < impl_->pos_min[j] || p > impl_->pos_max[j]) {
      return Status::InvalidArgument("arx5: joint " + std::to_string(j) + " target outside the SDK's limits");
    }
  }
  if (!std::isfinite(command.gripper)) return Status::InvalidArgument("arx5: the gripper is not finite");
  std::lock_guard<std::mutex> lock(impl_->mu);
  if (impl_->damping.load()) return Status::FailedPrecondition("arx5: damping; GoHome first");
  try {
    arx::JointState cmd(impl_->dof);
    for (int j = 0; j < impl_->dof; ++j) cmd.pos[j] = command.position[j];
    cmd.gripper_pos = ToArx5Gripper(command.gripper, impl_->gripper_width);
    impl_->controller->set_joint_cmd(cmd);  // timestamp 0: the SDK's default preview time
  } catch (const std::exception& e) {
    return FromException("sending a joint command", e);
  }
  impl_->last = command;
  impl_->have_last = true;
  return Status::Ok();
}

Status Arx5Arm::Hold() {
  if (impl_->damping.load()) return Status::FailedPrecondition("arx5: damping; GoHome first");
  JointCommand hold;
  {
    std::lock_guard<std::mutex> lock(impl_->mu);
    if (impl_->have_last) {
      hold = impl_->last;
    } else {
      // Nothing commanded yet: hold where the arm is.
      try {
        const arx::JointState s = impl_->controller->get_joint_state();
        for (int j = 0; j < impl_->dof; ++j) hold.position[j] = static_cast<float>(s.pos[j]);
        hold.gripper = ToOpenpiGripper(s.gripper_pos, impl_->gripper_width);
      } catch (const std::exception& e) {
        return FromException("reading the joint state", e);
      }
      for (int j = 0; j < impl_->dof; ++j) hold.position[j] = std::clamp(hold.position[j], impl_->pos_min[j], impl_->pos_max[j]);
    }
  }
  return SendCommand(hold);
}

Status Arx5Arm::Damp() {
  impl_->damping.store(true);  // first: no command passes from now on
  std::lock_guard<std::mutex> lock(impl_->mu);
  try {
    impl_->controller->set_to_damping();
  } catch (const std::exception& e) {
    return FromException("switching to damping", e);
  }
  return Status::Ok();
}

Status Arx5Arm::GoHome() {
  std::lock_guard<std::mutex> lock(impl_->mu);
  try {
    impl_->controller->reset_to_home();  // blocks while the SDK interpolates home
  } catch (const std::exception& e) {
    return FromException("going home", e);
  }
  impl_->have_last = false;
  impl_->damping.store(false);
  return Status::Ok();
}

SafetyLimits Arx5Arm::Limits(double rate_hz, float margin, float velocity_fraction) const {
  SafetyLimits limits;
  limits.dof = impl_->dof;
  limits.mode = ActionMode::kAbsolute;
  for (int j = 0; j < impl_->dof; ++j) {
    limits.position_min[j] = impl_->pos_min[j] + margin;
    limits.position_max[j] = impl_->pos_max[j] - margin;
    limits.max_delta[j] = static_cast<float>(velocity_fraction * impl_->vel_max[j] / rate_hz);
  }
  return limits;
}

}  // namespace traceflow::bridge
