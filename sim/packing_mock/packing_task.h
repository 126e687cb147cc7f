// The simulated ordered-packing task (docs/mock-policy.md): a 2-D table with three fruits
// (identities 0, 1, 2) and a box. The task is to put the fruits into the box in the order
// 0 → 1 → 2; only ScoreEpisode (the success check) and the scripted expert
// (packing_policy.h) know that order. Each episode's layout comes from a seed: the fruits
// sit in three slots on an arc around the box, in a random permutation, with jitter.
//
// The robot is an end effector (x, y) with a gripper. An action is (dx, dy, gripper) in
// robot units: dx, dy are clipped to ±max_speed per step, the gripper to [0, 1] (> 0.5 =
// closed). Closing within grasp_radius of a loose fruit grasps it; opening while holding
// releases it: into the box inside box_radius, otherwise the fruit drops where it is.
//
// Thread safety: a PackingEnv is a plain value (one episode); distinct envs are
// independent. The free functions are pure.
#pragma once

#include <array>
#include <cstdint>
#include <vector>

#include "common/status.h"

namespace traceflow::mock {

// Actions per control step: dx, dy, gripper (the robot's d_robot; the model's d too).
inline constexpr int kPackingActionDim = 3;
inline constexpr int kFruitCount = 3;

struct Vec2 {
  double x = 0.0;
  double y = 0.0;
};

struct PackingTaskConfig {
  int horizon = 10;          // H: actions per chunk
  int n_exec = 5;            // actions executed per query before replanning
  int max_steps = 120;       // control steps per episode (the step limit)
  double max_speed = 0.05;   // |dx|, |dy| per step, table units
  double slot_radius = 0.5;  // distance of the three fruit slots from the box's nominal centre
  std::array<double, 3> slot_angles_deg{50.0, 90.0, 130.0};  // slot directions seen from the box
  double slot_jitter = 0.03;                                 // uniform ± per axis on each fruit's position
  double box_jitter = 0.03;                                  // uniform ± per axis on the box's position
  double start_jitter = 0.02;  // uniform ± per axis on the start position (at the box)
  double grasp_radius = 0.04;  // closing the gripper this close to a fruit grasps it
  double box_radius = 0.08;    // releasing this close to the box centre puts the fruit in

  // OK when the fields are usable (H >= 1, 1 <= n_exec <= H, positive sizes).
  Status Validate() const;
};

// One episode's initial scene.
struct Layout {
  Vec2 box;
  std::array<Vec2, kFruitCount> fruit;         // by fruit identity
  std::array<int, kFruitCount> slot_of_fruit;  // which slot (0, 1, 2 = left to right) holds fruit i
  Vec2 start;                                  // the end effector's start position
};

// The layout of episode `seed`: a uniformly random permutation of fruits to slots, jitter.
Layout MakeLayout(const PackingTaskConfig& config, std::uint64_t seed);

// The permutation of a layout as an index in [0, 6) (for tests and diagnostics only).
int PermutationIndex(const Layout& layout);

// What the robot observes at one control step (everything but the task's order).
struct Observation {
  Vec2 ee;
  double gripper = 0.0;  // last commanded gripper value in [0, 1]
  int held = -1;         // the fruit in the gripper, -1 none
  std::array<Vec2, kFruitCount> fruit;
  std::array<bool, kFruitCount> in_box{};
  Vec2 box;
  Vec2 last_move;  // the previous step's executed displacement (proprioceptive velocity)
  int step = 0;    // control steps executed so far
};

// The measured outcome of one episode (paper Table III conventions).
struct EpisodeOutcome {
  std::vector<int> packed;      // fruits in the order they entered the box
  bool success = false;         // TSR: all three packed in the correct order within the limit
  bool wrong_sequence = false;  // WS: some fruit entered the box out of order
  int stages = 0;               // CSR numerator: fruits in the box, order-insensitive (0..3)
  int steps = 0;                // control steps used
};

// The task's success check: the only place besides the scripted expert that knows the order.
EpisodeOutcome ScoreEpisode(const std::vector<int>& packed, int steps);

// The fruit the correct order asks for next, given which fruits are in the box; -1 when
// all are packed. For the scripted expert only.
int NextFruitInCorrectOrder(const std::array<bool, kFruitCount>& in_box);

class PackingEnv {
 public:
  // A new episode at `layout`. The config must be valid.
  PackingEnv(const PackingTaskConfig& config, const Layout& layout);

  // The current observation.
  Observation Observe() const;
  // Executes one action (kPackingActionDim floats, robot units). INVALID_ARGUMENT on NaN/Inf
  // (the state is then unchanged), FAILED_PRECONDITION when the episode is done.
  Status Step(const float* action);
  // True once every fruit is in the box or the step limit is reached.
  bool done() const;
  // Control steps executed.
  int steps() const { return steps_; }
  // The outcome so far (final once done()).
  EpisodeOutcome Outcome() const { return ScoreEpisode(packed_, steps_); }
  const Layout& layout() const { return layout_; }

 private:
  PackingTaskConfig config_;
  Layout layout_;
  Vec2 ee_;
  double gripper_ = 0.0;
  int held_ = -1;
  std::array<Vec2, kFruitCount> fruit_;
  std::array<bool, kFruitCount> in_box_{};
  std::vector<int> packed_;
  Vec2 last_move_;
  int steps_ = 0;
};

}  // namespace traceflow::mock
