// TraceCache: loads on demand under a byte budget (LRU), and Prefetch fills free room
// without ever evicting a trace.

#include "bank/trace_cache.h"

#include <random>

#include <gtest/gtest.h>

#include "bank/trace_store.h"
#include "tests/support/random_traces.h"
#include "tests/support/temp_dir.h"

namespace traceflow::bank {
namespace {

constexpr int kKeyDim = 8;
constexpr int kActionDim = 2;
constexpr int kLength = 20;
// Bytes one cached trace holds: keys, progress and actions of every step.
constexpr std::size_t kTraceBytes = kLength * (kKeyDim + 1 + kActionDim) * sizeof(float);

class TraceCacheTest : public ::testing::Test {
 protected:
  void SetUp() override {
    auto store = TraceStore::Open(dir_.File("bank.db"), {});
    ASSERT_TRUE(store.ok()) << store.status().ToString();
    store_ = std::move(store).value();
    BankInfo info;
    info.name = "b";
    info.key_dim = kKeyDim;
    info.action_dim = kActionDim;
    ASSERT_TRUE(store_->CreateBank(info).ok());
    std::mt19937 rng(5);
    std::vector<TraceData> traces;
    for (int i = 0; i < 6; ++i) {
      traces.push_back(testing_support::RandomTrace(rng, "pick", Outcome::kSuccess, kLength, kKeyDim, kActionDim));
    }
    auto ids = store_->ImportTraces("b", traces);
    ASSERT_TRUE(ids.ok()) << ids.status().ToString();
    ids_ = *ids;
  }
  traceflow::testing::TempDir dir_;  // declared first: removed after the store is closed
  std::unique_ptr<TraceStore> store_;
  std::vector<std::int64_t> ids_;
};

TEST_F(TraceCacheTest, GetKeepsTheBudgetByEvictingTheLeastRecentlyUsed) {
  TraceCache cache(store_.get(), 3 * kTraceBytes);
  for (int i = 0; i < 3; ++i) ASSERT_TRUE(cache.Get(ids_[i]).ok());
  EXPECT_EQ(cache.bytes(), 3 * kTraceBytes);
  EXPECT_EQ(cache.loads(), 3);
  ASSERT_TRUE(cache.Get(ids_[0]).ok());  // hit: ids_[0] becomes the most recent
  EXPECT_EQ(cache.loads(), 3);
  ASSERT_TRUE(cache.Get(ids_[3]).ok());  // evicts ids_[1], the least recently used
  EXPECT_EQ(cache.bytes(), 3 * kTraceBytes);
  ASSERT_TRUE(cache.Get(ids_[0]).ok());
  EXPECT_EQ(cache.loads(), 4);
  ASSERT_TRUE(cache.Get(ids_[1]).ok());  // was evicted: loaded again
  EXPECT_EQ(cache.loads(), 5);
  auto t = cache.Get(ids_[2]);  // evicted by the reload of ids_[1]
  ASSERT_TRUE(t.ok());
  EXPECT_EQ((*t)->steps.length, kLength);
  EXPECT_EQ((*t)->steps.key_dim, kKeyDim);
  EXPECT_EQ(cache.loads(), 6);
  EXPECT_EQ(cache.Get(123456789).status().code(), StatusCode::kNotFound);
}

TEST_F(TraceCacheTest, PrefetchFillsFreeRoomAndNeverEvicts) {
  TraceCache cache(store_.get(), 3 * kTraceBytes + kTraceBytes / 2);
  ASSERT_TRUE(cache.Get(ids_[0]).ok());  // in real use
  auto r = cache.Prefetch(ids_[1]);
  ASSERT_TRUE(r.ok());
  EXPECT_TRUE(*r);
  EXPECT_TRUE(*cache.Prefetch(ids_[1]));  // already there: no load
  EXPECT_EQ(cache.loads(), 2);
  EXPECT_TRUE(*cache.Prefetch(ids_[2]));
  EXPECT_EQ(cache.bytes(), 3 * kTraceBytes);
  EXPECT_FALSE(*cache.Prefetch(ids_[3]));  // would not fit: refused, nothing evicted
  EXPECT_EQ(cache.bytes(), 3 * kTraceBytes);
  // Prefetched traces enter as least recently used: a new Get evicts the last prefetched
  // one, not the trace in real use, and every other trace is served from memory.
  ASSERT_TRUE(cache.Get(ids_[4]).ok());
  const std::int64_t loads = cache.loads();
  ASSERT_TRUE(cache.Get(ids_[0]).ok());
  ASSERT_TRUE(cache.Get(ids_[1]).ok());
  EXPECT_EQ(cache.loads(), loads);
  ASSERT_TRUE(cache.Get(ids_[2]).ok());  // the one evicted
  EXPECT_EQ(cache.loads(), loads + 1);
  EXPECT_EQ(cache.Prefetch(123456789).status().code(), StatusCode::kNotFound);
}

}  // namespace
}  // namespace traceflow::bank
