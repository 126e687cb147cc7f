// Arx5Arm: the RobotArm adapter for ARX X5 / L5 arms through arx5-sdk's C++ joint
// controller (`arx::Arx5JointController(model, interface)`; real-stanford/arx5-sdk at
// 79240ef, docs/bridge.md). The SDK runs its own 500 Hz send/receive thread and
// interpolates linearly from its current target to each command's timestamp; a command
// stamped 0 (or within 1 ms of now) replaces the target at once, since the joint
// controller's default preview time is 0. So every command here is stamped one control
// tick ahead (the SDK's clock + 1 / rate_hz, as the SDK's joint waypoint example stamps
// its waypoints): the arm reaches it as the next one arrives. Built only with
// -DTRACEFLOW_WITH_ARX5=ON -DARX5_SDK_DIR=<SDK build folder's checkout or install prefix>;
// the unit tests build it against an SDK test double (tests/arx5_double/). Everything
// ARX-specific lives here: model names, CAN interface, units, the gripper's sense
// (ToOpenpiGripper / ToArx5Gripper, the one place).
//
// The robot model and the CAN interface are explicit configuration with no default:
// driving an L5 with X5 settings (or the reverse) moves the arm dangerously.
//
// GoHome first: after opening, the SDK holds kp = 0 (damping), so commands would be
// accepted and move nothing; SendCommand and Hold refuse them until GoHome
// (reset_to_home, which ramps kp to the SDK's defaults) has succeeded, and again after
// Damp.
//
// A dead CAN bus: the SDK restamps its cached motor data every 2 ms whether or not a frame
// arrived, so the state's timestamp never goes stale. ReadState instead watches the
// motors' readings (joint positions, velocities and currents, the gripper's too): a live
// motor under position control never repeats its readout to the bit for long, so, while
// active (after GoHome, not damping), `frozen_reads` identical readings in a row are
// reported as UNAVAILABLE (the loop then damps and stops the episode).
//
// Thread safety: as RobotArm (Damp from any thread; the SDK guards its own state).
// No exception crosses this interface: the SDK's exceptions become Status values.
#pragma once

#include <memory>
#include <string>

#include "client/bridge/robot_arm.h"
#include "client/bridge/safety_stage.h"
#include "common/status.h"

namespace traceflow::bridge {

struct Arx5ArmConfig {
  // The SDK's 6-joint models, exact (required): "X5", "L5", or their gripper variants
  // "X5_umi", "X5_iphumi", "L5_umi", "L5_iphumi". The 7-joint X7_left / X7_right are refused.
  std::string model;
  // The SDK's interface (required): can* for a USB-CAN adapter, en* / eth* for EtherCAT-CAN.
  std::string interface;
  double rate_hz = 50.0;  // the control loop's rate: each command is stamped 1 / rate_hz ahead
  // Identical motor readings in a row that mean a dead bus (0.5 s at 50 Hz).
  int frozen_reads = 25;

  // OK when the model is one of the above, the interface a plausible can* / en* / eth*
  // network interface name, 0 < rate_hz ≤ 250 (a tick of at least two SDK cycles) and
  // frozen_reads ≥ 2.
  Status Validate() const;
};

// Gripper units, the one conversion: openpi 0 = open … 1 = closed; arx5-sdk metres of
// opening, 0 = closed … width = fully open. Values outside the range are clamped.
float ToOpenpiGripper(double arx5_metres, double width_metres);
double ToArx5Gripper(float openpi, double width_metres);

class Arx5Arm : public RobotArm {
 public:
  // Opens the controller (the arm stays damped: GoHome before the first command).
  // INVALID_ARGUMENT on a bad config; UNAVAILABLE when the SDK cannot open the arm (its
  // message included); FAILED_PRECONDITION when the SDK reports another model or a joint
  // count other than 6.
  static Result<std::unique_ptr<Arx5Arm>> Create(const Arx5ArmConfig& config);
  ~Arx5Arm() override;
  Arx5Arm(const Arx5Arm&) = delete;
  Arx5Arm& operator=(const Arx5Arm&) = delete;

  int dof() const override;
  // The SDK's state (timestamp: the SDK's clock, s). UNAVAILABLE when the SDK throws, or,
  // while active, when the motors' readings have not changed to the bit for frozen_reads
  // reads (a dead bus or unpowered motors), until they change again.
  Status ReadState(ArmState* state) override;
  // Sends the target stamped one tick ahead. FAILED_PRECONDITION before the first GoHome
  // and while damping; INVALID_ARGUMENT for a non-finite value or a joint outside the SDK's
  // limits (the SafetyStage already clamps: this is the adapter's own last check).
  Status SendCommand(const JointCommand& command) override;
  // Re-sends the last command (or the measured position); FAILED_PRECONDITION as SendCommand.
  Status Hold() override;
  Status Damp() override;
  // reset_to_home (blocks about 1 to 4 s) and checks that the SDK's kp is now non-zero.
  Status GoHome() override;

  // SafetyStage limits from the SDK's robot config: its joint limits shrunk by `margin`
  // (joint units) and a per-tick delta of velocity_fraction × joint_vel_max / rate_hz.
  SafetyLimits Limits(double rate_hz, float margin = 0.05f, float velocity_fraction = 0.5f) const;

 private:
  struct Impl;
  explicit Arx5Arm(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace traceflow::bridge
