// TraceBank: opening, banks, import and rounds, pins and forks, backup (the sessions and
// retrieval are in trace_bank_retrieve.cc, recording and stacking in trace_bank_stacking.cc,
// Verify in trace_bank_verify.cc).
#include "bank/trace_bank_impl.h"

#include <algorithm>

#include <spdlog/spdlog.h>

namespace traceflow::bank {

const char* TaskScopeName(TaskScope scope) {
  switch (scope) {
    case TaskScope::kSameTask: return "same_task";
    case TaskScope::kTasks: return "tasks";
    case TaskScope::kWholeBank: return "whole_bank";
  }
  return "unknown";
}

TraceBank::TraceBank(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
TraceBank::~TraceBank() = default;

Result<std::unique_ptr<TraceBank>> TraceBank::Open(const std::string& path, const TraceBankOptions& options) {
  if (options.session_ttl_ms <= 0) return Status::InvalidArgument("session_ttl_ms must be > 0");
  if (options.tracker.radius < 0 || !(options.tracker.progress_band >= 0.0f)) {
    return Status::InvalidArgument("tracker radius and progress_band must be >= 0");
  }
  auto impl = std::make_unique<Impl>();
  impl->options = options;
  TF_ASSIGN_OR_RETURN(impl->store, TraceStore::Open(path, options.store));
  impl->cache = std::make_unique<TraceCache>(impl->store.get(), options.trace_cache_bytes);
  if (options.search_slots < 0 || options.search_batch < 1 ||
      options.search_batch > SimilarityGate::kBatchGroup) {
    return Status::InvalidArgument("search_slots must be >= 0 and search_batch in [1, " +
                                   std::to_string(SimilarityGate::kBatchGroup) + "]");
  }
  if (options.search_slots > 0 && options.search_batch > 1) {
    impl->combiner = std::make_unique<GateCombiner>(options.search_slots, options.search_batch);
  }
  TF_ASSIGN_OR_RETURN(std::vector<BankInfo> banks, impl->store->ListBanks());
  for (const BankInfo& info : banks) {
    TF_ASSIGN_OR_RETURN(auto state, impl->LoadBank(info));
    spdlog::info("bank '{}': {} success and {} failure anchors of {} dims, round {}", info.name,
                 state->gate.size(Outcome::kSuccess), state->gate.size(Outcome::kFailure), info.key_dim,
                 state->latest_round);
    impl->banks.emplace(info.name, std::move(state));
  }
  if (options.store_sync_interval_ms < 0) return Status::InvalidArgument("store_sync_interval_ms must be >= 0");
  if (options.warm_trace_cache) {
    Impl* raw = impl.get();
    impl->warmer = std::thread([raw] { raw->WarmLoop(); });
    impl->RequestWarm();
  }
  if (options.store_sync_interval_ms > 0) {
    Impl* raw = impl.get();
    impl->watcher = std::thread([raw] { raw->WatchLoop(); });
  }
  return std::unique_ptr<TraceBank>(new TraceBank(std::move(impl)));
}

Status TraceBank::CreateBank(BankInfo info, const std::string& head_path) {
  std::shared_ptr<const RetrievalHead> head;
  if (!head_path.empty()) {
    TF_ASSIGN_OR_RETURN(RetrievalHead loaded, RetrievalHead::Load(head_path));
    head = std::make_shared<const RetrievalHead>(std::move(loaded));
    if (info.key_dim == 0) info.key_dim = head->output_dim();
    if (info.head_input_dim == 0) info.head_input_dim = head->input_dim();
    if (info.key_dim != head->output_dim() || info.head_input_dim != head->input_dim()) {
      return Status::InvalidArgument("bank '" + info.name + "': key_dim " + std::to_string(info.key_dim) +
                                     " / head_input_dim " + std::to_string(info.head_input_dim) +
                                     " disagree with the head's output " + std::to_string(head->output_dim()) +
                                     " / input " + std::to_string(head->input_dim()));
    }
    if (!info.head_fingerprint.empty() && info.head_fingerprint != head->fingerprint()) {
      return Status::InvalidArgument("bank '" + info.name + "': the given fingerprint is not the head file's");
    }
    info.head_fingerprint = head->fingerprint();
    TF_RETURN_IF_ERROR(impl_->store->RegisterHead({head->fingerprint(), "{}", head_path}));
  }
  std::unique_lock lock(impl_->banks_mu);
  TF_RETURN_IF_ERROR(impl_->store->CreateBank(info));
  TF_ASSIGN_OR_RETURN(BankInfo stored, impl_->store->GetBank(info.name));
  auto state =
      std::make_shared<BankState>(stored, impl_->options.gate_screening, impl_->options.gate_screen_format);
  state->head = head;
  impl_->banks[stored.name] = std::move(state);
  return Status::Ok();
}

namespace {
BankInfo CurrentInfo(const BankState& state) {
  BankInfo info = state.info;
  std::shared_lock lock(state.mu);
  info.pinned_round = state.pinned_round;
  return info;
}
}  // namespace

Result<BankInfo> TraceBank::GetBank(const std::string& bank) const {
  TF_ASSIGN_OR_RETURN(auto state, impl_->RequireBank(bank));
  return CurrentInfo(*state);
}

Result<std::vector<BankInfo>> TraceBank::ListBanks() const {
  std::shared_lock lock(impl_->banks_mu);
  std::vector<BankInfo> out;
  for (const auto& [name, state] : impl_->banks) out.push_back(CurrentInfo(*state));
  return out;
}

Result<std::vector<std::int64_t>> TraceBank::ImportTraces(const std::string& bank, std::vector<TraceData> traces) {
  TF_ASSIGN_OR_RETURN(auto state, impl_->RequireBank(bank));
  TF_RETURN_IF_ERROR(impl_->KeyWithHead(*state, traces));
  TF_ASSIGN_OR_RETURN(std::vector<std::int64_t> ids, impl_->store->ImportTraces(bank, traces));
  TF_RETURN_IF_ERROR(impl_->AppendAnchors(*state, ids));
  return ids;
}

Result<std::int64_t> TraceBank::CommitRound(const std::string& bank, const std::vector<TraceData>& traces) {
  TF_ASSIGN_OR_RETURN(auto state, impl_->RequireBank(bank));
  TF_ASSIGN_OR_RETURN(std::int64_t round, impl_->store->CommitRound(bank, traces));
  TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> summaries, impl_->store->ListTraces(bank, round));
  std::vector<std::int64_t> ids;
  for (const TraceSummary& s : summaries) {
    if (s.round == round) ids.push_back(s.trace_id);
  }
  TF_RETURN_IF_ERROR(impl_->AppendAnchors(*state, ids));
  std::unique_lock lock(state->mu);
  state->latest_round = std::max(state->latest_round, round);
  return round;
}

Status TraceBank::PinRound(const std::string& bank_name, std::optional<std::int64_t> round) {
  TF_ASSIGN_OR_RETURN(auto bank, impl_->RequireBank(bank_name));
  // Not between a replica sync's read of the store and its update of the pin (stale).
  std::lock_guard sync(impl_->sync_mu);
  TF_RETURN_IF_ERROR(impl_->store->PinRound(bank_name, round));
  std::unique_lock lock(bank->mu);
  bank->pinned_round = round;
  return Status::Ok();
}

Status TraceBank::ForkBank(const std::string& bank_name, std::int64_t round, const std::string& new_name) {
  TF_ASSIGN_OR_RETURN(auto parent, impl_->RequireBank(bank_name));
  std::unique_lock lock(impl_->banks_mu);
  TF_RETURN_IF_ERROR(impl_->store->ForkBank(bank_name, round, new_name));
  TF_ASSIGN_OR_RETURN(BankInfo info, impl_->store->GetBank(new_name));
  TF_ASSIGN_OR_RETURN(auto state, impl_->LoadBank(info));
  state->head = parent->head;
  impl_->banks[new_name] = std::move(state);
  return Status::Ok();
}

Result<std::int64_t> TraceBank::Backup(const std::string& path) { return impl_->store->Backup(path); }

Status TraceBank::SyncFromStore() { return impl_->SyncFromStore(); }

std::shared_ptr<const RetrievalHead> TraceBank::Head(const std::string& bank) const {
  auto state = impl_->FindBank(bank);
  return state ? state->head : nullptr;
}

const TraceStore& TraceBank::store() const { return *impl_->store; }

Status TraceBank::Checkpoint() { return impl_->store->Checkpoint(); }

}  // namespace traceflow::bank
