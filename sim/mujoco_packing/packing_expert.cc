#include "sim/mujoco_packing/packing_expert.h"

#include <algorithm>
#include <cmath>

namespace traceflow::sim {
namespace {

// Steps after a release during which the object is left to settle before it counts as
// "not in the box" again (it falls and comes to rest within about 0.5 s).
constexpr int kSettleWindow = 12;

}  // namespace

ScriptedExpert::ScriptedExpert(const ExpertConfig& config, const Order& order, std::uint64_t seed)
    : config_(config), order_(order), rng_(seed) {}

bool ScriptedExpert::PickNext(const PackingState& s) {
  bool waiting = false;
  for (int k : order_) {
    const auto kk = static_cast<std::size_t>(k);
    if (s.in_box[kk] || given_up_[kk]) continue;
    if (s.inside[kk] || s.step - released_at_[kk] < kSettleWindow) {  // still settling in the box
      waiting = true;
      continue;
    }
    current_ = k;
    attempts_ = 0;
    phase_ = Phase::kApproach;
    phase_start_ = s.step;
    return true;
  }
  current_ = -1;
  phase_ = waiting ? Phase::kWait : Phase::kDone;
  return false;
}

void ScriptedExpert::Act(const PackingState& s, float* action) {
  const ExpertConfig& c = config_;
  Vec3 goal = s.target;
  double grip = s.grip_cmd;
  if (current_ < 0) {
    if (!PickNext(s)) {
      goal = {s.target[0], s.target[1], c.travel_z};
      grip = 0.0;
    }
  }
  // Drop point: the box corner with the index of the objects already in the box.
  int in_box = 0;
  for (bool b : s.in_box) in_box += b ? 1 : 0;
  const int slot = std::min(in_box, kNumObjects - 1);
  const double drop_x = s.box[0] + ((slot & 1) ? c.corner_x : -c.corner_x);
  const double drop_y = s.box[1] + ((slot & 2) ? c.corner_y : -c.corner_y);
  // A phase that takes too long (pushed object, blocked fingers) starts the grasp over.
  if (current_ >= 0 && phase_ != Phase::kApproach && s.step - phase_start_ > c.phase_timeout) {
    ++failed_grasps_;
    phase_ = Phase::kApproach;
    phase_start_ = s.step;
  }

  // Phase transitions, then the goal of the (new) phase. A few phases end in one step.
  for (int guard = 0; guard < 4 && current_ >= 0; ++guard) {
    const auto kk = static_cast<std::size_t>(current_);
    const Vec3& o = s.obj[kk];
    const double aim_x = o[0] + c.grasp_offset[0], aim_y = o[1] + c.grasp_offset[1];
    const double grasp_z =
        std::max(c.min_grasp_z, std::min(o[2], ObjectHalfHeight(current_)) + c.grasp_offset[2]);
    const double dxy_obj = std::hypot(s.ee[0] - aim_x, s.ee[1] - aim_y);
    const Phase before = phase_;
    switch (phase_) {
      case Phase::kApproach:
        goal = {aim_x, aim_y, c.travel_z};
        grip = 0.0;
        if (dxy_obj < c.xy_tolerance && s.finger_gap > 0.08 && s.speed[kk] < 0.05) phase_ = Phase::kDescend;
        break;
      case Phase::kDescend:
        goal = {aim_x, aim_y, grasp_z};
        grip = 0.0;
        if (dxy_obj > 3.0 * c.xy_tolerance) {
          phase_ = Phase::kApproach;  // the object moved (pushed): go back up
        } else if (std::abs(s.ee[2] - grasp_z) < c.z_tolerance) {
          phase_ = Phase::kClose;
          counter_ = 0;
          grasp_xy_ = {s.ee[0], s.ee[1]};
        }
        break;
      case Phase::kClose:
        goal = {grasp_xy_[0], grasp_xy_[1], grasp_z};
        grip = 1.0;
        if (counter_++ >= c.close_steps) phase_ = Phase::kLift;
        break;
      case Phase::kLift:
        goal = {grasp_xy_[0], grasp_xy_[1], c.travel_z};
        grip = 1.0;
        if (s.ee[2] > c.travel_z - 0.02) {
          if (s.held[kk] && o[2] > ObjectHalfHeight(current_) + 0.04) {
            phase_ = Phase::kCarry;
          } else {  // the grasp failed: open and try again
            ++failed_grasps_;
            if (++attempts_ >= c.max_attempts) {
              given_up_[kk] = true;
              if (!PickNext(s)) goal = {s.target[0], s.target[1], c.travel_z};
            } else {
              phase_ = Phase::kApproach;
            }
          }
        }
        break;
      case Phase::kCarry:
        goal = {drop_x, drop_y, c.travel_z};
        grip = 1.0;
        if (!s.held[kk]) {
          ++failed_grasps_;
          phase_ = Phase::kApproach;  // dropped on the way
        } else if (std::hypot(s.ee[0] - drop_x, s.ee[1] - drop_y) < c.xy_tolerance) {
          phase_ = Phase::kLower;
          // Lower until the object's bottom is release_gap above the box floor.
          const double bottom = o[2] - ObjectHalfHeight(current_);
          release_z_ = std::max(c.min_release_z, s.ee[2] - (bottom - c.box_floor - c.release_gap));
        }
        break;
      case Phase::kLower:
        goal = {drop_x, drop_y, release_z_};
        grip = 1.0;
        if (!s.held[kk]) {
          ++failed_grasps_;
          phase_ = Phase::kApproach;
        } else if (std::abs(s.ee[2] - release_z_) < c.z_tolerance) {
          phase_ = Phase::kRelease;
          counter_ = 0;
        }
        break;
      case Phase::kRelease:
        goal = {s.target[0], s.target[1], release_z_};
        grip = 0.0;
        if (counter_++ >= c.release_steps) {
          released_at_[kk] = s.step;
          phase_ = Phase::kRetreat;
        }
        break;
      case Phase::kRetreat:
        goal = {s.target[0], s.target[1], c.travel_z};
        grip = 0.0;
        if (s.ee[2] > c.travel_z - 0.02) {
          if (!PickNext(s)) goal = {s.target[0], s.target[1], c.travel_z};
        }
        break;
      case Phase::kWait:
      case Phase::kDone:
        break;
    }
    if (phase_ == before) break;
    phase_start_ = s.step;
  }
  // Close the loop on the target the actuators track, with a little noise.
  for (int i = 0; i < 3; ++i) {
    const auto ii = static_cast<std::size_t>(i);
    const double d = std::clamp(c.gain * (goal[ii] - s.target[ii]), -0.03, 0.03) + c.action_noise * rng_.Normal();
    action[i] = static_cast<float>(d);
  }
  action[3] = static_cast<float>(grip);
}

}  // namespace traceflow::sim
