// ProgressAligner, BuildAlignmentReference and PoolAdjacentViolators (SPEC §7).
//
// The synthetic task: a key is a smooth curve on the unit sphere as a function of progress
// (Gaussian bumps along the dimensions, plus small noise), so that the round-0 anchors that
// match a state best are the ones at the same progress.

#include "bank/progress_aligner.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <numeric>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "bank/progress_tracker.h"

namespace traceflow::bank {
namespace {

constexpr int kKeyDim = 24;
constexpr int kActionDim = 7;
constexpr int kStride = 5;

// The key of a state at progress p: bumps centred along [0,1], noise, then unit norm.
std::vector<float> KeyAt(double p, std::mt19937& rng, double noise) {
  std::normal_distribution<double> gauss(0.0, noise);
  std::vector<double> k(kKeyDim);
  double sq = 0.0;
  for (int c = 0; c < kKeyDim; ++c) {
    const double centre = static_cast<double>(c) / (kKeyDim - 1);
    k[c] = std::exp(-(p - centre) * (p - centre) / (2.0 * 0.08 * 0.08)) + (noise > 0.0 ? gauss(rng) : 0.0);
    sq += k[c] * k[c];
  }
  std::vector<float> out(kKeyDim);
  for (int c = 0; c < kKeyDim; ++c) out[c] = static_cast<float>(k[c] / std::sqrt(sq));
  return out;
}

// A smooth action path: consecutive steps of a moving robot differ by much more than 1e-3.
std::vector<float> ActionAt(double p) {
  return {static_cast<float>(p),
          static_cast<float>(std::sin(3.0 * p)),
          static_cast<float>(std::cos(2.0 * p)),
          static_cast<float>(0.5 * p * p),
          static_cast<float>(0.2 * std::sin(5.0 * p)),
          0.1f,
          -0.3f};
}

// Round-0 traces of the synthetic task, owned by the test.
struct OwnedReference {
  std::vector<std::vector<float>> keys, progress, gripper;
  std::vector<ReferenceTrace> views;
  std::vector<double> close_at, open_at;  // per-trace gripper event progress (when gripper is on)
};

// n traces of lengths 54..66; with `gripper`, the gripper is closed (1) on [close_i, open_i)
// of each trace's progress, with per-trace jitter around 0.3 and 0.7.
OwnedReference MakeReferenceTraces(int n, std::mt19937& rng, bool gripper) {
  OwnedReference r;
  std::uniform_real_distribution<double> jitter(-0.04, 0.04);
  for (int i = 0; i < n; ++i) {
    const int L = 54 + (i * 7) % 13;
    std::vector<float> keys, prog, grip;
    const double close = 0.3 + jitter(rng);
    const double open = 0.7 + jitter(rng);
    for (int s = 0; s < L; ++s) {
      const double p = static_cast<double>(s) / (L - 1);
      const std::vector<float> k = KeyAt(p, rng, 0.02);
      keys.insert(keys.end(), k.begin(), k.end());
      prog.push_back(static_cast<float>(p));
      grip.push_back(p >= close && p < open ? 1.0f : 0.0f);
    }
    r.keys.push_back(std::move(keys));
    r.progress.push_back(std::move(prog));
    r.gripper.push_back(std::move(grip));
    r.close_at.push_back(close);
    r.open_at.push_back(open);
  }
  for (int i = 0; i < n; ++i) {
    ReferenceTrace t;
    t.length = static_cast<std::int64_t>(r.progress[i].size());
    t.keys = r.keys[i].data();
    t.progress = r.progress[i].data();
    t.gripper = gripper ? r.gripper[i].data() : nullptr;
    r.views.push_back(t);
  }
  return r;
}

AlignmentReference MakeReference(std::mt19937& rng, bool gripper = false) {
  OwnedReference traces = MakeReferenceTraces(20, rng, gripper);
  Result<AlignmentReference> ref = BuildAlignmentReference(kKeyDim, kStride, traces.views, 0.5f);
  EXPECT_TRUE(ref.ok()) << ref.status().ToString();
  return std::move(ref).value();
}

// An episode held by the test, with the true progress of every step.
struct OwnedEpisode {
  std::vector<double> truth;
  std::vector<float> keys, actions, gripper;
  EpisodeArrays view() const {
    EpisodeArrays e;
    e.length = static_cast<std::int64_t>(truth.size());
    e.key_dim = kKeyDim;
    e.action_dim = kActionDim;
    e.keys = keys.data();
    e.actions = actions.data();
    e.gripper = gripper.empty() ? nullptr : gripper.data();
    return e;
  }
  void Push(double p, std::mt19937& rng) {
    truth.push_back(p);
    const std::vector<float> k = KeyAt(p, rng, 0.02);
    keys.insert(keys.end(), k.begin(), k.end());
    const std::vector<float> a = ActionAt(p);
    actions.insert(actions.end(), a.begin(), a.end());
  }
  // The robot pauses: the last step repeats `n` times (same key, identical action).
  void Pause(int n) {
    for (int i = 0; i < n; ++i) {
      truth.push_back(truth.back());
      keys.insert(keys.end(), keys.end() - kKeyDim, keys.end());
      actions.insert(actions.end(), actions.end() - kActionDim, actions.end());
    }
  }
};

// Steps at progress first, first + (last−first)/(n−1), …, last.
OwnedEpisode Linear(double first, double last, int n, std::mt19937& rng) {
  OwnedEpisode e;
  for (int j = 0; j < n; ++j)
    e.Push(first + (last - first) * (n > 1 ? static_cast<double>(j) / (n - 1) : 0.0), rng);
  return e;
}

ProgressAligner MakeAligner(AlignerConfig config = {}) {
  Result<ProgressAligner> a = ProgressAligner::Create(config);
  EXPECT_TRUE(a.ok()) << a.status().ToString();
  return std::move(a).value();
}

// ---------------------------------------------------------------------------------------
// PoolAdjacentViolators

// Independent reference: the min-max formula of isotonic regression,
// x_i = max_{j<=i} min_{k>=i} Avg_w(y_j..y_k). O(n³).
std::vector<double> IsotonicMinMax(const std::vector<float>& y, const std::vector<float>& w) {
  const std::size_t n = y.size();
  std::vector<double> x(n);
  for (std::size_t i = 0; i < n; ++i) {
    double best = -std::numeric_limits<double>::infinity();
    for (std::size_t j = 0; j <= i; ++j) {
      double lowest = std::numeric_limits<double>::infinity();
      for (std::size_t k = i; k < n; ++k) {
        double sw = 0.0, swy = 0.0;
        for (std::size_t t = j; t <= k; ++t) {
          const double wt = w.empty() ? 1.0 : w[t];
          sw += wt;
          swy += wt * y[t];
        }
        lowest = std::min(lowest, swy / sw);
      }
      best = std::max(best, lowest);
    }
    x[i] = best;
  }
  return x;
}

TEST(PoolAdjacentViolatorsTest, MatchesMinMaxFormulaOnRandomSequences) {
  std::mt19937 rng(7);
  std::uniform_int_distribution<int> len(1, 24);
  std::normal_distribution<float> gauss(0.0f, 1.0f);
  std::uniform_real_distribution<float> weight(0.05f, 4.0f);
  for (int trial = 0; trial < 500; ++trial) {
    const int n = len(rng);
    std::vector<float> y(n), w;
    // Mix of noise around a trend and pure noise, sometimes with repeated values.
    for (int i = 0; i < n; ++i) y[i] = (trial % 3 == 0 ? 0.1f * i : 0.0f) + gauss(rng);
    if (trial % 5 == 1 && n > 2) y[1] = y[2];
    if (trial % 2 == 1) {
      w.resize(n);
      for (float& v : w) v = weight(rng);
    }
    std::vector<float> out(n, -99.0f);
    PoolAdjacentViolators(y, w, out);
    const std::vector<double> expect = IsotonicMinMax(y, w);
    for (int i = 0; i < n; ++i) {
      ASSERT_NEAR(out[i], expect[i], 1e-4) << "trial " << trial << " i " << i;
      if (i > 0) {
        ASSERT_LE(out[i - 1], out[i]) << "trial " << trial;
      }
    }
  }
}

TEST(PoolAdjacentViolatorsTest, MonotoneInputUnchangedAndInPlace) {
  const std::vector<float> y{-1.0f, 0.0f, 0.0f, 0.5f, 2.0f, 7.25f};
  std::vector<float> out(y.size());
  PoolAdjacentViolators(y, {}, out);
  EXPECT_EQ(out, y);
  std::vector<float> v{3.0f, 1.0f, 2.0f};
  PoolAdjacentViolators(v, {}, v);  // aliasing
  EXPECT_FLOAT_EQ(v[0], 2.0f);
  EXPECT_FLOAT_EQ(v[1], 2.0f);
  EXPECT_FLOAT_EQ(v[2], 2.0f);
}

TEST(PoolAdjacentViolatorsTest, WorkedExampleAndZeroWeights) {
  // The docs/stacking.md example: 0.0 0.3 0.2 0.2 0.6 0.5 → 0.0 0.233 0.233 0.233 0.55 0.55.
  const std::vector<float> y{0.0f, 0.3f, 0.2f, 0.2f, 0.6f, 0.5f};
  std::vector<float> out(y.size());
  PoolAdjacentViolators(y, {}, out);
  const std::vector<float> expect{0.0f, 0.7f / 3, 0.7f / 3, 0.7f / 3, 0.55f, 0.55f};
  for (std::size_t i = 0; i < y.size(); ++i) EXPECT_NEAR(out[i], expect[i], 1e-6) << i;

  // A zero-weight violator takes the value of its weighted block.
  const std::vector<float> y2{1.0f, 10.0f, 2.0f};
  const std::vector<float> w2{1.0f, 0.0f, 1.0f};
  std::vector<float> out2(3);
  PoolAdjacentViolators(y2, w2, out2);
  EXPECT_FLOAT_EQ(out2[0], 1.0f);
  EXPECT_FLOAT_EQ(out2[1], 2.0f);
  EXPECT_FLOAT_EQ(out2[2], 2.0f);

  // Size mismatch: nothing written.
  std::vector<float> out3(2, 5.0f);
  PoolAdjacentViolators(y2, {}, out3);
  EXPECT_EQ(out3, (std::vector<float>{5.0f, 5.0f}));
}

// ---------------------------------------------------------------------------------------
// Config, reference and input validation

TEST(ProgressAlignerTest, BadConfigRejectedNamingTheField) {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  struct Case {
    const char* field;
    void (*mutate)(AlignerConfig&, float);
  };
  const Case cases[] = {
      {"vote_neighbors", [](AlignerConfig& c, float) { c.vote_neighbors = 0; }},
      {"runtime_blend", [](AlignerConfig& c, float) { c.runtime_blend = 1.5f; }},
      {"runtime_blend", [](AlignerConfig& c, float) { c.runtime_blend = -0.1f; }},
      {"runtime_blend", [](AlignerConfig& c, float v) { c.runtime_blend = v; }},
      {"runtime_clip", [](AlignerConfig& c, float) { c.runtime_clip = -0.01f; }},
      {"max_forward_factor", [](AlignerConfig& c, float) { c.max_forward_factor = 0.0f; }},
      {"max_forward_factor", [](AlignerConfig& c, float) { c.max_forward_factor = INFINITY; }},
      {"hold_progress_tol", [](AlignerConfig& c, float) { c.hold_progress_tol = -1.0f; }},
      {"hold_action_tol", [](AlignerConfig& c, float v) { c.hold_action_tol = v; }},
      {"gripper_threshold", [](AlignerConfig& c, float v) { c.gripper_threshold = v; }},
  };
  for (const Case& c : cases) {
    AlignerConfig config;
    c.mutate(config, nan);
    Result<ProgressAligner> a = ProgressAligner::Create(config);
    ASSERT_FALSE(a.ok()) << c.field;
    EXPECT_EQ(a.status().code(), StatusCode::kInvalidArgument);
    EXPECT_NE(a.status().message().find(c.field), std::string::npos) << a.status().message();
  }
  EXPECT_TRUE(AlignerConfig{}.Validate().ok());
}

TEST(ProgressAlignerTest, EmptyReferenceIsFailedPrecondition) {
  std::mt19937 rng(1);
  Result<AlignmentReference> empty = BuildAlignmentReference(kKeyDim, kStride, {}, 0.5f);
  ASSERT_TRUE(empty.ok());
  EXPECT_EQ(empty->size(), 0);
  OwnedEpisode ep = Linear(0.0, 1.0, 30, rng);
  Result<AlignedTrace> r = MakeAligner().Align(*empty, Outcome::kSuccess, ep.view());
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kFailedPrecondition);
  EXPECT_NE(r.status().message().find("no round-0 anchors"), std::string::npos);
}

TEST(ProgressAlignerTest, NonFiniteInputRejectedNamingTheStep) {
  std::mt19937 rng(2);
  const AlignmentReference ref = MakeReference(rng);
  const ProgressAligner aligner = MakeAligner();
  const float nan = std::numeric_limits<float>::quiet_NaN();
  const float inf = std::numeric_limits<float>::infinity();

  OwnedEpisode ep = Linear(0.0, 1.0, 40, rng);
  ep.keys[7 * kKeyDim + 3] = nan;
  Result<AlignedTrace> r = MakeAligner().Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(r.status().message().find("vote"), std::string::npos) << r.status().message();
  EXPECT_NE(r.status().message().find("row 7"), std::string::npos) << r.status().message();

  OwnedEpisode ep2 = Linear(0.0, 1.0, 40, rng);
  ep2.actions[12 * kActionDim] = inf;
  r = aligner.Align(ref, Outcome::kFailure, ep2.view());
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(r.status().message().find("actions"), std::string::npos) << r.status().message();

  OwnedEpisode ep3 = Linear(0.0, 1.0, 40, rng);
  ep3.gripper.assign(40, 0.0f);
  ep3.gripper[5] = nan;
  r = aligner.Align(ref, Outcome::kSuccess, ep3.view());
  ASSERT_FALSE(r.ok());
  EXPECT_NE(r.status().message().find("gripper"), std::string::npos) << r.status().message();

  OwnedEpisode ep4 = Linear(0.0, 1.0, 40, rng);
  ep4.keys[3 * kKeyDim] = 1e7f;  // finite, but its dot products could overflow
  r = aligner.Align(ref, Outcome::kSuccess, ep4.view());
  ASSERT_FALSE(r.ok());
  EXPECT_NE(r.status().message().find("squared norm"), std::string::npos) << r.status().message();

  AlignmentReference bad = ref;
  bad.anchor_progress[3] = nan;
  r = aligner.Align(bad, Outcome::kSuccess, Linear(0.0, 1.0, 10, rng).view());
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument);

