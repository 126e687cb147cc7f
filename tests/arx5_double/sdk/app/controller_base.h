// Test double of arx5-sdk's include/app/controller_base.h at 79240ef: Arx5ControllerBase
// with the SDK's public calls that Arx5Arm makes, recording every call in arx::double_log()
// instead of driving a CAN bus. It keeps the SDK's behaviour where Arx5Arm depends on it:
//  - after construction kp = 0 (damping): set_joint_cmd is accepted but the motors follow
//    their measured position, so a command moves nothing until reset_to_home;
//  - reset_to_home sets the default kp / kd, set_to_damping sets kp = 0;
//  - get_joint_state returns the motors' cached data stamped with the current time
//    (the SDK restamps it every 2 ms even when no CAN frame arrived);
//  - get_timestamp() is the controller's clock (s since construction).
// Header-only; one controller at a time.
#pragma once

#include <mutex>
#include <stdexcept>
#include <string>
#include <vector>

#include "app/common.h"
#include "app/config.h"

namespace arx {

// What the double saw, and how it should misbehave.
struct DoubleLog {
  std::mutex mu;
  std::string model, interface;
  std::vector<JointState> commands;   // as set_joint_cmd resolved them (timestamp 0 → now + preview)
  std::vector<double> command_times;  // get_timestamp() when each command arrived
  int fixed_commands = 0;             // commands within 1 ms of now: the SDK jumps to them (init_fixed)
  int ignored_commands = 0;           // commands while kp = 0: the SDK does not move the arm
  int damping_calls = 0;
  int home_calls = 0;
  int constructed = 0;
  int destroyed = 0;
  bool kp_nonzero = false;  // the controller's gain, as the SDK holds it
  double now_s = 0.0;       // the controller's clock; each get_joint_state advances it 2 ms
  // Injected behaviour.
  std::string report_model;     // non-empty: get_robot_config names this model
  bool throw_on_state = false;  // get_joint_state throws
  bool motors_live = true;  // false: the motors' data freezes (a dead CAN bus), the timestamp still advances
  std::vector<std::string> missing_interfaces{
      "can9", "enx000000000000"};                         // constructing on these throws (no such adapter)
  std::vector<std::string> unpowered_interfaces{"can7"};  // constructing throws: no motor answers
  JointState state{6};                                    // the motors' data get_joint_state returns

  void Reset() {
    std::lock_guard<std::mutex> lock(mu);
    model.clear();
    interface.clear();
    commands.clear();
    command_times.clear();
    fixed_commands = ignored_commands = damping_calls = home_calls = constructed = destroyed = 0;
    kp_nonzero = false;
    now_s = 0.0;
    report_model.clear();
    throw_on_state = false;
    motors_live = true;
    state = JointState(6);
  }
};

inline DoubleLog& double_log() {
  static DoubleLog log;
  return log;
}

class Arx5ControllerBase {
 public:
  Arx5ControllerBase(RobotConfig robot_config, ControllerConfig controller_config, std::string interface_name)
      : robot_config_(robot_config), controller_config_(controller_config), gain_(robot_config.joint_dof) {
    // The messages of the SDK's closed libhardware.so (its strings; the can* and en* ones seen
    // for real, docs/bridge.md) and of init_robot_().
    if (interface_name.rfind("can", 0) != 0 && interface_name.rfind("en", 0) != 0 &&
        interface_name.rfind("eth", 0) != 0) {
      throw std::runtime_error(
          "Interface name should start with can (for USB-CAN adapter) or en/eth (for EtherCAT-CAN adapter). "
          "Unrecognized interface name " +
          interface_name);
    }
    DoubleLog& log = double_log();
    std::lock_guard<std::mutex> lock(log.mu);
    for (const std::string& missing : log.missing_interfaces) {
      if (interface_name == missing) {
        throw std::runtime_error(interface_name.rfind("can", 0) == 0
                                     ? "Failed to open USB-CAN adapter with interface name " + interface_name
                                     : "EtherCAT config init failed on interface " + interface_name);
      }
    }
    for (const std::string& dead : log.unpowered_interfaces) {
      if (interface_name == dead) {
        throw std::runtime_error(
            "None of the motors are initialized. Please check the connection or power of the arm.");
      }
    }
    if (!log.report_model.empty()) robot_config_.robot_model = log.report_model;
    gain_.kd = controller_config_.default_kd;  // init_robot_: damping
    log.kp_nonzero = false;
    log.model = robot_config.robot_model;
    log.interface = interface_name;
    ++log.constructed;
  }
  ~Arx5ControllerBase() {
    std::lock_guard<std::mutex> lock(double_log().mu);
    ++double_log().destroyed;
  }

  JointState get_joint_state() {
    DoubleLog& log = double_log();
    std::lock_guard<std::mutex> lock(log.mu);
    if (log.throw_on_state) throw std::runtime_error("motor 4 not responding");
    log.now_s += 0.002;
    if (log.motors_live) {
      // A live motor's current readout never holds still to the last bit.
      for (int j = 0; j < log.state.torque.size(); ++j)
        log.state.torque[j] = (log.state.torque[j] > 0.0 ? -1e-3 : 1e-3) * (j + 1);
    }
    log.state.timestamp = log.now_s;
    return log.state;
  }
  double get_timestamp() {
    std::lock_guard<std::mutex> lock(double_log().mu);
    return double_log().now_s;
  }
  void set_gain(Gain new_gain) {
    std::lock_guard<std::mutex> lock(double_log().mu);
    gain_ = new_gain;
    double_log().kp_nonzero = !gain_.kp.isZero();
  }
  Gain get_gain() {
    std::lock_guard<std::mutex> lock(double_log().mu);
    return gain_;
  }
  RobotConfig get_robot_config() { return robot_config_; }
  ControllerConfig get_controller_config() { return controller_config_; }
  void reset_to_home() {
    std::lock_guard<std::mutex> lock(double_log().mu);
    ++double_log().home_calls;
    if (gain_.kp.isZero()) {
      gain_ = Gain(controller_config_.default_kp, controller_config_.default_kd,
                   static_cast<float>(controller_config_.default_gripper_kp),
                   static_cast<float>(controller_config_.default_gripper_kd));
    }
    double_log().kp_nonzero = !gain_.kp.isZero();
  }
  void set_to_damping() {
    std::lock_guard<std::mutex> lock(double_log().mu);
    ++double_log().damping_calls;
    gain_ = Gain(robot_config_.joint_dof);
    gain_.kd = controller_config_.default_kd;
    double_log().kp_nonzero = false;
  }

 protected:
  RobotConfig robot_config_;
  ControllerConfig controller_config_;
  Gain gain_;
};

}  // namespace arx
