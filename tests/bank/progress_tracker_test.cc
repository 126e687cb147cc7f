// ProgressTracker, ExtractWindow, WeightedMedian and RetrieveForSession (SPEC §5).

#include "bank/progress_tracker.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <map>
#include <random>
#include <vector>

namespace traceflow::bank {
namespace {

// A trace held by the test: keys, progress and actions (action_dim 2: {step, trace_id}),
// so that a window's rows tell which step and trace they came from.
struct OwnedTrace {
  std::int64_t id = 0;
  Outcome outcome = Outcome::kSuccess;
  int d = 0;
  std::vector<float> keys;
  std::vector<float> progress;
  std::vector<float> actions;
  TraceSteps view() const {
    TraceSteps t;
    t.trace_id = id;
    t.length = static_cast<std::int32_t>(progress.size());
    t.key_dim = d;
    t.keys = keys.data();
    t.progress = progress.data();
    t.action_dim = 2;
    t.actions = actions.data();
    return t;
  }
};

class MapProvider : public TraceProvider {
 public:
  void Add(const OwnedTrace& t) { views_[t.id] = t.view(); }
  void Remove(std::int64_t id) { views_.erase(id); }
  const TraceSteps* Find(std::int64_t id) const override {
    auto it = views_.find(id);
    return it == views_.end() ? nullptr : &it->second;
  }

