#include "guidance/action_transform.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>
#include <utility>

#include "common/finite.h"

namespace traceflow::guidance {
namespace {

// openpi's aloha_policy.py helpers.
double Normalize01(double x, double min_val, double max_val) { return (x - min_val) / (max_val - min_val); }
double Unnormalize01(double x, double min_val, double max_val) { return x * (max_val - min_val) + min_val; }

// The constants of openpi's aloha_policy.py (from the Aloha and Interbotix code).
constexpr double kPuppetGripperPositionOpen = 0.01844;  // _gripper_to_angular's linear range
constexpr double kPuppetGripperPositionClosed = 0.05800;
constexpr double kArmLength = 0.036;
constexpr double kHornRadius = 0.022;
constexpr double kPiGripperMin = 0.5476;  // pi0's gripper range, radians
constexpr double kPiGripperMax = 1.6296;
constexpr double kPuppetGripperJointOpen = -0.6213;  // _gripper_from_angular's range
constexpr double kPuppetGripperJointClose = 1.4910;

// ALOHA's `_joint_flip_mask()`.
const std::vector<float> kAlohaFlip = {1, -1, -1, 1, 1, 1, 1, 1, -1, -1, 1, 1, 1, 1};

}  // namespace

std::vector<bool> MakeBoolMask(const std::vector<int>& dims) {
  std::vector<bool> out;
  for (int d : dims) {
    if (d > 0) {
      out.insert(out.end(), static_cast<std::size_t>(d), true);
    } else {
      out.insert(out.end(), static_cast<std::size_t>(-static_cast<long long>(d)), false);
    }
  }
  return out;
}

Result<ActionTransformConfig> OpenpiFamilyTransforms(std::string_view family) {
  ActionTransformConfig c;
  if (family == "aloha" || family == "aloha_absolute") {
    c.sign_flip = kAlohaFlip;
    c.aloha_gripper = {6, 13};
    if (family == "aloha") c.delta_mask = MakeBoolMask({6, -1, 6, -1});
  } else if (family == "droid_joint") {
    c.delta_mask = MakeBoolMask({7, -1});
  } else if (family == "libero") {
    c.delta_mask = MakeBoolMask({6, -1});
  } else if (family != "none") {
    return Status::InvalidArgument("unknown openpi config family '" + std::string(family) +
                                   "' (expected aloha, aloha_absolute, droid_joint, libero or none)");
  }
  return c;
}

double AlohaGripperFromAngular(double value) {
  // _gripper_from_angular: value + 0.5476, then _normalize to (PUPPET_GRIPPER_JOINT_OPEN, _CLOSE).
  return Normalize01(value + kPiGripperMin, kPuppetGripperJointOpen, kPuppetGripperJointClose);
}

double AlohaGripperFromAngularInv(double value) {
  return Unnormalize01(value, kPuppetGripperJointOpen, kPuppetGripperJointClose) - kPiGripperMin;
}

double AlohaGripperToAngular(double value) {
  const double linear = Unnormalize01(value, kPuppetGripperPositionOpen, kPuppetGripperPositionClosed);
  // linear_to_radian: arcsin(clip((r² + x² − l²) / (2 r x), −1, 1)).
  const double ratio =
      (kHornRadius * kHornRadius + linear * linear - kArmLength * kArmLength) / (2.0 * kHornRadius * linear);
  const double radians = std::asin(std::clamp(ratio, -1.0, 1.0));  // NaN stays NaN (refused by the caller)
  return Normalize01(radians, kPiGripperMin, kPiGripperMax);
}

ActionTransform::ActionTransform(ActionTransformConfig config, int dim, std::vector<double> flip,
                                 std::vector<bool> gripper, std::vector<bool> delta)
    : config_(std::move(config)),
      dim_(dim),
      flip_(std::move(flip)),
      gripper_(std::move(gripper)),
      delta_(std::move(delta)) {}

ActionTransform ActionTransform::Identity(int dim) {
  return ActionTransform({}, std::max(dim, 0), {}, {}, {});
}

Result<ActionTransform> ActionTransform::Create(const ActionTransformConfig& config, int dim) {
  if (dim < 1)
    return Status::InvalidArgument("action transform dimension must be >= 1, got " + std::to_string(dim));
  const auto d = static_cast<std::size_t>(dim);
  std::vector<double> flip;
  if (!config.sign_flip.empty()) {
    if (config.sign_flip.size() != d) {
      return Status::InvalidArgument(
          "action_transforms.sign_flip has " + std::to_string(config.sign_flip.size()) +
          " entries; it needs one per robot column (d_robot = " + std::to_string(dim) + ")");
    }
    for (std::size_t j = 0; j < d; ++j) {
      const float s = config.sign_flip[j];
      if (s != 1.0f && s != -1.0f) {
        return Status::InvalidArgument("action_transforms.sign_flip[" + std::to_string(j) + "] is " +
                                       std::to_string(s) + "; entries are 1 or -1");
      }
    }
    flip.assign(config.sign_flip.begin(), config.sign_flip.end());
  }
  std::vector<bool> gripper;
  if (!config.aloha_gripper.empty()) {
    gripper.assign(d, false);
    for (int c : config.aloha_gripper) {
      if (c < 0 || c >= dim) {
        return Status::InvalidArgument("action_transforms.aloha_gripper column " + std::to_string(c) +
                                       " is outside [0, d_robot = " + std::to_string(dim) + ")");
      }
      if (gripper[static_cast<std::size_t>(c)]) {
        return Status::InvalidArgument("action_transforms.aloha_gripper names column " + std::to_string(c) +
                                       " twice");
      }
      gripper[static_cast<std::size_t>(c)] = true;
    }
  }
  if (config.delta_mask.size() > d) {
    return Status::InvalidArgument("action_transforms delta mask has " +
                                   std::to_string(config.delta_mask.size()) +
                                   " entries, more than d_robot = " + std::to_string(dim));
  }
  std::vector<bool> delta;
  if (std::find(config.delta_mask.begin(), config.delta_mask.end(), true) != config.delta_mask.end()) {
    delta = config.delta_mask;  // openpi's DeltaActions with an all-false mask is the identity
  }
  return ActionTransform(config, dim, std::move(flip), std::move(gripper), std::move(delta));
}

Status ActionTransform::CheckState(const float* state, std::size_t n) const {
  if (state == nullptr) n = 0;
  if (needs_state() && n < delta_.size()) {
    if (n == 0) {
      return Status::InvalidArgument(
          "the robot's current state is required: the action map has a delta step (action_transforms, "
          "openpi's "
          "DeltaActions) and needs the first " +
          std::to_string(delta_.size()) + " state entries; pass the observation's state with the query");
    }
    return Status::InvalidArgument("state has " + std::to_string(n) +
                                   " entries; the action map's delta mask needs " +
                                   std::to_string(delta_.size()));
  }
  if (n > 0) TF_RETURN_IF_ERROR(CheckFinite(state, n, "state"));
  return Status::Ok();
}

Status ActionTransform::Apply(bool to_model, const float* in, std::size_t rows, float* out,
                              const float* state, std::size_t state_n, std::size_t in_stride,
                              std::size_t out_stride) const {
  const auto d = static_cast<std::size_t>(dim_);
  if (in_stride == 0) in_stride = d;
  if (out_stride == 0) out_stride = d;
  if (in_stride < d || out_stride < d) {
    return Status::InvalidArgument("action transform strides (" + std::to_string(in_stride) + ", " +
                                   std::to_string(out_stride) + ") are below its dimension " +
                                   std::to_string(d));
  }
  TF_RETURN_IF_ERROR(CheckState(state, state_n));
  for (std::size_t r = 0; r < rows; ++r) {
    const std::size_t bad = FirstNonFinite(in + r * in_stride, d);
    if (bad != d) {
      return Status::InvalidArgument(std::string(to_model ? "action transform" : "inverse action transform") +
                                     " input holds a non-finite value at row " + std::to_string(r) +
                                     ", column " + std::to_string(bad));
    }
  }
  // The state as openpi's DeltaActions sees it: through the state side of the steps before it.
  double offset[64];
  std::vector<double> offset_heap;
  double* s = offset;
  const std::size_t m = delta_.size();
  if (m > 64) {
    offset_heap.resize(m);
    s = offset_heap.data();
  }
  for (std::size_t j = 0; j < m; ++j) {
    if (!delta_[j]) {
      s[j] = 0.0;
      continue;
    }
    double x = state[j];
    if (!flip_.empty()) x *= flip_[j];
    if (!gripper_.empty() && gripper_[j]) x = AlohaGripperToAngular(x);
    if (!std::isfinite(x)) {
      return Status::InvalidArgument("state[" + std::to_string(j) + "] = " + std::to_string(state[j]) +
                                     " maps to a non-finite value (ALOHA gripper state?)");
    }
    s[j] = x;
  }
  for (std::size_t r = 0; r < rows; ++r) {
    const float* x = in + r * in_stride;
    float* y = out + r * out_stride;
    for (std::size_t j = 0; j < d; ++j) {
      double v = x[j];
      if (to_model) {
        if (!flip_.empty()) v *= flip_[j];
        if (!gripper_.empty() && gripper_[j]) v = AlohaGripperFromAngularInv(v);
        if (j < m) v -= s[j];
      } else {
        if (j < m) v += s[j];
        if (!gripper_.empty() && gripper_[j]) v = AlohaGripperFromAngular(v);
        if (!flip_.empty()) v *= flip_[j];
      }
      y[j] = static_cast<float>(v);
    }
  }
  for (std::size_t r = 0; r < rows; ++r) {
    const std::size_t bad = FirstNonFinite(out + r * out_stride, d);
    if (bad != d) {
      return Status::InvalidArgument(std::string(to_model ? "transformed" : "inverse-transformed") +
                                     " action overflows float32 at row " + std::to_string(r) + ", column " +
                                     std::to_string(bad));
    }
  }
  return Status::Ok();
}

Status ActionTransform::ToModel(const float* in, std::size_t rows, float* out, const float* state,
                                std::size_t state_n, std::size_t in_stride, std::size_t out_stride) const {
  return Apply(true, in, rows, out, state, state_n, in_stride, out_stride);
}

Status ActionTransform::ToRobot(const float* in, std::size_t rows, float* out, const float* state,
                                std::size_t state_n, std::size_t in_stride, std::size_t out_stride) const {
  return Apply(false, in, rows, out, state, state_n, in_stride, out_stride);
}

Status MapToModel(const ActionTransform& transform, const Normalizer& normalizer, const float* in,
                  std::size_t rows, float* out, const float* state, std::size_t state_n,
                  std::size_t in_stride, std::size_t out_stride) {
  if (transform.dim() != normalizer.dim()) {
    return Status::InvalidArgument("action transform over " + std::to_string(transform.dim()) +
                                   " columns, normalizer over " + std::to_string(normalizer.dim()));
  }
  if (transform.is_identity()) return normalizer.Normalize(in, rows, out, in_stride, out_stride);
  // The chain writes into `out`, the normalizer then works there in place.
  TF_RETURN_IF_ERROR(transform.ToModel(in, rows, out, state, state_n, in_stride, out_stride));
  return normalizer.Normalize(out, rows, out, out_stride, out_stride);
}

Status MapToRobot(const ActionTransform& transform, const Normalizer& normalizer, const float* in,
                  std::size_t rows, float* out, const float* state, std::size_t state_n,
                  std::size_t in_stride, std::size_t out_stride) {
  if (transform.dim() != normalizer.dim()) {
    return Status::InvalidArgument("action transform over " + std::to_string(transform.dim()) +
                                   " columns, normalizer over " + std::to_string(normalizer.dim()));
  }
  if (transform.is_identity()) return normalizer.Unnormalize(in, rows, out, in_stride, out_stride);
  // The state is checked before anything is written.
  TF_RETURN_IF_ERROR(transform.CheckState(state, state_n));
  TF_RETURN_IF_ERROR(normalizer.Unnormalize(in, rows, out, in_stride, out_stride));
  return transform.ToRobot(out, rows, out, state, state_n, out_stride, out_stride);
}

}  // namespace traceflow::guidance
