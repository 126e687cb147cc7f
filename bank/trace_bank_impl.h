// TraceBank's private state (banks, sessions, the cache warmer) and the helpers its source
// files share: trace_bank.cc (opening, banks, import, rounds, pins, forks, backup),
// trace_bank_retrieve.cc (sessions and retrieval), trace_bank_stacking.cc (recording and
// stacking), trace_bank_verify.cc (Verify); the helpers' bodies are in trace_bank_impl.cc.
// Not a public header: include it only from those files.
#pragma once

#include <chrono>
#include <condition_variable>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <random>
#include <shared_mutex>
#include <thread>
#include <unordered_map>
#include <unordered_set>
#include <utility>
#include <vector>

#include "bank/trace_bank.h"
#include "bank/trace_cache.h"

namespace traceflow::bank {

using Clock = std::chrono::steady_clock;

// One bank's in-memory state. The gate is appended to under an exclusive lock and searched
// under shared locks.
struct BankState {
  BankState(BankInfo bank_info, bool screening, ScreenFormat format)
      : info(std::move(bank_info)), gate(info.key_dim) {
    gate.SetScreening(screening);
    gate.SetScreenFormat(format);
  }
  const BankInfo info;  // as loaded; pinned_round lives in `pinned_round` below
  mutable std::shared_mutex mu;
  SimilarityGate gate;
  std::int64_t latest_round = 0;
  std::optional<std::int64_t> pinned_round;   // guarded by mu
  std::shared_ptr<const RetrievalHead> head;  // null: tokens only
  std::mutex stack_mu;                        // one StackRound of this bank at a time
  // The traces whose anchors are in the gate (guarded by mu): appending is idempotent, so a
  // replica's sync and this process's own writes may both append a new round.
  std::unordered_set<std::int64_t> traces_in_gate;
  // The store's version of this bank at the last sync (guarded by sync_mu of the engine).
  std::optional<TraceStore::BankVersion> synced_version;

  // The round a new session or a stateless request without a round sees.
  std::int64_t ServingRound() const {
    std::shared_lock lock(mu);
    return pinned_round.value_or(latest_round);
  }
};

struct Session {
  std::mutex mu;  // one request of a session at a time
  SessionInfo info;
  ProgressTracker tracker;
  std::optional<HeadInputHistory> history;  // T-input heads fed one state per query
  Clock::time_point last_used;
};

struct TraceBank::Impl {
  TraceBankOptions options;
  std::unique_ptr<TraceStore> store;
  std::unique_ptr<TraceCache> cache;
  std::unique_ptr<GateCombiner> combiner;  // null: searches run one by one

  mutable std::shared_mutex banks_mu;
  std::map<std::string, std::shared_ptr<BankState>> banks;

  mutable std::mutex sessions_mu;
  std::unordered_map<std::uint64_t, std::shared_ptr<Session>> sessions;
  std::mt19937_64 session_ids{std::random_device{}()};
  Clock::time_point last_sweep = Clock::now();

  mutable std::mutex tasks_mu;
  std::unordered_map<std::string, std::int64_t> task_ids;  // names seen; ids never change

  std::shared_ptr<BankState> FindBank(const std::string& name) const {
    std::shared_lock lock(banks_mu);
    auto it = banks.find(name);
    return it == banks.end() ? nullptr : it->second;
  }

  Result<std::shared_ptr<BankState>> RequireBank(const std::string& name) const {
    auto bank = FindBank(name);
    if (bank == nullptr) return Status::NotFound("no bank named '" + name + "'");
    return bank;
  }

  // The id of a task, or nullopt when no trace has used it yet.
  Result<std::optional<std::int64_t>> LookupTask(const std::string& name);

  // Loads a bank's head from its registered path; null (and a warning) when unavailable.
  std::shared_ptr<const RetrievalHead> LoadHead(const BankInfo& info);

  // Builds a bank's in-memory state from the store.
  Result<std::shared_ptr<BankState>> LoadBank(const BankInfo& info);

  // ---- cache warming (options.warm_trace_cache): a low-priority thread loads traces
  // while the cache has room, after Open and after anchors are appended, so that the first
  // queries that meet a trace do not wait for its read.
  std::mutex warm_mu;
  std::condition_variable warm_cv;
  bool warm_pending = false;  // guarded by warm_mu
  bool warm_stop = false;     // guarded by warm_mu
  std::thread warmer;         // joined in ~Impl, before the cache and store go

  // ---- replicas (options.store_sync_interval_ms): a thread re-reads the store's bank
  // versions and loads what another server committed (SyncFromStore).
  std::mutex sync_mu;            // one sync at a time
  std::mutex watch_mu;
  std::condition_variable watch_cv;
  bool watch_stop = false;       // guarded by watch_mu
  std::thread watcher;           // joined in ~Impl

  void WatchLoop();
  Status SyncFromStore();

  ~Impl() {
    if (watcher.joinable()) {
      {
        std::lock_guard lock(watch_mu);
        watch_stop = true;
      }
      watch_cv.notify_one();
      watcher.join();
    }
    if (!warmer.joinable()) return;
    {
      std::lock_guard lock(warm_mu);
      warm_stop = true;
    }
    warm_cv.notify_one();
    warmer.join();
  }

  void RequestWarm() {
    if (!warmer.joinable()) return;
    {
      std::lock_guard lock(warm_mu);
      warm_pending = true;
    }
    warm_cv.notify_one();
  }

  std::vector<std::int64_t> AllTraceIds() const;

  void WarmLoop();

  // Appends the anchors of freshly written traces to the bank's gate, then wakes the warmer.
  Status AppendAnchors(BankState& bank, const std::vector<std::int64_t>& trace_ids) {
    const Status s = AppendToGate(bank, trace_ids);
    RequestWarm();
    return s;
  }

  Status AppendToGate(BankState& bank, const std::vector<std::int64_t>& trace_ids);

  // Keys traces that came with head inputs only.
  Status KeyWithHead(const BankState& bank, std::vector<TraceData>& traces);

  // Drops sessions idle for longer than the TTL; call with sessions_mu held.
  void SweepLocked(Clock::time_point now);

  // The episodes of the sessions open now (after a sweep): a recording episode outside it
  // is unfinished.
  std::unordered_set<std::int64_t> RecordingEpisodes();

  Result<std::shared_ptr<Session>> FindSession(std::uint64_t id);

  // Resolves the query token of a request (SPEC §8); may push one state into the
  // session's T-input history.
  Result<std::vector<float>> ResolveToken(const BankState& bank, const RetrieveRequest& r, Session* session);
};

}  // namespace traceflow::bank