  // The reference builder checks its traces too.
  OwnedReference traces = MakeReferenceTraces(3, rng, false);
  traces.keys[1][kStride * kKeyDim] = nan;  // an anchor key
  Result<AlignmentReference> b = BuildAlignmentReference(kKeyDim, kStride, traces.views, 0.5f);
  ASSERT_FALSE(b.ok());
  EXPECT_EQ(b.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(b.status().message().find("trace 1"), std::string::npos) << b.status().message();
}

TEST(ProgressAlignerTest, ShapeMismatchRejected) {
  std::mt19937 rng(3);
  const AlignmentReference ref = MakeReference(rng);
  const ProgressAligner aligner = MakeAligner();
  OwnedEpisode ep = Linear(0.0, 1.0, 20, rng);
  EpisodeArrays v = ep.view();
  v.key_dim = kKeyDim - 1;
  EXPECT_EQ(aligner.Align(ref, Outcome::kSuccess, v).status().code(), StatusCode::kInvalidArgument);
  v = ep.view();
  v.length = 0;
  EXPECT_EQ(aligner.Align(ref, Outcome::kSuccess, v).status().code(), StatusCode::kInvalidArgument);
  v = ep.view();
  v.actions = nullptr;
  EXPECT_EQ(aligner.Align(ref, Outcome::kSuccess, v).status().code(), StatusCode::kInvalidArgument);
  v = ep.view();
  v.head_input_dim = 4;  // no head_inputs pointer
  EXPECT_EQ(aligner.Align(ref, Outcome::kSuccess, v).status().code(), StatusCode::kInvalidArgument);
  AlignmentReference bad = ref;
  bad.anchor_keys.pop_back();
  EXPECT_EQ(aligner.Align(bad, Outcome::kSuccess, ep.view()).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(aligner.Align(ref, static_cast<Outcome>(5), ep.view()).status().code(),
            StatusCode::kInvalidArgument);
}

// ---------------------------------------------------------------------------------------
// Reference and vote

TEST(ProgressAlignerTest, ReferenceAnchorsAndMedianLength) {
  std::mt19937 rng(4);
  OwnedReference traces = MakeReferenceTraces(20, rng, false);
  Result<AlignmentReference> ref = BuildAlignmentReference(kKeyDim, kStride, traces.views, 0.5f);
  ASSERT_TRUE(ref.ok());
  std::vector<std::int64_t> lengths;
  std::int64_t anchors = 0;
  for (const ReferenceTrace& t : traces.views) {
    lengths.push_back(t.length);
    anchors += (t.length + kStride - 1) / kStride;
  }
  std::sort(lengths.begin(), lengths.end());
  EXPECT_EQ(ref->size(), anchors);
  EXPECT_EQ(ref->anchor_progress.size(), static_cast<std::size_t>(anchors));
  EXPECT_EQ(ref->median_length, (lengths[9] + lengths[10] + 1) / 2);
  EXPECT_TRUE(ref->gripper_landmarks.empty());
  // The second anchor of the first trace is its step D.
  EXPECT_FLOAT_EQ(ref->anchor_progress[1], traces.progress[0][kStride]);
  EXPECT_EQ(ref->anchor_keys[kKeyDim], traces.keys[0][kStride * kKeyDim]);

  // Without stored progress the round-0 rule step/(L−1) applies: the same anchors.
  std::vector<ReferenceTrace> bare = traces.views;
  for (ReferenceTrace& t : bare) t.progress = nullptr;
  Result<AlignmentReference> ref2 = BuildAlignmentReference(kKeyDim, kStride, bare, 0.5f);
  ASSERT_TRUE(ref2.ok()) << ref2.status().ToString();
  ASSERT_EQ(ref2->anchor_progress.size(), ref->anchor_progress.size());
  for (std::size_t i = 0; i < ref->anchor_progress.size(); ++i) {
    EXPECT_NEAR(ref2->anchor_progress[i], ref->anchor_progress[i], 1e-7) << i;
  }
}

TEST(ProgressAlignerTest, VoteIsWeightedMedianOfTopMAnchors) {
  std::mt19937 rng(5);
  const AlignmentReference ref = MakeReference(rng);
  AlignerConfig config;
  config.vote_neighbors = 9;
  OwnedEpisode ep = Linear(0.0, 1.0, 33, rng);
  Result<AlignedTrace> r = MakeAligner(config).Align(ref, Outcome::kFailure, ep.view());
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->votes.size(), 33u);
  const std::int64_t n = ref.size();
  for (int j = 0; j < 33; ++j) {
    std::vector<std::pair<double, std::int64_t>> scored;
    for (std::int64_t a = 0; a < n; ++a) {
      double s = 0.0;
      for (int c = 0; c < kKeyDim; ++c)
        s += double{ep.keys[j * kKeyDim + c]} * ref.anchor_keys[a * kKeyDim + c];
      scored.push_back({-s, a});
    }
    std::sort(scored.begin(), scored.end());
    std::vector<float> values, weights;
    for (int m = 0; m < 9; ++m) {
      values.push_back(ref.anchor_progress[scored[m].second]);
      weights.push_back(static_cast<float>(std::max(-scored[m].first, 0.0)));
    }
    EXPECT_NEAR(r->votes[j], *WeightedMedian(values, weights), 1e-6) << j;
    // Failures with α = 0 keep the votes as their curve.
    EXPECT_EQ(r->curve[j], r->votes[j]);
  }
}

TEST(ProgressAlignerTest, VoteTiesGoToTheLowerAnchorAndZeroWeightsUseThePlainMedian) {
  AlignmentReference ref;
  ref.key_dim = 2;
  ref.median_length = 10;
  // Anchors 0 and 1 share a key; anchors 2–4 point away from e0 (similarity −1 → weight 0).
  ref.anchor_keys = {1, 0, 1, 0, -1, 0, -1, 0, -1, 0};
  ref.anchor_progress = {0.2f, 0.8f, 0.1f, 0.5f, 0.9f};
  const std::vector<float> keys{1, 0, -1, 0};
  const std::vector<float> actions{0, 1};
  EpisodeArrays ep;
  ep.length = 2;
  ep.key_dim = 2;
  ep.action_dim = 1;
  ep.keys = keys.data();
  ep.actions = actions.data();
  AlignerConfig config;
  config.vote_neighbors = 1;
  Result<AlignedTrace> one = MakeAligner(config).Align(ref, Outcome::kFailure, ep);
  ASSERT_TRUE(one.ok()) << one.status().ToString();
  EXPECT_EQ(one->votes[0], 0.2f);  // tie between anchors 0 and 1: the lower index
  EXPECT_EQ(one->votes[1], 0.1f);  // tie among 2–4: anchor 2
  config.vote_neighbors = 3;
  // Step 1 (−e0) matches anchors 2–4 with similarity 1; step 0 (e0) matches 0, 1 (sim 1) and
  // then 2 (sim −1, weight 0): weighted median of {0.2, 0.8, 0.1} with weights {1, 1, 0}.
  Result<AlignedTrace> three = MakeAligner(config).Align(ref, Outcome::kFailure, ep);
  ASSERT_TRUE(three.ok());
  EXPECT_NEAR(three->votes[0], 0.5f, 1e-6);
  EXPECT_NEAR(three->votes[1], 0.5f, 1e-6);
  // A step orthogonal to every anchor: all weights 0, the plain median of the first 3 anchors.
  const std::vector<float> ortho{0, 1};
  ep.length = 1;
  ep.keys = ortho.data();
  Result<AlignedTrace> zero = MakeAligner(config).Align(ref, Outcome::kFailure, ep);
  ASSERT_TRUE(zero.ok());
  EXPECT_EQ(zero->votes[0], 0.2f);  // median of {0.2, 0.8, 0.1}
}

// ---------------------------------------------------------------------------------------
// Successes

TEST(ProgressAlignerTest, SuccessIsMonotoneFromZeroToOneOnTheReferenceGrid) {
  std::mt19937 rng(6);
  const AlignmentReference ref = MakeReference(rng);
  // A fast success: 35 steps where the reference takes ~60.
  OwnedEpisode ep = Linear(0.0, 1.0, 35, rng);
  Result<AlignedTrace> r = MakeAligner().Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  const std::int64_t l_ref = ref.median_length;
  ASSERT_EQ(r->length, l_ref);
  ASSERT_EQ(r->progress.size(), static_cast<std::size_t>(l_ref));
  EXPECT_EQ(r->keys.size(), static_cast<std::size_t>(l_ref * kKeyDim));
  EXPECT_EQ(r->actions.size(), static_cast<std::size_t>(l_ref * kActionDim));
  EXPECT_TRUE(r->gripper.empty());
  EXPECT_TRUE(r->head_inputs.empty());
  EXPECT_EQ(r->progress.front(), 0.0f);
  EXPECT_EQ(r->progress.back(), 1.0f);
  for (std::int64_t i = 0; i < l_ref; ++i) {
    EXPECT_NEAR(r->progress[i], static_cast<double>(i) / (l_ref - 1), 1e-6);
    if (i > 0) {
      EXPECT_LE(r->progress[i - 1], r->progress[i]);
    }
  }
  EXPECT_EQ(r->curve.front(), 0.0f);
  EXPECT_EQ(r->curve.back(), 1.0f);
  for (std::size_t j = 1; j < r->curve.size(); ++j) EXPECT_LE(r->curve[j - 1], r->curve[j]);
  // The first row is the first state; the last is the first state whose curve reaches 1 (the
  // votes saturate before the episode ends: flat runs resample to their first step).
  EXPECT_TRUE(std::equal(r->keys.begin(), r->keys.begin() + kKeyDim, ep.keys.begin()));
  const auto done =
      static_cast<std::ptrdiff_t>(std::find(r->curve.begin(), r->curve.end(), 1.0f) - r->curve.begin());
  EXPECT_TRUE(
      std::equal(r->actions.end() - kActionDim, r->actions.end(), ep.actions.begin() + done * kActionDim));
}

TEST(ProgressAlignerTest, ResampledRowsInterpolateOnTheCurve) {
  std::mt19937 rng(8);
  const AlignmentReference ref = MakeReference(rng);
  OwnedEpisode ep = Linear(0.0, 1.0, 80, rng);
  // Action = {step index, 0, …}: an output action then says where on the original steps it sits.
  for (int j = 0; j < 80; ++j) ep.actions[j * kActionDim] = static_cast<float>(j);
  std::vector<float> head(80 * 2);
  for (int j = 0; j < 80; ++j) head[2 * j] = head[2 * j + 1] = static_cast<float>(j);
  EpisodeArrays v = ep.view();
  v.head_input_dim = 2;
  v.head_inputs = head.data();
  Result<AlignedTrace> r = MakeAligner().Align(ref, Outcome::kSuccess, v);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->holds_removed, 0);
  ASSERT_EQ(r->head_inputs.size(), static_cast<std::size_t>(r->length * 2));
  for (std::int64_t i = 0; i < r->length; ++i) {
    const double x = r->actions[i * kActionDim];
    const auto j = static_cast<std::size_t>(std::floor(x));
    const double w = x - static_cast<double>(j);
    const double g = r->progress[i];
    const double at =
        j + 1 < r->curve.size() ? r->curve[j] + w * (r->curve[j + 1] - r->curve[j]) : r->curve[j];
    EXPECT_NEAR(at, g, 1e-4) << "row " << i;
    // Keys and head inputs come from the nearer step.
    const std::size_t nearest = w > 0.5 ? j + 1 : j;
    EXPECT_EQ(r->head_inputs[2 * i], static_cast<float>(nearest)) << "row " << i;
    EXPECT_TRUE(std::equal(r->keys.begin() + i * kKeyDim, r->keys.begin() + (i + 1) * kKeyDim,
                           ep.keys.begin() + static_cast<std::ptrdiff_t>(nearest * kKeyDim)))
        << "row " << i;
  }
}

