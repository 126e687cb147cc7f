// Arx5Arm against the arx5-sdk test double (tests/arx5_double/sdk, kept to the SDK's
// signatures, model names, limits and messages at 79240ef): configuration checks, the
// gripper's unit conversion, joint limits, GoHome before the first command, commands
// stamped one tick ahead, a dead bus seen in the motors' data, and the SDK calls each
// RobotArm call makes.
#include "client/bridge/arx5_arm.h"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>

#include "app/joint_controller.h"
#include "client/bridge/control_loop.h"
#include "tests/bridge/bridge_test_util.h"

namespace traceflow::bridge {
namespace {

class Arx5ArmTest : public ::testing::Test {
 protected:
  void SetUp() override { arx::double_log().Reset(); }
};

TEST_F(Arx5ArmTest, ModelAndInterfaceAreRequiredAndChecked) {
  EXPECT_EQ(Arx5Arm::Create({"", "can0"}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Arx5Arm::Create({"x5", "can0"}).status().code(), StatusCode::kInvalidArgument);  // exact names
  EXPECT_EQ(Arx5Arm::Create({"X7_left", "can0"}).status().code(), StatusCode::kInvalidArgument);  // 7 joints
  EXPECT_EQ(Arx5Arm::Create({"X7Left", "can0"}).status().code(), StatusCode::kInvalidArgument);   // the old name
  EXPECT_EQ(Arx5Arm::Create({"X5", ""}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Arx5Arm::Create({"X5", "can0; rm -rf"}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Arx5Arm::Create({"X5", "a_very_long_interface_name"}).status().code(), StatusCode::kInvalidArgument);
  // The SDK opens can* (USB-CAN) and en* / eth* (EtherCAT-CAN) only.
  const Status vcan = Arx5Arm::Create({"X5", "vcan0"}).status();
  EXPECT_EQ(vcan.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(vcan.message().find("can"), std::string::npos) << vcan.ToString();
  EXPECT_EQ(arx::double_log().constructed, 0);  // nothing reached the SDK
  // The SDK's gripper variants of the 6-joint arms are exact model names too.
  auto umi = Arx5Arm::Create({"X5_umi", "enx6c1ff70ac436"});
  ASSERT_TRUE(umi.ok()) << umi.status().ToString();
  EXPECT_EQ(arx::double_log().model, "X5_umi");
  umi->reset();
  auto arm = Arx5Arm::Create({"L5", "can1"});
  ASSERT_TRUE(arm.ok()) << arm.status().ToString();
  EXPECT_EQ(arx::double_log().model, "L5");
  EXPECT_EQ(arx::double_log().interface, "can1");
  EXPECT_EQ((*arm)->dof(), 6);
}

TEST_F(Arx5ArmTest, SdkFailuresBecomeStatusValues) {
  auto missing = Arx5Arm::Create({"X5", "can9"});  // the double throws like the SDK
  ASSERT_FALSE(missing.ok());
  EXPECT_EQ(missing.status().code(), StatusCode::kUnavailable);
  EXPECT_NE(missing.status().message().find("Failed to open USB-CAN adapter with interface name can9"), std::string::npos)
      << missing.status().ToString();
  auto no_ecat = Arx5Arm::Create({"L5", "enx000000000000"});  // as the real SDK said on this machine
  EXPECT_EQ(no_ecat.status().code(), StatusCode::kUnavailable);
  EXPECT_NE(no_ecat.status().message().find("EtherCAT config init failed on interface enx000000000000"), std::string::npos)
      << no_ecat.status().ToString();
  auto unpowered = Arx5Arm::Create({"X5", "can7"});
  EXPECT_EQ(unpowered.status().code(), StatusCode::kUnavailable);
  EXPECT_NE(unpowered.status().message().find("None of the motors are initialized"), std::string::npos);
  arx::double_log().report_model = "X5";
  auto mismatch = Arx5Arm::Create({"L5", "can0"});
  EXPECT_EQ(mismatch.status().code(), StatusCode::kFailedPrecondition);
  arx::double_log().report_model.clear();
  auto arm = Arx5Arm::Create({"X5", "can0"});
  ASSERT_TRUE(arm.ok());
  arx::double_log().throw_on_state = true;
  ArmState state;
  EXPECT_EQ((*arm)->ReadState(&state).code(), StatusCode::kUnavailable);
}

TEST_F(Arx5ArmTest, GripperConversionIsOpenpiZeroOpenOneClosed) {
  const double w = 0.088;
  EXPECT_FLOAT_EQ(ToOpenpiGripper(w, w), 0.0f);    // fully open
  EXPECT_FLOAT_EQ(ToOpenpiGripper(0.0, w), 1.0f);  // closed
  EXPECT_NEAR(ToOpenpiGripper(0.022, w), 0.75f, 1e-6f);
  EXPECT_FLOAT_EQ(ToOpenpiGripper(0.2, w), 0.0f);  // clamped
  EXPECT_DOUBLE_EQ(ToArx5Gripper(0.0f, w), w);
  EXPECT_DOUBLE_EQ(ToArx5Gripper(1.0f, w), 0.0);
  EXPECT_NEAR(ToArx5Gripper(0.25f, w), 0.066, 1e-9);
  EXPECT_DOUBLE_EQ(ToArx5Gripper(std::numeric_limits<float>::quiet_NaN(), w), w);  // never closes on NaN
  for (float g : {0.0f, 0.1f, 0.5f, 0.9f, 1.0f}) EXPECT_NEAR(ToOpenpiGripper(ToArx5Gripper(g, w), w), g, 1e-6f);
}

TEST_F(Arx5ArmTest, CommandsAndStatesCrossInTheSdksUnits) {
  auto arm = Arx5Arm::Create({"X5", "can0"});
  ASSERT_TRUE(arm.ok());
  ASSERT_TRUE((*arm)->GoHome().ok());
  JointCommand command;
  for (int j = 0; j < 6; ++j) command.position[j] = 0.1f * static_cast<float>(j);
  command.gripper = 1.0f;  // closed
  ASSERT_TRUE((*arm)->SendCommand(command).ok());
  {
    auto& log = arx::double_log();
    ASSERT_EQ(log.commands.size(), 1u);
    EXPECT_EQ(log.commands[0].pos.size(), 6);
    EXPECT_NEAR(log.commands[0].pos[5], 0.5, 1e-6);
    EXPECT_DOUBLE_EQ(log.commands[0].gripper_pos, 0.0);  // closed = 0 m
  }
  arx::double_log().state.pos[2] = 0.7;
  arx::double_log().state.vel[2] = -0.3;
  arx::double_log().state.gripper_pos = 0.088;
  ArmState state;
  ASSERT_TRUE((*arm)->ReadState(&state).ok());
  EXPECT_FLOAT_EQ(state.position[2], 0.7f);
  EXPECT_FLOAT_EQ(state.velocity[2], -0.3f);
  EXPECT_FLOAT_EQ(state.gripper, 0.0f);  // open
  EXPECT_GT(state.timestamp_s, 0.0);
  // Hold re-sends the last command.
  ASSERT_TRUE((*arm)->Hold().ok());
  ASSERT_EQ(arx::double_log().commands.size(), 2u);
  EXPECT_NEAR(arx::double_log().commands[1].pos[5], 0.5, 1e-6);
  EXPECT_EQ(arx::double_log().ignored_commands, 0);
}

TEST_F(Arx5ArmTest, OutOfLimitOrNonFiniteCommandsNeverReachTheSdk) {
  auto arm = Arx5Arm::Create({"X5", "can0"});
  ASSERT_TRUE(arm.ok());
  ASSERT_TRUE((*arm)->GoHome().ok());
  JointCommand command;
  command.position[1] = -0.2f;  // X5 joint 1 minimum is -0.05 rad
  EXPECT_EQ((*arm)->SendCommand(command).code(), StatusCode::kInvalidArgument);
  command.position[1] = 0.0f;
  command.position[3] = std::numeric_limits<float>::infinity();
  EXPECT_EQ((*arm)->SendCommand(command).code(), StatusCode::kInvalidArgument);
  command.position[3] = 0.0f;
  command.gripper = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ((*arm)->SendCommand(command).code(), StatusCode::kInvalidArgument);
  EXPECT_TRUE(arx::double_log().commands.empty());
}

TEST_F(Arx5ArmTest, DampLatchesUntilHome) {
  auto arm = Arx5Arm::Create({"X5", "can0"});
  ASSERT_TRUE(arm.ok());
  ASSERT_TRUE((*arm)->GoHome().ok());
  ASSERT_TRUE((*arm)->Damp().ok());
  EXPECT_EQ(arx::double_log().damping_calls, 1);
  EXPECT_EQ((*arm)->SendCommand(JointCommand{}).code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ((*arm)->Hold().code(), StatusCode::kFailedPrecondition);
  EXPECT_TRUE(arx::double_log().commands.empty());
  ASSERT_TRUE((*arm)->GoHome().ok());
  EXPECT_EQ(arx::double_log().home_calls, 2);
  EXPECT_TRUE((*arm)->SendCommand(JointCommand{}).ok());
  EXPECT_EQ(arx::double_log().ignored_commands, 0);
}

TEST_F(Arx5ArmTest, SafetyLimitsComeFromTheSdksRobotConfig) {
  auto arm = Arx5Arm::Create({"X5", "can0"});
  ASSERT_TRUE(arm.ok());
  ASSERT_TRUE((*arm)->GoHome().ok());
  const SafetyLimits limits = (*arm)->Limits(50.0, 0.05f, 0.5f);
  ASSERT_TRUE(limits.Validate().ok());
  EXPECT_EQ(limits.dof, 6);
  EXPECT_EQ(limits.mode, ActionMode::kAbsolute);
  EXPECT_NEAR(limits.position_min[0], -3.14f + 0.05f, 1e-6f);
  EXPECT_NEAR(limits.position_max[1], 3.50f - 0.05f, 1e-6f);  // the SDK's limits since late 2024
  EXPECT_NEAR(limits.position_max[2], 3.20f - 0.05f, 1e-6f);
  EXPECT_NEAR(limits.max_delta[2], 0.5f * 5.5f / 50.0f, 1e-6f);  // rad per tick
  // Every command the SafetyStage produces with these limits is accepted by the adapter.
  SafetyStage stage(limits);
  const float wild[7] = {-9.0f, 9.0f, 9.0f, -9.0f, 9.0f, -9.0f, 3.0f};
  JointCommand command;
  for (int i = 0; i < 200; ++i) {
    ASSERT_TRUE(stage.Apply(wild, 7, &command, nullptr).ok());
    ASSERT_TRUE((*arm)->SendCommand(command).ok()) << "tick " << i;
  }
  EXPECT_NEAR(command.position[1], 3.50f - 0.05f, 1e-5f);
}

// After construction the SDK's kp is 0: a command would be accepted and move nothing.
TEST_F(Arx5ArmTest, CommandsAreRefusedUntilGoHome) {
  auto arm = Arx5Arm::Create({"X5", "can0"});
  ASSERT_TRUE(arm.ok());
  const Status before = (*arm)->SendCommand(JointCommand{});
  EXPECT_EQ(before.code(), StatusCode::kFailedPrecondition);
  EXPECT_NE(before.message().find("GoHome"), std::string::npos) << before.ToString();
  EXPECT_NE(before.message().find("kp"), std::string::npos) << before.ToString();
  EXPECT_EQ((*arm)->Hold().code(), StatusCode::kFailedPrecondition);
  EXPECT_TRUE(arx::double_log().commands.empty());
  ArmState state;
  EXPECT_TRUE((*arm)->ReadState(&state).ok());  // reading is fine
  ASSERT_TRUE((*arm)->GoHome().ok());
  EXPECT_TRUE(arx::double_log().kp_nonzero);
  EXPECT_TRUE((*arm)->SendCommand(JointCommand{}).ok());
  EXPECT_TRUE((*arm)->Hold().ok());
  EXPECT_EQ(arx::double_log().commands.size(), 2u);
  EXPECT_EQ(arx::double_log().ignored_commands, 0);
}

// A command stamped 0 replaces the SDK's target at once (the joint controller's preview
// time is 0); stamped one control tick ahead it is interpolated to over that tick.
TEST_F(Arx5ArmTest, CommandsAreStampedOneControlTickAhead) {
  auto arm = Arx5Arm::Create({"X5", "can0"});  // the loop's default rate, 50 Hz
  ASSERT_TRUE(arm.ok());
  ASSERT_TRUE((*arm)->GoHome().ok());
  ArmState state;
  JointCommand command;
  for (int i = 0; i < 5; ++i) {
    ASSERT_TRUE((*arm)->ReadState(&state).ok());  // the SDK's clock moves on
    command.position[0] = 0.01f * static_cast<float>(i);
    ASSERT_TRUE((*arm)->SendCommand(command).ok());
  }
  ASSERT_TRUE((*arm)->Hold().ok());
  const auto& log = arx::double_log();
  ASSERT_EQ(log.commands.size(), 6u);
  for (std::size_t i = 0; i < log.commands.size(); ++i) {
    EXPECT_NEAR(log.commands[i].timestamp - log.command_times[i], 0.02, 1e-9) << "command " << i;
  }
  EXPECT_EQ(log.fixed_commands, 0);  // none jumped
  arm->reset();
  arx::double_log().Reset();
  Arx5ArmConfig fast{"L5", "can1"};
  fast.rate_hz = 100.0;
  auto arm100 = Arx5Arm::Create(fast);
  ASSERT_TRUE(arm100.ok());
  ASSERT_TRUE((*arm100)->GoHome().ok());
  ASSERT_TRUE((*arm100)->SendCommand(command).ok());
  ASSERT_EQ(arx::double_log().commands.size(), 1u);
  EXPECT_NEAR(arx::double_log().commands[0].timestamp - arx::double_log().command_times[0], 0.01, 1e-9);
  for (double bad : {0.0, -50.0, 1000.0, std::numeric_limits<double>::quiet_NaN()}) {
    fast.rate_hz = bad;
    EXPECT_EQ(Arx5Arm::Create(fast).status().code(), StatusCode::kInvalidArgument) << bad;
  }
}

// The SDK restamps its cached motor data every 2 ms, so the timestamp keeps moving on a
// dead bus; the motors' own readings (positions, velocities, currents) freeze to the bit.
TEST_F(Arx5ArmTest, ADeadBusIsSeenInTheMotorsDataNotTheTimestamp) {
  auto arm = Arx5Arm::Create({"X5", "can0"});
  ASSERT_TRUE(arm.ok());
  ASSERT_TRUE((*arm)->GoHome().ok());
  ArmState state;
  for (int i = 0; i < 200; ++i) ASSERT_TRUE((*arm)->ReadState(&state).ok()) << "live bus, read " << i;
  arx::double_log().motors_live = false;
  double last = state.timestamp_s;
  int failed_at = -1;
  Status failure;
  for (int i = 0; i < 200 && failed_at < 0; ++i) {
    failure = (*arm)->ReadState(&state);
    if (!failure.ok()) {
      failed_at = i;
    } else {
      EXPECT_GT(state.timestamp_s, last);  // what the loop's stale-state check watches
      last = state.timestamp_s;
    }
  }
  ASSERT_GE(failed_at, 0) << "a frozen bus was never reported";
  EXPECT_EQ(failure.code(), StatusCode::kUnavailable);
  EXPECT_NE(failure.message().find("CAN"), std::string::npos) << failure.ToString();
  EXPECT_LE(failed_at, 30);
  EXPECT_GE(failed_at, 5);  // not on the first unchanged reading
  // It stays reported until the bus lives again.
  EXPECT_EQ((*arm)->ReadState(&state).code(), StatusCode::kUnavailable);
  arx::double_log().motors_live = true;
  EXPECT_TRUE((*arm)->ReadState(&state).ok());
  // Before GoHome and while damping (kp 0, an arm at rest may read the same) it is not counted.
  ASSERT_TRUE((*arm)->Damp().ok());
  arx::double_log().motors_live = false;
  for (int i = 0; i < 100; ++i) ASSERT_TRUE((*arm)->ReadState(&state).ok()) << "damping, read " << i;
}

// The same through the control loop: on a dead bus the episode ends with an arm error and
// the arm damps, where before it ran on to max_ticks.
TEST_F(Arx5ArmTest, TheControlLoopStopsOnADeadBus) {
  auto arm = Arx5Arm::Create({"X5", "can0"});
  ASSERT_TRUE(arm.ok());
  ASSERT_TRUE((*arm)->GoHome().ok());
  testing::FakePolicyConnection policy([](const ChunkRequest&, ChunkReply* reply) {
    reply->horizon = 8;
    reply->row_dim = 7;
    reply->actions.assign(8 * 7, 0.0f);  // hold the home pose, gripper open
  });
  testing::FreeTask task;
  task.on_tick = [](int tick) {
    if (tick == 20) arx::double_log().motors_live = false;
  };
  ControlLoopConfig config;
  config.n_exec = 4;
  config.max_ticks = 150;
  config.watchdog_periods = 10.0;
  config.end_episode_timeout_s = 0.5;
  ControlLoop loop(config, (*arm)->Limits(config.rate_hz), arm->get(), &policy, &task);
  auto report = loop.RunEpisode("arx5-dead-bus");
  ASSERT_TRUE(report.ok()) << report.status().ToString();
  EXPECT_EQ(report->stop, StopReason::kArmError) << StopReasonName(report->stop) << ": " << report->detail;
  EXPECT_LT(report->ticks, 60);
  EXPECT_GE(arx::double_log().damping_calls, 1);
  EXPECT_GT(report->rows_sent, 0);
  EXPECT_EQ(arx::double_log().ignored_commands, 0);
}

}  // namespace
}  // namespace traceflow::bridge
