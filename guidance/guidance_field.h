// GuidanceField: the bounded success/failure guidance g(A_t, t, v_base) of one query
// (paper Eq. 4, SPEC §2). Built once per query from the retrieved windows (in the policy's
// normalized coordinates), evaluated at every Euler step.
//
//   g+ = −λ(t) s^+,   g− = λ(t) β− s^−,
//   bounded: g+ capped at c_pos‖v‖, g− at c_neg‖v‖, then g = g+ + g− capped at c_total‖v‖;
//   direct:  g = g+ + g−.
// Only the first d_robot columns get guidance. Norms are Frobenius over the active block.
//
// Thread safety: a field owns scratch buffers, so one field serves one sampler at a time;
// distinct fields may run concurrently. The field packs its own copy of the windows' active
// blocks at construction (once per query): the caller's buffers may go away afterwards.
// NaN or Inf in windows, similarities, A_t or v_base, or an entry of a window, A_t or v_base
// beyond ±kMaxGuidanceMagnitude (1e9), is rejected with INVALID_ARGUMENT, and the output is
// then left untouched; within that range every quantity of the field (responsibilities,
// scores, norms, the step record) is finite: g is finite or an error.
#pragma once

#include <cstddef>
#include <vector>

#include "common/status.h"
#include "guidance/guidance_config.h"
#include "guidance/kernel_density.h"

namespace traceflow::guidance {

// Retrieved windows of one outcome: count windows of H×d floats, contiguous.
struct WindowSet {
  const float* windows = nullptr;       // count × H × d, normalized coordinates
  const float* similarities = nullptr;  // count cosine similarities a_i (unused for failures)
  std::size_t count = 0;
};

// Diagnostics of one Euler step. Norms are over the active block; the cap flags say which
// rescaling actually shortened a term.
struct StepRecord {
  float t = 0.0f;            // solver time of this step
  float lambda = 0.0f;       // λ(t)
  float v_norm = 0.0f;       // ‖v_base‖
  float g_pos_norm = 0.0f;   // ‖g+‖ after its cap
  float g_neg_norm = 0.0f;   // ‖g−‖ after its cap
  float g_norm = 0.0f;       // ‖g‖ after the total cap: the correction actually applied
  float g_pos_raw_norm = 0.0f;  // ‖−λ s^+‖ before any cap
  float g_neg_raw_norm = 0.0f;  // ‖λ β− s^−‖ before any cap
  bool cap_pos = false;      // g+ was shortened by c_pos
  bool cap_neg = false;      // g− was shortened by c_neg
  bool cap_total = false;    // g was shortened by c_total
  // The kernels' effective number of windows at A_t, exp(entropy of the responsibilities r_i)
  // (1 = one window takes all the weight, K = spread evenly); 0 when not recorded
  // (GuidanceField::set_record_effective_windows) or at an inactive step.
  float eff_pos = 0.0f;
  float eff_neg = 0.0f;
  // The query's prior-weighted mean success similarity ā and the factor it put on c_pos and
  // c_total (GuidanceConfig::trust_gain; 1 = the paper's caps). Set at active steps.
  float similarity = 0.0f;
  float cap_scale = 1.0f;
};

// One query's steps in a few figures (diagnostics): over the active steps (λ > 0), how often a
// cap bound and the means of ‖g‖/‖v‖, the success kernel's effective windows, the success
// similarity ā and the caps' factor. All 0 when no step was active.
struct StepSummary {
  int active_steps = 0;
  int capped_steps = 0;       // a cap shortened g+, g− or g
  double g_over_v = 0.0;      // mean ‖g‖ / ‖v‖ (steps with ‖v‖ = 0 count 0)
  double eff_pos = 0.0;       // mean effective success windows (0 unless recorded)
  double similarity = 0.0;    // mean ā
  double cap_scale = 0.0;     // mean cap factor
};
StepSummary SummarizeSteps(const std::vector<StepRecord>& steps);

class GuidanceField {
 public:
  // Validates `config` and `shape`, checks every window and similarity for NaN/Inf, and
  // precomputes the priors (success: softmax(temperature · a); failure: uniform).
  // Either set may be empty; an empty set contributes zero.
  static Result<GuidanceField> Create(const GuidanceConfig& config, ChunkShape shape,
                                      WindowSet success, WindowSet failure);

  // Writes g(A_t, t, v) into `g` (H×d; padded columns 0) and fills `record` if non-null.
  // For t <= t_cut, or with no windows at all, g is exactly zero and no kernel math runs.
  // INVALID_ARGUMENT when `a_t` or `v` holds NaN/Inf or a value beyond ±1e9.
  Status Compute(const float* a_t, float t, const float* v, float* g, StepRecord* record);

  // Selects the score kernel of both densities and the per-step passes that go with it
  // (default ScoreKernel::kFused; kTwoPass runs the step as it was before issue 14).
  void set_score_kernel(ScoreKernel kernel);

  // When on, Compute also fills StepRecord::eff_pos / eff_neg at every active step: one more
  // pass over the windows per step, for diagnostics (the evaluator), off by default.
  void set_record_effective_windows(bool on) { effective_windows_ = on; }

  const GuidanceConfig& config() const { return config_; }
  const ChunkShape& shape() const { return shape_; }
  // The success and failure densities, for tests and diagnostics.
  const KernelDensity& success_density() const { return success_; }
  const KernelDensity& failure_density() const { return failure_; }

 private:
  GuidanceField(const GuidanceConfig& config, ChunkShape shape, WindowSet success,
                WindowSet failure);
  // Compute with the kernels before issue 14 (ScoreKernel::kTwoPass): one pass per check,
  // norm and cap.
  Status ComputeTwoPass(const float* a_t, float t, const float* v, float* g, StepRecord* record);
  // Names the first bad entry of a_t or v (the fast check found one).
  Status InputError(const float* a_t, const float* v) const;
  // Fills rec->eff_pos / eff_neg at a_t when effective_windows_ is on and rec is non-null.
  void RecordEffectiveWindows(const float* a_t, StepRecord* rec);

  GuidanceConfig config_;
  ChunkShape shape_;
  KernelDensity success_;
  KernelDensity failure_;
  ScoreKernel kernel_ = ScoreKernel::kFused;
  bool effective_windows_ = false;
  float similarity_ = 0.0f;  // ā: the success prior's mean similarity (0 without successes)
  float cap_scale_ = 1.0f;   // the similarity-scaled caps' factor on c_pos and c_total
  std::vector<float> responsibilities_;  // scratch of RecordEffectiveWindows
  // Scratch reused at every step: no allocation in the Euler loop; cache-line aligned, as
  // the fused pass writes the scores straight into them.
  AlignedFloats g_pos_;
  AlignedFloats g_neg_;
};

}  // namespace traceflow::guidance
