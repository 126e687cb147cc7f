// GateCombiner: coalesces concurrent searches of one SimilarityGate into batched searches
// (flat combining). A search that finds a free slot (fewer than max_parallel batches
// running) runs at once, alone, exactly as a direct call would: no latency is added when
// the server is not busy. When every slot is busy, searches queue; the first queued one to
// get a slot becomes the leader and runs, in one batched pass over the keys, every queued
// search compatible with its own (same gate, outcome, dim, k and filter), up to max_batch;
// the others wait and receive their results. Batched results are bitwise equal to single
// searches (SimilarityGate), so combining changes timing only, never a result.
//
// Under load this turns "one pass over the keys per query" into one pass per batch: the
// saturation throughput rises, and queued queries finish sooner than they would one by one.
//
// Thread safety: every method may be called concurrently. The gate must stay alive and
// unmodified while any search on it is in flight (callers hold the bank's shared lock).
#pragma once

#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <mutex>
#include <optional>
#include <vector>

#include "bank/similarity_gate.h"
#include "common/status.h"

namespace traceflow::bank {

struct CombinerStats {
  std::uint64_t searches = 0;        // searches that went through the combiner
  std::uint64_t batches = 0;         // passes run (a lone search is a batch of one)
  std::uint64_t batched_searches = 0;  // searches answered by a batch of two or more
  std::uint64_t largest_batch = 0;
  std::uint64_t expired = 0;         // dropped unrun: their deadline passed while queued
};

class GateCombiner {
 public:
  // max_parallel (>= 1): batches running at once, normally the cores given to searching;
  // max_batch (1..SimilarityGate::kBatchGroup): searches per batch, which bounds how long
  // one batch (and so every search in it) takes.
  GateCombiner(int max_parallel, int max_batch);
  GateCombiner(const GateCombiner&) = delete;
  GateCombiner& operator=(const GateCombiner&) = delete;

  // As SimilarityGate::SearchSuccess / SearchFailure. A search still queued when its
  // deadline passes is answered DEADLINE_EXCEEDED without being run, so that an overloaded
  // server spends no scan on answers nobody waits for.
  using Deadline = std::optional<std::chrono::steady_clock::time_point>;
  Result<std::vector<GateHit>> SearchSuccess(const SimilarityGate& gate, const float* z, std::int32_t dim,
                                             std::int32_t k, const GateFilter& filter,
                                             Deadline deadline = std::nullopt);
  Result<std::vector<GateHit>> SearchFailure(const SimilarityGate& gate, const float* z, std::int32_t dim,
                                             std::int32_t k, const GateFilter& filter,
                                             const std::optional<ProgressBand>& band,
                                             Deadline deadline = std::nullopt);

  CombinerStats stats() const;
  int max_parallel() const { return max_parallel_; }
  int max_batch() const { return max_batch_; }

 private:
  struct Ticket;
  Result<std::vector<GateHit>> Search(Ticket* t);
  // Runs the tickets of `batch` (all compatible) and stores each one's result.
  static void RunBatch(std::vector<Ticket*>& batch);
  static void RunOne(Ticket* t);
  // With mu_ held: hands a free slot to the oldest queued ticket, if any.
  void PromoteLocked();

  const int max_parallel_;
  const int max_batch_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  int running_ = 0;             // guarded by mu_: batches running or promised to a leader
  std::deque<Ticket*> queue_;   // guarded by mu_: waiting, oldest first
  CombinerStats stats_;         // guarded by mu_
};

}  // namespace traceflow::bank
