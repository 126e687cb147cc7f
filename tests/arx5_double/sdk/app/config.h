// Test double of arx5-sdk's include/app/config.h at 79240ef: RobotConfig and
// ControllerConfig with the SDK's members, and their factories with the SDK's model names,
// values (joint limits in rad, rad/s; gripper in m) and error messages. Not the SDK's code;
// the members the double does not use (motor ids, URDF paths, ...) are left out.
#pragma once

#include <stdexcept>
#include <string>
#include <vector>

#include "app/common.h"

namespace arx {

class RobotConfig {
 public:
  std::string robot_model;
  std::string interface_name;
  VecDoF joint_pos_min;
  VecDoF joint_pos_max;
  VecDoF joint_vel_max;     // rad/s
  VecDoF joint_torque_max;  // N·m
  double gripper_vel_max = 0.0;
  double gripper_torque_max = 0.0;
  double gripper_width = 0.0;  // m, fully opened: gripper_width, fully closed: 0
  double gripper_open_readout = 0.0;
  int joint_dof = 0;
  std::vector<int> motor_id;
  std::vector<MotorType> motor_type;
};

class RobotConfigFactory {
 public:
  static RobotConfigFactory& get_instance() {
    static RobotConfigFactory instance;
    return instance;
  }
  // The SDK throws std::runtime_error("Unknown robot model. Currently available: " + the
  // names, each followed by a space; the SDK's order is an unordered_map's).
  RobotConfig get_config(const std::string& robot_model) {
    for (const RobotConfig& c : configurations_) {
      if (c.robot_model == robot_model) return c;
    }
    std::string available_models;
    for (const RobotConfig& c : configurations_) available_models += c.robot_model + " ";
    throw std::runtime_error("Unknown robot model. Currently available: " + available_models);
  }
  RobotConfigFactory(const RobotConfigFactory&) = delete;
  RobotConfigFactory& operator=(const RobotConfigFactory&) = delete;

