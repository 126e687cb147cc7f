// ActionTransform: openpi's data transforms between the robot's actions and the space the
// policy normalizes (SPEC §1), so that bank windows (absolute robot units) and recorded rows
// go through the same chain as the policy's own actions. Composed with the Normalizer:
//
//   robot → model: sign flip, ALOHA gripper (inverse map), delta (− state on the mask), Normalize
//   model → robot: Unnormalize, absolute (+ state on the mask), ALOHA gripper, sign flip
//
// The steps and their order are openpi's (read at openpi 15a9616): the robot → model
// direction is what its input pipeline does to a training chunk (AlohaInputs'
// `_encode_actions_inv`: `_joint_flip_mask() * a`, then `_gripper_from_angular_inv` on the
// gripper columns; then `DeltaActions(mask)`; then `Normalize`), the model → robot direction
// what its output pipeline does to a sampled chunk (`Unnormalize`, `AbsoluteActions(mask)`,
// AlohaOutputs' `_encode_actions`: flip, then `_gripper_from_angular`). Each step is the exact
// inverse of its partner, so robot → model → robot is the identity up to float32 rounding.
//
// The state: the robot's current state in the robot's own convention, as the policy's
// observation carries it (ALOHA: `state`, 14; DROID: `joint_position` ++ `gripper_position`,
// 8; LIBERO: `observation/state`, 8). The delta step uses it as openpi's DeltaActions sees it,
// i.e. after the input transforms' state side: the same sign flip, and ALOHA's
// `_gripper_to_angular` (not the inverse of the action map: openpi decodes the state with
// another formula) on the gripper columns. Only the first `delta_mask.size()` entries are read.
//
// What the bank stores (SPEC §1): the absolute actions in the robot's convention, i.e. what
// openpi's output transforms hand the robot. Columns beyond d_robot are never touched.
//
// Pure and immutable after construction: one transform may serve several threads at once.
// Computed in double per value, rounded to float32 once per step chain. NaN or Inf in the
// input or the state is INVALID_ARGUMENT (output untouched); a finite input whose image is
// not finite (a zero ALOHA gripper state, an overflow) is INVALID_ARGUMENT too (output partial).
#pragma once

#include <cstddef>
#include <string_view>
#include <vector>

#include "common/status.h"
#include "guidance/normalizer.h"

namespace traceflow::guidance {

// The chain's steps, applied in the fixed order above. All empty: the identity (today's
// action map, bit for bit).
struct ActionTransformConfig {
  // ±1 per robot column (exactly d_robot entries), applied to actions and state alike
  // (openpi's ALOHA `_joint_flip_mask`). Empty: no flip.
  std::vector<float> sign_flip;
  // Robot columns holding an ALOHA gripper (openpi: 6 and 13): actions through
  // `_gripper_from_angular_inv` / `_gripper_from_angular`, the state through `_gripper_to_angular`.
  std::vector<int> aloha_gripper;
  // openpi's DeltaActions / AbsoluteActions mask (1 to d_robot entries; `make_bool_mask`):
  // masked columns are relative to the current state. Empty (or no true entry): absolute.
  std::vector<bool> delta_mask;

