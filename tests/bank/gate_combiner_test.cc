// GateCombiner: concurrent searches through it return exactly what direct single searches
// return, whatever batches they were grouped into, and a bad query fails alone.

#include "bank/gate_combiner.h"

#include <gtest/gtest.h>

#include <atomic>
#include <limits>
#include <random>
#include <thread>
#include <vector>

#include "tests/support/random_traces.h"

namespace traceflow::bank {
namespace {

using testing_support::UnitVector;

// n rows per outcome in traces of 10, 4 tasks, progress cycling over the trace.
SimilarityGate MakeGate(std::mt19937_64& rng, int n, int d) {
  SimilarityGate gate(d);
  for (Outcome o : {Outcome::kSuccess, Outcome::kFailure}) {
    gate.Reserve(o, n);
    for (int r = 0; r < n; ++r) {
      AnchorRef a;
      a.trace_id = r / 10 + (o == Outcome::kFailure ? 100000 : 0);
      a.step = 5 * (r % 10);
      a.progress = static_cast<float>(r % 10) / 9.0f;
      a.task_id = (r / 10) % 4;
      a.round = (r / 10) % 2;
      const std::vector<float> k = UnitVector(rng, d);
      EXPECT_TRUE(gate.Append(o, k.data(), d, a).ok());
    }
  }
  return gate;
}

TEST(GateCombinerTest, LoneSearchesRunAloneAndEqualDirectCalls) {
  std::mt19937_64 rng(1);
  const SimilarityGate gate = MakeGate(rng, 500, 32);
  GateCombiner combiner(2, 4);
  for (int i = 0; i < 20; ++i) {
    const std::vector<float> q = UnitVector(rng, 32);
    auto got = combiner.SearchSuccess(gate, q.data(), 32, 8, {});
    ASSERT_TRUE(got.ok());
    EXPECT_EQ(*got, *gate.SearchSuccess(q.data(), 32, 8, {}));
    const std::optional<ProgressBand> band = ProgressBand{0.5f, 0.2f};
    auto fail = combiner.SearchFailure(gate, q.data(), 32, 5, {}, band);
    ASSERT_TRUE(fail.ok());
    EXPECT_EQ(*fail, *gate.SearchFailure(q.data(), 32, 5, {}, band));
  }
  const CombinerStats s = combiner.stats();
  EXPECT_EQ(s.searches, 40u);
  EXPECT_EQ(s.batches, 40u);  // nothing overlapped: every search ran alone
  EXPECT_EQ(s.batched_searches, 0u);
  EXPECT_EQ(s.largest_batch, 1u);
}

TEST(GateCombinerTest, ConcurrentMixedSearchesEqualDirectCallsAndDoBatch) {
  constexpr int kDim = 64;
  constexpr int kThreads = 12;
  constexpr int kPerThread = 40;
  std::mt19937_64 rng(7);
  const SimilarityGate gate = MakeGate(rng, 6000, kDim);
  // Filters shared by the threads, so that some searches are compatible and some are not.
  const std::vector<std::int64_t> task1 = {1};
  const std::vector<std::int64_t> task2 = {2, 3};
  const std::vector<std::int64_t> excluded = {5, 17};
  std::vector<GateFilter> filters(4);
  filters[1].task_ids = task1;
  filters[2].task_ids = task2;
  filters[2].as_of_round = 0;
  filters[3].exclude_trace_ids = excluded;

  struct Query {
    std::vector<float> z;
    bool success;
    int k;
    int filter;
    std::optional<ProgressBand> band;
  };
  std::vector<std::vector<Query>> work(kThreads);
  for (auto& w : work) {
    for (int i = 0; i < kPerThread; ++i) {
      Query q{UnitVector(rng, kDim), rng() % 3 != 0, rng() % 2 == 0 ? 16 : 8, static_cast<int>(rng() % 4), std::nullopt};
      if (!q.success && rng() % 2 == 0) q.band = ProgressBand{static_cast<float>(rng() % 10) / 9.0f, 0.15f};
      w.push_back(std::move(q));
    }
  }
  GateCombiner combiner(1, 4);  // one slot: concurrent searches must queue and combine
  std::atomic<int> mismatches{0};
  std::atomic<int> errors{0};
  std::vector<std::thread> threads;
  for (int t = 0; t < kThreads; ++t) {
    threads.emplace_back([&, t] {
      for (const Query& q : work[static_cast<std::size_t>(t)]) {
        const GateFilter& f = filters[static_cast<std::size_t>(q.filter)];
        auto got = q.success ? combiner.SearchSuccess(gate, q.z.data(), kDim, q.k, f)
                             : combiner.SearchFailure(gate, q.z.data(), kDim, q.k, f, q.band);
        auto want = q.success ? gate.SearchSuccess(q.z.data(), kDim, q.k, f)
                              : gate.SearchFailure(q.z.data(), kDim, q.k, f, q.band);
        if (!got.ok() || !want.ok()) {
          ++errors;
        } else if (*got != *want) {  // bitwise: GateHit == compares the floats exactly
          ++mismatches;
        }
      }
    });
  }
  for (auto& th : threads) th.join();
  EXPECT_EQ(errors.load(), 0);
  EXPECT_EQ(mismatches.load(), 0);
  const CombinerStats s = combiner.stats();
  EXPECT_EQ(s.searches, static_cast<std::uint64_t>(kThreads * kPerThread));
  EXPECT_LT(s.batches, s.searches);  // 12 threads on one slot: passes were shared
  EXPECT_GT(s.batched_searches, 0u);
  EXPECT_LE(s.largest_batch, 4u);
  EXPECT_GE(s.largest_batch, 2u);
}

TEST(GateCombinerTest, ABadQueryFailsAloneInsideABatch) {
  constexpr int kDim = 256;
  std::mt19937_64 rng(11);
  const SimilarityGate gate = MakeGate(rng, 20000, kDim);
  GateCombiner combiner(1, 16);
  std::vector<std::vector<float>> good;
  for (int i = 0; i < 6; ++i) good.push_back(UnitVector(rng, kDim));
  std::vector<float> bad = UnitVector(rng, kDim);
  bad[3] = std::numeric_limits<float>::quiet_NaN();
  // Rounds of: one search holding the only slot, then several queued behind it that the
  // next leader runs together (bad one included). At least 5 rounds, and more (up to 40)
  // until a batch has formed: on a loaded machine the threads may not have queued in time.
  for (int round = 0; round < 40 && (round < 5 || combiner.stats().largest_batch < 2); ++round) {
    std::vector<Result<std::vector<GateHit>>> results(good.size(), Status::Internal("not run"));
    Result<std::vector<GateHit>> bad_result = Status::Internal("not run");
    std::vector<std::thread> threads;
    threads.emplace_back([&] { results[0] = combiner.SearchSuccess(gate, good[0].data(), kDim, 16, {}); });
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
    for (std::size_t i = 1; i < good.size(); ++i) {
      threads.emplace_back([&, i] { results[i] = combiner.SearchSuccess(gate, good[i].data(), kDim, 16, {}); });
    }
    threads.emplace_back([&] { bad_result = combiner.SearchSuccess(gate, bad.data(), kDim, 16, {}); });
    for (auto& th : threads) th.join();
    EXPECT_EQ(bad_result.status().code(), StatusCode::kInvalidArgument) << bad_result.status().ToString();
    for (std::size_t i = 0; i < good.size(); ++i) {
      ASSERT_TRUE(results[i].ok()) << results[i].status().ToString();
      EXPECT_EQ(*results[i], *gate.SearchSuccess(good[i].data(), kDim, 16, {}));
    }
  }
  EXPECT_GE(combiner.stats().largest_batch, 2u);  // the queued searches did share passes
}

TEST(GateCombinerTest, ASearchPastItsDeadlineIsNeverRun) {
  constexpr int kDim = 256;
  std::mt19937_64 rng(13);
  const SimilarityGate gate = MakeGate(rng, 30000, kDim);
  GateCombiner combiner(1, 4);
  const std::vector<float> q = UnitVector(rng, kDim);
  for (int round = 0; round < 3; ++round) {
    // One search holds the only slot; a second comes with a deadline already past, a third
    // with none.
    Result<std::vector<GateHit>> first = Status::Internal("not run"), late = first, patient = first;
    std::thread holder([&] { first = combiner.SearchSuccess(gate, q.data(), kDim, 16, {}); });
    std::this_thread::sleep_for(std::chrono::microseconds(300));
    // Already past: refused whether it finds the slot taken (queued, then dropped by the
    // next leader or on promotion) or free.
    const auto past = std::chrono::steady_clock::now() - std::chrono::microseconds(1);
    std::thread hurried([&] { late = combiner.SearchSuccess(gate, q.data(), kDim, 16, {}, past); });
    std::thread waiting([&] { patient = combiner.SearchSuccess(gate, q.data(), kDim, 16, {}); });
    holder.join();
    hurried.join();
    waiting.join();
    const auto want = gate.SearchSuccess(q.data(), kDim, 16, {});
    ASSERT_TRUE(first.ok() && patient.ok());
    EXPECT_EQ(*first, *want);
    EXPECT_EQ(*patient, *want);
    EXPECT_EQ(late.status().code(), StatusCode::kDeadlineExceeded) << late.status().ToString();
  }
  EXPECT_EQ(combiner.stats().expired, 3u);
}

}  // namespace
}  // namespace traceflow::bank
