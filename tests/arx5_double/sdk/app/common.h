// Test double of arx5-sdk's include/app/common.h (real-stanford/arx5-sdk at 79240ef, the
// commit docs/bridge.md names): the types Arx5Arm uses, with the SDK's names, members,
// constructors and units. Not the SDK's code.
#pragma once

#include <stdexcept>

#include <Eigen/Core>

namespace arx {

using VecDoF = Eigen::VectorXd;  // one entry per joint motor

enum class MotorType { EC_A4310, DM_J4310, DM_J4340, DM_J8009, NONE };

struct JointState {
  double timestamp = 0.0;    // s, the controller's clock (get_timestamp())
  VecDoF pos;                // rad
  VecDoF vel;                // rad/s
  VecDoF torque;             // N·m
  double gripper_pos = 0.0;  // m; 0 = closed, gripper_width = fully open
  double gripper_vel = 0.0;
  double gripper_torque = 0.0;
  JointState(int dof)
      : pos(VecDoF::Zero(dof)),
        vel(VecDoF::Zero(dof)),
        torque(VecDoF::Zero(dof)) {}  // implicit, as in the SDK
  JointState(VecDoF p, VecDoF v, VecDoF t, double g) : pos(p), vel(v), torque(t), gripper_pos(g) {}
};

struct Gain {
  VecDoF kp;
  VecDoF kd;
  float gripper_kp = 0.0f;
  float gripper_kd = 0.0f;
  Gain(int dof) : kp(VecDoF::Zero(dof)), kd(VecDoF::Zero(dof)) {}  // implicit, as in the SDK
  Gain(VecDoF p, VecDoF d, float gp, float gd) : kp(p), kd(d), gripper_kp(gp), gripper_kd(gd) {
    if (kp.size() != kd.size()) throw std::invalid_argument("Length of kp is not equal to kd.");
  }
};

}  // namespace arx
