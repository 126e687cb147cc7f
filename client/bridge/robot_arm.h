// The robot the bridge drives (docs/bridge.md): read the joint state and gripper, send one
// joint command, hold, damp, go home. One adapter per robot (sim_arm.h, arx5_arm.h); the
// hardware's units, gripper sense and model names live in that adapter alone, so every
// value crossing this interface is in the bridge's units: joints in the robot's own joint
// units (rad for ARX), the gripper in openpi's convention, 0 = open … 1 = closed.
//
// Thread safety: ReadState, SendCommand, Hold and GoHome are called from the control loop
// only. Damp may be called from any thread at any time (the watchdog and the emergency
// stop call it), so every adapter makes Damp safe against a concurrent loop call.
#pragma once

#include <array>

#include "common/status.h"

namespace traceflow::bridge {

// The most joints an arm may have (ARX X5/L5: 6; a 7-DoF arm fits). Fixed arrays keep
// the control loop free of allocation.
inline constexpr int kMaxJoints = 8;

using JointVector = std::array<float, kMaxJoints>;

// One reading of the arm. Entries past dof are zero.
struct ArmState {
  double timestamp_s = 0.0;  // when the adapter measured it (its own clock, seconds)
  JointVector position{};    // joint units
  JointVector velocity{};    // joint units per second
  float gripper = 0.0f;      // 0 = open … 1 = closed
};

// One joint-position command. Entries past dof are ignored.
struct JointCommand {
  JointVector position{};
  float gripper = 0.0f;  // 0 = open … 1 = closed
};

class RobotArm {
 public:
  virtual ~RobotArm() = default;
  // Joints, without the gripper (1 ≤ dof ≤ kMaxJoints).
  virtual int dof() const = 0;
  // The latest state. UNAVAILABLE when the arm cannot be read.
  virtual Status ReadState(ArmState* state) = 0;
  // Sends one position target; the caller (SafetyStage) has already checked it.
  // FAILED_PRECONDITION while the arm is damping.
  virtual Status SendCommand(const JointCommand& command) = 0;
  // Keeps the last commanded target (re-sent where the hardware needs it).
  virtual Status Hold() = 0;
  // Switches to damping (no position target; the arm sinks slowly). Latches until GoHome.
  virtual Status Damp() = 0;
  // Moves to the home pose and leaves damping. Blocking for real arms: never in the loop.
  virtual Status GoHome() = 0;
};

}  // namespace traceflow::bridge
