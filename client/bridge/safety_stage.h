// SafetyStage: the one stage every command passes through before it reaches a RobotArm
// (SPEC §11, docs/bridge.md). It turns one policy action row into one joint command:
//  - finiteness: a row holding NaN or Inf is refused (INVALID_ARGUMENT) and produces no
//    command; the caller holds instead;
//  - joint limits: each joint target is clamped to [position_min, position_max];
//  - per-tick delta: each joint moves at most max_delta from the previous command;
//  - the gripper is clamped to [0, 1] (0 = open … 1 = closed).
// It also writes the row as actually sent (the clipped row, in the action's own units),
// which is what the bridge reports as executed to the policy server and records.
//
// Action rows hold dof joint values then the gripper (row_dim = dof + 1). In kAbsolute mode
// the joint values are targets (openpi's joint-position policies, ARX); in kDelta mode they
// are increments added to the previous command (the packing mock's dx, dy).
//
// Thread safety: a SafetyStage is a plain value used by one thread. No allocation.
#pragma once

#include "client/bridge/robot_arm.h"
#include "common/status.h"

namespace traceflow::bridge {

enum class ActionMode { kAbsolute, kDelta };

struct SafetyLimits {
  int dof = 0;                 // joints (the gripper is extra)
  JointVector position_min{};  // joint units
  JointVector position_max{};  // joint units
  JointVector max_delta{};     // most a joint target may move per tick, joint units (> 0)
  ActionMode mode = ActionMode::kAbsolute;

  // OK when 1 ≤ dof ≤ kMaxJoints, every bound is finite, min < max and max_delta > 0.
  Status Validate() const;
};

// What Apply did to a row.
struct SafetyVerdict {
  bool clipped = false;  // some value was changed to respect a limit
};

class SafetyStage {
 public:
  // Limits must be valid (Validate()); an invalid stage refuses every row.
  explicit SafetyStage(const SafetyLimits& limits);

  // Sets the previous command (the reference of the first delta), e.g. from the arm's
  // measured state at the start of an episode. Values are clamped to the joint limits.
  void Reset(const JointCommand& current);

  // Turns `row` (row_dim floats) into `*command` and writes the row as sent to
  // `executed_row` (row_dim floats; may be null). INVALID_ARGUMENT on a wrong row_dim or a
  // non-finite value; then nothing is written and the previous command is unchanged.
  Result<SafetyVerdict> Apply(const float* row, int row_dim, JointCommand* command, float* executed_row);

  // The last command Apply produced (or Reset set).
  const JointCommand& last_command() const { return last_; }
  const SafetyLimits& limits() const { return limits_; }
  // Columns of an action row: dof + 1.
  int row_dim() const { return limits_.dof + 1; }

 private:
  SafetyLimits limits_;
  Status valid_;
  JointCommand last_;
};

}  // namespace traceflow::bridge
