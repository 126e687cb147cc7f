#include "client/bridge/arx5_arm.h"

#include <algorithm>
#include <array>
#include <atomic>
#include <cctype>
#include <cmath>
#include <cstring>
#include <exception>
#include <mutex>
#include <string_view>

#include "app/joint_controller.h"  // arx5-sdk (or the test double)

namespace traceflow::bridge {

namespace {
// arx5-sdk's RobotConfigFactory names at 79240ef with 6 joints (X7_left / X7_right have 7).
constexpr std::array<std::string_view, 6> kModels = {"X5", "L5", "X5_umi", "X5_iphumi", "L5_umi", "L5_iphumi"};

bool StartsWith(const std::string& s, std::string_view prefix) { return s.rfind(prefix, 0) == 0; }
}  // namespace

Status Arx5ArmConfig::Validate() const {
  if (std::find(kModels.begin(), kModels.end(), model) == kModels.end()) {
    std::string names;
    for (std::string_view m : kModels) names += (names.empty() ? "" : ", ") + std::string(m);
    std::string why = "arx5: model must be one of " + names + " (exact, no default: a wrong model is dangerous), got \"" +
                      model + "\"";
    if (StartsWith(model, "X7")) why += "; the 7-joint X7 arms are not supported by this adapter";
    return Status::InvalidArgument(why);
  }
  // Linux interface names: 1..15 characters, letters, digits, '-', '_', '.'; the SDK opens
  // can* through SocketCAN and en* / eth* through its EtherCAT-CAN adapter, nothing else.
  const bool name_ok = !interface.empty() && interface.size() <= 15 &&
                       std::all_of(interface.begin(), interface.end(), [](unsigned char c) {
                         return std::isalnum(c) || c == '-' || c == '_' || c == '.';
                       });
  const bool kind_ok = StartsWith(interface, "can") || StartsWith(interface, "en") || StartsWith(interface, "eth");
  if (!name_ok || !kind_ok) {
    return Status::InvalidArgument("arx5: the interface is required: can* (USB-CAN) or en* / eth* (EtherCAT-CAN), got \"" +
                                   interface + "\"");
  }
  if (!(rate_hz > 0.0 && rate_hz <= 250.0)) {
    return Status::InvalidArgument("arx5: rate_hz must be in (0, 250] (a command is stamped one tick ahead)");
  }
  if (frozen_reads < 2) return Status::InvalidArgument("arx5: frozen_reads must be >= 2");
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
  // kNotHomed until the first GoHome (the SDK's kp is 0), kDamping from Damp to GoHome.
  enum Mode : int { kNotHomed, kActive, kDamping };

  // The motors' readings as the SDK reports them, compared to the bit.
  struct MotorReadings {
    std::array<double, 3 * kMaxJoints + 3> values{};
    void From(const arx::JointState& s, int dof) {
      for (int j = 0; j < dof; ++j) {
        values[3 * j] = s.pos[j];
        values[3 * j + 1] = s.vel[j];
        values[3 * j + 2] = s.torque[j];
      }
      values[3 * kMaxJoints] = s.gripper_pos;
      values[3 * kMaxJoints + 1] = s.gripper_vel;
      values[3 * kMaxJoints + 2] = s.gripper_torque;
    }
    bool SameBits(const MotorReadings& o) const { return std::memcmp(values.data(), o.values.data(), sizeof(values)) == 0; }
  };

  // FAILED_PRECONDITION unless the arm is active (homed and not damping).
  static Status CheckActive(int mode) {
    if (mode == kNotHomed) {
      return Status::FailedPrecondition(
          "arx5: GoHome (the SDK's reset_to_home) before the first command: until then the SDK's kp is 0 and a "
          "command would not move the arm");
    }
    if (mode == kDamping) return Status::FailedPrecondition("arx5: damping; GoHome first");
    return Status::Ok();
  }

  std::unique_ptr<arx::Arx5JointController> controller;
  int dof = 0;
  double gripper_width = 0.0;
  double period_s = 0.02;
  int frozen_reads = 25;
  JointVector pos_min{}, pos_max{}, vel_max{};
  std::mutex mu;  // serializes our calls into the controller
  JointCommand last;
  bool have_last = false;
  std::atomic<int> mode{kNotHomed};
  std::atomic<unsigned> damp_calls{0};  // a Damp during GoHome keeps the arm damping
  MotorReadings previous;  // guarded by mu
  int same_readings = 0;   // consecutive reads equal to `previous`
};

namespace {
Status FromException(const char* what, const std::exception& e) {
  return Status::Unavailable(std::string("arx5: ") + what + ": " + e.what());
}
}  // namespace

Result<std::unique_ptr<Arx5Arm>> Arx5Arm::Create(const Arx5ArmConfig& config) {
  if (Status s = config.Validate(); !s.ok()) return s;
  auto impl = std::make_unique<Impl>();
  impl->period_s = 1.0 / config.rate_hz;
  impl->frozen_reads = config.frozen_reads;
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
    if (s.pos.size() != impl_->dof || s.vel.size() != impl_->dof || s.torque.size() != impl_->dof) {
      return Status::Internal("arx5: state has the wrong size");
    }
    // Counted only while active (homed, not damping): an arm under position control with
    // gravity compensation never reads the same to the bit for long; a damped arm at rest
    // might.
    Impl::MotorReadings now;
    now.From(s, impl_->dof);
    const bool active = impl_->mode.load() == Impl::kActive;
    impl_->same_readings = active && now.SameBits(impl_->previous) ? impl_->same_readings + 1 : 0;
    impl_->previous = now;
    // `same_readings` equal pairs span same_readings + 1 identical reads.
    if (impl_->same_readings + 1 >= impl_->frozen_reads) {
      return Status::Unavailable("arx5: the motors' readings (positions, velocities, currents) have not changed for " +
                                 std::to_string(impl_->same_readings + 1) +
                                 " reads although the SDK's timestamp moves on: the CAN bus is dead or the motors "
                                 "lost power");
    }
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
  if (Status s = Impl::CheckActive(impl_->mode.load()); !s.ok()) return s;
  for (int j = 0; j < impl_->dof; ++j) {
    const float p = command.position[j];
    if (!std::isfinite(p)) return Status::InvalidArgument("arx5: joint " + std::to_string(j) + " is not finite");
    if (p < impl_->pos_min[j] || p > impl_->pos_max[j]) {
      return Status::InvalidArgument("arx5: joint " + std::to_string(j) + " target outside the SDK's limits");
    }
  }
  if (!std::isfinite(command.gripper)) return Status::InvalidArgument("arx5: the gripper is not finite");
  std::lock_guard<std::mutex> lock(impl_->mu);
  if (Status s = Impl::CheckActive(impl_->mode.load()); !s.ok()) return s;  // Damp may have come in between
  try {
    arx::JointState cmd(impl_->dof);
    for (int j = 0; j < impl_->dof; ++j) cmd.pos[j] = command.position[j];
    cmd.gripper_pos = ToArx5Gripper(command.gripper, impl_->gripper_width);
    // One tick ahead on the SDK's clock: interpolated to over the tick (a timestamp of 0
    // would be now + a preview time of 0, a jump).
    cmd.timestamp = impl_->controller->get_timestamp() + impl_->period_s;
    impl_->controller->set_joint_cmd(cmd);
  } catch (const std::exception& e) {
    return FromException("sending a joint command", e);
  }
  impl_->last = command;
  impl_->have_last = true;
  return Status::Ok();
}

Status Arx5Arm::Hold() {
  if (Status s = Impl::CheckActive(impl_->mode.load()); !s.ok()) return s;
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
  impl_->damp_calls.fetch_add(1);   // before the mode: GoHome rechecks it after going active
  impl_->mode.store(Impl::kDamping);  // first: no command passes from now on
  std::lock_guard<std::mutex> lock(impl_->mu);
  try {
    impl_->controller->set_to_damping();
  } catch (const std::exception& e) {
    return FromException("switching to damping", e);
  }
  return Status::Ok();
}

Status Arx5Arm::GoHome() {
  const unsigned damps = impl_->damp_calls.load();
  std::lock_guard<std::mutex> lock(impl_->mu);
  try {
    impl_->controller->reset_to_home();  // blocks while the SDK ramps kp up and interpolates home
    if (impl_->controller->get_gain().kp.isZero()) {
      return Status::FailedPrecondition("arx5: reset_to_home left the SDK's kp at 0: commands would not move the arm");
    }
  } catch (const std::exception& e) {
    return FromException("going home", e);
  }
  impl_->have_last = false;
  impl_->same_readings = 0;
  impl_->mode.store(Impl::kActive);
  if (impl_->damp_calls.load() != damps) {  // a Damp came in while going home: it wins
    impl_->mode.store(Impl::kDamping);
    return Status::FailedPrecondition("arx5: Damp was called while going home; the arm stays damping");
  }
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
