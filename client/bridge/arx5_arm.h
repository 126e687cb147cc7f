// Arx5Arm: the RobotArm adapter for ARX X5 / L5 arms through arx5-sdk's C++ joint
// controller (`arx::Arx5JointController(model, interface)`, which runs its own 500 Hz
// send/receive loop with interpolation). Built only with -DTRACEFLOW_WITH_ARX5=ON
// -DARX5_SDK_DIR=<sdk checkout>; the unit tests build it against an SDK test double
// (tests/arx5_double/). Everything ARX-specific lives here: model names, CAN interface,
// units, the gripper's sense (ToOpenpiGripper / ToArx5Gripper, the one place).
//
// The robot model and the CAN interface are explicit configuration with no default:
// driving an L5 with X5 settings (or the reverse) moves the arm dangerously.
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
  std::string model;      // "X5" or "L5" (required, exact)
  std::string interface;  // CAN interface, e.g. "can0" (required)

  // OK when the model is X5 or L5 and the interface is a plausible network interface name.
  Status Validate() const;
};

// Gripper units, the one conversion: openpi 0 = open … 1 = closed; arx5-sdk metres of
// opening, 0 = closed … width = fully open. Values outside the range are clamped.
float ToOpenpiGripper(double arx5_metres, double width_metres);
double ToArx5Gripper(float openpi, double width_metres);

class Arx5Arm : public RobotArm {
 public:
  // Opens the controller. INVALID_ARGUMENT on a bad config; UNAVAILABLE when the SDK
  // cannot open the arm (its message included); FAILED_PRECONDITION when the SDK reports
  // another model or a joint count other than 6.
  static Result<std::unique_ptr<Arx5Arm>> Create(const Arx5ArmConfig& config);
  ~Arx5Arm() override;
  Arx5Arm(const Arx5Arm&) = delete;
  Arx5Arm& operator=(const Arx5Arm&) = delete;

  int dof() const override;
  Status ReadState(ArmState* state) override;
  // INVALID_ARGUMENT for a non-finite value or a joint outside the SDK's limits (the
  // SafetyStage already clamps: this is the adapter's own last check).
  Status SendCommand(const JointCommand& command) override;
  Status Hold() override;
  Status Damp() override;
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