TEST(ProgressAlignerTest, HalfSpeedWithPausesRecoversTrueProgress) {
  std::mt19937 rng(9);
  const AlignmentReference ref = MakeReference(rng);
  // The reference pace is ~60 steps; this success takes 119 moving steps plus three pauses of
  // 10 steps (identical action, same key).
  OwnedEpisode ep;
  const int moving = 119;
  for (int j = 0; j < moving; ++j) {
    ep.Push(static_cast<double>(j) / (moving - 1), rng);
    if (j == 30 || j == 60 || j == 90) ep.Pause(10);
  }
  ASSERT_EQ(ep.truth.size(), 149u);
  Result<AlignedTrace> r = MakeAligner().Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->curve.size(), ep.truth.size());
  double mae = 0.0;
  for (std::size_t j = 0; j < ep.truth.size(); ++j) mae += std::abs(r->curve[j] - ep.truth[j]);
  mae /= static_cast<double>(ep.truth.size());
  std::printf("half-speed MAE (curve vs truth) = %.4f, holds removed = %lld, L' = %lld\n", mae,
              static_cast<long long>(r->holds_removed), static_cast<long long>(r->length));
  EXPECT_LE(mae, 0.05);
  EXPECT_EQ(r->length, ref.median_length);
  EXPECT_EQ(r->holds_removed, 30);
  // Resampled actions follow the true path: at grid value g the action is ActionAt(g).
  double action_err = 0.0;
  for (std::int64_t i = 0; i < r->length; ++i) {
    action_err += std::abs(r->actions[i * kActionDim + 1] - std::sin(3.0 * r->progress[i]));
  }
  action_err /= static_cast<double>(r->length);
  EXPECT_LE(action_err, 0.1);
}

