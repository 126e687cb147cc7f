#include "bank/progress_tracker.h"

#include <Eigen/Core>
#include <algorithm>
#include <cstdlib>
#include <string>
#include <utility>

#include "common/finite.h"

namespace traceflow::bank {
namespace {

float Dot(const float* a, const float* b, std::int32_t d) {
  return Eigen::Map<const Eigen::VectorXf>(a, d).dot(Eigen::Map<const Eigen::VectorXf>(b, d));
}

Status CheckTrace(const TraceSteps& t, std::int32_t dim) {
  if (t.length < 1 || t.keys == nullptr || t.progress == nullptr) {
    return Status::FailedPrecondition("trace " + std::to_string(t.trace_id) +
                                      " has no steps, keys or progress");
  }
  if (t.key_dim != dim) {
    return Status::FailedPrecondition("trace " + std::to_string(t.trace_id) + " has key_dim " +
                                      std::to_string(t.key_dim) + ", the query has " +
                                      std::to_string(dim));
  }
  return Status::Ok();
}

Status CheckQuery(const float* z, std::int32_t dim, std::int32_t n_exec) {
  if (z == nullptr || dim <= 0) return Status::InvalidArgument("query: null or empty");
  if (n_exec < 0) return Status::InvalidArgument("n_exec must be >= 0, got " + std::to_string(n_exec));
  return CheckFinite(z, static_cast<std::size_t>(dim), "query");
}

}  // namespace

std::int32_t MatchForward(const TraceSteps& trace, const float* z, std::int32_t cursor,
                          std::int32_t n_exec, std::int32_t radius) {
  const std::int64_t last = trace.length - 1;
  const std::int64_t c = std::clamp<std::int64_t>(cursor, 0, last);
  const std::int64_t target = c + n_exec;  // where dead reckoning alone would put the cursor
  const std::int64_t hi = std::min<std::int64_t>(target + radius, last);
  std::int64_t best = c;
  float best_sim = Dot(trace.keys + c * trace.key_dim, z, trace.key_dim);
  for (std::int64_t s = c + 1; s <= hi; ++s) {
    const float sim = Dot(trace.keys + s * trace.key_dim, z, trace.key_dim);
    // s increases, so an equal distance to the target keeps the lower step.
    if (sim > best_sim || (sim == best_sim && std::llabs(s - target) < std::llabs(best - target))) {
      best = s;
      best_sim = sim;
    }
  }
  return static_cast<std::int32_t>(best);
}

ProgressTracker::ProgressTracker(TrackerConfig config) : config_(config) {}

Status ProgressTracker::AdvanceAll(const float* z, std::int32_t dim, std::int32_t n_exec,
                                   const TraceProvider& provider) {
  TF_RETURN_IF_ERROR(CheckQuery(z, dim, n_exec));
  if (config_.radius < 0) return Status::InvalidArgument("tracker radius must be >= 0");
  std::vector<TraceCursor> next;
  next.reserve(cursors_.size());
  for (const TraceCursor& c : cursors_) {
    const TraceSteps* t = provider.Find(c.trace_id);
    if (t == nullptr) continue;  // the trace is gone: drop its cursor
    TF_RETURN_IF_ERROR(CheckTrace(*t, dim));
    next.push_back({c.trace_id, MatchForward(*t, z, c.step, n_exec, config_.radius)});
  }
  cursors_ = std::move(next);
  ++queries_;
  return Status::Ok();
}

std::int32_t ProgressTracker::StartOrGet(std::int64_t trace_id, std::int32_t step,
                                         std::int32_t length) {
  auto it = std::lower_bound(cursors_.begin(), cursors_.end(), trace_id,
                             [](const TraceCursor& c, std::int64_t id) { return c.trace_id < id; });
  if (it != cursors_.end() && it->trace_id == trace_id) return it->step;
  const std::int32_t s = std::clamp<std::int32_t>(step, 0, std::max<std::int32_t>(length - 1, 0));
  cursors_.insert(it, TraceCursor{trace_id, s});
  return s;
}

std::optional<std::int32_t> ProgressTracker::cursor(std::int64_t trace_id) const {
  auto it = std::lower_bound(cursors_.begin(), cursors_.end(), trace_id,
                             [](const TraceCursor& c, std::int64_t id) { return c.trace_id < id; });
  if (it != cursors_.end() && it->trace_id == trace_id) return it->step;
  return std::nullopt;
}

std::optional<float> WeightedMedian(std::span<const float> values, std::span<const float> weights) {
  const std::size_t n = std::min(values.size(), weights.size());
  if (n == 0) return std::nullopt;
  std::vector<std::pair<float, double>> vw(n);
  double total = 0.0;
  for (std::size_t i = 0; i < n; ++i) {
    vw[i] = {values[i], std::max(static_cast<double>(weights[i]), 0.0)};
    total += vw[i].second;
  }
  if (total <= 0.0) {  // no positive weight: the ordinary median
    for (auto& p : vw) p.second = 1.0;
    total = static_cast<double>(n);
  }
  std::stable_sort(vw.begin(), vw.end(),
                   [](const auto& a, const auto& b) { return a.first < b.first; });
  const double half = total / 2.0;
  double cum = 0.0;
  for (std::size_t i = 0; i < n; ++i) {
    cum += vw[i].second;
    if (cum < half) continue;
    if (cum == half) {  // exactly half below: average with the next value that has weight
      for (std::size_t j = i + 1; j < n; ++j) {
        if (vw[j].second > 0.0) return 0.5f * (vw[i].first + vw[j].first);
      }
    }
    return vw[i].first;
  }
  return vw[n - 1].first;  // unreachable with finite weights; rounding guard
}

void ExtractWindow(const float* actions, std::int32_t L, std::int32_t action_dim,
                   std::int32_t start, std::int32_t H, float* out) {
  if (L < 1 || action_dim <= 0 || H <= 0) return;
  const std::int64_t s0 = std::clamp<std::int32_t>(start, 0, L - 1);
  for (std::int64_t h = 0; h < H; ++h) {
    const std::int64_t step = std::min<std::int64_t>(s0 + h, L - 1);
    std::copy_n(actions + step * action_dim, action_dim, out + h * action_dim);
  }
}

Result<SessionRetrieval> RetrieveForSession(const SimilarityGate& gate,
                                            const TraceProvider& provider,
                                            ProgressTracker* session, const float* z,
                                            std::int32_t dim, std::int32_t n_exec,
                                            const RetrievalParams& params,
                                            GateScratch* scratch) {
  if (session == nullptr) return Status::InvalidArgument("null session");
  if (params.horizon < 0) return Status::InvalidArgument("horizon must be >= 0");
  if (dim != gate.key_dim()) {
    return Status::InvalidArgument("query dim " + std::to_string(dim) + " != key_dim " +
                                   std::to_string(gate.key_dim()));
  }
  using Clock = std::chrono::steady_clock;
  auto micros = [](Clock::time_point a, Clock::time_point b) {
    return std::chrono::duration_cast<std::chrono::microseconds>(b - a).count();
  };
  RetrievalTimings timings;
  const Clock::time_point t0 = Clock::now();
  // Work on a copy: the session changes only when the whole query succeeds.
  ProgressTracker next = *session;
  TF_RETURN_IF_ERROR(next.AdvanceAll(z, dim, n_exec, provider));  // (1)
  const Clock::time_point t1 = Clock::now();
  TF_ASSIGN_OR_RETURN(std::vector<GateHit> pos,
                      params.combiner != nullptr
                          ? params.combiner->SearchSuccess(gate, z, dim, params.k_pos, params.filter, params.deadline)
                          : gate.SearchSuccess(z, dim, params.k_pos, params.filter, scratch));  // (2)
  const Clock::time_point t2 = Clock::now();

  std::int32_t action_dim = -1;
  auto lookup = [&](const GateHit& h) -> Result<const TraceSteps*> {
    const TraceSteps* t = provider.Find(h.trace_id);
    if (t == nullptr) {
      return Status::FailedPrecondition("retrieved trace " + std::to_string(h.trace_id) +
                                        " is unknown to the provider");
    }
    TF_RETURN_IF_ERROR(CheckTrace(*t, dim));
    if (t->actions == nullptr || t->action_dim <= 0 || h.step >= t->length ||
        (action_dim >= 0 && t->action_dim != action_dim)) {
      return Status::FailedPrecondition("trace " + std::to_string(h.trace_id) +
                                        ": missing actions, mixed action_dim or anchor past its end");
    }
    action_dim = t->action_dim;
    return t;
  };
  auto window = [&](const TraceSteps& t, const GateHit& h, std::int32_t start) {
    RetrievedWindow w;
    w.trace_id = h.trace_id;
    w.anchor_step = h.step;
    w.start_step = start;
    w.similarity = h.similarity;
    w.progress = t.progress[start];
    w.window.resize(static_cast<std::size_t>(params.horizon) * static_cast<std::size_t>(t.action_dim));
    ExtractWindow(t.actions, t.length, t.action_dim, start, params.horizon, w.window.data());
    return w;
  };

  SessionRetrieval out;
  std::vector<float> cursor_progress;
  std::vector<float> sims;
  for (const GateHit& h : pos) {
    TF_ASSIGN_OR_RETURN(const TraceSteps* t, lookup(h));
    const std::int32_t c = next.StartOrGet(h.trace_id, h.step, t->length);  // (3)
    out.success.push_back(window(*t, h, c));                                // (4)
    cursor_progress.push_back(t->progress[c]);
    sims.push_back(h.similarity);
  }
  out.progress = WeightedMedian(cursor_progress, sims);  // (5)

  std::optional<ProgressBand> band;
  if (out.progress) band = ProgressBand{*out.progress, next.config().progress_band};
  const Clock::time_point t3 = Clock::now();
  TF_ASSIGN_OR_RETURN(std::vector<GateHit> neg,
                      params.combiner != nullptr
                          ? params.combiner->SearchFailure(gate, z, dim, params.k_neg, params.filter, band, params.deadline)
                          : gate.SearchFailure(z, dim, params.k_neg, params.filter, band, scratch));  // (6)
  const Clock::time_point t4 = Clock::now();
  for (const GateHit& h : neg) {
    TF_ASSIGN_OR_RETURN(const TraceSteps* t, lookup(h));
    out.failure.push_back(window(*t, h, h.step));
  }
  const Clock::time_point t5 = Clock::now();
  timings.advance_us = micros(t0, t1);
  timings.success_search_us = micros(t1, t2);
  timings.failure_search_us = micros(t3, t4);
  timings.windows_us = micros(t2, t3) + micros(t4, t5);
  out.timings = timings;
  if (params.deadline && std::chrono::steady_clock::now() > *params.deadline) {
    return Status::DeadlineExceeded(
        "the deadline passed while the retrieval ran; the session's cursors are unchanged");
  }
  *session = std::move(next);
  return out;
}

}  // namespace traceflow::bank