 private:
  RobotConfigFactory() {
    // X5 and L5 (and their _umi / _iphumi gripper variants) share these joint limits, as in the
    // SDK since its 21da61b (2024-11-06): joint 1 up to 3.50 rad, joint 2 up to 3.20 rad.
    auto six = [](const std::string& model, bool ec_motors, double width, double readout) {
      RobotConfig c;
      c.robot_model = model;
      c.joint_dof = 6;
      c.joint_pos_min = (VecDoF(6) << -3.14, -0.05, -0.1, -1.6, -1.57, -2).finished();
      c.joint_pos_max = (VecDoF(6) << 2.618, 3.50, 3.20, 1.55, 1.57, 2).finished();
      c.joint_vel_max = (VecDoF(6) << 5.0, 5.0, 5.5, 5.5, 5.0, 5.0).finished();
      c.joint_torque_max = (VecDoF(6) << 30.0, 40.0, 30.0, 15.0, 10.0, 10.0).finished();
      c.gripper_vel_max = 0.3;
      c.gripper_torque_max = 1.5;
      c.gripper_width = width;
      c.gripper_open_readout = readout;
      c.motor_id = {1, 2, 4, 5, 6, 7};
      const MotorType big = ec_motors ? MotorType::EC_A4310 : MotorType::DM_J4340;
      c.motor_type = {big, big, big, MotorType::DM_J4310, MotorType::DM_J4310, MotorType::DM_J4310};
      return c;
    };
    configurations_.push_back(six("X5", true, 0.088, 5.03));
    configurations_.push_back(six("X5_umi", true, 0.086, 4.90));
    configurations_.push_back(six("X5_iphumi", true, 0.086, 4.90));
    configurations_.push_back(six("L5", false, 0.088, 5.03));
    configurations_.push_back(six("L5_umi", false, 0.086, 4.90));
    configurations_.push_back(six("L5_iphumi", false, 0.086, 4.90));
    auto seven = [](const std::string& model, VecDoF lo, VecDoF hi) {
      RobotConfig c;
      c.robot_model = model;
      c.joint_dof = 7;
      c.joint_pos_min = lo;
      c.joint_pos_max = hi;
      c.joint_vel_max = (VecDoF(7) << 3.0, 5.0, 5.0, 5.5, 5.5, 5.0, 5.0).finished();
      c.joint_torque_max = (VecDoF(7) << 30.0, 30.0, 40.0, 30.0, 15.0, 10.0, 10.0).finished();
      c.gripper_vel_max = 0.3;
      c.gripper_torque_max = 1.5;
      c.gripper_width = 0.088;
      c.gripper_open_readout = 5.03;
      c.motor_id = {1, 2, 3, 4, 5, 6, 7};
      c.motor_type = {MotorType::DM_J4340, MotorType::DM_J4340, MotorType::DM_J4340, MotorType::DM_J4340,
                      MotorType::DM_J4310, MotorType::DM_J4310, MotorType::DM_J4310};
      return c;
    };
    configurations_.push_back(seven("X7_left",
                                    (VecDoF(7) << -2.09439, -1.5, -1.5, -1.5, -1.2, -0.3, -0.7854).finished(),
                                    (VecDoF(7) << 2.09439, 0.3, 1.5, 0.3, 1.2, 0.7854, 0.7854).finished()));
    configurations_.push_back(
        seven("X7_right", (VecDoF(7) << -2.09439, -0.3, -1.5, -0.3, -1.2, -0.7854, -0.7854).finished(),
              (VecDoF(7) << 2.09439, 1.5, 1.5, 1.5, 1.2, 0.3, 0.7854).finished()));
  }
  std::vector<RobotConfig> configurations_;
};

class ControllerConfig {
 public:
  std::string controller_type;
  VecDoF default_kp;
  VecDoF default_kd;
  double default_gripper_kp = 0.0;
  double default_gripper_kd = 0.0;
  int over_current_cnt_max = 0;
  double controller_dt = 0.0;  // s, the background send/receive period
  bool gravity_compensation = false;
  bool background_send_recv = false;
  bool shutdown_to_passive = false;
  std::string interpolation_method;   // "linear" or "cubic"
  double default_preview_time = 0.0;  // s; the preview time of a command with timestamp 0
};

class ControllerConfigFactory {
 public:
  static ControllerConfigFactory& get_instance() {
    static ControllerConfigFactory instance;
    return instance;
  }
  ControllerConfig get_config(const std::string& controller_type, const int joint_dof) {
    if (controller_type == "joint_controller" && (joint_dof == 6 || joint_dof == 7)) {
      ControllerConfig c;
      c.controller_type = controller_type;
      c.default_kp = joint_dof == 6 ? (VecDoF(6) << 80.0, 70.0, 70.0, 30.0, 30.0, 20.0).finished()
                                    : (VecDoF(7) << 80.0, 70.0, 70.0, 70.0, 30.0, 30.0, 20.0).finished();
      c.default_kd = joint_dof == 6 ? (VecDoF(6) << 2.0, 2.0, 2.0, 1.0, 1.0, 0.7).finished()
                                    : (VecDoF(7) << 2.0, 2.0, 2.0, 2.0, 1.0, 1.0, 0.7).finished();
      c.default_gripper_kp = 5.0;
      c.default_gripper_kd = 0.2;
      c.over_current_cnt_max = 20;
      c.controller_dt = 0.002;
      c.gravity_compensation = true;
      c.background_send_recv = true;
      c.shutdown_to_passive = true;
      c.interpolation_method = "linear";
      c.default_preview_time = 0.0;  // the joint controller's (the Cartesian one's is 0.1)
      return c;
    }
    throw std::runtime_error(
        "Unknown controller type. Currently available: joint_controller, cartesian_controller");
  }
  ControllerConfigFactory(const ControllerConfigFactory&) = delete;
  ControllerConfigFactory& operator=(const ControllerConfigFactory&) = delete;

 private:
  ControllerConfigFactory() = default;
};

}  // namespace arx
