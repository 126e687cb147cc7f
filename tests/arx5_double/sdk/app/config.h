// Test double of arx5-sdk's include/app/config.h: RobotConfig with the members Arx5Arm
// reads, and the X5 / L5 values the SDK ships (joint limits in rad, rad/s; gripper in m).
#pragma once

#include <stdexcept>
#include <string>

#include "app/common.h"

namespace arx {

class RobotConfig {
 public:
  std::string robot_model;
  VecDoF joint_pos_min;
  VecDoF joint_pos_max;
  VecDoF joint_vel_max;
  double gripper_width = 0.0;
  int joint_dof = 0;
};

// The SDK's factory throws std::runtime_error for an unknown model.
inline RobotConfig DoubleRobotConfig(const std::string& model) {
  if (model != "X5" && model != "L5" && model != "X7Left" && model != "X7Right") {
    throw std::runtime_error("Unknown robot model. Currently available: X5, L5, X7Left, X7Right");
  }
  RobotConfig c;
  c.robot_model = model;
  const int dof = model.rfind("X7", 0) == 0 ? 7 : 6;
  c.joint_dof = dof;
  c.joint_pos_min = VecDoF::Constant(dof, -1.5);
  c.joint_pos_max = VecDoF::Constant(dof, 1.5);
  c.joint_vel_max = VecDoF::Constant(dof, 5.0);
  if (dof == 6) {
    c.joint_pos_min << -3.14, -0.05, -0.1, -1.6, -1.57, -2;
    c.joint_pos_max << 2.618, 3.14, 3.24, 1.55, 1.57, 2;
    c.joint_vel_max << 5.0, 5.0, 5.5, 5.5, 5.0, 5.0;
  }
  c.gripper_width = 0.088;
  return c;
}

}  // namespace arx
