#include "client/bridge/safety_stage.h"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>

#include "tests/bridge/bridge_test_util.h"

namespace traceflow::bridge {
namespace {

using testing::TwoJointLimits;

TEST(SafetyStage, ClampsToJointLimitsAndPerTickDelta) {
  SafetyStage stage(TwoJointLimits());
  JointCommand start;
  start.position[0] = 0.98f;
  start.position[1] = 0.0f;
  stage.Reset(start);
  const float row[3] = {1.5f, -0.3f, 0.7f};  // joint 0 past the limit, joint 1 past the delta
  JointCommand command;
  float sent[3];
  auto verdict = stage.Apply(row, 3, &command, sent);
  ASSERT_TRUE(verdict.ok()) << verdict.status().ToString();
  EXPECT_TRUE(verdict->clipped);
  EXPECT_FLOAT_EQ(command.position[0], 1.0f);
  EXPECT_FLOAT_EQ(command.position[1], -0.05f);
  EXPECT_FLOAT_EQ(command.gripper, 0.7f);
  EXPECT_FLOAT_EQ(sent[0], 1.0f);
  EXPECT_FLOAT_EQ(sent[1], -0.05f);
  // Inside every limit: passed unchanged.
  const float ok_row[3] = {0.97f, -0.08f, 1.0f};
  verdict = stage.Apply(ok_row, 3, &command, sent);
  ASSERT_TRUE(verdict.ok());
  EXPECT_FALSE(verdict->clipped);
  EXPECT_FLOAT_EQ(command.position[0], 0.97f);
  EXPECT_FLOAT_EQ(command.position[1], -0.08f);
}

TEST(SafetyStage, DeltaRowsAreReportedAsSent) {
  SafetyStage stage(TwoJointLimits(ActionMode::kDelta));
  JointCommand start;
  start.position[0] = 0.99f;
  stage.Reset(start);
  const float row[3] = {0.04f, -0.2f, 2.0f};
  JointCommand command;
  float sent[3];
  auto verdict = stage.Apply(row, 3, &command, sent);
  ASSERT_TRUE(verdict.ok());
  EXPECT_TRUE(verdict->clipped);
  EXPECT_FLOAT_EQ(command.position[0], 1.0f);    // joint limit
  EXPECT_FLOAT_EQ(command.position[1], -0.05f);  // per-tick delta
  EXPECT_NEAR(sent[0], 0.01f, 1e-6f);            // what the arm was actually moved by
  EXPECT_NEAR(sent[1], -0.05f, 1e-6f);
  EXPECT_FLOAT_EQ(sent[2], 1.0f);  // gripper clamped to closed
}

TEST(SafetyStage, NonFiniteRowsAreRefusedAndLeaveThePreviousCommand) {
  SafetyStage stage(TwoJointLimits());
  const float good[3] = {0.02f, 0.01f, 0.0f};
  JointCommand command;
  ASSERT_TRUE(stage.Apply(good, 3, &command, nullptr).ok());
  const JointCommand before = stage.last_command();
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float inf = std::numeric_limits<float>::infinity();
  const float rows[3][3] = {{nan, 0.0f, 0.0f}, {0.0f, inf, 0.0f}, {0.0f, 0.0f, -inf}};
  for (const auto& row : rows) {
    JointCommand out;
    out.position[0] = 42.0f;
    float sent[3] = {7.0f, 7.0f, 7.0f};
    auto verdict = stage.Apply(row, 3, &out, sent);
    ASSERT_FALSE(verdict.ok());
    EXPECT_EQ(verdict.status().code(), StatusCode::kInvalidArgument);
    EXPECT_FLOAT_EQ(out.position[0], 42.0f);  // untouched
    EXPECT_FLOAT_EQ(sent[0], 7.0f);
    EXPECT_EQ(stage.last_command().position, before.position);
  }
  EXPECT_FALSE(stage.Apply(good, 2, &command, nullptr).ok());  // wrong row size
}

TEST(SafetyStage, InvalidLimitsRefuseEveryRow) {
  SafetyLimits limits = TwoJointLimits();
  limits.max_delta[1] = 0.0f;
  EXPECT_FALSE(limits.Validate().ok());
  limits = TwoJointLimits();
  limits.position_min[0] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_FALSE(limits.Validate().ok());
  limits = TwoJointLimits();
  limits.position_max[0] = -2.0f;
  EXPECT_FALSE(limits.Validate().ok());
  SafetyStage stage(limits);
  const float row[3] = {0.0f, 0.0f, 0.0f};
  JointCommand command;
  EXPECT_FALSE(stage.Apply(row, 3, &command, nullptr).ok());
}

}  // namespace
}  // namespace traceflow::bridge