TEST(ProgressAlignerTest, IncrementLimitSpreadsAJump) {
  std::mt19937 rng(10);
  const AlignmentReference ref = MakeReference(rng);
  // A success whose states jump from progress 0.3 to 0.7 between two steps.
  OwnedEpisode ep = Linear(0.0, 0.3, 20, rng);
  OwnedEpisode tail = Linear(0.7, 1.0, 20, rng);
  ep.truth.insert(ep.truth.end(), tail.truth.begin(), tail.truth.end());
  ep.keys.insert(ep.keys.end(), tail.keys.begin(), tail.keys.end());
  ep.actions.insert(ep.actions.end(), tail.actions.begin(), tail.actions.end());

  auto max_step = [](const std::vector<float>& c) {
    float m = 0.0f;
    for (std::size_t j = 1; j < c.size(); ++j) m = std::max(m, c[j] - c[j - 1]);
    return m;
  };
  auto steps_inside = [](const std::vector<float>& c, float lo, float hi) {
    return std::count_if(c.begin(), c.end(), [&](float p) { return p > lo && p < hi; });
  };

  AlignerConfig loose;
  loose.max_forward_factor = 1000.0f;
  Result<AlignedTrace> free_run = MakeAligner(loose).Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_TRUE(free_run.ok());
  EXPECT_GE(max_step(free_run->curve), 0.3f);  // unlimited: the jump is one step
  EXPECT_LE(steps_inside(free_run->curve, 0.4f, 0.65f), 1);

  Result<AlignedTrace> limited = MakeAligner().Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_TRUE(limited.ok());
  const double limit = 3.0 / static_cast<double>(ref.median_length - 1);
  EXPECT_LE(max_step(limited->curve), 1.25 * limit);        // stretch may widen it by 1/range
  EXPECT_GE(steps_inside(limited->curve, 0.4f, 0.65f), 3);  // spread over several steps
  EXPECT_EQ(limited->curve.back(), 1.0f);
}

