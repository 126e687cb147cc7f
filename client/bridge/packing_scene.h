// PackingScene: the packing mock task (sim/packing_mock/packing_task.h) played on a
// SimArm, so that the bridge's simulated episodes are scored by the task's own success
// check (docs/bridge.md). The arm is a 2-joint gantry whose joints are the end effector's
// x and y (table units); the policy's rows (dx, dy, gripper) are deltas (ActionMode::kDelta).
// After every tick the scene steps a mock::PackingEnv with the arm's MEASURED motion and
// gripper, so grasps and releases follow what the arm did, not what it was told.
//
// Observation sent to the policy server: mock::Observation's fields under the keys the
// packing mock server reads (docs/bridge.md): "observation/ee" [2], "observation/gripper"
// [1], "observation/held" int (−1 none), "observation/fruit" [3, 2], "observation/in_box"
// [3] (0/1), "observation/box" [2], "observation/last_move" [2], "observation/step" int,
// all float32; and "prompt".
//
// Thread safety: one scene per episode runner thread.
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <vector>
#include <string>

#include "client/bridge/camera_source.h"
#include "client/bridge/observation.h"
#include "client/bridge/safety_stage.h"
#include "client/bridge/sim_arm.h"
#include "sim/packing_mock/packing_task.h"
#include "sim/packing_mock/vlm_features.h"

namespace traceflow::bridge {

class PackingScene : public EpisodeTask {
 public:
  // `arm` must have dof 2 and outlive the scene; the task config must be valid.
  PackingScene(SimArm* arm, const mock::PackingTaskConfig& task, std::string prompt = "pack the fruits");

  // The arm the scene expects: 2 joints on [−1, 1], fast first-order response.
  static SimArmConfig ArmConfig(const mock::PackingTaskConfig& task);
  // The SafetyStage limits that fit the task: [−1, 1], max_speed per tick, delta rows.
  static SafetyLimits Limits(const mock::PackingTaskConfig& task);

  // A new episode from `seed` (mock::MakeLayout): the arm is placed at the layout's start.
  Status Reset(std::uint64_t seed);

  Status Fill(const ArmState& arm, Observation* observation) override;
  Status AfterTick(const ArmState& arm, bool row_sent) override;
  bool done() const override;

  // The episode's outcome by the task's success check (final once done()).
  mock::EpisodeOutcome outcome() const;
  const mock::PackingEnv* env() const { return env_.get(); }
  const mock::PackingTaskConfig& task() const { return task_; }
  // The mock VLM state (mock::VlmStateEncoder, noise-free) of the scene before each tick
  // that sent a row: rows × state_dim, the head inputs of the episode's local trace file.
  const std::vector<float>& head_inputs() const { return head_inputs_; }
  int head_input_dim() const { return encoder_ ? encoder_->state_dim() : 0; }

 private:
  SimArm* arm_;
  mock::PackingTaskConfig task_;
  std::string prompt_;
  std::unique_ptr<mock::PackingEnv> env_;
  JointVector last_position_{};
  std::optional<mock::VlmStateEncoder> encoder_;
  std::vector<float> head_inputs_;
};

// A synthetic camera looking down on a PackingScene: the table [−1, 1]² fills the frame's
// height, centred (a 4:3 frame such as 240 × 320 leaves side bars, as a real camera's does
// after resize-with-pad). Drawn each Capture from the scene's current state: the box (blue
// square of box_radius), the fruits (0 red, 1 green, 2 yellow discs; a held one at the
// gripper), the gripper (white ring, filled when closed). Frames therefore change with the
// scene, for tests and the simulated deployment (`--camera KEY=scene`).
class PackingSceneCamera : public CameraSource {
 public:
  // `scene` must outlive the camera.
  PackingSceneCamera(const PackingScene* scene, int height = 240, int width = 320)
      : scene_(scene), height_(height), width_(width) {}
  Status Capture(Image* image) override;

 private:
  const PackingScene* scene_;
  int height_;
  int width_;
};

}  // namespace traceflow::bridge
