// Test double of arx5-sdk's include/app/common.h (real-stanford/arx5-sdk): the types the
// bridge's Arx5Arm uses, with the SDK's names, members and units. Not the SDK's code.
#pragma once

#include <Eigen/Core>

namespace arx {

using VecDoF = Eigen::VectorXd;

struct JointState {
  double timestamp = 0.0;
  VecDoF pos;
  VecDoF vel;
  VecDoF torque;
  double gripper_pos = 0.0;  // m; 0 = closed, gripper_width = fully open
  double gripper_vel = 0.0;
  double gripper_torque = 0.0;
  explicit JointState(int dof) : pos(VecDoF::Zero(dof)), vel(VecDoF::Zero(dof)), torque(VecDoF::Zero(dof)) {}
};

}  // namespace arx
