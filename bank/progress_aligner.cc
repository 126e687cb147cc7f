#include "bank/progress_aligner.h"

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <numeric>
#include <string>

#include <Eigen/Core>

#include "bank/progress_tracker.h"
#include "bank/similarity_gate.h"
#include "common/finite.h"

namespace traceflow::bank {
namespace {

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

// Steps whose similarities to every anchor are computed in one matrix product.
constexpr std::int64_t kVoteBlock = 64;

Status RequireFinite(const char* field, float v) {
  if (!std::isfinite(v)) {
    return Status::InvalidArgument(std::string("aligner config: ") + field + " must be finite, got " +
                                   std::to_string(v));
  }
  return Status::Ok();
}

// Checks rows × dim floats for NaN/Inf and, when `bound_norm`, the squared-norm bound that keeps
// every dot product finite. `what` names the array and the algorithm step for the message.
Status CheckRows(const std::string& what, const float* p, std::int64_t rows, std::int64_t dim,
                 bool bound_norm) {
  const auto n = static_cast<std::size_t>(rows * dim);
  const std::size_t bad = FirstNonFinite(p, n);
  if (bad < n) {
    return Status::InvalidArgument(what + ": row " + std::to_string(bad / static_cast<std::size_t>(dim)) +
                                   " has a NaN or infinite value");
  }
  if (!bound_norm) return Status::Ok();
  for (std::int64_t r = 0; r < rows; ++r) {
    double sq = 0.0;
    for (std::int64_t c = 0; c < dim; ++c) sq += static_cast<double>(p[r * dim + c]) * p[r * dim + c];
    if (sq > kMaxSquaredNorm) {
      return Status::InvalidArgument(what + ": row " + std::to_string(r) + " has squared norm " +
                                     std::to_string(sq) + " (keys must be unit vectors)");
    }
  }
  return Status::Ok();
}

// The median of a non-empty set of values (middle pair averaged for an even count).
float PlainMedian(std::vector<float> v) {
  std::sort(v.begin(), v.end());
  const std::size_t n = v.size();
  if (n % 2 == 1) return v[n / 2];
  return static_cast<float>(0.5 * (static_cast<double>(v[n / 2 - 1]) + v[n / 2]));
}

// Steps j >= 1 where the gripper crosses `threshold` (state g >= threshold changes).
std::vector<std::int64_t> GripperEvents(const float* gripper, std::int64_t length, float threshold) {
  std::vector<std::int64_t> events;
  for (std::int64_t j = 1; j < length; ++j) {
    if ((gripper[j] >= threshold) != (gripper[j - 1] >= threshold)) events.push_back(j);
  }
  return events;
}

Status CheckReference(const AlignmentReference& ref) {
  if (ref.anchor_progress.empty()) {
    return Status::FailedPrecondition("align: no round-0 anchors for the task (empty alignment reference)");
  }
  if (ref.key_dim < 1) {
    return Status::InvalidArgument("align: reference key_dim must be >= 1, got " +
                                   std::to_string(ref.key_dim));
  }
  const std::size_t n = ref.anchor_progress.size();
  if (ref.anchor_keys.size() != n * static_cast<std::size_t>(ref.key_dim)) {
    return Status::InvalidArgument("align: reference has " + std::to_string(n) +
                                   " anchor progress values but " + std::to_string(ref.anchor_keys.size()) +
                                   " key floats (key_dim " + std::to_string(ref.key_dim) + ")");
  }
  if (ref.median_length < 1) {
    return Status::InvalidArgument("align: reference median_length must be >= 1, got " +
                                   std::to_string(ref.median_length));
  }
  TF_RETURN_IF_ERROR(CheckRows("align (vote): reference anchor keys", ref.anchor_keys.data(),
                               static_cast<std::int64_t>(n), ref.key_dim, /*bound_norm=*/true));
  for (std::size_t i = 0; i < n; ++i) {
    const float p = ref.anchor_progress[i];
    if (!std::isfinite(p) || p < 0.0f || p > 1.0f) {
      return Status::InvalidArgument("align (vote): reference anchor " + std::to_string(i) +
                                     " has progress outside [0,1] or not finite: " + std::to_string(p));
    }
  }
  float prev = 0.0f;
  for (std::size_t k = 0; k < ref.gripper_landmarks.size(); ++k) {
    const float l = ref.gripper_landmarks[k];
    if (!std::isfinite(l) || l < prev || l > 1.0f) {
      return Status::InvalidArgument("align (landmarks): reference gripper landmark " + std::to_string(k) +
                                     " must be finite, in [0,1] and non-decreasing, got " +
                                     std::to_string(l));
    }
    prev = l;
  }
  return Status::Ok();
}

Status CheckEpisode(const AlignmentReference& ref, const EpisodeArrays& ep) {
  if (ep.length < 1) {
    return Status::InvalidArgument("align: episode length must be >= 1, got " + std::to_string(ep.length));
  }
  if (ep.key_dim != ref.key_dim) {
    return Status::InvalidArgument("align: episode key_dim " + std::to_string(ep.key_dim) +
                                   " differs from the reference key_dim " + std::to_string(ref.key_dim));
  }
  if (ep.action_dim < 0 || ep.head_input_dim < 0) {
    return Status::InvalidArgument("align: episode action_dim and head_input_dim must be >= 0");
  }
  if (ep.keys == nullptr) return Status::InvalidArgument("align: episode keys are missing");
  if (ep.action_dim > 0 && ep.actions == nullptr) {
    return Status::InvalidArgument("align: episode actions are missing (action_dim " +
                                   std::to_string(ep.action_dim) + ")");
  }
  if ((ep.head_input_dim > 0) != (ep.head_inputs != nullptr)) {
    return Status::InvalidArgument(
        "align: episode head_inputs must be given exactly when head_input_dim > 0 (" +
        std::to_string(ep.head_input_dim) + ")");
  }
  TF_RETURN_IF_ERROR(CheckRows("align (vote): episode keys", ep.keys, ep.length, ep.key_dim, true));
  if (ep.action_dim > 0) {
    TF_RETURN_IF_ERROR(
        CheckRows("align (holds): episode actions", ep.actions, ep.length, ep.action_dim, false));
  }
  if (ep.gripper != nullptr) {
    TF_RETURN_IF_ERROR(CheckRows("align (landmarks): episode gripper", ep.gripper, ep.length, 1, false));
  }
  if (ep.head_inputs != nullptr) {
    TF_RETURN_IF_ERROR(CheckRows("align (resample): episode head_inputs", ep.head_inputs, ep.length,
                                 ep.head_input_dim, false));
  }
  return Status::Ok();
}

// Step 1: vote_j = WeightedMedian(progress of the M most similar anchors, max(sim, 0)).
std::vector<float> Vote(const AlignmentReference& ref, const EpisodeArrays& ep, int neighbors) {
  const std::int64_t n = ref.size();
  const std::int64_t d = ref.key_dim;
  const std::int64_t m = std::min<std::int64_t>(neighbors, n);
  const Eigen::Map<const RowMatrix> anchors(ref.anchor_keys.data(), n, d);
  RowMatrix sims(std::min(kVoteBlock, ep.length), n);
  std::vector<std::int64_t> order(static_cast<std::size_t>(n));
  std::vector<float> values(static_cast<std::size_t>(m));
  std::vector<float> weights(static_cast<std::size_t>(m));
  std::vector<float> votes(static_cast<std::size_t>(ep.length));
  for (std::int64_t b0 = 0; b0 < ep.length; b0 += kVoteBlock) {
    const std::int64_t rows = std::min(kVoteBlock, ep.length - b0);
    const Eigen::Map<const RowMatrix> queries(ep.keys + b0 * d, rows, d);
    sims.topRows(rows).noalias() = queries * anchors.transpose();
    for (std::int64_t r = 0; r < rows; ++r) {
      const float* s = sims.data() + r * n;
      std::iota(order.begin(), order.end(), std::int64_t{0});
      std::partial_sort(order.begin(), order.begin() + m, order.end(), [s](std::int64_t a, std::int64_t b) {
        return s[a] > s[b] || (s[a] == s[b] && a < b);
      });
      for (std::int64_t k = 0; k < m; ++k) {
        const auto idx = static_cast<std::size_t>(order[static_cast<std::size_t>(k)]);
        values[static_cast<std::size_t>(k)] = ref.anchor_progress[idx];
        weights[static_cast<std::size_t>(k)] = std::max(s[idx], 0.0f);
      }
      // WeightedMedian falls back to the plain median when every weight is 0.
      votes[static_cast<std::size_t>(b0 + r)] = WeightedMedian(values, weights).value_or(0.0f);
    }
  }
  return votes;
}

// SPEC §7 step 5: the monotone piecewise-linear warp (0→0, e_k→l_k, 1→1) applied in place to a
// non-decreasing curve. Returns false (curve untouched) when the episode's events do not
// match the landmarks one to one at distinct progress values inside (0,1).
bool WarpToLandmarks(const std::vector<float>& landmarks, const float* gripper, float threshold,
                     std::vector<float>& curve) {
  const std::vector<std::int64_t> events =
      GripperEvents(gripper, static_cast<std::int64_t>(curve.size()), threshold);
  if (events.size() != landmarks.size()) return false;
  std::vector<double> x{0.0};
  std::vector<double> y{0.0};
  for (std::size_t k = 0; k < events.size(); ++k) {
    const double e = curve[static_cast<std::size_t>(events[k])];
    if (!(e > x.back()) || !(e < 1.0)) return false;
    x.push_back(e);
    y.push_back(landmarks[k]);
  }
  x.push_back(1.0);
  y.push_back(1.0);
  std::size_t seg = 0;  // the curve is non-decreasing: the segment index only moves forward
  for (float& p : curve) {
    const double v = p;
    while (seg + 2 < x.size() && v >= x[seg + 1]) ++seg;
    const double t = (v - x[seg]) / (x[seg + 1] - x[seg]);
    p = static_cast<float>(std::clamp(y[seg] + t * (y[seg + 1] - y[seg]), 0.0, 1.0));
  }
  return true;
}

// Appends one output row: actions and gripper interpolated between original steps a and b
// (weight w on b), keys and head inputs from the nearer of the two (a on a tie).
void EmitRow(const EpisodeArrays& ep, std::int64_t a, std::int64_t b, double w, float progress,
             AlignedTrace& out) {
  const std::int64_t near = w > 0.5 ? b : a;
  out.keys.insert(out.keys.end(), ep.keys + near * ep.key_dim, ep.keys + (near + 1) * ep.key_dim);
  for (int c = 0; c < ep.action_dim; ++c) {
    const double va = ep.actions[a * ep.action_dim + c];
    const double vb = ep.actions[b * ep.action_dim + c];
    out.actions.push_back(static_cast<float>(va + w * (vb - va)));
  }
  if (ep.gripper != nullptr) {
    const double ga = ep.gripper[a];
    const double gb = ep.gripper[b];
    out.gripper.push_back(static_cast<float>(ga + w * (gb - ga)));
  }
  if (ep.head_inputs != nullptr) {
    out.head_inputs.insert(out.head_inputs.end(), ep.head_inputs + near * ep.head_input_dim,
                           ep.head_inputs + (near + 1) * ep.head_input_dim);
  }
  out.progress.push_back(progress);
  ++out.length;
}

// Locates position `s` along the kept steps, whose positions `pos` are non-decreasing:
// the first kept step reaching s and its predecessor bracket it (flat runs: the first step
// reaching s). `cursor` is the search position, moved forward only (targets are increasing).
// Sets the bracketing kept indices lo/hi and the weight w on hi; past either end, lo = hi.
void Bracket(const std::vector<double>& pos, double s, std::size_t& cursor, std::size_t& lo, std::size_t& hi,
             double& w) {
  while (cursor < pos.size() && pos[cursor] < s) ++cursor;
  if (cursor == 0) {
    lo = hi = 0;
    w = 0.0;
  } else if (cursor == pos.size()) {
    lo = hi = pos.size() - 1;
    w = 0.0;
  } else {
    lo = cursor - 1;
    hi = cursor;
    w = (s - pos[lo]) / (pos[hi] - pos[lo]);  // pos[lo] < s <= pos[hi]: no zero division
  }
}

}  // namespace

Status AlignerConfig::Validate() const {
  if (vote_neighbors < 1 || vote_neighbors > kMaxVoteNeighbors) {
    return Status::InvalidArgument("aligner config: vote_neighbors must be in [1, " +
                                   std::to_string(kMaxVoteNeighbors) + "], got " +
                                   std::to_string(vote_neighbors));
  }
  TF_RETURN_IF_ERROR(RequireFinite("runtime_blend", runtime_blend));
  if (runtime_blend < 0.0f || runtime_blend > 1.0f) {
    return Status::InvalidArgument("aligner config: runtime_blend must be in [0,1], got " +
                                   std::to_string(runtime_blend));
  }
  TF_RETURN_IF_ERROR(RequireFinite("runtime_clip", runtime_clip));
  if (runtime_clip < 0.0f) {
    return Status::InvalidArgument("aligner config: runtime_clip must be >= 0, got " +
                                   std::to_string(runtime_clip));
  }
  TF_RETURN_IF_ERROR(RequireFinite("max_forward_factor", max_forward_factor));
  if (!(max_forward_factor > 0.0f)) {
    return Status::InvalidArgument("aligner config: max_forward_factor must be > 0, got " +
                                   std::to_string(max_forward_factor));
  }
  TF_RETURN_IF_ERROR(RequireFinite("hold_progress_tol", hold_progress_tol));
  if (hold_progress_tol < 0.0f) {
    return Status::InvalidArgument("aligner config: hold_progress_tol must be >= 0, got " +
                                   std::to_string(hold_progress_tol));
  }
  TF_RETURN_IF_ERROR(RequireFinite("hold_action_tol", hold_action_tol));
  if (hold_action_tol < 0.0f) {
    return Status::InvalidArgument("aligner config: hold_action_tol must be >= 0, got " +
                                   std::to_string(hold_action_tol));
  }
  TF_RETURN_IF_ERROR(RequireFinite("gripper_threshold", gripper_threshold));
  return Status::Ok();
}

Result<AlignmentReference> BuildAlignmentReference(int key_dim, int anchor_stride,
                                                   std::span<const ReferenceTrace> traces,
                                                   float gripper_threshold) {
  if (key_dim < 1) {
    return Status::InvalidArgument("alignment reference: key_dim must be >= 1, got " +
                                   std::to_string(key_dim));
  }
  if (anchor_stride < 1) {
    return Status::InvalidArgument("alignment reference: anchor_stride must be >= 1, got " +
                                   std::to_string(anchor_stride));
  }
  if (!std::isfinite(gripper_threshold)) {
    return Status::InvalidArgument("alignment reference: gripper_threshold must be finite");
  }
  AlignmentReference ref;
  ref.key_dim = key_dim;
  std::vector<std::int64_t> lengths;
  std::vector<std::vector<float>> event_times;  // per trace with gripper values
  for (std::size_t i = 0; i < traces.size(); ++i) {
    const ReferenceTrace& t = traces[i];
    const std::string where = "alignment reference: trace " + std::to_string(i);
    if (t.length < 1)
      return Status::InvalidArgument(where + ": length must be >= 1, got " + std::to_string(t.length));
    if (t.keys == nullptr) return Status::InvalidArgument(where + ": keys are required");
    for (std::int64_t s = 0; s < t.length; s += anchor_stride) {
      TF_RETURN_IF_ERROR(CheckRows(where + " keys (step " + std::to_string(s) + ")", t.keys + s * key_dim, 1,
                                   key_dim, /*bound_norm=*/true));
      const float p =
          t.progress != nullptr
              ? t.progress[s]
              : (t.length > 1 ? static_cast<float>(static_cast<double>(s) / static_cast<double>(t.length - 1))
                              : 0.0f);
      if (!std::isfinite(p) || p < 0.0f || p > 1.0f) {
        return Status::InvalidArgument(where + ": progress at step " + std::to_string(s) +
                                       " is outside [0,1] or not finite: " + std::to_string(p));
      }
      ref.anchor_keys.insert(ref.anchor_keys.end(), t.keys + s * key_dim, t.keys + (s + 1) * key_dim);
      ref.anchor_progress.push_back(p);
    }
    lengths.push_back(t.length);
    if (t.gripper != nullptr) {
      TF_RETURN_IF_ERROR(CheckRows(where + " gripper", t.gripper, t.length, 1, false));
      std::vector<float> times;
      for (std::int64_t j : GripperEvents(t.gripper, t.length, gripper_threshold)) {
        times.push_back(static_cast<float>(static_cast<double>(j) / static_cast<double>(t.length - 1)));
      }
      event_times.push_back(std::move(times));
    }
  }
  if (!lengths.empty()) {
    std::sort(lengths.begin(), lengths.end());
    const std::size_t n = lengths.size();
    ref.median_length = n % 2 == 1 ? lengths[n / 2] : (lengths[n / 2 - 1] + lengths[n / 2] + 1) / 2;
  }
  if (!event_times.empty()) {
    // The most common event count (ties: the smaller), then per-event medians over those traces.
    std::vector<std::size_t> counts;
    for (const auto& times : event_times) counts.push_back(times.size());
    std::sort(counts.begin(), counts.end());
    std::size_t mode = counts[0];
    std::size_t best = 0;
    for (std::size_t a = 0; a < counts.size();) {
      std::size_t b = a;
      while (b < counts.size() && counts[b] == counts[a]) ++b;
      if (b - a > best) {
        best = b - a;
        mode = counts[a];
      }
      a = b;
    }
    for (std::size_t k = 0; k < mode; ++k) {
      std::vector<float> kth;
      for (const auto& times : event_times) {
        if (times.size() == mode) kth.push_back(times[k]);
      }
      ref.gripper_landmarks.push_back(PlainMedian(std::move(kth)));
    }
    // Each trace's event times increase, so the per-event medians do not decrease; guard rounding.
    for (std::size_t k = 1; k < ref.gripper_landmarks.size(); ++k) {
      ref.gripper_landmarks[k] = std::max(ref.gripper_landmarks[k], ref.gripper_landmarks[k - 1]);
    }
  }
  return ref;
}

Result<ProgressAligner> ProgressAligner::Create(AlignerConfig config) {
  TF_RETURN_IF_ERROR(config.Validate());
  return ProgressAligner(config);
}

Result<AlignedTrace> ProgressAligner::Align(const AlignmentReference& ref, Outcome outcome,
                                            const EpisodeArrays& episode) const {
  if (outcome != Outcome::kSuccess && outcome != Outcome::kFailure) {
    return Status::InvalidArgument("align: unknown outcome value " +
                                   std::to_string(static_cast<int>(outcome)));
  }
  TF_RETURN_IF_ERROR(CheckReference(ref));
  TF_RETURN_IF_ERROR(CheckEpisode(ref, episode));
  const bool success = outcome == Outcome::kSuccess;
  const std::int64_t L = episode.length;
  const std::int64_t l_ref = ref.median_length;
  const auto n_steps = static_cast<std::size_t>(L);

  AlignedTrace out;
  out.votes = Vote(ref, episode, config_.vote_neighbors);  // (1)

  // (2) Runtime blend: ρ_j = j/(L−1) clipped to vote_j ± δ, then p_j = (1−α)·vote_j + α·clip(ρ_j).
  std::vector<float>& curve = out.curve;
  curve.resize(n_steps);
  const double alpha = config_.runtime_blend;
  const double delta = config_.runtime_clip;
  for (std::size_t j = 0; j < n_steps; ++j) {
    const double v = out.votes[j];
    const double rho = L > 1 ? static_cast<double>(j) / static_cast<double>(L - 1) : 0.0;
    const double clipped = std::clamp(rho, v - delta, v + delta);
    curve[j] = static_cast<float>((1.0 - alpha) * v + alpha * clipped);
  }

  if (success) {
    // (3) Monotone projection, forward-increment limit, stretch onto [0,1].
    PoolAdjacentViolators(curve, {}, curve);
    const double limit = static_cast<double>(config_.max_forward_factor) /
                         static_cast<double>(std::max<std::int64_t>(l_ref - 1, 1));
    for (std::size_t j = 1; j < n_steps; ++j) {
      curve[j] = static_cast<float>(std::min(static_cast<double>(curve[j]), curve[j - 1] + limit));
    }
    const double lo = curve.front();
    const double hi = curve.back();
    if (hi > lo) {
      for (float& p : curve) p = static_cast<float>(std::clamp((p - lo) / (hi - lo), 0.0, 1.0));
      curve.front() = 0.0f;
      curve.back() = 1.0f;
    } else {  // flat: no vote information left, fall back to the runtime clock
      for (std::size_t j = 0; j < n_steps; ++j) {
        curve[j] = L > 1 ? static_cast<float>(static_cast<double>(j) / static_cast<double>(L - 1)) : 0.0f;
      }
    }
    // (5) Optional gripper landmarks.
    if (config_.gripper_landmarks && episode.gripper != nullptr && !ref.gripper_landmarks.empty()) {
      out.landmarks_applied =
          WarpToLandmarks(ref.gripper_landmarks, episode.gripper, config_.gripper_threshold, curve);
    }
  }

  // (4) Holds: a step whose progress and action both stay within tolerance of the previous kept
  // step collapses into it (a paused robot repeats its action).
  std::vector<std::int64_t> kept{0};
  for (std::int64_t j = 1; j < L; ++j) {
    const std::int64_t k = kept.back();
    const double dp = std::abs(static_cast<double>(curve[static_cast<std::size_t>(j)]) -
                               static_cast<double>(curve[static_cast<std::size_t>(k)]));
    double da2 = 0.0;
    for (int c = 0; c < episode.action_dim; ++c) {
      const double diff = static_cast<double>(episode.actions[j * episode.action_dim + c]) -
                          static_cast<double>(episode.actions[k * episode.action_dim + c]);
      da2 += diff * diff;
    }
    const double tol_a = config_.hold_action_tol;
    if (dp <= config_.hold_progress_tol && da2 <= tol_a * tol_a) {
      ++out.holds_removed;
    } else {
      kept.push_back(j);
    }
  }

  // Resampling. Positions of the kept steps: their progress (success, non-decreasing) or the
  // cumulative |Δp| arc length (failure).
  std::vector<double> pos(kept.size());
  pos[0] = success ? static_cast<double>(curve[static_cast<std::size_t>(kept[0])]) : 0.0;
  for (std::size_t t = 1; t < kept.size(); ++t) {
    const double c = curve[static_cast<std::size_t>(kept[t])];
    pos[t] = success ? c
                     : pos[t - 1] +
                           std::abs(c - static_cast<double>(curve[static_cast<std::size_t>(kept[t - 1])]));
  }
  std::size_t cursor = 0;
  std::size_t lo = 0;
  std::size_t hi = 0;
  double w = 0.0;
  if (success) {
    for (std::int64_t i = 0; i < l_ref; ++i) {
      const double g =
          l_ref > 1 ? (i == l_ref - 1 ? 1.0 : static_cast<double>(i) / static_cast<double>(l_ref - 1)) : 0.0;
      Bracket(pos, g, cursor, lo, hi, w);
      EmitRow(episode, kept[lo], kept[hi], w, static_cast<float>(g), out);
    }
  } else {
    // Uniform arc-length grid of spacing 1/(L_ref−1), ending exactly at the last kept step.
    const double total = pos.back();
    std::int64_t full = 0;  // grid points after s = 0 that lie at or before the endpoint
    if (l_ref > 1) {
      const double h = 1.0 / static_cast<double>(l_ref - 1);
      full = static_cast<std::int64_t>(std::floor(total / h));
      if (total - static_cast<double>(full) * h <= 1e-3 * h) --full;  // that point is the endpoint
      for (std::int64_t i = 0; i <= full; ++i) {
        const double s = static_cast<double>(i) * h;
        Bracket(pos, s, cursor, lo, hi, w);
        const double ca = curve[static_cast<std::size_t>(kept[lo])];
        const double cb = curve[static_cast<std::size_t>(kept[hi])];
        EmitRow(episode, kept[lo], kept[hi], w, static_cast<float>(ca + w * (cb - ca)), out);
      }
    } else if (total > 0.0) {
      EmitRow(episode, kept.front(), kept.front(), 0.0, curve[static_cast<std::size_t>(kept.front())], out);
    }
    const std::int64_t last = kept.back();
    EmitRow(episode, last, last, 0.0, curve[static_cast<std::size_t>(last)], out);
  }
  return out;
}

void PoolAdjacentViolators(std::span<const float> y, std::span<const float> w, std::span<float> out) {
  const std::size_t n = y.size();
  if (out.size() != n || (!w.empty() && w.size() != n)) return;
  struct Block {
    double weight;  // Σ w (positive weights only)
    double wsum;    // Σ w·y
    double sum;     // Σ y, for blocks of zero weight
    std::size_t count;
    double mean() const { return weight > 0.0 ? wsum / weight : sum / static_cast<double>(count); }
  };
  std::vector<Block> blocks;
  blocks.reserve(n);
  for (std::size_t i = 0; i < n; ++i) {
    const double yi = y[i];
    double wi = w.empty() ? 1.0 : static_cast<double>(w[i]);
    if (!(wi > 0.0)) wi = 0.0;  // NaN and non-positive weights count as zero
    Block b{wi, wi * yi, yi, 1};
    // Pool while the previous block's mean exceeds this one's (merged zero-weight points take
    // the weighted mean of their block).
    while (!blocks.empty() && blocks.back().mean() > b.mean()) {
      const Block& p = blocks.back();
      b = Block{p.weight + b.weight, p.wsum + b.wsum, p.sum + b.sum, p.count + b.count};
      blocks.pop_back();
    }
    blocks.push_back(b);
  }
  std::size_t i = 0;
  for (const Block& b : blocks) {
    const auto v = static_cast<float>(b.mean());
    for (std::size_t k = 0; k < b.count; ++k) out[i++] = v;
  }
}

}  // namespace traceflow::bank
