// ProgressAligner: Align_[0,1] of the paper (Sec. 3.4, SPEC §7), the progress normalization an
// episode goes through before it is admitted to a new round: every step gets the progress of
// the round-0 states it matches (a similarity-weighted vote), successes are made monotone
// (pool-adjacent-violators), rate-limited and stretched onto [0,1], holds are collapsed, and
// the trace is resampled on the reference clock. Only the progress clock changes: never the
// outcome bit, never a weight.
//
// Pure math: no I/O. Inputs are float32 arrays owned by the caller; NaN or infinite input is
// INVALID_ARGUMENT naming the step of the algorithm that saw it, never propagated.
// Thread safety: a ProgressAligner and an AlignmentReference are immutable values; Align may
// run concurrently on one aligner and one reference from several threads.
#pragma once

#include <cstdint>
#include <span>
#include <vector>

#include "bank/types.h"
#include "common/status.h"

namespace traceflow::bank {

// The most round-0 anchors that may vote per step.
inline constexpr int kMaxVoteNeighbors = 1024;

// Align_[0,1] settings (SPEC §7 defaults).
struct AlignerConfig {
  int vote_neighbors = 16;          // M: round-0 anchors voting per step, 1 … kMaxVoteNeighbors
  float runtime_blend = 0.0f;       // α in [0,1]: weight of the clipped runtime estimate j/(L−1)
  float runtime_clip = 0.1f;        // δ >= 0: the runtime estimate is clipped to vote ± δ (progress units)
  float max_forward_factor = 3.0f;  // F_max > 0: success increment limit F_max / max(L_ref−1, 1)
  float hold_progress_tol = 1e-4f;  // a step "does not advance" when |Δp| <= this (progress units)
  float hold_action_tol = 1e-3f;    // ... and its action is within this L2 distance (robot units)
  bool gripper_landmarks = false;   // SPEC §7 step 5: warp successes so gripper events hit landmarks
  float gripper_threshold = 0.5f;   // a gripper event is a crossing of this value (open <-> close)

  // OK when every field is finite and in range; INVALID_ARGUMENT naming the field otherwise.
  Status Validate() const;
};

// The round-0 reference of ONE task, built once per stacking run (BuildAlignmentReference).
struct AlignmentReference {
  int key_dim = 0;
  std::vector<float> anchor_keys;        // n × key_dim unit vectors (round-0 anchors of the task)
  std::vector<float> anchor_progress;    // n values in [0,1]
  std::int64_t median_length = 0;        // L_ref: median round-0 trace length of the task (>= 1)
  std::vector<float> gripper_landmarks;  // median normalized time (step/(L−1)) of the k-th gripper
                                         // event over round-0 traces, non-decreasing; may be empty

  // Number of anchors n.
  std::int64_t size() const {
    return key_dim > 0 ? static_cast<std::int64_t>(anchor_keys.size()) / key_dim : 0;
  }
};

// One round-0 trace as the reference builder needs it. Views into caller memory.
struct ReferenceTrace {
  std::int64_t length = 0;          // L >= 1
  const float* keys = nullptr;      // L × key_dim, every step's key
  const float* progress = nullptr;  // L values in [0,1], or nullptr for the round-0 rule step/(L−1)
  const float* gripper = nullptr;   // L gripper values, or nullptr
};

// Builds the reference of one task from its round-0 traces: the anchors are steps 0, D, 2D, …
// of every trace (D = anchor_stride, SPEC §3), L_ref is the median length (the mean of the two
// middle lengths rounded up for an even count), and the landmarks are, for the most common
// gripper event count k among traces with gripper values (ties: the smaller k), the per-event
// median normalized time over the traces with exactly k events (empty when k = 0 or no trace
// has gripper values). An empty `traces` gives an empty reference (Align then refuses it).
// INVALID_ARGUMENT on key_dim < 1, anchor_stride < 1, a trace with L < 1 or no keys,
// NaN/Inf keys, progress or gripper values, progress outside [0,1], or a non-finite threshold.
Result<AlignmentReference> BuildAlignmentReference(int key_dim, int anchor_stride,
                                                   std::span<const ReferenceTrace> traces,
                                                   float gripper_threshold);

// An episode to align, as recorded (robot units). Views into caller memory.
struct EpisodeArrays {
  std::int64_t length = 0;             // L >= 1
  int key_dim = 0;                     // must equal the reference's key_dim
  int action_dim = 0;                  // d_robot >= 0
  int head_input_dim = 0;              // raw head input floats per step; 0 = none
  const float* keys = nullptr;         // L × key_dim unit vectors
  const float* actions = nullptr;      // L × action_dim executed actions
  const float* gripper = nullptr;      // L gripper values, or nullptr
  const float* head_inputs = nullptr;  // L × head_input_dim, or nullptr (iff head_input_dim == 0)
};

// An aligned episode: L' rows on the reference clock, ready to be stored.
struct AlignedTrace {
  std::int64_t length = 0;         // L' after hold removal and resampling
  std::vector<float> keys;         // L' × key_dim
  std::vector<float> actions;      // L' × action_dim
  std::vector<float> progress;     // L' values in [0,1]
  std::vector<float> gripper;      // L' values; empty when the episode has none
  std::vector<float> head_inputs;  // L' × head_input_dim; empty when the episode has none
  // Diagnostics for dry runs and tests:
  std::vector<float> votes;        // raw vote_j per original step (step 1)
  std::vector<float> curve;        // progress per original step that the resampling uses: after
                                   // blend/PAV/limit/stretch/landmark warp (failures: blended votes)
  std::int64_t holds_removed = 0;  // original steps dropped as holds
  bool landmarks_applied = false;  // the gripper-landmark warp was applied
};

class ProgressAligner {
 public:
  // Validates `config`; INVALID_ARGUMENT naming the bad field.
  static Result<ProgressAligner> Create(AlignerConfig config);

  const AlignerConfig& config() const { return config_; }

  // Align_[0,1] of SPEC §7 for an episode with outcome y (see docs/stacking.md for every
  // step). Successes come out with exactly L_ref rows whose progress is the uniform grid
  // 0, 1/(L_ref−1), …, 1; failures keep their estimated endpoint and come out with as many
  // rows as their progress arc length covers at that spacing (at least one, endpoint kept).
  // INVALID_ARGUMENT on a shape mismatch (key_dim, missing arrays, L < 1), NaN/Inf in the
  // episode or the reference, or a reference that is malformed; FAILED_PRECONDITION when the
  // reference has no anchors (no round-0 anchors for the task).
  Result<AlignedTrace> Align(const AlignmentReference& ref, Outcome outcome,
                             const EpisodeArrays& episode) const;

 private:
  explicit ProgressAligner(AlignerConfig config) : config_(config) {}

  AlignerConfig config_;
};

// L2 isotonic regression by pool adjacent violators: writes to `out` the non-decreasing
// sequence x minimizing Σ w_i (x_i − y_i)², in O(n). An empty `w` means unit weights; a weight
// that is <= 0 or NaN counts as zero (such a point takes the value of the block it is pooled
// with; a block of zero-weight points alone takes their plain mean). Preconditions: out and a
// non-empty w have y.size() elements (otherwise nothing is written); y finite (not checked).
// `out` may alias `y`.
void PoolAdjacentViolators(std::span<const float> y, std::span<const float> w, std::span<float> out);

}  // namespace traceflow::bank
