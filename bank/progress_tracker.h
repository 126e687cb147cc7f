// ProgressTracker: the forward-only per-session cursors of progress-aligned retrieval
// (paper Sec. 3.3, SPEC §5), the window extraction rule (SPEC §3) and the weighted median,
// plus RetrieveForSession, the whole per-query sequence over a SimilarityGate.
//
// Ranking picks which rollout; the tracker picks which moment: a cursor starts at the
// matched anchor of a success trace and then only moves forward along that trace, by
// local state matching against the step keys, never crossing the episode boundary.
//
// Pure math: trace data come from the caller through TraceProvider (the facade loads and
// caches traces from the store). No I/O, and no clock except a caller's deadline, which
// RetrieveForSession checks before it commits a query. The facade keeps a session's last-use
// time next to its tracker and expires it by dropping the object (expiry loses only
// cursors). Thread safety: a ProgressTracker is a plain value, used by one thread at a
// time; the free functions are reentrant.
#pragma once

#include <cstdint>
#include <chrono>
#include <optional>
#include <span>
#include <vector>

#include "bank/gate_combiner.h"
#include "bank/similarity_gate.h"
#include "bank/types.h"
#include "common/status.h"

namespace traceflow::bank {

// Read-only per-step arrays of one stored trace. Views into memory the provider owns.
struct TraceSteps {
  std::int64_t trace_id = 0;
  std::int32_t length = 0;          // L >= 1
  std::int32_t key_dim = 0;         // floats per key
  const float* keys = nullptr;      // L × key_dim, every step's key (not only anchors')
  const float* progress = nullptr;  // L
  std::int32_t action_dim = 0;      // d_robot; only RetrieveForSession reads actions
  const float* actions = nullptr;   // L × action_dim, executed actions in robot units
};

// Looks traces up by id for the tracker. The tracker and RetrieveForSession use each
// returned pointer before the next Find call and never keep it, so a caching provider needs
// to keep only the most recently returned trace alive (e.g. hold its shared_ptr).
class TraceProvider {
 public:
  virtual ~TraceProvider() = default;
  // The trace's arrays, valid at least until the next Find call; nullptr when unknown (or
  // unavailable: a tracked cursor is then dropped, a retrieved trace fails the query).
  virtual const TraceSteps* Find(std::int64_t trace_id) const = 0;
};

// Progress-alignment settings (SPEC §5 defaults).
struct TrackerConfig {
  std::int32_t radius = 10;     // extra steps a cursor may look ahead of c + n_exec (2·D, D = 5)
  float progress_band = 0.15f;  // failure anchors kept where |p_anchor − p_session| <= band
};

// One tracked trace: its cursor (a step index in [0, L−1]).
struct TraceCursor {
  std::int64_t trace_id = 0;
  std::int32_t step = 0;
  friend bool operator==(const TraceCursor&, const TraceCursor&) = default;
};

// The step a cursor moves to: argmax over s in [c, min(c + n_exec + radius, L−1)] of
// dot(key_s, z); ties go to the step nearest c + n_exec, then to the lower step. A cursor
// past the trace's end is first clamped to L−1. Preconditions: trace valid, z has key_dim
// floats, n_exec >= 0, radius >= 0.
std::int32_t MatchForward(const TraceSteps& trace, const float* z, std::int32_t cursor,
                          std::int32_t n_exec, std::int32_t radius);

class ProgressTracker {
 public:
  explicit ProgressTracker(TrackerConfig config = {});

  const TrackerConfig& config() const { return config_; }

  // Step (1) of a query: moves every tracked cursor by MatchForward with this query's z and
  // n_exec. A trace the provider no longer knows is dropped (its cursor is lost, like an
  // expiry). INVALID_ARGUMENT on n_exec < 0, a bad query (dim, NaN/Inf); FAILED_PRECONDITION
  // when a trace's key_dim differs from dim or its arrays are missing. On error no cursor
  // has moved.
  Status AdvanceAll(const float* z, std::int32_t dim, std::int32_t n_exec,
                    const TraceProvider& provider);

  // Step (3): starts a cursor at `step` (clamped to [0, length−1]) for a trace not yet
  // tracked; a tracked trace keeps its cursor. Returns the trace's cursor.
  std::int32_t StartOrGet(std::int64_t trace_id, std::int32_t step, std::int32_t length);

