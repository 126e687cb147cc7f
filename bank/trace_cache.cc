#include "bank/trace_cache.h"

#include <iterator>
#include <utility>

namespace traceflow::bank {

TraceCache::TraceCache(const TraceStore* store, std::size_t budget_bytes)
    : store_(store), budget_bytes_(budget_bytes) {}

Result<std::shared_ptr<const CachedTrace>> TraceCache::Get(std::int64_t trace_id) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = entries_.find(trace_id);
    if (it != entries_.end()) {
      lru_.splice(lru_.begin(), lru_, it->second.position);
      return it->second.trace;
    }
  }
  // Load outside the lock: other sessions keep hitting the cache meanwhile. Two threads
  // may load the same trace at once; the second insert keeps the first copy.
  TF_ASSIGN_OR_RETURN(std::shared_ptr<CachedTrace> trace, Load(trace_id));

  std::lock_guard<std::mutex> lock(mu_);
  ++loads_;
  auto it = entries_.find(trace_id);
  if (it != entries_.end()) return it->second.trace;
  lru_.push_front(trace_id);
  bytes_ += trace->bytes();
  entries_.emplace(trace_id, Entry{trace, lru_.begin()});
  // Evict least recently used entries, never the one just loaded.
  while (bytes_ > budget_bytes_ && lru_.size() > 1) {
    const std::int64_t victim = lru_.back();
    auto v = entries_.find(victim);
    bytes_ -= v->second.trace->bytes();
    entries_.erase(v);
    lru_.pop_back();
  }
  return std::shared_ptr<const CachedTrace>(trace);
}

Result<bool> TraceCache::Prefetch(std::int64_t trace_id) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    if (entries_.count(trace_id) != 0) return true;
    if (bytes_ >= budget_bytes_) return false;
  }
  TF_ASSIGN_OR_RETURN(std::shared_ptr<CachedTrace> trace, Load(trace_id));
  std::lock_guard<std::mutex> lock(mu_);
  ++loads_;
  if (entries_.count(trace_id) != 0) return true;
  if (bytes_ + trace->bytes() > budget_bytes_) return false;
  lru_.push_back(trace_id);
  bytes_ += trace->bytes();
  entries_.emplace(trace_id, Entry{std::move(trace), std::prev(lru_.end())});
  return true;
}

Result<std::shared_ptr<CachedTrace>> TraceCache::Load(std::int64_t trace_id) const {
  TF_ASSIGN_OR_RETURN(StoredTrace stored, store_->ReadTrace(trace_id));
  auto trace = std::make_shared<CachedTrace>();
  trace->keys = std::move(stored.data.keys);
  trace->progress = std::move(stored.data.progress);
  trace->actions = std::move(stored.data.actions);
  const auto length = static_cast<std::int32_t>(stored.data.length);
  trace->steps.trace_id = trace_id;
  trace->steps.length = length;
  trace->steps.key_dim = length > 0 ? static_cast<std::int32_t>(trace->keys.size() / length) : 0;
  trace->steps.keys = trace->keys.data();
  trace->steps.progress = trace->progress.data();
  trace->steps.action_dim = length > 0 ? static_cast<std::int32_t>(trace->actions.size() / length) : 0;
  trace->steps.actions = trace->actions.data();
  return trace;
}

void TraceCache::Clear() {
  std::lock_guard<std::mutex> lock(mu_);
  entries_.clear();
  lru_.clear();
  bytes_ = 0;
}

std::size_t TraceCache::bytes() const {
  std::lock_guard<std::mutex> lock(mu_);
  return bytes_;
}

std::int64_t TraceCache::loads() const {
  std::lock_guard<std::mutex> lock(mu_);
  return loads_;
}

}  // namespace traceflow::bank