  bool empty() const { return sign_flip.empty() && aloha_gripper.empty() && delta_mask.empty(); }
};

// openpi's `make_bool_mask(*dims)`: a positive n appends n trues, a negative n appends −n
// falses, 0 appends nothing. make_bool_mask(6, -1, 6, -1) is ALOHA's.
std::vector<bool> MakeBoolMask(const std::vector<int>& dims);

// The chain of a stock openpi config family (its data config's defaults at openpi 15a9616):
//   "aloha":          LeRobotAlohaDataConfig (adapt_to_pi, use_delta_joint_actions): flip
//                     [1,-1,-1,1,1,1,1, 1,-1,-1,1,1,1,1], grippers 6 and 13, delta (6,-1,6,-1);
//   "aloha_absolute": the same with use_delta_joint_actions=False (flip and grippers only);
//   "droid_joint":    RLDSDroidDataConfig, action_space JOINT_POSITION: delta (7,-1);
//   "libero":         LeRobotLiberoDataConfig with extra_delta_transform=True: delta (6,-1);
//   "none":           no transform (LIBERO without the extra delta, DROID joint velocity, ...).
// INVALID_ARGUMENT for another name (the message lists these).
Result<ActionTransformConfig> OpenpiFamilyTransforms(std::string_view family);

// openpi's ALOHA gripper maps, verbatim formulas (aloha_policy.py), in double.
double AlohaGripperFromAngular(double value);     // model → robot (AlohaOutputs)
double AlohaGripperFromAngularInv(double value);  // robot → model (AlohaInputs, on actions)
double AlohaGripperToAngular(double value);       // the state (AlohaInputs' _decode_state)

class ActionTransform {
 public:
  // y = x over `dim` columns.
  static ActionTransform Identity(int dim);
  // The chain of `config` over `dim` (= d_robot) columns. INVALID_ARGUMENT when sign_flip is
  // not d_robot entries of ±1, a gripper column is outside [0, dim) or repeated, or the
  // delta mask has more than `dim` entries (the message names the field).
  static Result<ActionTransform> Create(const ActionTransformConfig& config, int dim);

  // True when no step changes anything: the map is the Normalizer alone.
  bool is_identity() const { return flip_.empty() && gripper_.empty() && !needs_state(); }
  // True when a delta step has a true entry: every call needs the current state.
  bool needs_state() const { return !delta_.empty(); }
  // The state entries the chain needs (the delta mask's length, as openpi slices the state;
  // 0 when it reads none).
  std::size_t state_size() const { return delta_.size(); }
  int dim() const { return dim_; }
  const ActionTransformConfig& config() const { return config_; }

  // OK when `state` (n floats) is usable: present with at least state_size() entries when
  // the chain needs one, and finite wherever given. INVALID_ARGUMENT otherwise, naming it.
  Status CheckState(const float* state, std::size_t n) const;

  // Robot units → the policy's pre-normalization space, over `rows` rows of dim() values
  // (strides in floats, >= dim(); 0 means dim(); in == out with equal strides allowed).
  Status ToModel(const float* in, std::size_t rows, float* out, const float* state, std::size_t state_n,
                 std::size_t in_stride = 0, std::size_t out_stride = 0) const;
  // The inverse map, same layout rules.
  Status ToRobot(const float* in, std::size_t rows, float* out, const float* state, std::size_t state_n,
                 std::size_t in_stride = 0, std::size_t out_stride = 0) const;

 private:
  ActionTransform(ActionTransformConfig config, int dim, std::vector<double> flip, std::vector<bool> gripper,
                  std::vector<bool> delta);
  Status Apply(bool to_model, const float* in, std::size_t rows, float* out, const float* state,
               std::size_t state_n, std::size_t in_stride, std::size_t out_stride) const;

  ActionTransformConfig config_;
  int dim_ = 0;
  std::vector<double> flip_;   // dim entries, or empty
  std::vector<bool> gripper_;  // dim entries, or empty
  std::vector<bool> delta_;    // the whole mask when it has a true entry, else empty
};

// The whole action map: robot rows (in_stride) → the chain → the normalizer → model rows
// (out_stride). Columns of `out` beyond dim() are not written.
Status MapToModel(const ActionTransform& transform, const Normalizer& normalizer, const float* in,
                  std::size_t rows, float* out, const float* state, std::size_t state_n,
                  std::size_t in_stride = 0, std::size_t out_stride = 0);
// Its inverse: model rows → unnormalize → the chain's inverse → robot rows.
Status MapToRobot(const ActionTransform& transform, const Normalizer& normalizer, const float* in,
                  std::size_t rows, float* out, const float* state, std::size_t state_n,
                  std::size_t in_stride = 0, std::size_t out_stride = 0);

}  // namespace traceflow::guidance
