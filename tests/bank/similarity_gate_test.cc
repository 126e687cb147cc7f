// SimilarityGate against a brute-force reference written here with plain loops (score every
// row, filter, sort everything, group by trace): the gate must return exactly what the
// reference returns, in the same order. The randomized tests run once per scan variant
// (GateDispatchTest): the legacy kernel, and the blocked kernel with each dispatch path
// (auto, bf16 dot forced, portable forced, baseline forced).

#include "bank/similarity_gate.h"

#include <gtest/gtest.h>

#include "bank/gate_screen.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <optional>
#include <random>
#include <set>
#include <string>
#include <thread>
#include <vector>

namespace traceflow::bank {
namespace {

// ---------------------------------------------------------------- reference implementation

struct RefRow {
  std::vector<float> key;
  AnchorRef ref;
};

struct RefFilter {
  std::set<std::int64_t> tasks;  // empty = all
  std::int64_t as_of = kAllRounds;
  std::set<std::int64_t> excluded;
  bool has_band = false;
  float centre = 0;
  float band = 0;
};

struct RefHit {
  double sim;
  std::int64_t trace;
  std::int32_t step;
  std::int64_t row;
  float progress;
};

std::vector<RefHit> Reference(const std::vector<RefRow>& rows, const float* q, int d, int k,
                              const RefFilter& f, bool per_trace) {
  std::vector<RefHit> all;
  for (std::size_t r = 0; r < rows.size(); ++r) {
    const AnchorRef& a = rows[r].ref;
    if (a.round > f.as_of) continue;
    if (!f.tasks.empty() && f.tasks.count(a.task_id) == 0) continue;
    if (f.excluded.count(a.trace_id) != 0) continue;
    if (f.has_band && !(std::fabs(a.progress - f.centre) <= f.band)) continue;
    double s = 0;
    for (int i = 0; i < d; ++i) s += static_cast<double>(rows[r].key[i]) * q[i];
    all.push_back({s, a.trace_id, a.step, static_cast<std::int64_t>(r), a.progress});
  }
  std::sort(all.begin(), all.end(), [](const RefHit& a, const RefHit& b) {
    if (a.sim != b.sim) return a.sim > b.sim;
    if (a.trace != b.trace) return a.trace < b.trace;
    if (a.step != b.step) return a.step < b.step;
    return a.row < b.row;
  });
  std::vector<RefHit> out;
  std::set<std::int64_t> seen;
  for (const RefHit& h : all) {
    if (static_cast<int>(out.size()) >= k) break;
    if (per_trace) {
      if (seen.count(h.trace) != 0) continue;
      seen.insert(h.trace);
    }
    out.push_back(h);
  }
  return out;
}

// ---------------------------------------------------------------- data

// Unit vectors with m nonzeros of ±1/sqrt(m) (m = 4 or 16): every product and partial sum
// is exact in float, so the gate's scores equal the reference's bit for bit whatever the
// summation order, and ties are frequent.
std::vector<float> GridUnit(std::mt19937_64& rng, int d) {
  const int m = d >= 16 && (rng() % 2 == 0) ? 16 : 4;
  const float v = m == 16 ? 0.25f : 0.5f;
  std::vector<float> x(d, 0.0f);
  std::vector<int> idx(d);
  for (int i = 0; i < d; ++i) idx[i] = i;
  std::shuffle(idx.begin(), idx.end(), rng);
  for (int i = 0; i < m; ++i) x[idx[i]] = (rng() % 2 == 0) ? v : -v;
  return x;
}

std::vector<float> GaussianUnit(std::mt19937_64& rng, int d) {
  std::normal_distribution<float> g;
  std::vector<float> x(d);
  double sq = 0;
  for (float& v : x) {
    v = g(rng);
    sq += static_cast<double>(v) * v;
  }
  for (float& v : x) v = static_cast<float>(v / std::sqrt(sq));
  return x;
}

struct Bank {
  int d = 0;
  std::vector<RefRow> rows[2];  // by outcome
};

// Builds random anchors: traces of random length with random (possibly negative) ids, most
// rows contiguous per trace, some shuffled; keys drawn from a small pool to force ties.
Bank MakeBank(std::mt19937_64& rng, int n_per_outcome, int d, bool grid) {
  Bank b;
  b.d = d;
  const int pool_size = 1 + static_cast<int>(rng() % 40);
  std::vector<std::vector<float>> pool;
  for (int i = 0; i < pool_size; ++i) pool.push_back(grid ? GridUnit(rng, d) : GaussianUnit(rng, d));
  for (int o = 0; o < 2; ++o) {
    auto& rows = b.rows[o];
    std::int64_t trace = static_cast<std::int64_t>(rng() % 1000) - 500;
    while (static_cast<int>(rows.size()) < n_per_outcome) {
      trace += 1 + static_cast<std::int64_t>(rng() % 7);
      const int len = 1 + static_cast<int>(rng() % 30);
      const std::int64_t task = static_cast<std::int64_t>(rng() % 5);
      const std::int64_t round = static_cast<std::int64_t>(rng() % 4);
      for (int s = 0; s < len && static_cast<int>(rows.size()) < n_per_outcome; ++s) {
        RefRow r;
        const bool from_pool = rng() % 3 != 0;
        r.key = from_pool ? pool[rng() % pool.size()] : (grid ? GridUnit(rng, d) : GaussianUnit(rng, d));
        r.ref.trace_id = trace;
        r.ref.step = 5 * s + (rng() % 10 == 0 ? -5 * std::min(s, 1) : 0);  // some repeated steps
        r.ref.progress = static_cast<float>(rng() % 21) / 20.0f;
        r.ref.task_id = rng() % 20 == 0 ? (task + 1) % 5 : task;  // rarely, a row of another task
        r.ref.round = rng() % 10 == 0 ? (round + 1) % 4 : round;
        rows.push_back(r);
      }
    }
    // Shuffle a few rows so that some traces are not contiguous.
    for (int i = 0; i < n_per_outcome / 20; ++i) {
      std::swap(rows[rng() % rows.size()], rows[rng() % rows.size()]);
    }
  }
  return b;
}

Outcome OutcomeOf(int o) { return o == 1 ? Outcome::kSuccess : Outcome::kFailure; }

// The scan and screen format the current GateDispatchTest variant runs (BuildGate applies
// them).
GateKernel g_kernel = GateKernel::kBlocked;
ScreenFormat g_format = ScreenFormat::kAuto;

SimilarityGate BuildGate(const Bank& b) {
  SimilarityGate gate(b.d);
  gate.SetKernel(g_kernel);
  gate.SetScreenFormat(g_format);
  for (int o = 0; o < 2; ++o) {
    gate.Reserve(OutcomeOf(o), static_cast<std::int64_t>(b.rows[o].size()));
    for (const RefRow& r : b.rows[o]) {
      EXPECT_TRUE(gate.Append(OutcomeOf(o), r.key.data(), b.d, r.ref).ok());
    }
  }
  return gate;
}

struct FilterPair {
  RefFilter ref;
  std::vector<std::int64_t> tasks;
  std::vector<std::int64_t> excluded;
  GateFilter gate;
  std::optional<ProgressBand> band;
};

FilterPair RandomFilter(std::mt19937_64& rng, const Bank& b) {
  FilterPair f;
  const int nt = static_cast<int>(rng() % 4);  // 0 = whole bank
  for (int i = 0; i < nt; ++i) f.tasks.push_back(static_cast<std::int64_t>(rng() % 6));  // 5 absent
  const int as_of_choice = static_cast<int>(rng() % 6);
  f.ref.as_of = as_of_choice == 5 ? kAllRounds : as_of_choice - 1;
  const int ne = static_cast<int>(rng() % 4);
  for (int i = 0; i < ne; ++i) {
    const auto& rows = b.rows[rng() % 2];
    if (!rows.empty() && rng() % 4 != 0) {
      f.excluded.push_back(rows[rng() % rows.size()].ref.trace_id);
    } else {
      f.excluded.push_back(123456789);  // not in the bank
    }
  }
  if (rng() % 2 == 0) {
    const float bands[] = {0.0f, 0.05f, 0.15f, 0.3f, 2.0f};
    f.band = ProgressBand{static_cast<float>(rng() % 21) / 20.0f, bands[rng() % 5]};
    f.ref.has_band = true;
    f.ref.centre = f.band->centre;
    f.ref.band = f.band->band;
  }
  f.ref.tasks.insert(f.tasks.begin(), f.tasks.end());
  f.ref.excluded.insert(f.excluded.begin(), f.excluded.end());
  f.gate.task_ids = f.tasks;
  f.gate.as_of_round = f.ref.as_of;
  f.gate.exclude_trace_ids = f.excluded;
  return f;
}

void ExpectSameExact(const std::vector<GateHit>& got, const std::vector<RefHit>& want,
                     const char* what) {
  ASSERT_EQ(got.size(), want.size()) << what;
  for (std::size_t i = 0; i < got.size(); ++i) {
    SCOPED_TRACE(::testing::Message() << what << " hit " << i);
    EXPECT_EQ(got[i].trace_id, want[i].trace);
    EXPECT_EQ(got[i].step, want[i].step);
    EXPECT_EQ(got[i].row, want[i].row);
    EXPECT_EQ(got[i].progress, want[i].progress);
    EXPECT_NEAR(got[i].similarity, want[i].sim, 1e-5);
    EXPECT_EQ(static_cast<double>(got[i].similarity), want[i].sim);  // grid keys: exact
  }
}

// ---------------------------------------------------------------- scan variants

struct Variant {
  GateKernel kernel;
  screen::ScreenPath path;
  const char* name;
  ScreenFormat format = ScreenFormat::kBf16;
};

class GateDispatchTest : public ::testing::TestWithParam<Variant> {
 protected:
  void SetUp() override {
    g_kernel = GetParam().kernel;
    g_format = GetParam().format;
    screen::SetScreenPath(GetParam().path);
  }
  void TearDown() override {
    g_kernel = GateKernel::kBlocked;
    g_format = ScreenFormat::kAuto;
    screen::SetScreenPath(screen::ScreenPath::kAuto);
  }
};

INSTANTIATE_TEST_SUITE_P(
    Scans, GateDispatchTest,
    ::testing::Values(
        Variant{GateKernel::kBlocked, screen::ScreenPath::kAuto, "BlockedAuto"},
        Variant{GateKernel::kBlocked, screen::ScreenPath::kBf16, "BlockedBf16"},
        Variant{GateKernel::kBlocked, screen::ScreenPath::kPortable, "BlockedPortable"},
        Variant{GateKernel::kBlocked, screen::ScreenPath::kBaseline, "BlockedBaseline"},
        Variant{GateKernel::kLegacy, screen::ScreenPath::kAuto, "Legacy"},
        // int8 screen: VNNI where the CPU has it, and the portable loop forced
        Variant{GateKernel::kBlocked, screen::ScreenPath::kAuto, "Int8Auto", ScreenFormat::kInt8},
        Variant{GateKernel::kBlocked, screen::ScreenPath::kPortable, "Int8Portable", ScreenFormat::kInt8}),
    [](const ::testing::TestParamInfo<Variant>& p) { return std::string(p.param.name); });

// ---------------------------------------------------------------- randomized equivalence

TEST_P(GateDispatchTest, RandomizedEqualsBruteForceExactly) {
  std::mt19937_64 rng(20240601);
  const int sizes[] = {0, 1, 2, 7, 40, 255, 256, 257, 600, 2000};
  const int dims[] = {4, 5, 16, 17, 31, 64, 100};
  int searches = 0;
  for (int cfg = 0; cfg < 120; ++cfg) {
    const int n = sizes[rng() % std::size(sizes)];
    const int d = dims[rng() % std::size(dims)];
    SCOPED_TRACE(::testing::Message() << "cfg " << cfg << " n " << n << " d " << d);
    const Bank b = MakeBank(rng, n, d, /*grid=*/true);
    const SimilarityGate gate = BuildGate(b);
    for (int qi = 0; qi < 25; ++qi) {
      // Queries: half from the bank's own keys (similarity 1 ties), half fresh.
      std::vector<float> q = GridUnit(rng, d);
      if (qi % 2 == 0 && n > 0) q = b.rows[rng() % 2][rng() % n].key;
      const FilterPair f = RandomFilter(rng, b);
      const int ks[] = {0, 1, 2, 3, 8, 16, 50, 100000};
      const int k = ks[rng() % std::size(ks)];

      RefFilter no_band = f.ref;
      no_band.has_band = false;
      auto s = gate.SearchSuccess(q.data(), d, k, f.gate);
      ASSERT_TRUE(s.ok()) << s.status().ToString();
      ExpectSameExact(*s, Reference(b.rows[1], q.data(), d, k, no_band, true), "success");

      auto fl = gate.SearchFailure(q.data(), d, k, f.gate, f.band);
      ASSERT_TRUE(fl.ok()) << fl.status().ToString();
      ExpectSameExact(*fl, Reference(b.rows[0], q.data(), d, k, f.ref, false), "failure");
      searches += 2;
      if (::testing::Test::HasFailure()) return;
    }
  }
  EXPECT_GE(searches, 6000);
}

TEST_P(GateDispatchTest, RandomFloatKeysMatchBruteForce) {
  // Generic float keys: summation order differs from the reference, so near-ties (within
  // 1e-5) may swap; everything else must be identical.
  std::mt19937_64 rng(77);
  int identical = 0;
  int total = 0;
  for (int cfg = 0; cfg < 12; ++cfg) {
    const int d = cfg % 2 == 0 ? 1024 : 33;
    const int n = 300 + static_cast<int>(rng() % 1500);
    const Bank b = MakeBank(rng, n, d, /*grid=*/false);
    const SimilarityGate gate = BuildGate(b);
    for (int qi = 0; qi < 20; ++qi) {
      const std::vector<float> q = GaussianUnit(rng, d);
      const FilterPair f = RandomFilter(rng, b);
      for (int o = 0; o < 2; ++o) {
        const bool success = o == 1;
        RefFilter rf = f.ref;
        if (success) rf.has_band = false;
        const int k = success ? 16 : 8;
        auto got = success ? gate.SearchSuccess(q.data(), d, k, f.gate)
                           : gate.SearchFailure(q.data(), d, k, f.gate, f.band);
        ASSERT_TRUE(got.ok());
        const auto want = Reference(b.rows[o], q.data(), d, k, rf, success);
        ASSERT_EQ(got->size(), want.size());
        bool same = true;
        for (std::size_t i = 0; i < want.size(); ++i) {
          const GateHit& g = (*got)[i];
          // The k-th best values agree even when identities of near-ties swap.
          EXPECT_NEAR(g.similarity, want[i].sim, 1e-5);
          // The reported similarity is the row's true similarity.
          double true_sim = 0;
          for (int j = 0; j < d; ++j) true_sim += static_cast<double>(b.rows[o][g.row].key[j]) * q[j];
          EXPECT_NEAR(g.similarity, true_sim, 1e-5);
          EXPECT_EQ(b.rows[o][g.row].ref.trace_id, g.trace_id);
          EXPECT_EQ(b.rows[o][g.row].ref.step, g.step);
          if (g.trace_id != want[i].trace || g.step != want[i].step) {
            same = false;
            EXPECT_LT(std::fabs(g.similarity - want[i].sim), 1e-5) << "swap without a near-tie";
          }
        }
        identical += same ? 1 : 0;
        ++total;
      }
    }
  }
  EXPECT_GE(identical, total * 95 / 100);
}

TEST_P(GateDispatchTest, BatchedEqualsSingleCalls) {
  std::mt19937_64 rng(5);
  for (int cfg = 0; cfg < 30; ++cfg) {
    const int d = cfg % 3 == 0 ? 1024 : static_cast<int>(4 + rng() % 90);
    const int n = static_cast<int>(rng() % 900);
    const Bank b = MakeBank(rng, n, d, /*grid=*/cfg % 2 == 0);
    const SimilarityGate gate = BuildGate(b);
    const int nq = 1 + static_cast<int>(rng() % 40);  // crosses kBatchGroup
    std::vector<float> z;
    std::vector<std::optional<ProgressBand>> bands;
    for (int i = 0; i < nq; ++i) {
      const auto q = cfg % 2 == 0 ? GridUnit(rng, d) : GaussianUnit(rng, d);
      z.insert(z.end(), q.begin(), q.end());
      if (rng() % 2 == 0) {
        bands.push_back(ProgressBand{static_cast<float>(rng() % 21) / 20.0f, 0.15f});
      } else {
        bands.push_back(std::nullopt);
      }
    }
    FilterPair f = RandomFilter(rng, b);
    const int k = 1 + static_cast<int>(rng() % 20);
    GateScratch scratch;
    auto sb = gate.SearchSuccessBatch(z.data(), nq, d, k, f.gate, &scratch);
    auto fb = gate.SearchFailureBatch(z.data(), nq, d, k, f.gate, bands, &scratch);
    auto fb_noband = gate.SearchFailureBatch(z.data(), nq, d, k, f.gate, {}, &scratch);
    ASSERT_TRUE(sb.ok() && fb.ok() && fb_noband.ok());
    ASSERT_EQ(sb->size(), static_cast<std::size_t>(nq));
    for (int i = 0; i < nq; ++i) {
      const float* q = z.data() + static_cast<std::ptrdiff_t>(i) * d;
      auto s = gate.SearchSuccess(q, d, k, f.gate);
      auto fl = gate.SearchFailure(q, d, k, f.gate, bands[i]);
      auto fl0 = gate.SearchFailure(q, d, k, f.gate, std::nullopt);
      ASSERT_TRUE(s.ok() && fl.ok() && fl0.ok());
      EXPECT_EQ((*sb)[i], *s) << "query " << i;  // bitwise: GateHit == compares floats exactly
      EXPECT_EQ((*fb)[i], *fl) << "query " << i;
      EXPECT_EQ((*fb_noband)[i], *fl0) << "query " << i;
    }
  }
}

// The failure screen in progress buckets (the default) against the row-order screen and
// the reference: continuous progress (some outside [0, 1], some far outside, some exactly on
// bucket edges), bands of every width at any centre, batches whose queries have different
// bands or none, rows appended in several batches, and the layout switched while rows are
// held. Grid keys, so every result is exact.
TEST_P(GateDispatchTest, FailureBucketsEqualRowOrderAndReference) {
  std::mt19937_64 rng(909);
  int compared = 0;
  for (int cfg = 0; cfg < 40; ++cfg) {
    const int d = cfg % 4 == 0 ? 64 : static_cast<int>(4 + rng() % 40);
    Bank b = MakeBank(rng, static_cast<int>(rng() % 1500), d, /*grid=*/true);
    for (RefRow& r : b.rows[0]) {
      const int kind = static_cast<int>(rng() % 10);
      if (kind == 0) {
        r.ref.progress = static_cast<float>(rng() % 33) / 32.0f;  // on a bucket edge
      } else if (kind == 1) {
        const float far[] = {-1e6f, -1.5f, 1.5f, 3e7f};
        r.ref.progress = far[rng() % 4];
      } else {
        r.ref.progress = std::uniform_real_distribution<float>(-0.2f, 1.2f)(rng);
      }
    }
    SimilarityGate bucketed(d);
    SimilarityGate row_order(d);
    bucketed.SetKernel(g_kernel);
    row_order.SetKernel(g_kernel);
    bucketed.SetScreenFormat(g_format);
    row_order.SetScreenFormat(g_format);
    row_order.SetFailureBuckets(false);
    ASSERT_TRUE(bucketed.failure_buckets());
    ASSERT_FALSE(row_order.failure_buckets());
    // Appended in a few batches, so that buckets grow between searches' layouts.
    const std::size_t n0 = b.rows[0].size();
    std::size_t done = 0;
    while (done < n0) {
      const std::size_t take = std::min<std::size_t>(n0 - done, 1 + rng() % 400);
      for (std::size_t i = done; i < done + take; ++i) {
        for (SimilarityGate* g : {&bucketed, &row_order}) {
          ASSERT_TRUE(g->Append(Outcome::kFailure, b.rows[0][i].key.data(), d, b.rows[0][i].ref).ok());
        }
      }
      done += take;
    }
    if (cfg % 5 == 4) {  // switched while rows are held: rebuilt, the same results
      bucketed.SetFailureBuckets(false);
      bucketed.SetFailureBuckets(true);
    }
    for (int qi = 0; qi < 12; ++qi) {
      const int nq = 1 + static_cast<int>(rng() % 20);
      std::vector<float> z;
      std::vector<std::optional<ProgressBand>> bands;
      std::vector<RefFilter> refs;
      const FilterPair f = RandomFilter(rng, b);
      for (int i = 0; i < nq; ++i) {
        const auto q = n0 > 0 && rng() % 2 == 0 ? b.rows[0][rng() % n0].key : GridUnit(rng, d);
        z.insert(z.end(), q.begin(), q.end());
        RefFilter rf = f.ref;
        rf.has_band = rng() % 6 != 0;
        if (rf.has_band) {
          const float widths[] = {0.0f, 1e-7f, 0.01f, 0.15f, 0.5f, 5.0f};
          rf.centre = rng() % 8 == 0 ? static_cast<float>(rng() % 33) / 32.0f
                                     : std::uniform_real_distribution<float>(-0.4f, 1.4f)(rng);
          rf.band = widths[rng() % 6];
          bands.push_back(ProgressBand{rf.centre, rf.band});
        } else {
          bands.push_back(std::nullopt);
        }
        refs.push_back(rf);
      }
      const int k = 1 + static_cast<int>(rng() % 12);
      auto got = bucketed.SearchFailureBatch(z.data(), nq, d, k, f.gate, bands);
      auto want_rows = row_order.SearchFailureBatch(z.data(), nq, d, k, f.gate, bands);
      ASSERT_TRUE(got.ok() && want_rows.ok());
      for (int i = 0; i < nq; ++i) {
        SCOPED_TRACE(::testing::Message() << "cfg " << cfg << " query " << i);
        EXPECT_EQ((*got)[i], (*want_rows)[i]);
        ExpectSameExact(
            (*got)[i],
            Reference(b.rows[0], z.data() + static_cast<std::ptrdiff_t>(i) * d, d, k, refs[i], false),
            "bucketed failure");
        ++compared;
      }
      if (::testing::Test::HasFailure()) return;
    }
  }
  EXPECT_GE(compared, 2000);
}

// ---------------------------------------------------------------- handcrafted cases

AnchorRef Ref(std::int64_t trace, std::int32_t step, float p = 0.0f, std::int64_t task = 0,
              std::int64_t round = 0) {
  AnchorRef a;
  a.trace_id = trace;
  a.step = step;
  a.progress = p;
  a.task_id = task;
  a.round = round;
  return a;
}

TEST(SimilarityGateTest, TieBreaking) {
  SimilarityGate gate(2);
  const float e0[] = {1, 0};
  const float e1[] = {0, 1};
  const float mid[] = {0.6f, 0.8f};
  // Success: traces 7 and 3 tie at similarity 1; trace 7 holds two tying anchors.
  ASSERT_TRUE(gate.Append(Outcome::kSuccess, e0, 2, Ref(7, 10)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kSuccess, e0, 2, Ref(7, 5)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kSuccess, mid, 2, Ref(1, 0)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kSuccess, e0, 2, Ref(3, 20)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kSuccess, e1, 2, Ref(2, 0)).ok());
  auto s = gate.SearchSuccess(e0, 2, 10, {});
  ASSERT_TRUE(s.ok());
  ASSERT_EQ(s->size(), 4u);
  EXPECT_EQ((*s)[0].trace_id, 3);
  EXPECT_EQ((*s)[0].step, 20);
  EXPECT_EQ((*s)[1].trace_id, 7);
  EXPECT_EQ((*s)[1].step, 5);  // within a trace, tying anchors → lower step
  EXPECT_EQ((*s)[1].row, 1);
  EXPECT_EQ((*s)[2].trace_id, 1);
  EXPECT_FLOAT_EQ((*s)[2].similarity, 0.6f);
  EXPECT_EQ((*s)[3].trace_id, 2);
  EXPECT_EQ((*s)[3].similarity, 0.0f);

  // Failure: several anchors of one trace; duplicated (trace, step) rows → lower row.
  ASSERT_TRUE(gate.Append(Outcome::kFailure, e0, 2, Ref(9, 5)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kFailure, e0, 2, Ref(9, 0)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kFailure, e0, 2, Ref(4, 5)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kFailure, e0, 2, Ref(4, 5)).ok());
  auto f = gate.SearchFailure(e0, 2, 3, {}, std::nullopt);
  ASSERT_TRUE(f.ok());
  ASSERT_EQ(f->size(), 3u);
  EXPECT_EQ((*f)[0].trace_id, 4);
  EXPECT_EQ((*f)[0].row, 2);
  EXPECT_EQ((*f)[1].trace_id, 4);
  EXPECT_EQ((*f)[1].row, 3);
  EXPECT_EQ((*f)[2].trace_id, 9);
  EXPECT_EQ((*f)[2].step, 0);
}

TEST(SimilarityGateTest, SuccessKeepsOneAnchorPerTraceFailureDoesNot) {
  SimilarityGate gate(2);
  const float a[] = {1, 0};
  const float b[] = {0.8f, 0.6f};
  for (int s = 0; s < 5; ++s) {
    ASSERT_TRUE(gate.Append(Outcome::kSuccess, a, 2, Ref(1, 5 * s)).ok());
    ASSERT_TRUE(gate.Append(Outcome::kFailure, a, 2, Ref(1, 5 * s)).ok());
  }
  ASSERT_TRUE(gate.Append(Outcome::kSuccess, b, 2, Ref(2, 0)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kFailure, b, 2, Ref(2, 0)).ok());
  auto s = gate.SearchSuccess(a, 2, 3, {});
  ASSERT_TRUE(s.ok());
  ASSERT_EQ(s->size(), 2u);  // two traces, fewer than K
  EXPECT_EQ((*s)[0].trace_id, 1);
  EXPECT_EQ((*s)[1].trace_id, 2);
  auto f = gate.SearchFailure(a, 2, 3, {}, std::nullopt);
  ASSERT_TRUE(f.ok());
  ASSERT_EQ(f->size(), 3u);
  for (const GateHit& h : *f) EXPECT_EQ(h.trace_id, 1);
  EXPECT_EQ((*f)[2].step, 10);
}

TEST(SimilarityGateTest, FiltersScopeRoundExclusionAndBand) {
  SimilarityGate gate(2);
  const float a[] = {1, 0};
  ASSERT_TRUE(gate.Append(Outcome::kFailure, a, 2, Ref(1, 0, 0.10f, /*task=*/1, /*round=*/0)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kFailure, a, 2, Ref(2, 0, 0.50f, 2, 1)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kFailure, a, 2, Ref(3, 0, 0.60f, 1, 2)).ok());
  ASSERT_TRUE(gate.Append(Outcome::kFailure, a, 2, Ref(4, 0, 0.65f, 3, 0)).ok());
  auto ids = [&](const GateFilter& f, std::optional<ProgressBand> band) {
    std::vector<std::int64_t> out;
    auto r = gate.SearchFailure(a, 2, 10, f, band);
    EXPECT_TRUE(r.ok());
    for (const GateHit& h : *r) out.push_back(h.trace_id);
    return out;
  };
  using V = std::vector<std::int64_t>;
  EXPECT_EQ(ids({}, std::nullopt), (V{1, 2, 3, 4}));
  const std::int64_t t1[] = {1};
  const std::int64_t t13[] = {3, 1, 3};
  GateFilter f;
  f.task_ids = t1;
  EXPECT_EQ(ids(f, std::nullopt), (V{1, 3}));
  f.task_ids = t13;
  EXPECT_EQ(ids(f, std::nullopt), (V{1, 3, 4}));
  f.as_of_round = 1;
  EXPECT_EQ(ids(f, std::nullopt), (V{1, 4}));
  f = {};
  f.as_of_round = -1;
  EXPECT_TRUE(ids(f, std::nullopt).empty());
  f = {};
  const std::int64_t ex[] = {2, 99};
  f.exclude_trace_ids = ex;
  EXPECT_EQ(ids(f, std::nullopt), (V{1, 3, 4}));
  // |p − 0.55| <= 0.1 keeps 0.50, 0.60, 0.65 (0.65 − 0.55 rounds to just under 0.1 in float).
  EXPECT_EQ(ids({}, ProgressBand{0.55f, 0.1f}), (V{2, 3, 4}));
  EXPECT_EQ(ids({}, ProgressBand{0.5f, 0.0f}), (V{2}));
  EXPECT_EQ(ids({}, ProgressBand{0.9f, 0.15f}), V{});
}

TEST(SimilarityGateTest, KZeroEmptyGateAndFewCandidates) {
  SimilarityGate gate(3);
  const float q[] = {1, 0, 0};
  auto e = gate.SearchSuccess(q, 3, 16, {});
  ASSERT_TRUE(e.ok());
  EXPECT_TRUE(e->empty());
  ASSERT_TRUE(gate.Append(Outcome::kSuccess, q, 3, Ref(1, 0)).ok());
  auto k0 = gate.SearchSuccess(q, 3, 0, {});
  ASSERT_TRUE(k0.ok());
  EXPECT_TRUE(k0->empty());
  auto k9 = gate.SearchSuccess(q, 3, 9, {});
  ASSERT_TRUE(k9.ok());
  EXPECT_EQ(k9->size(), 1u);
  auto nf = gate.SearchFailure(q, 3, 9, {}, std::nullopt);
  ASSERT_TRUE(nf.ok());
  EXPECT_TRUE(nf->empty());  // outcomes are separate matrices
  auto b0 = gate.SearchSuccessBatch(q, 0, 3, 4, {});
  ASSERT_TRUE(b0.ok());
  EXPECT_TRUE(b0->empty());
}

TEST(SimilarityGateTest, RejectsBadInput) {
  SimilarityGate gate(3);
  const float ok[] = {1, 0, 0};
  const float nan[] = {std::numeric_limits<float>::quiet_NaN(), 0, 0};
  const float inf[] = {0, std::numeric_limits<float>::infinity(), 0};
  const float huge[] = {2e6f, 0, 0};
  auto code = [](const Status& s) { return s.code(); };
  const auto kInv = StatusCode::kInvalidArgument;
  EXPECT_EQ(code(gate.Append(Outcome::kSuccess, ok, 2, Ref(1, 0))), kInv);
  EXPECT_EQ(code(gate.Append(Outcome::kSuccess, nan, 3, Ref(1, 0))), kInv);
  EXPECT_EQ(code(gate.Append(Outcome::kSuccess, inf, 3, Ref(1, 0))), kInv);
  EXPECT_EQ(code(gate.Append(Outcome::kSuccess, huge, 3, Ref(1, 0))), kInv);
  EXPECT_EQ(code(gate.Append(Outcome::kSuccess, ok, 3, Ref(1, -1))), kInv);
  EXPECT_EQ(code(gate.Append(Outcome::kSuccess, nullptr, 3, Ref(1, 0))), kInv);
  AnchorRef bad_p = Ref(1, 0);
  bad_p.progress = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ(code(gate.Append(Outcome::kSuccess, ok, 3, bad_p)), kInv);
  // A batch with one bad row appends nothing.
  const float rows[] = {1, 0, 0, 0, 1, 0, 0, 0, std::numeric_limits<float>::infinity()};
  const AnchorRef refs[] = {Ref(1, 0), Ref(1, 5), Ref(1, 10)};
  EXPECT_EQ(code(gate.AppendRows(Outcome::kSuccess, rows, 3, 3, refs)), kInv);
  EXPECT_EQ(gate.size(Outcome::kSuccess), 0);
  ASSERT_TRUE(gate.AppendRows(Outcome::kSuccess, rows, 2, 3, refs).ok());
  EXPECT_EQ(gate.size(Outcome::kSuccess), 2);

  EXPECT_EQ(code(gate.SearchSuccess(ok, 2, 1, {}).status()), kInv);
  EXPECT_EQ(code(gate.SearchSuccess(ok, 4, 1, {}).status()), kInv);
  EXPECT_EQ(code(gate.SearchSuccess(nan, 3, 1, {}).status()), kInv);
  EXPECT_EQ(code(gate.SearchFailure(inf, 3, 1, {}, std::nullopt).status()), kInv);
  EXPECT_EQ(code(gate.SearchSuccess(huge, 3, 1, {}).status()), kInv);
  EXPECT_EQ(code(gate.SearchSuccess(nullptr, 3, 1, {}).status()), kInv);
  EXPECT_EQ(code(gate.SearchSuccess(ok, 3, -1, {}).status()), kInv);
  EXPECT_EQ(code(gate.SearchFailure(ok, 3, 1, {}, ProgressBand{0.5f, -0.1f}).status()), kInv);
  EXPECT_EQ(code(gate.SearchFailure(ok, 3, 1, {}, ProgressBand{std::nanf(""), 0.1f}).status()), kInv);
  // A NaN in the second query of a batch rejects the whole batch.
  const float two[] = {1, 0, 0, 0, std::numeric_limits<float>::quiet_NaN(), 0};
  EXPECT_EQ(code(gate.SearchSuccessBatch(two, 2, 3, 1, {}).status()), kInv);
  const std::optional<ProgressBand> one_band[] = {std::nullopt};
  const float two_ok[] = {1, 0, 0, 0, 1, 0};
  EXPECT_EQ(code(gate.SearchFailureBatch(two_ok, 2, 3, 1, {}, one_band).status()), kInv);
  SimilarityGate zero(0);
  EXPECT_EQ(code(zero.Append(Outcome::kSuccess, ok, 0, Ref(1, 0))), kInv);
  EXPECT_EQ(code(zero.SearchSuccess(ok, 0, 1, {}).status()), kInv);
}

TEST(SimilarityGateTest, LayoutMemoryAndClear) {
  constexpr int d = 1024;
  SimilarityGate gate(d);
  gate.SetScreenFormat(ScreenFormat::kBf16);
  gate.Reserve(Outcome::kSuccess, 500);
  std::vector<float> key(d, 0.0f);
  key[0] = 1.0f;
  for (int i = 0; i < 500; ++i) ASSERT_TRUE(gate.Append(Outcome::kSuccess, key.data(), d, Ref(i, 0)).ok());
  EXPECT_EQ(reinterpret_cast<std::uintptr_t>(gate.keys(Outcome::kSuccess)) % 64, 0u);
  const double raw = 500.0 * d * sizeof(float);
  // Float keys + the bf16 screen (half as much again) + per-row metadata.
  EXPECT_LE(static_cast<double>(gate.MemoryBytes()), 1.7 * raw);
  EXPECT_GE(static_cast<double>(gate.MemoryBytes()), 1.5 * raw);
  gate.SetScreening(false);
  EXPECT_LE(static_cast<double>(gate.MemoryBytes()), 1.2 * raw);
  EXPECT_GE(static_cast<double>(gate.MemoryBytes()), raw);
  gate.SetScreening(true);
  // The int8 screen: a quarter of the float keys, plus 12 bytes per row.
  gate.SetScreenFormat(ScreenFormat::kInt8);
  EXPECT_TRUE(gate.int8_screen());
  EXPECT_LE(static_cast<double>(gate.MemoryBytes()), 1.45 * raw);
  EXPECT_GE(static_cast<double>(gate.MemoryBytes()), 1.25 * raw);
  EXPECT_EQ(gate.anchor(Outcome::kSuccess, 42).trace_id, 42);
  EXPECT_EQ(gate.keys(Outcome::kSuccess)[42 * d], 1.0f);
  gate.Clear();
  EXPECT_EQ(gate.size(Outcome::kSuccess), 0);
  auto r = gate.SearchSuccess(key.data(), d, 4, {});
  ASSERT_TRUE(r.ok());
  EXPECT_TRUE(r->empty());
  gate.ShrinkToFit();
  EXPECT_LT(gate.MemoryBytes(), 4096u);
}

TEST(SimilarityGateTest, ConcurrentConstSearchesAgree) {
  std::mt19937_64 rng(9);
  const Bank b = MakeBank(rng, 3000, 64, /*grid=*/true);
  const SimilarityGate gate = BuildGate(b);
  std::vector<std::vector<float>> qs;
  std::vector<std::vector<GateHit>> want;
  for (int i = 0; i < 32; ++i) {
    qs.push_back(GridUnit(rng, 64));
    want.push_back(*gate.SearchSuccess(qs.back().data(), 64, 16, {}));
  }
  std::vector<int> mismatches(4, 0);
  std::vector<std::thread> threads;
  for (int t = 0; t < 4; ++t) {
    threads.emplace_back([&, t] {
      for (int rep = 0; rep < 20; ++rep) {
        for (std::size_t i = 0; i < qs.size(); ++i) {
          auto r = gate.SearchSuccess(qs[i].data(), 64, 16, {});
          if (!r.ok() || *r != want[i]) ++mismatches[t];
        }
      }
    });
  }
  for (auto& th : threads) th.join();
  for (int m : mismatches) EXPECT_EQ(m, 0);
}

// ---------------------------------------------------------------- the bf16 screen

// A float whose bf16 rounding errs by almost half a bf16 ulp: the low 16 bits set to 0x7FFF
// (rounds toward zero) or 0x8001 (rounds away from zero), the screen's worst case.
float WorstForBf16(float x, bool away) {
  std::uint32_t u;
  std::memcpy(&u, &x, sizeof u);
  u = (u & 0xFFFF0000u) | (away ? 0x8001u : 0x7FFFu);
  std::memcpy(&x, &u, sizeof x);
  return x;
}

// Near-duplicate keys around one direction (every score lands within a few bf16 errors of
// the K-th), each with worst-case bf16 rounding, random norms (some far from 1, one zero),
// so that a bound even slightly too tight would drop or reorder a true hit.
Bank AdversarialBank(std::mt19937_64& rng, int n, int d) {
  Bank b;
  b.d = d;
  const std::vector<float> base = GaussianUnit(rng, d);
  std::normal_distribution<float> g;
  std::uniform_real_distribution<float> scale(0.25f, 4.0f);
  for (int o = 0; o < 2; ++o) {
    std::int64_t trace = 0;
    for (int r = 0; r < n; ++r) {
      if (r % 7 == 0) ++trace;
      RefRow row;
      row.key.resize(d);
      const float spread = (r % 3 == 0) ? 0.0005f : 0.003f;
      const float norm = r % 11 == 0 ? 1.0f : scale(rng);
      const bool away = rng() % 2 == 0;  // all components of a key err the same way
      for (int i = 0; i < d; ++i) {
        const float v = (base[i] + spread * g(rng)) * norm;
        row.key[i] = r == n / 2 ? 0.0f : WorstForBf16(v, away);
      }
      row.ref.trace_id = trace;
      row.ref.step = 5 * (r % 7);
      row.ref.progress = static_cast<float>(r % 7) / 6.0f;
      row.ref.task_id = trace % 2;
      row.ref.round = 0;
      b.rows[o].push_back(row);
    }
  }
  return b;
}

TEST_P(GateDispatchTest, ScreenedEqualsUnscreenedBitwise) {
  std::mt19937_64 rng(424242);
  int compared = 0;
  for (int cfg = 0; cfg < 24; ++cfg) {
    const int d = cfg % 3 == 0 ? 1024 : cfg % 3 == 1 ? 33 : 7;
    const int n = 200 + static_cast<int>(rng() % 1200);
    const Bank b = cfg % 2 == 0 ? AdversarialBank(rng, n, d) : MakeBank(rng, n, d, /*grid=*/false);
    SimilarityGate gate = BuildGate(b);
    ASSERT_TRUE(gate.screening());
    std::vector<float> z;
    std::vector<std::optional<ProgressBand>> bands;
    const int nq = 1 + static_cast<int>(rng() % 20);
    for (int i = 0; i < nq; ++i) {
      // Queries: a stored key (its own score is the top), or a fresh direction.
      std::vector<float> q = rng() % 2 == 0 ? b.rows[rng() % 2][rng() % b.rows[0].size()].key
                                            : GaussianUnit(rng, d);
      if (rng() % 4 == 0) {
        for (float& v : q) v = WorstForBf16(v * 3.0f, rng() % 2 == 0);  // not unit either
      }
      z.insert(z.end(), q.begin(), q.end());
      bands.push_back(rng() % 2 == 0 ? std::optional<ProgressBand>(ProgressBand{0.5f, 0.3f})
                                     : std::nullopt);
    }
    const FilterPair f = RandomFilter(rng, b);
    const int ks[] = {1, 3, 8, 16, 64};
    const int k = ks[rng() % std::size(ks)];
    GateScratch scratch;
    auto sb = gate.SearchSuccessBatch(z.data(), nq, d, k, f.gate, &scratch);
    auto fb = gate.SearchFailureBatch(z.data(), nq, d, k, f.gate, bands, &scratch);
    ASSERT_TRUE(sb.ok() && fb.ok());
    std::vector<std::vector<GateHit>> s1, f1;
    for (int i = 0; i < nq; ++i) {
      const float* q = z.data() + static_cast<std::ptrdiff_t>(i) * d;
      s1.push_back(*gate.SearchSuccess(q, d, k, f.gate));
      f1.push_back(*gate.SearchFailure(q, d, k, f.gate, bands[i]));
    }
    gate.SetScreening(false);
    ASSERT_FALSE(gate.screening());
    auto sb0 = gate.SearchSuccessBatch(z.data(), nq, d, k, f.gate, &scratch);
    auto fb0 = gate.SearchFailureBatch(z.data(), nq, d, k, f.gate, bands, &scratch);
    ASSERT_TRUE(sb0.ok() && fb0.ok());
    for (int i = 0; i < nq; ++i) {
      SCOPED_TRACE(::testing::Message() << "cfg " << cfg << " d " << d << " query " << i);
      EXPECT_EQ((*sb)[i], (*sb0)[i]);  // GateHit == compares the float scores bit for bit
      EXPECT_EQ((*fb)[i], (*fb0)[i]);
      EXPECT_EQ(s1[i], (*sb0)[i]);
      EXPECT_EQ(f1[i], (*fb0)[i]);
      ++compared;
    }
    gate.SetScreening(true);  // rebuilt from the float keys: same results again
    auto again = gate.SearchSuccessBatch(z.data(), nq, d, k, f.gate, &scratch);
    ASSERT_TRUE(again.ok());
    EXPECT_EQ(*again, *sb0);
    if (::testing::Test::HasFailure()) return;
  }
  EXPECT_GE(compared, 100);
}

TEST(SimilarityGateTest, ScreenBoundCoversWorstCaseRounding) {
  // The bound in closed form at D = 1024 is about 2^-8 + 3·γ_1024 ≈ 0.00409, and the
  // measured worst gap of a bf16 dot product (all errors aligned) stays under it.
  const float c = SimilarityGate::ScreenErrorFactor(1024);
  EXPECT_GT(c, 1.0f / 256.0f);
  EXPECT_LT(c, 0.0042f);
  EXPECT_TRUE(std::isinf(SimilarityGate::ScreenErrorFactor(0)));
  std::mt19937_64 rng(3);
  for (int rep = 0; rep < 50; ++rep) {
    const int d = 1024;
    std::vector<float> k = GaussianUnit(rng, d);
    for (float& v : k) v = WorstForBf16(v, false);  // every component rounds toward zero
    std::vector<float> q = k;                       // errors all of one sign in the sum
    double exact = 0, screened = 0, nk = 0, nq = 0;
    for (int i = 0; i < d; ++i) {
      std::uint32_t u;
      std::memcpy(&u, &k[i], sizeof u);
      u += 0x7FFFu + ((u >> 16) & 1u);
      u &= 0xFFFF0000u;
      float kb;
      std::memcpy(&kb, &u, sizeof kb);
      exact += static_cast<double>(k[i]) * q[i];
      screened += static_cast<double>(kb) * q[i];
      nk += static_cast<double>(k[i]) * k[i];
      nq += static_cast<double>(q[i]) * q[i];
    }
    const double gap = exact - screened;
    EXPECT_GT(gap, 0.0);
    EXPECT_LE(gap, c * std::sqrt(nk) * std::sqrt(nq));
  }
}

// ---------------------------------------------------------------- the blocked kernels

// Screened scores of the blocked kernel the current dispatch selects for nq queries, or of
// the legacy screen (screen::ScreenBlock) when `legacy`.
std::vector<float> BlockedScores(const std::vector<std::vector<float>>& keys,
                                 const std::vector<std::vector<float>>& queries, int d,
                                 bool legacy, screen::BlockedKernel* used) {
  const int nq = static_cast<int>(queries.size());
  const int m = static_cast<int>(keys.size());
  std::vector<std::uint16_t> k16(static_cast<std::size_t>(m) * d);
  for (int t = 0; t < m; ++t) screen::ToBf16Row(keys[t].data(), d, k16.data() + static_cast<std::ptrdiff_t>(t) * d);
  const int stride = screen::Bf16QueryStride(d);
  std::vector<std::uint16_t> q16(static_cast<std::size_t>(nq) * stride, 0);
  std::vector<const float*> qp;
  std::vector<const std::uint16_t*> qp16;
  std::vector<float> split(static_cast<std::size_t>(nq) * d);
  std::vector<const float*> qps;
  for (int j = 0; j < nq; ++j) {
    screen::SplitPairs(queries[j].data(), d, split.data() + static_cast<std::ptrdiff_t>(j) * d);
    qps.push_back(split.data() + static_cast<std::ptrdiff_t>(j) * d);
    screen::ToBf16Row(queries[j].data(), d, q16.data() + static_cast<std::ptrdiff_t>(j) * stride);
    qp.push_back(queries[j].data());
    qp16.push_back(q16.data() + static_cast<std::ptrdiff_t>(j) * stride);
  }
  std::vector<float> out(static_cast<std::size_t>(m) * nq, std::nanf(""));
  if (legacy) {
    *used = screen::BlockedKernel{};
    used->name = "legacy ScreenBlock";
    screen::ScreenBlock(k16.data(), d, nullptr, m, qp.data(), nq, out.data());
    return out;
  }
  *used = screen::ActiveBlockedKernel(nq);
  used->block(k16.data(), d, nullptr, m, screen::BlockQueries{qp.data(), qps.data(), qp16.data(), nq, 0}, out.data());
  return out;
}

// ---------------------------------------------------------------- the int8 screen

// Screened int8 scores (m × nq) of the kernel the current dispatch selects, with each
// query's bound terms; rows quantized as the gate does.
struct Int8Scores {
  std::vector<float> scores;
  std::vector<screen::Int8Row> rows;
  std::vector<screen::Int8Query> queries;
  const char* name = "";
};

Int8Scores ScreenInt8(const std::vector<std::vector<float>>& keys,
                      const std::vector<std::vector<float>>& queries, int d,
                      const std::int32_t* idx = nullptr, int m_idx = -1) {
  const int stride = screen::Int8Stride(d);
  const int n = static_cast<int>(keys.size());
  const int nq = static_cast<int>(queries.size());
  Int8Scores out;
  std::vector<std::int8_t> k8(static_cast<std::size_t>(n) * stride, 99);
  std::vector<float> scales;
  std::vector<std::int32_t> sums;
  for (int t = 0; t < n; ++t) {
    out.rows.push_back(
        screen::ToInt8Row(keys[t].data(), d, k8.data() + static_cast<std::ptrdiff_t>(t) * stride));
    scales.push_back(out.rows.back().scale);
    sums.push_back(out.rows.back().sum);
  }
  std::vector<std::uint8_t> q8(static_cast<std::size_t>(nq) * stride, 7);
  std::vector<const std::uint8_t*> qp;
  std::vector<float> qs;
  for (int j = 0; j < nq; ++j) {
    std::uint8_t* u = q8.data() + static_cast<std::ptrdiff_t>(j) * stride;
    out.queries.push_back(screen::ToInt8Query(queries[j].data(), d, u));
    qp.push_back(u);
    qs.push_back(out.queries.back().scale);
  }
  const int m = idx != nullptr ? m_idx : n;
  out.scores.assign(static_cast<std::size_t>(m) * nq, std::nanf(""));
  const screen::Int8Kernel kernel = screen::ActiveInt8Kernel();
  out.name = kernel.name;
  kernel.block(k8.data(), d, scales.data(), sums.data(), idx, m,
               screen::Int8Queries{qp.data(), qs.data(), nq, 0}, out.scores.data());
  return out;
}

void ExpectInt8KernelWithinItsBound() {
  // Keys whose quantization residue lines up with the key (one value at level 127, the
  // rest 0.49 of a step below it, so every residue points against its value), queries the keys themselves,
  // other keys, or fresh directions; a zero key, a subnormal one, one far from unit norm. Every screened
  // score must lie within the bound of the exact (double) score, and for the aligned pairs the gap must reach
  // a real share of it: the bound is needed, and not vacuous.
  std::mt19937_64 rng(12);
  for (int d : {1024, 33, 7, 64, 65}) {
    for (int nq : {1, 2, 3, 4, 5, 16}) {
      SCOPED_TRACE(::testing::Message() << "d " << d << " nq " << nq);
      std::vector<std::vector<float>> keys;
      for (int t = 0; t < 13; ++t) {
        std::vector<float> k(d);
        const float step = std::ldexp(1.0f, -10 - static_cast<int>(rng() % 3));
        for (int i = 0; i < d; ++i)
          k[i] = (i == 0 ? 127.0f : 126.51f) * step * (rng() % 2 == 0 ? 1.0f : -1.0f);
        if (t == 4) k = GaussianUnit(rng, d);
        if (t == 5) std::fill(k.begin(), k.end(), 0.0f);
        if (t == 6)
          for (float& v : k) v = std::copysign(1e-39f, v);
        if (t == 7)
          for (float& v : k) v *= 900.0f;
        keys.push_back(k);
      }
      std::vector<std::vector<float>> queries;
      for (int j = 0; j < nq; ++j) {
        std::vector<float> q = keys[j == 0 ? 0 : rng() % keys.size()];
        if (j == 2) q = GaussianUnit(rng, d);
        queries.push_back(q);
      }
      const Int8Scores got = ScreenInt8(keys, queries, d);
      double worst = 0.0;  // gap / bound over the aligned pairs
      for (std::size_t t = 0; t < keys.size(); ++t) {
        for (int j = 0; j < nq; ++j) {
          double exact = 0.0;
          for (int i = 0; i < d; ++i) exact += static_cast<double>(keys[t][i]) * queries[j][i];
          const screen::Int8Query& iq = got.queries[static_cast<std::size_t>(j)];
          const SimilarityGate::Int8Bound b = SimilarityGate::Int8ScreenBound(
              d, screen::NormUp(queries[j].data(), d), iq.scale, iq.qnorm, iq.residue);
          const double bound = static_cast<double>(b.a) * screen::NormUp(keys[t].data(), d) +
                               static_cast<double>(b.b) * got.rows[t].residue +
                               SimilarityGate::kScreenAbsSlack;
          const double gap = std::fabs(exact - got.scores[t * nq + j]);
          ASSERT_LE(gap, bound) << got.name << " row " << t << " query " << j;
          if (t == 0 && queries[j] == keys[0]) worst = std::max(worst, gap / bound);
        }
      }
      EXPECT_GT(worst, 0.5) << got.name;
    }
  }
}

TEST(GateInt8, QuantizationLevelsSumsAndResidues) {
  std::mt19937_64 rng(31);
  for (int d : {1, 7, 63, 64, 65, 1024}) {
    for (int rep = 0; rep < 20; ++rep) {
      std::vector<float> x = GaussianUnit(rng, d);
      if (rep == 1) std::fill(x.begin(), x.end(), 0.0f);
      if (rep == 2)
        for (float& v : x) v *= 1e-38f;
      const int stride = screen::Int8Stride(d);
      ASSERT_EQ(stride % 64, 0);
      ASSERT_GE(stride, d);
      std::vector<std::int8_t> k8(stride, 55);
      const screen::Int8Row row = screen::ToInt8Row(x.data(), d, k8.data());
      std::vector<std::uint8_t> q8(stride, 3);
      const screen::Int8Query q = screen::ToInt8Query(x.data(), d, q8.data());
      EXPECT_EQ(row.scale, q.scale);
      std::int64_t sum = 0;
      double res = 0.0, qsq = 0.0;
      for (int i = 0; i < stride; ++i) {
        if (i >= d) {
          EXPECT_EQ(k8[i], 0);
          EXPECT_EQ(q8[i], 128);
          continue;
        }
        ASSERT_GE(k8[i], -127);
        EXPECT_EQ(static_cast<int>(q8[i]) - 128, k8[i]);
        sum += k8[i];
        qsq += static_cast<double>(k8[i]) * k8[i];
        const double e = static_cast<double>(x[i]) - static_cast<double>(row.scale) * k8[i];
        EXPECT_LE(std::fabs(e), static_cast<double>(row.scale) * 0.5000001 + 1e-45);  // nearest level
        res += e * e;
      }
      EXPECT_EQ(row.sum, sum);
      EXPECT_GE(static_cast<double>(row.residue), std::sqrt(res));
      EXPECT_LE(static_cast<double>(row.residue), std::sqrt(res) * 1.0001 + 1e-44);
      EXPECT_GE(static_cast<double>(q.qnorm), std::sqrt(qsq));
      EXPECT_EQ(q.residue, row.residue);
    }
  }
}

TEST(GateInt8, VnniAndPortableKernelsAgreeBitwise) {
  // Both kernels sum the same integers exactly and round the same two float products, so
  // every score is the same bits, for any row subset (idx) and query count; both equal the
  // integer definition (s_z·s_k)·float(Σ q_z q_k).
  std::mt19937_64 rng(32);
  for (int d : {1, 7, 64, 65, 130, 1024}) {
    std::vector<std::vector<float>> keys;
    for (int t = 0; t < 37; ++t) keys.push_back(GaussianUnit(rng, d));
    std::vector<std::int32_t> idx;
    for (int t = 36; t >= 0; t -= 1 + static_cast<int>(rng() % 3)) idx.push_back(t);
    for (int nq : {1, 2, 3, 4, 5, 7, 16}) {
      SCOPED_TRACE(::testing::Message() << "d " << d << " nq " << nq);
      std::vector<std::vector<float>> queries;
      for (int j = 0; j < nq; ++j) queries.push_back(GaussianUnit(rng, d));
      for (bool sub : {false, true}) {
        const std::int32_t* ip = sub ? idx.data() : nullptr;
        const int m = sub ? static_cast<int>(idx.size()) : -1;
        screen::SetScreenPath(screen::ScreenPath::kPortable);
        const Int8Scores portable = ScreenInt8(keys, queries, d, ip, m);
        screen::SetScreenPath(screen::ScreenPath::kAuto);
        const Int8Scores fast = ScreenInt8(keys, queries, d, ip, m);
        ASSERT_EQ(portable.scores.size(), fast.scores.size());
        const int rows = sub ? m : static_cast<int>(keys.size());
        for (int t = 0; t < rows; ++t) {
          const int r = sub ? idx[t] : t;
          std::vector<std::int8_t> kq(screen::Int8Stride(d));
          std::vector<std::uint8_t> qq(screen::Int8Stride(d));
          screen::ToInt8Row(keys[r].data(), d, kq.data());
          for (int j = 0; j < nq; ++j) {
            screen::ToInt8Query(queries[j].data(), d, qq.data());
            std::int64_t dot = 0;
            for (int i = 0; i < d; ++i) {
              dot += static_cast<std::int64_t>(static_cast<int>(qq[i]) - 128) * kq[i];
            }
            const float want = (fast.queries[j].scale * fast.rows[r].scale) * static_cast<float>(dot);
            const float a = portable.scores[static_cast<std::size_t>(t) * nq + j];
            const float b = fast.scores[static_cast<std::size_t>(t) * nq + j];
            ASSERT_EQ(std::memcmp(&a, &want, sizeof a), 0)
                << "portable row " << t << " query " << j << " sub " << sub;
            ASSERT_EQ(std::memcmp(&b, &want, sizeof b), 0) << fast.name << " row " << t << " query " << j;
          }
        }
      }
    }
  }
  std::printf("[ info ] int8 kernels: %s (VNNI on this CPU: %s)\n", screen::ActiveInt8Kernel().name,
              screen::CpuHasInt8Dot() ? "yes" : "no");
}

TEST(GateInt8, BoundNarrowEnoughToScreen) {
  // For unit Gaussian vectors at D = 1024 the bound is about 0.015 (twice the bf16 dot's
  // 0.008): wide enough to be proven, narrow enough to drop nearly every row of a scan.
  std::mt19937_64 rng(33);
  const int d = 1024;
  double worst = 0.0;
  for (int rep = 0; rep < 50; ++rep) {
    const std::vector<float> k = GaussianUnit(rng, d);
    const std::vector<float> z = GaussianUnit(rng, d);
    std::vector<std::int8_t> k8(screen::Int8Stride(d));
    std::vector<std::uint8_t> q8(screen::Int8Stride(d));
    const screen::Int8Row row = screen::ToInt8Row(k.data(), d, k8.data());
    const screen::Int8Query q = screen::ToInt8Query(z.data(), d, q8.data());
    const auto b =
        SimilarityGate::Int8ScreenBound(d, screen::NormUp(z.data(), d), q.scale, q.qnorm, q.residue);
    worst = std::max(worst, static_cast<double>(b.a) * screen::NormUp(k.data(), d) +
                                static_cast<double>(b.b) * row.residue);
  }
  EXPECT_LT(worst, 0.03);
  EXPECT_GT(worst, SimilarityGate::ScreenErrorFactorBf16Dot(d));
  EXPECT_TRUE(std::isinf(SimilarityGate::Int8ScreenBound(screen::kInt8MaxDim + 1, 1, 1, 1, 1).a));
  // Above kInt8MaxDim a gate asked for int8 keeps the bf16 screen.
  SimilarityGate wide(screen::kInt8MaxDim + 1);
  wide.SetScreenFormat(ScreenFormat::kInt8);
  EXPECT_FALSE(wide.int8_screen());
  SimilarityGate narrow(64);
  narrow.SetScreenFormat(ScreenFormat::kInt8);
  EXPECT_TRUE(narrow.int8_screen());
}

// A value whose bf16 rounding errs by almost the full bound 2^-8·|x|: significand
// 1 + 0x7FFF·2^-23 rounds down to 1 (relative error just under 2^-8).
float WorstRelativeBf16(int exponent, bool negative) {
  const float x = std::ldexp(1.0f + 32767.0f / 8388608.0f, exponent);
  return negative ? -x : x;
}

TEST_P(GateDispatchTest, ScreenKernelWithinItsBoundAndTight) {
  // Keys and queries whose every value rounds by almost 2^-8 toward zero, with the query's
  // signs matching the key's: every rounding error adds up. Against the double-precision
  // reference the screened score must stay within the kernel's bound, and for the bf16 dot
  // (both operands rounded) the gap must exceed the key-only bound: the wider bound is
  // needed, not merely safe. The int8 variants check the int8 kernel's bound instead.
  if (GetParam().format == ScreenFormat::kInt8) {
    ExpectInt8KernelWithinItsBound();
    return;
  }
  std::mt19937_64 rng(11);
  for (int d : {1024, 33, 7, 64}) {
    for (int nq : {1, 2, 3, 4, 5, 16}) {
      SCOPED_TRACE(::testing::Message() << "d " << d << " nq " << nq);
      std::vector<std::vector<float>> keys;
      std::vector<std::vector<float>> queries;
      for (int t = 0; t < 13; ++t) {
        std::vector<float> k(d);
        for (int i = 0; i < d; ++i) k[i] = WorstRelativeBf16(-6 - static_cast<int>(rng() % 3), rng() % 2 == 0);
        if (t == 5) {
          for (float& v : k) v = std::copysign(1e-39f, v);  // subnormal: flushed by vdpbf16ps
        }
        keys.push_back(k);
      }
      for (int j = 0; j < nq; ++j) {
        // Query 0 is key 0 itself (Cauchy–Schwarz is tight); others other keys (the
        // subnormal one among them), other magnitudes, or a fresh direction.
        std::vector<float> q = keys[j == 0 ? 0 : rng() % keys.size()];
        if (j % 2 == 1) {
          for (float& v : q) v = WorstRelativeBf16(-5, v < 0);  // other magnitudes, same signs
        }
        if (j == 2) q = GaussianUnit(rng, d);
        queries.push_back(q);
      }
      screen::BlockedKernel used;
      const std::vector<float> got =
          BlockedScores(keys, queries, d, GetParam().kernel == GateKernel::kLegacy, &used);
      const float factor = used.bf16_queries ? SimilarityGate::ScreenErrorFactorBf16Dot(d)
                                             : SimilarityGate::ScreenErrorFactor(d);
      const float slack = used.bf16_queries ? SimilarityGate::ScreenAbsSlackBf16Dot(d)
                                            : SimilarityGate::kScreenAbsSlack;
      double worst_ratio = 0.0;  // gap / (‖k‖‖q‖), over pairs away from the subnormals
      for (std::size_t t = 0; t < keys.size(); ++t) {
        for (int j = 0; j < nq; ++j) {
          double exact = 0, nk = 0, nqq = 0;
          for (int i = 0; i < d; ++i) {
            exact += static_cast<double>(keys[t][i]) * queries[j][i];
            nk += static_cast<double>(keys[t][i]) * keys[t][i];
            nqq += static_cast<double>(queries[j][i]) * queries[j][i];
          }
          const double norms = std::sqrt(nk) * std::sqrt(nqq);
          const double gap = std::fabs(exact - got[t * nq + j]);
          ASSERT_LE(gap, factor * norms + slack) << used.name << " row " << t << " query " << j;
          if (norms > 1e-20) worst_ratio = std::max(worst_ratio, gap / norms);
        }
      }
      // Aligned errors reach most of the rounding term of the bound: 2·2^-8 with both
      // operands rounded, 2^-8 with the key alone.
      const double rounding = used.bf16_queries ? 2.0 / 256.0 : 1.0 / 256.0;
      EXPECT_GT(worst_ratio, 0.9 * rounding) << used.name;
      EXPECT_LE(worst_ratio, factor) << used.name;
    }
  }
}

TEST(GateDispatch, PathsSelectTheExpectedKernels) {
  screen::SetScreenPath(screen::ScreenPath::kBaseline);
  EXPECT_FALSE(screen::ActiveBlockedKernel(16).bf16_queries);
  EXPECT_EQ(std::string(screen::ActiveBlockedKernel(16).name), "portable baseline");
  screen::SetScreenPath(screen::ScreenPath::kPortable);
  EXPECT_FALSE(screen::ActiveBlockedKernel(16).bf16_queries);
  screen::SetScreenPath(screen::ScreenPath::kBf16);
  EXPECT_EQ(screen::ActiveBlockedKernel(1).bf16_queries, screen::CpuHasBf16Dot());
  screen::SetScreenPath(screen::ScreenPath::kAuto);
  EXPECT_FALSE(screen::ActiveBlockedKernel(1).bf16_queries);  // memory-bound: portable
  EXPECT_EQ(screen::ActiveBlockedKernel(16).bf16_queries, screen::CpuHasBf16Dot());
  std::printf("[ info ] this CPU: bf16 dot %s; kAuto at 16 queries: %s\n",
              screen::CpuHasBf16Dot() ? "yes" : "no", screen::ActiveBlockedKernel(16).name);
}

TEST(GateDispatch, Bf16DotBoundInClosedForm) {
  // 2·2^-8 + 2^-16 + γ_1024·(1 + (1 + 2^-8)²) + 4u, ×1.001 ≈ 0.00796; the absolute slack
  // is negligible next to any score of unit vectors.
  const float c = SimilarityGate::ScreenErrorFactorBf16Dot(1024);
  EXPECT_GT(c, 2.0f / 256.0f);
  EXPECT_LT(c, 0.0080f);
  EXPECT_GT(c, SimilarityGate::ScreenErrorFactor(1024));
  EXPECT_LT(SimilarityGate::ScreenAbsSlackBf16Dot(1024), 1e-29f);
  EXPECT_GT(SimilarityGate::ScreenAbsSlackBf16Dot(1024), 0.0f);
  EXPECT_TRUE(std::isinf(SimilarityGate::ScreenErrorFactorBf16Dot(0)));
  EXPECT_TRUE(std::isinf(SimilarityGate::ScreenErrorFactorBf16Dot(200000)));
}

}  // namespace
}  // namespace traceflow::bank
