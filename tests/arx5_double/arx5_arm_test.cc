// Arx5Arm against the arx5-sdk test double (tests/arx5_double/sdk): configuration checks,
// the gripper's unit conversion, joint limits, and the SDK calls each RobotArm call makes.
#include "client/bridge/arx5_arm.h"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>

#include "app/joint_controller.h"

namespace traceflow::bridge {
namespace {

class Arx5ArmTest : public ::testing::Test {
 protected:
  void SetUp() override { arx::double_log().Reset(); }
};

TEST_F(Arx5ArmTest, ModelAndInterfaceAreRequiredAndChecked) {
  EXPECT_EQ(Arx5Arm::Create({"", "can0"}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Arx5Arm::Create({"x5", "can0"}).status().code(), StatusCode::kInvalidArgument);  // exact names
  EXPECT_EQ(Arx5Arm::Create({"X7Left", "can0"}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Arx5Arm::Create({"X5", ""}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Arx5Arm::Create({"X5", "can0; rm -rf"}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(Arx5Arm::Create({"X5", "a_very_long_interface_name"}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(arx::double_log().constructed, 0);  // nothing reached the SDK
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
  EXPECT_NE(missing.status().message().find("can9 not found"), std::string::npos);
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
}

TEST_F(Arx5ArmTest, OutOfLimitOrNonFiniteCommandsNeverReachTheSdk) {
  auto arm = Arx5Arm::Create({"X5", "can0"});
  ASSERT_TRUE(arm.ok());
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
  ASSERT_TRUE((*arm)->Damp().ok());
  EXPECT_EQ(arx::double_log().damping_calls, 1);
  EXPECT_EQ((*arm)->SendCommand(JointCommand{}).code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ((*arm)->Hold().code(), StatusCode::kFailedPrecondition);
  EXPECT_TRUE(arx::double_log().commands.empty());
  ASSERT_TRUE((*arm)->GoHome().ok());
  EXPECT_EQ(arx::double_log().home_calls, 1);
  EXPECT_TRUE((*arm)->SendCommand(JointCommand{}).ok());
}

TEST_F(Arx5ArmTest, SafetyLimitsComeFromTheSdksRobotConfig) {
  auto arm = Arx5Arm::Create({"X5", "can0"});
  ASSERT_TRUE(arm.ok());
  const SafetyLimits limits = (*arm)->Limits(50.0, 0.05f, 0.5f);
  ASSERT_TRUE(limits.Validate().ok());
  EXPECT_EQ(limits.dof, 6);
  EXPECT_EQ(limits.mode, ActionMode::kAbsolute);
  EXPECT_NEAR(limits.position_min[0], -3.14f + 0.05f, 1e-6f);
  EXPECT_NEAR(limits.position_max[2], 3.24f - 0.05f, 1e-6f);
  EXPECT_NEAR(limits.max_delta[2], 0.5f * 5.5f / 50.0f, 1e-6f);  // rad per tick
  // Every command the SafetyStage produces with these limits is accepted by the adapter.
  SafetyStage stage(limits);
  const float wild[7] = {-9.0f, 9.0f, 9.0f, -9.0f, 9.0f, -9.0f, 3.0f};
  JointCommand command;
  for (int i = 0; i < 200; ++i) {
    ASSERT_TRUE(stage.Apply(wild, 7, &command, nullptr).ok());
    ASSERT_TRUE((*arm)->SendCommand(command).ok()) << "tick " << i;
  }
  EXPECT_NEAR(command.position[1], 3.14f - 0.05f, 1e-5f);
}

}  // namespace
}  // namespace traceflow::bridge
