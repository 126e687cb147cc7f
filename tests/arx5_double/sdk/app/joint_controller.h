// Test double of arx5-sdk's include/app/joint_controller.h at 79240ef:
// arx::Arx5JointController with the SDK's constructors and set_joint_cmd, on the recording
// Arx5ControllerBase of controller_base.h. Not the SDK's code.
#pragma once

#include <cmath>
#include <mutex>
#include <string>

#include "app/common.h"
#include "app/config.h"
#include "app/controller_base.h"

namespace arx {

class Arx5JointController : public Arx5ControllerBase {
 public:
  Arx5JointController(RobotConfig robot_config, ControllerConfig controller_config,
                      std::string interface_name)
      : Arx5ControllerBase(robot_config, controller_config, interface_name) {}
  // The SDK's factories throw std::runtime_error for an unknown model.
  Arx5JointController(std::string model, std::string interface_name)
      : Arx5JointController(
            RobotConfigFactory::get_instance().get_config(model),
            ControllerConfigFactory::get_instance().get_config(
                "joint_controller", RobotConfigFactory::get_instance().get_config(model).joint_dof),
            interface_name) {}

  // As the SDK: timestamp 0 means now + default_preview_time (0 for the joint controller);
  // a target within 1 ms of now replaces the interpolator (the arm jumps, capped only by
  // joint_vel_max), a later one is interpolated to linearly from the current target.
  void set_joint_cmd(JointState new_cmd) {
    DoubleLog& log = double_log();
    std::lock_guard<std::mutex> lock(log.mu);
    const double current_time = log.now_s;
    if (new_cmd.timestamp == 0) new_cmd.timestamp = current_time + controller_config_.default_preview_time;
    if (std::abs(new_cmd.timestamp - current_time) < 1e-3) ++log.fixed_commands;
    if (gain_.kp.isZero()) ++log.ignored_commands;
    log.commands.push_back(new_cmd);
    log.command_times.push_back(current_time);
  }
};

}  // namespace arx