  // The cursor of a tracked trace, or nullopt.
  std::optional<std::int32_t> cursor(std::int64_t trace_id) const;
  // Every tracked cursor, sorted by trace id.
  const std::vector<TraceCursor>& cursors() const { return cursors_; }
  // Queries this session has seen (AdvanceAll calls that succeeded).
  std::int64_t queries() const { return queries_; }
  // Forgets every cursor.
  void Clear() { cursors_.clear(); }

 private:
  TrackerConfig config_;
  std::vector<TraceCursor> cursors_;  // sorted by trace_id
  std::int64_t queries_ = 0;
};

// Weighted median of values with weights max(w_i, 0): sort by value; with W the weight
// total and S_k the cumulative weight of the k smallest, the result is the first value whose
// S_k >= W/2, or, when S_k == W/2 exactly, the midpoint of that value and the next value of
// positive weight. Equal weights thus give the ordinary median (middle pair averaged for an
// even count). All weights <= 0 → the ordinary median of the values. Empty → nullopt.
// Values and weights must be finite (not checked here).
std::optional<float> WeightedMedian(std::span<const float> values, std::span<const float> weights);

// Writes the H actions starting at `start` into out (H × action_dim): row h is the action at
// step min(start + h, L−1), so past the trace's end the last action repeats (the robot
// holds) and a window never crosses into another trace. start is clamped to [0, L−1].
// Preconditions: L >= 1, action_dim >= 0, H >= 0, actions holds L × action_dim floats.
void ExtractWindow(const float* actions, std::int32_t L, std::int32_t action_dim,
                   std::int32_t start, std::int32_t H, float* out);

// What one query retrieves, besides the gate settings of the session.
struct RetrievalParams {
  std::int32_t k_pos = 16;     // K+: success traces
  std::int32_t k_neg = 8;      // K−: failure anchors
  std::int32_t horizon = 10;   // H: actions per window (the policy's chunk length)
  GateFilter filter;           // task scope, visible round, excluded traces
  GateCombiner* combiner = nullptr;  // set: searches may be batched with concurrent ones
  // Set: a combined search past it is not run, and a query that finishes past it fails
  // DEADLINE_EXCEEDED (its late answer would be dropped) without moving the session.
  std::optional<std::chrono::steady_clock::time_point> deadline;
};

// One retrieved window.
struct RetrievedWindow {
  std::int64_t trace_id = 0;
  std::int32_t anchor_step = 0;  // the gate's matched anchor
  std::int32_t start_step = 0;   // where the window starts: the cursor (success), the anchor (failure)
  float similarity = 0.0f;       // the anchor's gate similarity
  float progress = 0.0f;         // stored progress at start_step
  std::vector<float> window;     // H × action_dim
};

// Where one query's time went (microseconds, steady clock), for the server's stage stats.
struct RetrievalTimings {
  std::int64_t advance_us = 0;         // (1) copying the session's tracker and advancing its cursors
  std::int64_t success_search_us = 0;  // (2) the success search, waiting for a search slot included
  std::int64_t failure_search_us = 0;  // (6) the failure search, likewise
  std::int64_t windows_us = 0;         // (3)-(5) and the failure windows: lookups, cursors, copies
};

struct SessionRetrieval {
  std::vector<RetrievedWindow> success;  // gate order (best first)
  std::vector<RetrievedWindow> failure;  // gate order (best first)
  std::optional<float> progress;         // p_session; nullopt when no success trace came back
  RetrievalTimings timings;
};

// The per-query sequence of SPEC §5, in this order:
//   (1) every tracked cursor advances with this query's z and n_exec (AdvanceAll);
//   (2) the success search runs (filter as given);
//   (3) success traces not yet tracked start a cursor at their matched anchor;
//   (4) each success window starts at its trace's cursor;
//   (5) p_session = WeightedMedian(progress at those cursors, gate similarities);
//   (6) the failure search runs with band {p_session, config.progress_band}, or with no
//       band when there is no estimate; failure windows start at their anchors.
// Every trace returned by the gate must be known to the provider with actions of one
// action_dim (FAILED_PRECONDITION otherwise). INVALID_ARGUMENT on a bad query, n_exec < 0,
// k < 0 or horizon < 0; DEADLINE_EXCEEDED when it finishes past params.deadline. On any
// error the session is left exactly as it was.
Result<SessionRetrieval> RetrieveForSession(const SimilarityGate& gate,
                                            const TraceProvider& provider,
                                            ProgressTracker* session, const float* z,
                                            std::int32_t dim, std::int32_t n_exec,
                                            const RetrievalParams& params,
                                            GateScratch* scratch = nullptr);

}  // namespace traceflow::bank
