// SimArm: a simulated joint-space arm for tests and the simulated deployment
// (docs/bridge.md). Each joint follows its target with a first-order response (time
// constant), limited in velocity and position; a command takes effect after a fixed
// latency. Faults can be injected while it runs: dropped commands, a stale state (the
// reading stops updating), a stuck joint. Damp() drops the target: the joints stop.
//
// Time comes from a clock function (seconds); the arm integrates lazily up to the clock's
// present on every call, in steps of at most 1 ms. Tests pass a manual clock.
//
// Thread safety: every method may be called from several threads at once (one mutex).
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <random>

#include "client/bridge/robot_arm.h"
#include "common/status.h"

namespace traceflow::bridge {

struct SimArmConfig {
  int dof = 2;                  // joints (the gripper is extra)
  JointVector position_min{};   // joint units; the arm never leaves [min, max]
  JointVector position_max{};
  JointVector velocity_max{};   // joint units per second (> 0)
  JointVector home{};           // GoHome's target, and the start position
  double time_constant_s = 0.005;    // first-order response of joints and gripper
  double command_latency_s = 0.0;    // a command acts this long after SendCommand
  double gripper_velocity_max = 50;  // gripper units (0…1) per second

  // OK when dof is in range and the bounds are finite and ordered, velocities > 0.
  Status Validate() const;
};

struct SimFaults {
  double drop_command_probability = 0.0;  // each SendCommand is silently lost with this probability
  bool stale_state = false;               // ReadState keeps returning the last reading before the fault
  int stuck_joint = -1;                   // this joint no longer moves (-1 = none)
  std::uint64_t seed = 1;                 // for the drops
};

// The arm's clock: seconds, monotonic.
using SimClock = std::function<double()>;
// The process's steady clock in seconds.
double SteadySeconds();

class SimArm : public RobotArm {
 public:
  // The config must be valid (Create checks).
  static Result<std::unique_ptr<SimArm>> Create(const SimArmConfig& config, SimClock clock = SteadySeconds);
  SimArm(const SimArmConfig& config, SimClock clock);

  int dof() const override { return config_.dof; }
  Status ReadState(ArmState* state) override;
  Status SendCommand(const JointCommand& command) override;
  Status Hold() override;
  Status Damp() override;
  Status GoHome() override;

  // Places the arm at `position` at rest (gripper open) and clears damping: a new scene.
  void Teleport(const JointVector& position, float gripper);
  void SetFaults(const SimFaults& faults);
  // True while damping.
  bool damping() const;
  // Commands sent, and those a fault dropped.
  std::int64_t commands_received() const;
  std::int64_t commands_dropped() const;
  // The true state (ignores the stale-state fault): for scenes and tests.
  ArmState TrueState();

 private:
  void AdvanceLocked(double now);

  SimArmConfig config_;
  SimClock clock_;
  mutable std::mutex mu_;
  double time_ = 0.0;
  ArmState state_;
  ArmState stale_reading_;
  bool stale_captured_ = false;
  JointCommand target_;
  JointCommand pending_;            // the latest command not yet in effect
  double pending_at_ = -1.0;        // when it takes effect; < 0 = none
  bool damping_ = false;
  SimFaults faults_;
  std::mt19937_64 rng_;
  std::int64_t received_ = 0;
  std::int64_t dropped_ = 0;
};

}  // namespace traceflow::bridge
