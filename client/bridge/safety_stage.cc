#include "client/bridge/safety_stage.h"

#include <algorithm>
#include <cmath>
#include <string>

namespace traceflow::bridge {

Status SafetyLimits::Validate() const {
  if (dof < 1 || dof > kMaxJoints) {
    return Status::InvalidArgument("safety limits: dof must be in [1, " + std::to_string(kMaxJoints) + "], got " +
                                   std::to_string(dof));
  }
  for (int j = 0; j < dof; ++j) {
    const std::string joint = "safety limits: joint " + std::to_string(j);
    if (!std::isfinite(position_min[j]) || !std::isfinite(position_max[j]) || !std::isfinite(max_delta[j])) {
      return Status::InvalidArgument(joint + ": limits must be finite");
    }
    if (!(position_min[j] < position_max[j])) return Status::InvalidArgument(joint + ": position_min >= position_max");
    if (!(max_delta[j] > 0.0f)) return Status::InvalidArgument(joint + ": max_delta must be > 0");
  }
  return Status::Ok();
}

SafetyStage::SafetyStage(const SafetyLimits& limits) : limits_(limits), valid_(limits.Validate()) {
  if (valid_.ok()) {
    for (int j = 0; j < limits_.dof; ++j) last_.position[j] = 0.5f * (limits_.position_min[j] + limits_.position_max[j]);
  }
}

void SafetyStage::Reset(const JointCommand& current) {
  if (!valid_.ok()) return;
  for (int j = 0; j < limits_.dof; ++j) {
    const float v = std::isfinite(current.position[j]) ? current.position[j] : last_.position[j];
    last_.position[j] = std::clamp(v, limits_.position_min[j], limits_.position_max[j]);
  }
  last_.gripper = std::isfinite(current.gripper) ? std::clamp(current.gripper, 0.0f, 1.0f) : 0.0f;
}

Result<SafetyVerdict> SafetyStage::Apply(const float* row, int row_dim, JointCommand* command, float* executed_row) {
  if (!valid_.ok()) return valid_;
  if (row == nullptr || command == nullptr || row_dim != limits_.dof + 1) {
    return Status::InvalidArgument("safety: an action row has " + std::to_string(limits_.dof + 1) + " values, got " +
                                   std::to_string(row_dim));
  }
  for (int c = 0; c < row_dim; ++c) {
    if (!std::isfinite(row[c])) {
      return Status::InvalidArgument("safety: action row value " + std::to_string(c) + " is not finite");
    }
  }
  SafetyVerdict verdict;
  JointCommand next = last_;
  for (int j = 0; j < limits_.dof; ++j) {
    const float previous = last_.position[j];
    const float wanted = limits_.mode == ActionMode::kDelta ? previous + row[j] : row[j];
    float target = std::clamp(wanted, previous - limits_.max_delta[j], previous + limits_.max_delta[j]);
    target = std::clamp(target, limits_.position_min[j], limits_.position_max[j]);
    if (target != wanted) verdict.clipped = true;
    next.position[j] = target;
  }
  const float gripper = std::clamp(row[limits_.dof], 0.0f, 1.0f);
  if (gripper != row[limits_.dof]) verdict.clipped = true;
  next.gripper = gripper;
  if (executed_row != nullptr) {
    for (int j = 0; j < limits_.dof; ++j) {
      executed_row[j] = limits_.mode == ActionMode::kDelta ? next.position[j] - last_.position[j] : next.position[j];
    }
    executed_row[limits_.dof] = gripper;
  }
  last_ = next;
  *command = next;
  return verdict;
}

}  // namespace traceflow::bridge
