// The MuJoCo ordered-packing scene (docs/mujoco-packing.md): a tabletop, an x/y/z gantry
// with a two-finger gripper, four objects of different shapes at continuous random
// positions, and an open box. The task is to put the objects into the box in a fixed order;
// a task id names the order. PackingEnv owns one mjModel/mjData pair and steps it at the
// control rate (10 Hz, 25 physics substeps of 4 ms); the policy commands position targets.
//
// Thread safety: a PackingEnv is not shared; use one per thread. Create may be called from
// several threads (model loads are serialized); nothing else is global.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "common/status.h"

struct mjModel_;
struct mjData_;

namespace traceflow::sim {

inline constexpr int kNumObjects = 4;   // k = 0 cube, 1 cylinder, 2 ball, 3 prism
inline constexpr int kActionDim = 4;    // (dx, dy, dz, g)

using Vec3 = std::array<double, 3>;
using Order = std::array<int, kNumObjects>;  // order[i] = the object to place i-th

// Object names, by identity index.
const char* ObjectName(int k);
// Half height of object k standing upright (its centre's height on the table), metres.
double ObjectHalfHeight(int k);

// The path of assets/packing.xml: beside the running executable (assets/ installed there)
// if present, else the source tree's copy (TRACEFLOW_SIM_ASSET_DIR, set at build time).
std::string DefaultModelPath();

// Task names: "pack-" followed by the order's digits, e.g. "pack-0213".
std::string TaskName(const Order& order);
// Parses "0213" or "pack-0213" into an order; INVALID_ARGUMENT unless a permutation of 0..3.
Result<Order> ParseOrder(const std::string& text);
// A uniformly random permutation of 0..3 from `seed`.
Order RandomOrder(std::uint64_t seed);

struct Layout {
  std::array<std::array<double, 2>, kNumObjects> objects{};  // x, y
  std::array<double, kNumObjects> yaw{};                     // rad
  std::array<double, 2> box{};                               // box centre x, y
};

// How scenes vary between episodes (docs/mujoco-packing.md, "Layout regimes").
enum class LayoutRegime {
  kContinuous,  // every episode a fresh scene: objects anywhere in the object region
  kRegions,     // one nominal scene per task, each object jittered by +-J (LIBERO's init
                // regions, a real tabletop reset by hand): the bank's scenes repeat
};
// "continuous" / "regions".
const char* LayoutRegimeName(LayoutRegime regime);
// Parses "continuous" / "regions"; INVALID_ARGUMENT otherwise.
Result<LayoutRegime> ParseLayoutRegime(const std::string& name);

// Where things start. Continuous: random positions, rejection-sampled without overlap.
// Regions: `nominal`'s positions, each object moved uniformly by +-region_jitter per axis
// and the box by +-region_box_jitter (rejection-sampled to keep min_separation), every yaw
// uniformly random.
struct LayoutConfig {
  LayoutRegime regime = LayoutRegime::kContinuous;
  double box_x = 0.0, box_y = 0.22;  // nominal box centre, m
  double box_jitter = 0.04;          // continuous: uniform +- per axis, m
  double obj_x_min = -0.26, obj_x_max = 0.26;   // continuous: object region on the table, m
  double obj_y_min = -0.26, obj_y_max = 0.06;
  double min_separation = 0.09;      // between object centres, m
  double box_clearance = 0.17;       // continuous: object centre to box centre (Chebyshev), m
  double region_jitter = 0.03;       // regions: J, uniform +- per axis on each object, m
  double region_box_jitter = 0.01;   // regions: uniform +- per axis on the box, m
  Layout nominal;                    // regions: the task's nominal scene (NominalLayout)
};

// The nominal scene of the task packed in `task_order` (regions regime): the box at
// (0, 0.22) and the objects on four fixed slots, x = -0.21, -0.07, 0.07, 0.21 and
// y = -0.12, -0.16, -0.12, -0.16, object k on the slot a permutation derived from the task
// name gives (chosen once per task, the same in every process; yaw 0).
Layout NominalLayout(const Order& task_order);

// The layout config of the regions regime with jitter J (m) around `task_order`'s nominal
// scene.
LayoutConfig RegionsLayout(const Order& task_order, double jitter);

// INVALID_ARGUMENT unless the jitters are finite, in [0, 0.1] m, and the separation positive.
Status ValidateLayoutConfig(const LayoutConfig& config);

// A layout from `seed` (deterministic). Falls back to a larger search if needed; never fails
// for a config that ValidateLayoutConfig accepts.
Layout SampleLayout(std::uint64_t seed, const LayoutConfig& config = {});

// The embodiment's action map: the target moves by gain * (dx, dy, dz) + offset per step.
// The identity for the robot itself; a small gain/offset gives demos of a "slightly
// different embodiment" (round-0 bank).
struct ActionMap {
  double gain = 1.0;
  Vec3 offset{0.0, 0.0, 0.0};  // m per step
};

struct PackingEnvConfig {
  std::string model_path;        // "" = DefaultModelPath()
  int substeps = 50;             // physics steps per control step (dt 0.002 s in the MJCF)
  int max_steps = 300;           // control steps per episode
  double max_delta = 0.03;       // |dx|, |dy|, |dz| clip per step, m (0.3 m/s at 10 Hz)
  Vec3 workspace_min{-0.34, -0.34, 0.022};  // target clamp, m
  Vec3 workspace_max{0.34, 0.34, 0.20};
  Vec3 start{0.0, -0.05, 0.14};  // gantry start position, m
  double open_gap = 0.09;        // finger gap at g = 0, m
  double rest_speed = 0.03;      // an object is at rest below this speed, m/s
  ActionMap action_map;
};

// The true state after a step (what the scripted expert and the success checks read).
struct PackingState {
  int step = 0;                  // control steps taken
  Vec3 ee{};                     // fingertip centre, m
  Vec3 target{};                 // position target the actuators track, m
  double finger_gap = 0.0;       // m
  double grip_cmd = 0.0;         // last g, clipped to [0, 1]
  std::array<double, 2> box{};   // box centre x, y
  std::array<Vec3, kNumObjects> obj{};        // object centres, m
  std::array<double, kNumObjects> upright{};  // z component of the object's z axis
  std::array<double, kNumObjects> speed{};    // linear speed, m/s
  std::array<bool, kNumObjects> inside{};     // centre inside the box volume (moving or not)
  std::array<bool, kNumObjects> in_box{};     // inside, at rest, not touched by a finger
  std::array<bool, kNumObjects> held{};       // touched by both fingers
  std::vector<int> entry_order;  // objects in the order they first came to rest in the box
};

// Task metrics of one episode (as the paper's Table III).
struct EpisodeScore {
  bool success = false;   // TSR: all objects in the box at the end, entered in `order`
  bool wrong_order = false;  // WS: some object entered the box before an earlier one of `order`
  int placed = 0;         // objects in the box at the end (CSR numerator)
};
EpisodeScore ScoreEpisode(const PackingState& final_state, const Order& order);

class PackingEnv {
 public:
  // Loads the MJCF; NOT_FOUND / INVALID_ARGUMENT (with MuJoCo's message) if it cannot.
  static Result<std::unique_ptr<PackingEnv>> Create(const PackingEnvConfig& config = {});
  ~PackingEnv();
  PackingEnv(const PackingEnv&) = delete;
  PackingEnv& operator=(const PackingEnv&) = delete;