TEST(ProgressAlignerTest, LandmarksWarpEventsOntoTheLandmarks) {
  std::mt19937 rng(11);
  OwnedReference traces = MakeReferenceTraces(20, rng, /*gripper=*/true);
  Result<AlignmentReference> built = BuildAlignmentReference(kKeyDim, kStride, traces.views, 0.5f);
  ASSERT_TRUE(built.ok()) << built.status().ToString();
  const AlignmentReference& ref = *built;
  ASSERT_EQ(ref.gripper_landmarks.size(), 2u);
  // Expected landmarks: per trace the normalized time of the first step at or past each event.
  std::vector<double> closes, opens;
  for (std::size_t i = 0; i < traces.views.size(); ++i) {
    const std::vector<float>& g = traces.gripper[i];
    const double L = static_cast<double>(g.size());
    for (std::size_t s = 1; s < g.size(); ++s) {
      if (g[s] > g[s - 1]) closes.push_back(static_cast<double>(s) / (L - 1));
      if (g[s] < g[s - 1]) opens.push_back(static_cast<double>(s) / (L - 1));
    }
  }
  ASSERT_EQ(closes.size(), 20u);
  std::sort(closes.begin(), closes.end());
  std::sort(opens.begin(), opens.end());
  EXPECT_NEAR(ref.gripper_landmarks[0], 0.5 * (closes[9] + closes[10]), 1e-6);
  EXPECT_NEAR(ref.gripper_landmarks[1], 0.5 * (opens[9] + opens[10]), 1e-6);

  // A success whose gripper closes at 0.45 and opens at 0.55 (its own timing).
  OwnedEpisode ep = Linear(0.0, 1.0, 70, rng);
  int close_step = -1, open_step = -1;
  for (int j = 0; j < 70; ++j) {
    const bool closed = ep.truth[j] >= 0.45 && ep.truth[j] < 0.55;
    ep.gripper.push_back(closed ? 1.0f : 0.0f);
    if (closed && close_step < 0) close_step = j;
    if (!closed && close_step >= 0 && open_step < 0) open_step = j;
  }
  AlignerConfig config;
  config.gripper_landmarks = true;
  Result<AlignedTrace> r = MakeAligner(config).Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_TRUE(r->landmarks_applied);
  EXPECT_NEAR(r->curve[close_step], ref.gripper_landmarks[0], 1e-6);
  EXPECT_NEAR(r->curve[open_step], ref.gripper_landmarks[1], 1e-6);
  EXPECT_EQ(r->curve.front(), 0.0f);
  EXPECT_EQ(r->curve.back(), 1.0f);
  for (std::size_t j = 1; j < r->curve.size(); ++j) EXPECT_LE(r->curve[j - 1], r->curve[j]);
  // On the output grid the gripper closes within one grid cell of the first landmark.
  ASSERT_EQ(r->gripper.size(), static_cast<std::size_t>(r->length));
  const double cell = 1.0 / static_cast<double>(ref.median_length - 1);
  std::int64_t first_closed = -1;
  for (std::int64_t i = 0; i < r->length && first_closed < 0; ++i) {
    if (r->gripper[i] >= 0.5f) first_closed = i;
  }
  ASSERT_GE(first_closed, 0);
  EXPECT_NEAR(r->progress[first_closed], ref.gripper_landmarks[0], cell + 1e-6);

  // Without the option, the events stay where the votes put them (near 0.45).
  Result<AlignedTrace> plain = MakeAligner().Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_TRUE(plain.ok());
  EXPECT_FALSE(plain->landmarks_applied);
  EXPECT_NEAR(plain->curve[close_step], 0.45, 0.06);

  // An event count that differs from the landmarks': no warp.
  ep.gripper[5] = 1.0f;  // a spurious blip adds two events
  Result<AlignedTrace> mismatch = MakeAligner(config).Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_TRUE(mismatch.ok());
  EXPECT_FALSE(mismatch->landmarks_applied);
  EXPECT_EQ(mismatch->curve, plain->curve);
}