 private:
  std::map<std::int64_t, TraceSteps> views_;
};

std::vector<float> Basis(int d, int i) {
  std::vector<float> e(d, 0.0f);
  e[i % d] = 1.0f;
  return e;
}

// A trace whose step s has key keys_of(s); progress s/(L−1); action {s, id}.
template <typename KeyFn>
OwnedTrace MakeTrace(std::int64_t id, int L, int d, KeyFn keys_of) {
  OwnedTrace t;
  t.id = id;
  t.d = d;
  for (int s = 0; s < L; ++s) {
    const std::vector<float> k = keys_of(s);
    t.keys.insert(t.keys.end(), k.begin(), k.end());
    t.progress.push_back(L > 1 ? static_cast<float>(s) / static_cast<float>(L - 1) : 0.0f);
    t.actions.push_back(static_cast<float>(s));
    t.actions.push_back(static_cast<float>(id));
  }
  return t;
}

// Anchors every `stride` steps of each trace into the gate.
void AddAnchors(SimilarityGate* gate, const OwnedTrace& t, int stride = 5) {
  const int L = static_cast<int>(t.progress.size());
  for (int s = 0; s < L; s += stride) {
    AnchorRef a;
    a.trace_id = t.id;
    a.step = s;
    a.progress = t.progress[s];
    ASSERT_TRUE(gate->Append(t.outcome, t.keys.data() + s * t.d, t.d, a).ok());
  }
}

// ---------------------------------------------------------------- MatchForward / tracker

TEST(ProgressTrackerTest, RepeatedAppearanceLatePhaseWindow) {
  // Steps 15..25 (p ≈ 0.2) and 65..75 (p ≈ 0.7) look the same (key e0); every other step
  // has its own key. A fresh gate match lands on the early phase; a session past 0.5 keeps
  // getting the late-phase window.
  constexpr int d = 128;
  constexpr int L = 101;
  auto key = [](int s) {
    if ((s >= 15 && s <= 25) || (s >= 65 && s <= 75)) return Basis(d, 0);
    return Basis(d, 1 + s);
  };
  const OwnedTrace t = MakeTrace(42, L, d, key);
  SimilarityGate gate(d);
  AddAnchors(&gate, t);
  MapProvider provider;
  provider.Add(t);
  RetrievalParams params;
  params.k_pos = 4;
  params.horizon = 3;

  const std::vector<float> phase = Basis(d, 0);
  // Fresh session: the gate's best anchor (ties → lower step) is step 15, progress 0.15.
  ProgressTracker fresh;
  auto r0 = RetrieveForSession(gate, provider, &fresh, phase.data(), d, 0, params);
  ASSERT_TRUE(r0.ok()) << r0.status().ToString();
  ASSERT_EQ(r0->success.size(), 1u);
  EXPECT_EQ(r0->success[0].anchor_step, 15);
  EXPECT_EQ(r0->success[0].start_step, 15);
  EXPECT_EQ(r0->success[0].window[0], 15.0f);

  // A session that followed the trace to step 55 (p = 0.55): start it with the key of step
  // 55, then walk it forward along the trace's own keys.
  ProgressTracker late;
  const std::vector<float> k55 = key(55);
  auto r1 = RetrieveForSession(gate, provider, &late, k55.data(), d, 0, params);
  ASSERT_TRUE(r1.ok());
  EXPECT_EQ(late.cursor(42), 55);
  ASSERT_TRUE(r1->progress.has_value());
  EXPECT_NEAR(*r1->progress, 0.55f, 1e-6);
  const std::vector<float> k60 = key(60);
  ASSERT_TRUE(RetrieveForSession(gate, provider, &late, k60.data(), d, 5, params).ok());
  EXPECT_EQ(late.cursor(42), 60);
  // Now the phase key: the gate still matches anchor 15, but the window comes from 65 (the
  // tying step nearest c + n_exec = 65).
  auto r2 = RetrieveForSession(gate, provider, &late, phase.data(), d, 5, params);
  ASSERT_TRUE(r2.ok());
  ASSERT_EQ(r2->success.size(), 1u);
  EXPECT_EQ(r2->success[0].anchor_step, 15);
  EXPECT_EQ(r2->success[0].start_step, 65);
  EXPECT_EQ(r2->success[0].window, (std::vector<float>{65, 42, 66, 42, 67, 42}));
  EXPECT_NEAR(*r2->progress, 0.65f, 1e-6);
  for (int q = 0; q < 4; ++q) {
    auto r = RetrieveForSession(gate, provider, &late, phase.data(), d, 2, params);
    ASSERT_TRUE(r.ok());
    EXPECT_GE(r->success[0].start_step, 65);
    EXPECT_LE(r->success[0].start_step, 75);
    EXPECT_GT(*r->progress, 0.5f);
  }
}

TEST(ProgressTrackerTest, MatchForwardTieRuleAndRadius) {
  constexpr int d = 8;
  // Steps 10, 12, 14 and 16 share key e0; the rest are orthogonal.
  const OwnedTrace t = MakeTrace(1, 40, d, [](int s) {
    return (s == 10 || s == 12 || s == 14 || s == 16) ? Basis(d, 0) : Basis(d, 1 + s % 7);
  });
  const TraceSteps v = t.view();
  const std::vector<float> z = Basis(d, 0);
  // c = 8, n_exec = 5 → target 13: steps 12 and 14 are equally near → the lower, 12.
  EXPECT_EQ(MatchForward(v, z.data(), 8, 5, 10), 12);
  // target 14 → 14 exactly.
  EXPECT_EQ(MatchForward(v, z.data(), 8, 6, 10), 14);
  // target 20 → nearest tying step 16.
  EXPECT_EQ(MatchForward(v, z.data(), 8, 12, 10), 16);
  // Radius bound: window [0, 0 + 0 + radius]: radius 10 reaches step 10; radius 9 does not,
  // and with every step in [0, 9] scoring 0 the cursor stays at the target 0.
  EXPECT_EQ(MatchForward(v, z.data(), 0, 0, 10), 10);
  EXPECT_EQ(MatchForward(v, z.data(), 0, 0, 9), 0);
  // Never backward: from 17 the e0 steps are behind; all of [17, 27] tie at 0 → stays at 17.
  EXPECT_EQ(MatchForward(v, z.data(), 17, 0, 10), 17);
  // The window end is clamped at L−1 (ties → nearest the target 138 → 39), and a cursor
  // past the end is first clamped to L−1.
  EXPECT_EQ(MatchForward(v, z.data(), 38, 100, 10), 39);
  EXPECT_EQ(MatchForward(v, z.data(), 1000, 3, 10), 39);
}

TEST(ProgressTrackerTest, HoldsWhenNothingBetterAhead) {
  constexpr int d = 4;
  // All steps share one key: every step ties, so the cursor goes to the step nearest
  // c + n_exec (dead reckoning), clamped to the trace's end.
  const OwnedTrace t = MakeTrace(1, 30, d, [](int) { return Basis(d, 0); });
  const TraceSteps v = t.view();
  const std::vector<float> z = Basis(d, 0);
  EXPECT_EQ(MatchForward(v, z.data(), 3, 0, 10), 3);
  EXPECT_EQ(MatchForward(v, z.data(), 3, 4, 10), 7);
  EXPECT_EQ(MatchForward(v, z.data(), 25, 10, 10), 29);
}

TEST(ProgressTrackerTest, RandomWalksNeverGoBackwardNorLeaveTheTrace) {
  std::mt19937_64 rng(3);
  constexpr int d = 16;
  std::normal_distribution<float> g;
  for (int trial = 0; trial < 50; ++trial) {
    const int L = 1 + static_cast<int>(rng() % 80);
    const OwnedTrace t = MakeTrace(trial, L, d, [&](int) {
      std::vector<float> k(d);
      for (float& x : k) x = g(rng);
      return k;
    });
    MapProvider provider;
    provider.Add(t);
    TrackerConfig cfg;
    cfg.radius = static_cast<std::int32_t>(rng() % 12);
    ProgressTracker tracker(cfg);
    std::int32_t prev = tracker.StartOrGet(t.id, static_cast<std::int32_t>(rng() % L), L);
    for (int q = 0; q < 40; ++q) {
      std::vector<float> z(d);
      for (float& x : z) x = g(rng);
      const std::int32_t n_exec = static_cast<std::int32_t>(rng() % 8);
      ASSERT_TRUE(tracker.AdvanceAll(z.data(), d, n_exec, provider).ok());
      const std::int32_t c = *tracker.cursor(t.id);
      EXPECT_GE(c, prev);
      EXPECT_LE(c, std::min<std::int32_t>(prev + n_exec + cfg.radius, L - 1));
      EXPECT_LE(c, L - 1);
      prev = c;
    }
  }
}

TEST(ProgressTrackerTest, AdvanceErrorsLeaveCursorsAndUnknownTracesDrop) {
  constexpr int d = 4;
  const OwnedTrace a = MakeTrace(1, 20, d, [](int s) { return Basis(d, s); });
  const OwnedTrace b = MakeTrace(2, 20, d, [](int s) { return Basis(d, s); });
  MapProvider provider;
  provider.Add(a);
  provider.Add(b);
  ProgressTracker tracker;
  EXPECT_EQ(tracker.StartOrGet(2, 3, 20), 3);
  EXPECT_EQ(tracker.StartOrGet(1, 50, 20), 19);  // clamped into the trace
  EXPECT_EQ(tracker.StartOrGet(2, 9, 20), 3);    // already tracked: keeps its cursor
  const std::vector<TraceCursor> before = tracker.cursors();
  ASSERT_EQ(before.size(), 2u);
  EXPECT_EQ(before[0].trace_id, 1);  // sorted by id
  const std::vector<float> z = Basis(d, 1);
  const std::vector<float> nan(d, std::numeric_limits<float>::quiet_NaN());
  EXPECT_EQ(tracker.AdvanceAll(z.data(), d, -1, provider).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(tracker.AdvanceAll(nan.data(), d, 1, provider).code(), StatusCode::kInvalidArgument);
  const std::vector<float> wide = Basis(d + 1, 1);
  EXPECT_EQ(tracker.AdvanceAll(wide.data(), d + 1, 1, provider).code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(tracker.cursors(), before);
  EXPECT_EQ(tracker.queries(), 0);
  provider.Remove(1);
  ASSERT_TRUE(tracker.AdvanceAll(z.data(), d, 1, provider).ok());
  EXPECT_FALSE(tracker.cursor(1).has_value());
  EXPECT_TRUE(tracker.cursor(2).has_value());
  EXPECT_EQ(tracker.queries(), 1);
}

// ---------------------------------------------------------------- windows, median

TEST(ProgressTrackerTest, ExtractWindowHoldsPastTheEnd) {
  const float actions[] = {0, 10, 1, 11, 2, 12, 3, 13};  // L = 4, d = 2
  std::vector<float> out(10, -1.0f);
  ExtractWindow(actions, 4, 2, 1, 5, out.data());
  EXPECT_EQ(out, (std::vector<float>{1, 11, 2, 12, 3, 13, 3, 13, 3, 13}));
  ExtractWindow(actions, 4, 2, 3, 5, out.data());
  EXPECT_EQ(out, (std::vector<float>{3, 13, 3, 13, 3, 13, 3, 13, 3, 13}));
  ExtractWindow(actions, 4, 2, 9, 2, out.data());  // start clamped to the last step
  EXPECT_EQ(out[0], 3.0f);
  EXPECT_EQ(out[2], 3.0f);
  ExtractWindow(actions, 4, 2, 0, 4, out.data());
  EXPECT_EQ(std::vector<float>(out.begin(), out.begin() + 8),
            std::vector<float>(std::begin(actions), std::end(actions)));
  const float one[] = {7, 8};
  ExtractWindow(one, 1, 2, 0, 3, out.data());
  EXPECT_EQ(std::vector<float>(out.begin(), out.begin() + 6), (std::vector<float>{7, 8, 7, 8, 7, 8}));
}

TEST(ProgressTrackerTest, WeightedMedianCases) {
  using V = std::vector<float>;
  auto wm = [](V v, V w) { return WeightedMedian(v, w); };
  EXPECT_FALSE(wm({}, {}).has_value());
  EXPECT_EQ(*wm({0.4f}, {0.0f}), 0.4f);
  EXPECT_EQ(*wm({3, 1, 2}, {1, 1, 1}), 2.0f);          // odd count, equal weights
  EXPECT_EQ(*wm({4, 1, 3, 2}, {1, 1, 1, 1}), 2.5f);    // even count: middle pair averaged
  EXPECT_EQ(*wm({1, 2, 3}, {0.1f, 0.1f, 5.0f}), 3.0f); // heavy weight wins
  EXPECT_EQ(*wm({1, 2, 3}, {5.0f, 0.1f, 0.1f}), 1.0f);
  EXPECT_EQ(*wm({1, 2, 3}, {0, 0, 0}), 2.0f);          // all zero → plain median
  EXPECT_EQ(*wm({1, 2, 3, 10}, {-1, -2, 0, -3}), 2.5f); // all non-positive → plain median
  EXPECT_EQ(*wm({10, 20, 30}, {-1, 1, 1}), 25.0f);     // negative weight counts as 0
  EXPECT_EQ(*wm({1, 2, 3}, {1, 0, 1}), 2.0f);          // exactly half: midpoint with the next weighted value
  EXPECT_EQ(*wm({1, 5, 2, 3}, {1, 0, 0, 1}), 2.0f);    // zero-weight values between are skipped
  EXPECT_EQ(*wm({0.2f, 0.7f, 0.75f}, {0.9f, 0.5f, 0.5f}), 0.7f);
}

// ---------------------------------------------------------------- the per-query sequence

TEST(ProgressTrackerTest, UntrackedTracesStillAdvanceAndNewOnesStartAtTheirAnchor) {
  constexpr int d = 64;
  // Trace 1 walks through keys e1..e40; trace 2 through e20..e59 (offset by 19).
  const OwnedTrace t1 = MakeTrace(1, 40, d, [](int s) { return Basis(d, 1 + s); });
  const OwnedTrace t2 = MakeTrace(2, 40, d, [](int s) { return Basis(d, 20 + s); });
  SimilarityGate gate(d);
  AddAnchors(&gate, t1);
  AddAnchors(&gate, t2);
  MapProvider provider;
  provider.Add(t1);
  provider.Add(t2);
  RetrievalParams params;
  params.k_pos = 1;
  params.horizon = 2;
  ProgressTracker session;
  // Query e11 = key of trace 1's step 10 (an anchor): only trace 1 matches.
  auto r = RetrieveForSession(gate, provider, &session, Basis(d, 11).data(), d, 0, params);
  ASSERT_TRUE(r.ok());
  ASSERT_EQ(r->success.size(), 1u);
  EXPECT_EQ(r->success[0].trace_id, 1);
  EXPECT_EQ(session.cursor(1), 10);
  // Query e26 = trace 1's step 25 (an anchor) = trace 2's step 6 (not an anchor): the gate
  // returns trace 1 at anchor 25, and the tracked cursor has followed the state there
  // (within c + n_exec + radius = 10 + 5 + 10).
  r = RetrieveForSession(gate, provider, &session, Basis(d, 26).data(), d, 5, params);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->success[0].trace_id, 1);
  EXPECT_EQ(r->success[0].anchor_step, 25);
  EXPECT_EQ(session.cursor(1), 25);
  EXPECT_FALSE(session.cursor(2).has_value());
  // Query e40 = trace 2's step 20 (an anchor) = trace 1's step 39 (not an anchor): trace 2 is
  // retrieved for the first time and starts at its anchor 20 (not advanced this query);
  // trace 1 is not retrieved (k_pos = 1) but its cursor still advances to 39.
  r = RetrieveForSession(gate, provider, &session, Basis(d, 40).data(), d, 5, params);
  ASSERT_TRUE(r.ok());
  ASSERT_EQ(r->success.size(), 1u);
  EXPECT_EQ(r->success[0].trace_id, 2);
  EXPECT_EQ(r->success[0].anchor_step, 20);
  EXPECT_EQ(r->success[0].start_step, 20);
  EXPECT_EQ(session.cursor(2), 20);
  EXPECT_EQ(session.cursor(1), 39);
  EXPECT_EQ(r->success[0].window, (std::vector<float>{20, 2, 21, 2}));
  EXPECT_NEAR(*r->progress, 20.0f / 39.0f, 1e-6);
}

// A query that finishes past its deadline fails and leaves the session as it was; the same
// query within its deadline moves it.
TEST(ProgressTrackerTest, AQueryPastItsDeadlineLeavesTheSessionUntouched) {
  constexpr int d = 64;
  const OwnedTrace t1 = MakeTrace(1, 40, d, [](int s) { return Basis(d, 1 + s); });
  SimilarityGate gate(d);
  AddAnchors(&gate, t1);
  MapProvider provider;
  provider.Add(t1);
  RetrievalParams params;
  params.k_pos = 1;
  params.horizon = 2;
  ProgressTracker session;
  ASSERT_TRUE(RetrieveForSession(gate, provider, &session, Basis(d, 11).data(), d, 0, params).ok());
  ASSERT_EQ(session.cursor(1), 10);
  params.deadline = std::chrono::steady_clock::now() - std::chrono::milliseconds(1);
  auto late = RetrieveForSession(gate, provider, &session, Basis(d, 26).data(), d, 5, params);
  EXPECT_EQ(late.status().code(), StatusCode::kDeadlineExceeded);
  EXPECT_EQ(session.cursor(1), 10);
  EXPECT_EQ(session.queries(), 1);
  params.deadline = std::chrono::steady_clock::now() + std::chrono::seconds(60);
  ASSERT_TRUE(RetrieveForSession(gate, provider, &session, Basis(d, 26).data(), d, 5, params).ok());
  EXPECT_EQ(session.cursor(1), 25);
}

TEST(ProgressTrackerTest, FailureBandFollowsTheSessionEstimate) {
  constexpr int d = 8;
  const std::vector<float> e0 = Basis(d, 0);
  // A success trace of constant key; failure traces whose anchors all match the query, at
  // progress 0.0, 0.25, 0.5, 0.75, 1.0 (5 steps, stride 1).
  SimilarityGate gate(d);
  MapProvider provider;
  OwnedTrace s = MakeTrace(1, 21, d, [&](int) { return e0; });
  std::vector<OwnedTrace> fails;
  for (int i = 0; i < 3; ++i) {
    fails.push_back(MakeTrace(10 + i, 5, d, [&](int) { return e0; }));
    fails.back().outcome = Outcome::kFailure;
  }
  for (const OwnedTrace& f : fails) {
    AddAnchors(&gate, f, 1);
    provider.Add(f);
  }
  RetrievalParams params;
  params.k_neg = 100;
  params.horizon = 1;
  // No success trace in the gate yet: no estimate, no failure filter.
  ProgressTracker session;
  auto r = RetrieveForSession(gate, provider, &session, e0.data(), d, 0, params);
  ASSERT_TRUE(r.ok());
  EXPECT_FALSE(r->progress.has_value());
  EXPECT_EQ(r->failure.size(), 15u);

  AddAnchors(&gate, s);
  provider.Add(s);
  // The success trace ties everywhere; its best anchor is step 0; the session walks it by
  // dead reckoning (all steps tie → nearest c + n_exec): cursor 0, then 10 (p = 0.5).
  ProgressTracker walk;
  r = RetrieveForSession(gate, provider, &walk, e0.data(), d, 0, params);
  ASSERT_TRUE(r.ok());
  ASSERT_TRUE(r->progress.has_value());
  EXPECT_EQ(*r->progress, 0.0f);
  for (const RetrievedWindow& w : r->failure) EXPECT_LE(std::fabs(w.progress - 0.0f), 0.15f);
  EXPECT_EQ(r->failure.size(), 3u);  // the p = 0 anchor of each failure trace
  r = RetrieveForSession(gate, provider, &walk, e0.data(), d, 10, params);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(*r->progress, 0.5f);
  EXPECT_EQ(r->failure.size(), 3u);
  for (const RetrievedWindow& w : r->failure) {
    EXPECT_EQ(w.anchor_step, 2);
    EXPECT_EQ(w.start_step, 2);  // failure windows start at their anchor
    EXPECT_EQ(w.window[0], 2.0f);
  }
  // A wider band keeps the neighbours 0.25 and 0.75 too.
  TrackerConfig wide;
  wide.progress_band = 0.25f;
  ProgressTracker walk_wide(wide);
  ASSERT_TRUE(RetrieveForSession(gate, provider, &walk_wide, e0.data(), d, 0, params).ok());
  r = RetrieveForSession(gate, provider, &walk_wide, e0.data(), d, 10, params);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->failure.size(), 9u);
}

TEST(ProgressTrackerTest, RetrieveErrorsLeaveTheSessionUnchanged) {
  constexpr int d = 4;
  const OwnedTrace t = MakeTrace(1, 20, d, [](int s) { return Basis(d, s); });
  SimilarityGate gate(d);
  AddAnchors(&gate, t);
  MapProvider provider;
  provider.Add(t);
  ProgressTracker session;
  RetrievalParams params;
  ASSERT_TRUE(RetrieveForSession(gate, provider, &session, Basis(d, 0).data(), d, 0, params).ok());
  const auto before = session.cursors();
  const std::int64_t q = session.queries();
  const std::vector<float> nan(d, std::nanf(""));
  EXPECT_EQ(RetrieveForSession(gate, provider, &session, nan.data(), d, 1, params).status().code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(RetrieveForSession(gate, provider, &session, Basis(d, 1).data(), d, -1, params).status().code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(RetrieveForSession(gate, provider, &session, Basis(d + 1, 1).data(), d + 1, 1, params).status().code(),
            StatusCode::kInvalidArgument);
  RetrievalParams bad = params;
  bad.k_pos = -1;
  EXPECT_EQ(RetrieveForSession(gate, provider, &session, Basis(d, 1).data(), d, 1, bad).status().code(),
            StatusCode::kInvalidArgument);
  // The gate returns a trace the provider does not know.
  MapProvider empty;
  EXPECT_EQ(RetrieveForSession(gate, empty, &session, Basis(d, 1).data(), d, 1, params).status().code(),
            StatusCode::kFailedPrecondition);
  EXPECT_EQ(session.cursors(), before);
  EXPECT_EQ(session.queries(), q);
  EXPECT_EQ(RetrieveForSession(gate, provider, nullptr, Basis(d, 1).data(), d, 1, params).status().code(),
            StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace traceflow::bank