  // Puts the box and the objects where `layout` says, the gantry at config.start, gripper
  // open, and lets the objects settle (not counted as steps).
  Status Reset(const Layout& layout);

  // One control step: `action` holds kActionDim floats (dx, dy, dz, g). NaN or Inf is
  // INVALID_ARGUMENT and nothing moves. Deltas are clipped to max_delta, g to [0, 1].
  // INTERNAL if the physics diverged (MuJoCo's bad-acceleration warning); the episode is
  // then over (Done() is true) and its state is the last good one.
  Status Step(const float* action);

  const PackingState& state() const { return state_; }
  const PackingEnvConfig& config() const { return config_; }
  // True when every object is in the box or max_steps were taken.
  bool Done() const;

 private:
  PackingEnv(const PackingEnvConfig& config, mjModel_* model, mjData_* data);
  Status ResolveIds();
  void UpdateState();

  PackingEnvConfig config_;
  mjModel_* model_;
  mjData_* data_;
  PackingState state_;
  // Ids and addresses resolved once.
  int box_body_ = -1;
  int qpos_gx_ = -1, qpos_gy_ = -1, qpos_gz_ = -1, qpos_fl_ = -1, qpos_fr_ = -1;
  int dof_gz_ = -1;
  int finger_geom_l_ = -1, finger_geom_r_ = -1;
  std::array<int, kNumObjects> obj_body_{}, obj_geom_{}, obj_qpos_{}, obj_dof_{};
  double hand_weight_ = 0.0;  // N, cancelled on the z joint (gravity compensation)
  bool diverged_ = false;
};

}  // namespace traceflow::sim
