#include "client/bridge/sim_arm.h"

#include <gtest/gtest.h>

#include <memory>

namespace traceflow::bridge {
namespace {

// A manual clock the test advances.
struct ManualClock {
  double now = 100.0;
  SimClock fn() {
    return [this] { return now; };
  }
};

SimArmConfig TwoJoints() {
  SimArmConfig config;
  config.dof = 2;
  for (int j = 0; j < 2; ++j) {
    config.position_min[j] = -1.0f;
    config.position_max[j] = 1.0f;
    config.velocity_max[j] = 2.0f;
  }
  config.time_constant_s = 0.01;
  return config;
}

JointCommand Target(float a, float b, float gripper = 0.0f) {
  JointCommand c;
  c.position[0] = a;
  c.position[1] = b;
  c.gripper = gripper;
  return c;
}

TEST(SimArm, FollowsTheTargetWithAFirstOrderResponseAndVelocityLimit) {
  ManualClock clock;
  auto arm = SimArm::Create(TwoJoints(), clock.fn());
  ASSERT_TRUE(arm.ok());
  ASSERT_TRUE((*arm)->SendCommand(Target(0.01f, 0.5f, 1.0f)).ok());
  clock.now += 0.01;  // one time constant
  ArmState s;
  ASSERT_TRUE((*arm)->ReadState(&s).ok());
  EXPECT_NEAR(s.position[0], 0.01f * (1.0f - 0.3679f), 2e-4f);  // first order: 1 − e^{−1}
  EXPECT_NEAR(s.position[1], 0.02f, 1e-4f);                      // 2 units/s for 10 ms: velocity-limited
  EXPECT_NEAR(s.timestamp_s, 100.01, 1e-9);
  clock.now += 1.0;
  ASSERT_TRUE((*arm)->ReadState(&s).ok());
  EXPECT_NEAR(s.position[0], 0.01f, 1e-5f);
  EXPECT_NEAR(s.position[1], 0.5f, 1e-5f);
  EXPECT_NEAR(s.gripper, 1.0f, 1e-5f);
  // The limits hold even for a target outside them.
  ASSERT_TRUE((*arm)->SendCommand(Target(3.0f, -3.0f)).ok());
  clock.now += 2.0;
  ASSERT_TRUE((*arm)->ReadState(&s).ok());
  EXPECT_FLOAT_EQ(s.position[0], 1.0f);
  EXPECT_FLOAT_EQ(s.position[1], -1.0f);
}

TEST(SimArm, CommandLatencyDelaysTheTarget) {
  ManualClock clock;
  SimArmConfig config = TwoJoints();
  config.command_latency_s = 0.02;
  SimArm arm(config, clock.fn());
  ASSERT_TRUE(arm.SendCommand(Target(0.2f, 0.0f)).ok());
  clock.now += 0.019;
  EXPECT_FLOAT_EQ(arm.TrueState().position[0], 0.0f);
  clock.now += 0.2;
  EXPECT_NEAR(arm.TrueState().position[0], 0.2f, 1e-4f);
}

TEST(SimArm, DroppedCommandsNeverMoveTheArm) {
  ManualClock clock;
  SimArm arm(TwoJoints(), clock.fn());
  SimFaults faults;
  faults.drop_command_probability = 1.0;
  arm.SetFaults(faults);
  for (int i = 0; i < 10; ++i) ASSERT_TRUE(arm.SendCommand(Target(0.5f, 0.5f)).ok());
  clock.now += 1.0;
  EXPECT_FLOAT_EQ(arm.TrueState().position[0], 0.0f);
  EXPECT_EQ(arm.commands_received(), 10);
  EXPECT_EQ(arm.commands_dropped(), 10);
  faults.drop_command_probability = 0.5;
  faults.seed = 7;
  arm.SetFaults(faults);
  for (int i = 0; i < 200; ++i) ASSERT_TRUE(arm.SendCommand(Target(0.5f, 0.5f)).ok());
  EXPECT_GT(arm.commands_dropped() - 10, 60);
  EXPECT_LT(arm.commands_dropped() - 10, 140);
}

TEST(SimArm, StaleStateFreezesTheReadingButNotTheArm) {
  ManualClock clock;
  SimArm arm(TwoJoints(), clock.fn());
  SimFaults faults;
  faults.stale_state = true;
  arm.SetFaults(faults);
  ArmState first;
  ASSERT_TRUE(arm.ReadState(&first).ok());
  ASSERT_TRUE(arm.SendCommand(Target(0.3f, 0.0f)).ok());
  clock.now += 0.5;
  ArmState later;
  ASSERT_TRUE(arm.ReadState(&later).ok());
  EXPECT_EQ(later.timestamp_s, first.timestamp_s);
  EXPECT_FLOAT_EQ(later.position[0], first.position[0]);
  EXPECT_NEAR(arm.TrueState().position[0], 0.3f, 1e-4f);
  arm.SetFaults(SimFaults{});
  ASSERT_TRUE(arm.ReadState(&later).ok());
  EXPECT_NEAR(later.position[0], 0.3f, 1e-4f);
}

TEST(SimArm, AStuckJointDoesNotMove) {
  ManualClock clock;
  SimArm arm(TwoJoints(), clock.fn());
  SimFaults faults;
  faults.stuck_joint = 1;
  arm.SetFaults(faults);
  ASSERT_TRUE(arm.SendCommand(Target(0.3f, 0.3f)).ok());
  clock.now += 0.5;
  const ArmState s = arm.TrueState();
  EXPECT_NEAR(s.position[0], 0.3f, 1e-4f);
  EXPECT_FLOAT_EQ(s.position[1], 0.0f);
}

TEST(SimArm, DampingStopsTheArmAndRefusesCommandsUntilHome) {
  ManualClock clock;
  SimArm arm(TwoJoints(), clock.fn());
  ASSERT_TRUE(arm.SendCommand(Target(0.8f, 0.0f)).ok());
  clock.now += 0.05;
  ASSERT_TRUE(arm.Damp().ok());
  const float at_damp = arm.TrueState().position[0];
  clock.now += 1.0;
  EXPECT_FLOAT_EQ(arm.TrueState().position[0], at_damp);
  EXPECT_TRUE(arm.damping());
  EXPECT_EQ(arm.SendCommand(Target(0.0f, 0.0f)).code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(arm.Hold().code(), StatusCode::kFailedPrecondition);
  ASSERT_TRUE(arm.GoHome().ok());
  EXPECT_FALSE(arm.damping());
  clock.now += 1.0;
  EXPECT_NEAR(arm.TrueState().position[0], 0.0f, 1e-4f);
}

TEST(SimArm, InvalidConfigsAreRefused) {
  SimArmConfig config = TwoJoints();
  config.dof = 0;
  EXPECT_FALSE(SimArm::Create(config).ok());
  config = TwoJoints();
  config.velocity_max[0] = 0.0f;
  EXPECT_FALSE(SimArm::Create(config).ok());
  config = TwoJoints();
  config.home[1] = 5.0f;
  EXPECT_FALSE(SimArm::Create(config).ok());
}

}  // namespace
}  // namespace traceflow::bridge
