// Test double of arx5-sdk's include/app/joint_controller.h: arx::Arx5JointController with
// the SDK's constructor and the calls Arx5Arm makes (set_joint_cmd, get_joint_state,
// get_robot_config, reset_to_home, set_to_damping), recording every call in
// arx::double_log() instead of driving a CAN bus. Header-only; one controller at a time.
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
  std::vector<JointState> commands;
  int damping_calls = 0;
  int home_calls = 0;
  int constructed = 0;
  int destroyed = 0;
  // Injected behaviour.
  std::string report_model;           // non-empty: get_robot_config names this model
  bool throw_on_state = false;        // get_joint_state throws
  std::vector<std::string> missing_interfaces{"can9"};  // constructing on these throws
  JointState state{6};                // what get_joint_state returns (timestamp advances per call)

  void Reset() {
    std::lock_guard<std::mutex> lock(mu);
    model.clear();
    interface.clear();
    commands.clear();
    damping_calls = home_calls = constructed = destroyed = 0;
    report_model.clear();
    throw_on_state = false;
    state = JointState(6);
  }
};

inline DoubleLog& double_log() {
  static DoubleLog log;
  return log;
}

class Arx5JointController {
 public:
  Arx5JointController(std::string model, std::string interface_name) {
    config_ = DoubleRobotConfig(model);  // throws like the SDK for an unknown model
    DoubleLog& log = double_log();
    std::lock_guard<std::mutex> lock(log.mu);
    for (const std::string& missing : log.missing_interfaces) {
      if (interface_name == missing) throw std::runtime_error("CAN interface " + interface_name + " not found");
    }
    if (!log.report_model.empty()) config_.robot_model = log.report_model;
    log.model = model;
    log.interface = interface_name;
    ++log.constructed;
  }
  ~Arx5JointController() {
    std::lock_guard<std::mutex> lock(double_log().mu);
    ++double_log().destroyed;
  }

  void set_joint_cmd(JointState new_cmd) {
    std::lock_guard<std::mutex> lock(double_log().mu);
    double_log().commands.push_back(new_cmd);
  }
  JointState get_joint_state() {
    DoubleLog& log = double_log();
    std::lock_guard<std::mutex> lock(log.mu);
    if (log.throw_on_state) throw std::runtime_error("motor 4 not responding");
    log.state.timestamp += 0.002;
    return log.state;
  }
  RobotConfig get_robot_config() { return config_; }
  void reset_to_home() {
    std::lock_guard<std::mutex> lock(double_log().mu);
    ++double_log().home_calls;
  }
  void set_to_damping() {
    std::lock_guard<std::mutex> lock(double_log().mu);
    ++double_log().damping_calls;
  }

 private:
  RobotConfig config_;
};

}  // namespace arx
