// TraceCache: the per-step data of recently used traces (every step's key, progress and
// action), loaded from the TraceStore on demand and kept under a byte budget (LRU), so
// that progress tracking and window extraction never hold the whole bank in memory.
//
// Thread safety: every method may be called from several threads at once. Entries are
// shared_ptr<const ...>: a caller that holds one keeps it valid after eviction.
#pragma once

#include <cstddef>
#include <cstdint>
#include <list>
#include <memory>
#include <mutex>
#include <unordered_map>
#include <vector>

#include "bank/progress_tracker.h"
#include "bank/trace_store.h"
#include "common/status.h"

namespace traceflow::bank {

// One trace's arrays, owned, plus the TraceSteps view over them.
struct CachedTrace {
  std::vector<float> keys;      // L × key_dim
  std::vector<float> progress;  // L
  std::vector<float> actions;   // L × action_dim
  TraceSteps steps;             // views into the vectors above
  std::size_t bytes() const { return (keys.size() + progress.size() + actions.size()) * sizeof(float); }
};

class TraceCache {
 public:
  // `store` must outlive the cache. `budget_bytes` bounds the bytes of cached arrays; a
  // single trace larger than the budget is still returned (and dropped at the next load).
  TraceCache(const TraceStore* store, std::size_t budget_bytes);

  // The trace, from memory or loaded from the store; NOT_FOUND if the store has no such
  // trace, DATA_LOSS if its steps are not whole.
  Result<std::shared_ptr<const CachedTrace>> Get(std::int64_t trace_id);

  // Warming: loads the trace if it is not cached and fits in the budget without evicting
  // anything (it then enters as the least recently used entry, so traces in real use keep
  // priority). True when the trace is cached afterwards, false when the cache is full.
  Result<bool> Prefetch(std::int64_t trace_id);

  // Drops every entry (e.g. after the store changed under the cache).
  void Clear();

  // Bytes held now, and the number of loads from the store so far.
  std::size_t bytes() const;
  std::int64_t loads() const;

 private:
  using Lru = std::list<std::int64_t>;
  // Reads a trace from the store (no lock held).
  Result<std::shared_ptr<CachedTrace>> Load(std::int64_t trace_id) const;
  struct Entry {
    std::shared_ptr<const CachedTrace> trace;
    Lru::iterator position;
  };

  const TraceStore* store_;
  const std::size_t budget_bytes_;
  mutable std::mutex mu_;
  std::unordered_map<std::int64_t, Entry> entries_;
  Lru lru_;  // most recently used first
  std::size_t bytes_ = 0;
  std::int64_t loads_ = 0;
};

}  // namespace traceflow::bank