// ---------------------------------------------------------------------------------------
// Failures and blend

TEST(ProgressAlignerTest, FailureKeepsItsEndpoint) {
  std::mt19937 rng(12);
  const AlignmentReference ref = MakeReference(rng);
  // A failure at the reference pace that stops at 40 % and then dithers in place.
  OwnedEpisode ep = Linear(0.0, 0.4, 25, rng);
  Result<AlignedTrace> r = MakeAligner().Align(ref, Outcome::kFailure, ep.view());
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_NEAR(r->progress.back(), 0.4, 0.05);
  EXPECT_EQ(r->curve, r->votes);  // not projected, not stretched
  EXPECT_LT(*std::max_element(r->curve.begin(), r->curve.end()), 0.5f);
  EXPECT_LT(r->length, ref.median_length);
  // Arc length ~0.4 at spacing 1/(L_ref−1), plus the endpoint.
  const double expect_rows = 0.4 * static_cast<double>(ref.median_length - 1) + 1.0;
  EXPECT_NEAR(static_cast<double>(r->length), expect_rows, 6.0);
  // The last row is exactly the last recorded state.
  EXPECT_EQ(r->progress.back(), r->curve.back());
  EXPECT_TRUE(std::equal(r->actions.end() - kActionDim, r->actions.end(), ep.actions.end() - kActionDim));
  EXPECT_TRUE(std::equal(r->keys.end() - kKeyDim, r->keys.end(), ep.keys.end() - kKeyDim));
  for (float p : r->progress) {
    EXPECT_GE(p, 0.0f);
    EXPECT_LE(p, 1.0f);
  }

  // The same states labeled success are stretched to completion instead.
  Result<AlignedTrace> s = MakeAligner().Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_TRUE(s.ok());
  EXPECT_EQ(s->progress.back(), 1.0f);
}

