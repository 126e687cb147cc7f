#include "bank/gate_combiner.h"

#include <algorithm>
#include <utility>

namespace traceflow::bank {

struct GateCombiner::Ticket {
  const SimilarityGate* gate = nullptr;
  Outcome outcome = Outcome::kSuccess;
  const float* z = nullptr;
  std::int32_t dim = 0;
  std::int32_t k = 0;
  const GateFilter* filter = nullptr;
  std::optional<ProgressBand> band;
  GateCombiner::Deadline deadline;
  // Set under mu_ by the leader that answers it, or when the ticket is made a leader.
  bool leader = false;
  bool done = false;
  Result<std::vector<GateHit>> result = Status::Internal("search not run");
};

namespace {

bool SameSpan(std::span<const std::int64_t> a, std::span<const std::int64_t> b) {
  return std::equal(a.begin(), a.end(), b.begin(), b.end());
}

}  // namespace

GateCombiner::GateCombiner(int max_parallel, int max_batch)
    : max_parallel_(std::max(1, max_parallel)),
      max_batch_(std::clamp(max_batch, 1, static_cast<int>(SimilarityGate::kBatchGroup))) {}

Result<std::vector<GateHit>> GateCombiner::SearchSuccess(const SimilarityGate& gate, const float* z,
                                                         std::int32_t dim, std::int32_t k,
                                                         const GateFilter& filter, Deadline deadline) {
  Ticket t{&gate, Outcome::kSuccess, z, dim, k, &filter, std::nullopt, deadline};
  return Search(&t);
}

Result<std::vector<GateHit>> GateCombiner::SearchFailure(const SimilarityGate& gate, const float* z,
                                                         std::int32_t dim, std::int32_t k,
                                                         const GateFilter& filter,
                                                         const std::optional<ProgressBand>& band,
                                                         Deadline deadline) {
  Ticket t{&gate, Outcome::kFailure, z, dim, k, &filter, band, deadline};
  return Search(&t);
}

Result<std::vector<GateHit>> GateCombiner::Search(Ticket* t) {
  std::vector<Ticket*> batch;
  bool dropped = false;  // expired tickets were answered: wake them
  {
    std::unique_lock lock(mu_);
    ++stats_.searches;
    if (t->deadline && std::chrono::steady_clock::now() > *t->deadline) {
      ++stats_.expired;
      return Status::DeadlineExceeded("the deadline passed before the search started");
    }
    // After every hand-over either all slots are taken or no ticket waits for one (only
    // promoted leaders that have not woken yet), so a free slot is this search's to take.
    if (running_ < max_parallel_) {
      ++running_;  // a free slot: run alone, now
      batch.push_back(t);
    } else {
      queue_.push_back(t);
      cv_.wait(lock, [t] { return t->done || t->leader; });
      if (t->done) return std::move(t->result);
      // Leader (its slot is already counted): answer the queued tickets whose deadline has
      // passed, then take every compatible one.
      const auto now = std::chrono::steady_clock::now();
      for (auto it = queue_.begin(); it != queue_.end();) {
        Ticket* o = *it;
        if (!o->leader && o->deadline && now > *o->deadline) {
          o->result = Status::DeadlineExceeded("the deadline passed while the search waited for a free slot");
          o->done = true;
          ++stats_.expired;
          dropped = true;
          it = queue_.erase(it);
        } else {
          ++it;
        }
      }
      if (t->deadline && now > *t->deadline) {
        ++stats_.expired;
        queue_.erase(std::find(queue_.begin(), queue_.end(), t));
        --running_;
        PromoteLocked();
        lock.unlock();
        cv_.notify_all();
        return Status::DeadlineExceeded("the deadline passed while the search waited for a free slot");
      }
      auto compatible = [t](const Ticket* o) {
        return o->gate == t->gate && o->outcome == t->outcome && o->dim == t->dim && o->k == t->k &&
               o->filter->as_of_round == t->filter->as_of_round &&
               SameSpan(o->filter->task_ids, t->filter->task_ids) &&
               SameSpan(o->filter->exclude_trace_ids, t->filter->exclude_trace_ids);
      };
      batch.push_back(t);
      for (auto it = queue_.begin(); it != queue_.end() && static_cast<int>(batch.size()) < max_batch_;) {
        if (*it != t && !(*it)->leader && compatible(*it)) {  // another leader runs its own
          batch.push_back(*it);
          it = queue_.erase(it);
        } else {
          ++it;
        }
      }
      queue_.erase(std::find(queue_.begin(), queue_.end(), t));
    }
    ++stats_.batches;
    if (batch.size() > 1) stats_.batched_searches += batch.size();
    stats_.largest_batch = std::max<std::uint64_t>(stats_.largest_batch, batch.size());
  }

  if (dropped) cv_.notify_all();
  RunBatch(batch);  // outside the lock: other batches run beside this one

  {
    std::lock_guard lock(mu_);
    for (Ticket* o : batch) o->done = true;
    --running_;
    PromoteLocked();
  }
  cv_.notify_all();
  return std::move(t->result);
}

void GateCombiner::RunOne(Ticket* t) {
  t->result = t->outcome == Outcome::kSuccess ? t->gate->SearchSuccess(t->z, t->dim, t->k, *t->filter)
                                              : t->gate->SearchFailure(t->z, t->dim, t->k, *t->filter, t->band);
}

void GateCombiner::RunBatch(std::vector<Ticket*>& batch) {
  Ticket& first = *batch.front();
  const SimilarityGate& gate = *first.gate;
  if (batch.size() == 1) {
    RunOne(&first);
    return;
  }
  const std::size_t n = batch.size();
  const std::size_t d = static_cast<std::size_t>(first.dim);
  std::vector<float> z(n * d);
  std::vector<std::optional<ProgressBand>> bands;
  for (std::size_t i = 0; i < n; ++i) {
    std::copy_n(batch[i]->z, d, z.begin() + static_cast<std::ptrdiff_t>(i * d));
    if (first.outcome == Outcome::kFailure) bands.push_back(batch[i]->band);
  }
  auto all = first.outcome == Outcome::kSuccess
                 ? gate.SearchSuccessBatch(z.data(), static_cast<std::int32_t>(n), first.dim, first.k,
                                           *first.filter)
                 : gate.SearchFailureBatch(z.data(), static_cast<std::int32_t>(n), first.dim, first.k,
                                           *first.filter, bands);
  if (all.ok()) {
    for (std::size_t i = 0; i < n; ++i) batch[i]->result = std::move((*all)[i]);
    return;
  }
  // One bad query fails a whole batch: answer each on its own, so only it gets the error.
  for (Ticket* o : batch) RunOne(o);
}

void GateCombiner::PromoteLocked() {
  while (running_ < max_parallel_) {
    auto it = std::find_if(queue_.begin(), queue_.end(), [](const Ticket* o) { return !o->leader; });
    if (it == queue_.end()) return;
    (*it)->leader = true;
    ++running_;
  }
}

CombinerStats GateCombiner::stats() const {
  std::lock_guard lock(mu_);
  return stats_;
}

}  // namespace traceflow::bank
