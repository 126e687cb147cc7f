// The scripted expert of the MuJoCo packing task (docs/mujoco-packing.md): a closed-loop
// state machine on the TRUE state (privileged, as scripted demonstrators are) that packs the
// objects in a given order. For each object: approach above it, descend, close, lift and
// check the grasp (retry if it failed), carry to a free corner of the box, lower, release,
// retreat. Its action is what the policy outputs: (dx, dy, dz, g) per control step.
//
// Thread safety: one ScriptedExpert per episode and thread.
#pragma once

#include <cstdint>

#include "sim/mujoco_packing/packing_env.h"
#include "sim/packing_mock/random.h"

namespace traceflow::sim {

struct ExpertConfig {
  double travel_z = 0.12;      // carry height of the fingertip centre, m
  double box_floor = 0.01;     // top of the box floor, m
  double release_gap = 0.012;  // the object is released this far above the floor, m
  double min_release_z = 0.035;  // lowest fingertip centre when releasing, m
  double min_grasp_z = 0.022;  // lowest fingertip centre (fingers are 0.04 tall), m
  double xy_tolerance = 0.006; // "arrived" in x/y, m
  double z_tolerance = 0.005;  // "arrived" in z, m
  int close_steps = 3;         // control steps the gripper closes before lifting
  int release_steps = 2;       // control steps the gripper opens before retreating
  int max_attempts = 4;        // grasp attempts per object before giving it up
  double action_noise = 0.0015;  // Gaussian noise on dx, dy, dz, m (demo diversity)
  // Proportional gain of the motion: (dx, dy, dz) = clip(gain * (goal - target), +-0.03).
  // 1 jumps to the goal in one step once within 3 cm (the chunk's last delta is then a
  // sawtooth function of the distance); < 1 approaches geometrically (smooth in the distance).
  double gain = 1.0;
  // A perturbed grasp (tests, failure demos): the fingers aim this far off the object's
  // centre (x, y) and this much higher (z), m. 0 = the nominal grasp.
  Vec3 grasp_offset{0.0, 0.0, 0.0};
  // Drop points: the box centre +- these (the open fingers, 0.11 wide along y, stay clear
  // of the walls at +-0.09).
  double corner_x = 0.045, corner_y = 0.028;  // m
  int phase_timeout = 30;      // control steps a phase may take before the grasp starts over
};

class ScriptedExpert {
 public:
  // Packs in `order`; `seed` drives the action noise.
  ScriptedExpert(const ExpertConfig& config, const Order& order, std::uint64_t seed);

  // The next action (kActionDim floats written to `action`) for the true state `s`.
  void Act(const PackingState& s, float* action);

  // True when every object is in the box or has been given up.
  bool done() const { return phase_ == Phase::kDone; }
  // Grasp attempts that lifted nothing, summed over the objects.
  int failed_grasps() const { return failed_grasps_; }

 private:
  enum class Phase { kApproach, kDescend, kClose, kLift, kCarry, kLower, kRelease, kRetreat, kWait, kDone };
  // Chooses the next object in order_ (sets current_, kApproach); else kWait while a
  // released object settles, or kDone. Returns whether an object was chosen.
  bool PickNext(const PackingState& s);

  ExpertConfig config_;
  Order order_;
  mock::Rng rng_;
  Phase phase_ = Phase::kApproach;
  int current_ = -1;           // object being handled, -1 before the first pick
  int counter_ = 0;            // steps spent in kClose / kRelease
  int attempts_ = 0;           // grasp attempts on current_
  int failed_grasps_ = 0;
  std::array<int, kNumObjects> released_at_{-1000, -1000, -1000, -1000};  // step of release
  std::array<bool, kNumObjects> given_up_{};
  std::array<double, 2> grasp_xy_{};  // where the fingers closed
  double release_z_ = 0.0;     // fingertip height of the current release
  int phase_start_ = 0;        // step the current phase began
};

}  // namespace traceflow::sim