// The robot backs off: 0 → 0.5, back to 0.3, then on to the end (success) or stuck (failure).
OwnedEpisode Backtracking(bool finish, std::mt19937& rng) {
  OwnedEpisode ep = Linear(0.0, 0.5, 30, rng);
  OwnedEpisode back = Linear(0.49, 0.3, 12, rng);
  OwnedEpisode on = finish ? Linear(0.31, 1.0, 40, rng) : OwnedEpisode{};
  for (const OwnedEpisode* part : {&back, &on}) {
    ep.truth.insert(ep.truth.end(), part->truth.begin(), part->truth.end());
    ep.keys.insert(ep.keys.end(), part->keys.begin(), part->keys.end());
    ep.actions.insert(ep.actions.end(), part->actions.begin(), part->actions.end());
  }
  return ep;
}

// The largest fall below an earlier value: max over i < j of c_i − c_j (0 when non-decreasing).
float LargestDrop(const std::vector<float>& c) {
  float drop = 0.0f;
  float peak = c.empty() ? 0.0f : c[0];
  for (float v : c) {
    peak = std::max(peak, v);
    drop = std::max(drop, peak - v);
  }
  return drop;
}

TEST(ProgressAlignerTest, SuccessBacktrackIsProjectedFailureBacktrackIsKept) {
  std::mt19937 rng(17);
  const AlignmentReference ref = MakeReference(rng);
  OwnedEpisode win = Backtracking(true, rng);
  Result<AlignedTrace> s = MakeAligner().Align(ref, Outcome::kSuccess, win.view());
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  ASSERT_GT(LargestDrop(s->votes), 0.1f);  // the votes see the backtrack
  EXPECT_EQ(LargestDrop(s->curve), 0.0f);  // the success clock does not
  // PAV pools the backtrack into one level: the curve is flat somewhere inside it.
  const std::size_t mid = 36;
  EXPECT_EQ(s->curve[mid], s->curve[mid + 1]);
  EXPECT_EQ(s->length, ref.median_length);

  OwnedEpisode loss = Backtracking(false, rng);
  Result<AlignedTrace> f = MakeAligner().Align(ref, Outcome::kFailure, loss.view());
  ASSERT_TRUE(f.ok()) << f.status().ToString();
  EXPECT_EQ(f->curve, f->votes);
  EXPECT_GT(LargestDrop(f->curve), 0.1f);
  EXPECT_NEAR(f->progress.back(), 0.3, 0.05);
  // Resampled on arc length (0.5 forward + 0.2 back = 0.7) at spacing 1/(L_ref−1): the
  // resampled progress retraces the backtrack.
  const double expect_rows = 0.7 * static_cast<double>(ref.median_length - 1) + 1.0;
  EXPECT_NEAR(static_cast<double>(f->length), expect_rows, 6.0);
  EXPECT_GT(LargestDrop(f->progress), 0.0f);
  EXPECT_GT(*std::max_element(f->progress.begin(), f->progress.end()), 0.45f);
}

TEST(ProgressAlignerTest, FailurePauseCollapses) {
  std::mt19937 rng(13);
  const AlignmentReference ref = MakeReference(rng);
  OwnedEpisode ep = Linear(0.0, 0.6, 30, rng);
  ep.Pause(15);  // stuck at the end
  Result<AlignedTrace> r = MakeAligner().Align(ref, Outcome::kFailure, ep.view());
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(r->holds_removed, 15);
  EXPECT_NEAR(r->progress.back(), 0.6, 0.05);
}

TEST(ProgressAlignerTest, BlendWithAlphaOneTracksRuntimeWithinDelta) {
  std::mt19937 rng(14);
  const AlignmentReference ref = MakeReference(rng);
  OwnedEpisode ep;
  for (int j = 0; j < 50; ++j) {
    ep.Push(static_cast<double>(j) / 49.0, rng);
    if (j == 10) ep.Pause(25);  // runtime runs ahead of the votes after the pause
  }
  AlignerConfig config;
  config.runtime_blend = 1.0f;
  config.runtime_clip = 0.1f;
  Result<AlignedTrace> r = MakeAligner(config).Align(ref, Outcome::kFailure, ep.view());
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  const std::size_t L = r->curve.size();
  int clipped = 0, tracked = 0;
  for (std::size_t j = 0; j < L; ++j) {
    const double rho = static_cast<double>(j) / static_cast<double>(L - 1);
    const double v = r->votes[j];
    EXPECT_LE(std::abs(r->curve[j] - v), 0.1 + 1e-6) << j;
    if (std::abs(rho - v) <= 0.1) {
      EXPECT_NEAR(r->curve[j], rho, 1e-6) << j;
      ++tracked;
    } else {
      EXPECT_NEAR(std::abs(r->curve[j] - v), 0.1, 1e-6) << j;
      ++clipped;
    }
  }
  EXPECT_GT(clipped, 5);
  EXPECT_GT(tracked, 5);
}

// ---------------------------------------------------------------------------------------
// The worked example of docs/stacking.md, end to end: basis-vector keys and M = 1 make the
// votes exactly the chosen anchor progress values.

TEST(ProgressAlignerTest, DocsWorkedExample) {
  AlignmentReference ref;
  ref.key_dim = 5;
  ref.median_length = 21;
  ref.anchor_progress = {0.0f, 0.3f, 0.2f, 0.6f, 0.5f};
  ref.anchor_keys.assign(25, 0.0f);
  for (int i = 0; i < 5; ++i) ref.anchor_keys[i * 5 + i] = 1.0f;
  const int anchor_of_step[6] = {0, 1, 2, 2, 3, 4};
  std::vector<float> keys(30, 0.0f), actions(12);
  for (int j = 0; j < 6; ++j) {
    keys[j * 5 + anchor_of_step[j]] = 1.0f;
    actions[2 * j] = static_cast<float>(j);
    actions[2 * j + 1] = static_cast<float>(10 * j);
  }
  actions[6] = actions[4];  // step 3 repeats step 2's action: a hold
  actions[7] = actions[5];
  EpisodeArrays ep;
  ep.length = 6;
  ep.key_dim = 5;
  ep.action_dim = 2;
  ep.keys = keys.data();
  ep.actions = actions.data();
  AlignerConfig config;
  config.vote_neighbors = 1;
  const ProgressAligner aligner = MakeAligner(config);

  Result<AlignedTrace> s = aligner.Align(ref, Outcome::kSuccess, ep);
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  const std::vector<float> votes{0.0f, 0.3f, 0.2f, 0.2f, 0.6f, 0.5f};
  EXPECT_EQ(s->votes, votes);
  const double stretched[6] = {0.0, 0.28125, 0.4375, 0.4375, 0.71875, 1.0};
  for (int j = 0; j < 6; ++j) EXPECT_NEAR(s->curve[j], stretched[j], 1e-5) << j;
  EXPECT_EQ(s->holds_removed, 1);
  ASSERT_EQ(s->length, 21);
  // g = 0.35 (row 7): w = 0.44 between steps 1 and 2, key of step 1.
  EXPECT_NEAR(s->progress[7], 0.35, 1e-6);
  EXPECT_NEAR(s->actions[14], 0.56 * 1 + 0.44 * 2, 1e-4);
  EXPECT_NEAR(s->actions[15], 0.56 * 10 + 0.44 * 20, 1e-3);
  EXPECT_EQ(s->keys[7 * 5 + 1], 1.0f);
  EXPECT_EQ(s->actions[40], 5.0f);  // g = 1 is step 5

  Result<AlignedTrace> f = aligner.Align(ref, Outcome::kFailure, ep);
  ASSERT_TRUE(f.ok()) << f.status().ToString();
  EXPECT_EQ(f->curve, votes);
  EXPECT_EQ(f->holds_removed, 1);
  ASSERT_EQ(f->length, 19);  // arc 0.9 at spacing 0.05, endpoint included
  EXPECT_EQ(f->progress.back(), 0.5f);
  EXPECT_EQ(f->actions[36], 5.0f);
  // Arc position 0.35 (row 7): steps 1 → 2 span arc 0.3 → 0.4 (vote 0.3 → 0.2), so the row
  // sits halfway: vote 0.25, action halfway between steps 1 and 2.
  EXPECT_NEAR(f->progress[7], 0.25, 1e-5);
  EXPECT_NEAR(f->actions[14], 1.5, 1e-5);
  // Arc position 0.6 (row 12): halfway along steps 2 → 4 (arc 0.4 → 0.8, vote 0.2 → 0.6).
  EXPECT_NEAR(f->progress[12], 0.4, 1e-5);
  EXPECT_NEAR(f->actions[24], 3.0, 1e-4);  // halfway between step 2's 2 and step 4's 4
}

// ---------------------------------------------------------------------------------------
// Degenerate lengths

TEST(ProgressAlignerTest, SingleStepEpisode) {
  std::mt19937 rng(15);
  const AlignmentReference ref = MakeReference(rng);
  OwnedEpisode ep = Linear(0.5, 0.5, 1, rng);
  Result<AlignedTrace> s = MakeAligner().Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  EXPECT_EQ(s->length, ref.median_length);
  EXPECT_EQ(s->curve, std::vector<float>{0.0f});
  EXPECT_EQ(s->progress.back(), 1.0f);
  for (std::int64_t i = 0; i < s->length; ++i) {
    EXPECT_TRUE(std::equal(ep.actions.begin(), ep.actions.end(), s->actions.begin() + i * kActionDim));
  }
  Result<AlignedTrace> f = MakeAligner().Align(ref, Outcome::kFailure, ep.view());
  ASSERT_TRUE(f.ok()) << f.status().ToString();
  EXPECT_EQ(f->length, 1);
  EXPECT_NEAR(f->progress[0], 0.5, 0.06);
  EXPECT_EQ(f->progress[0], f->votes[0]);
}

TEST(ProgressAlignerTest, SingleStepReferenceClock) {
  std::mt19937 rng(16);
  AlignmentReference ref = MakeReference(rng);
  ref.median_length = 1;
  OwnedEpisode ep = Linear(0.0, 1.0, 20, rng);
  Result<AlignedTrace> s = MakeAligner().Align(ref, Outcome::kSuccess, ep.view());
  ASSERT_TRUE(s.ok());
  EXPECT_EQ(s->length, 1);
  EXPECT_EQ(s->progress, std::vector<float>{0.0f});
  Result<AlignedTrace> f = MakeAligner().Align(ref, Outcome::kFailure, ep.view());
  ASSERT_TRUE(f.ok());
  EXPECT_EQ(f->length, 2);  // start and endpoint
  EXPECT_EQ(f->progress.back(), f->curve.back());
}

}  // namespace
}  // namespace traceflow::bank
