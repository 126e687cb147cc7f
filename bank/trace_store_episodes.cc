// TraceStore: recorded rollouts (episodes): create, append steps, label, read, list.
#include "bank/trace_store_impl.h"

#include <algorithm>
#include <bit>
#include <cstring>
#include <limits>
#include <tuple>

namespace traceflow::bank {

// ---- Episodes -----------------------------------------------------------------------

const char* EpisodeStateName(EpisodeState state) {
  switch (state) {
    case EpisodeState::kRecording: return "recording";
    case EpisodeState::kLabeled: return "labeled";
    case EpisodeState::kAdmitted: return "admitted";
    case EpisodeState::kRejected: return "rejected";
  }
  return "recording";
}

Result<std::int64_t> TraceStore::CreateEpisode(const std::string& bank, const std::string& task,
                                               std::int64_t collected_round, std::uint64_t session_id) {
  TF_RETURN_IF_ERROR(ValidateTaskName(task).WithContext("an episode"));
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  TF_RETURN_IF_ERROR(impl_->CheckRound(b, collected_round));
  if (collected_round == kLatestRound) {
    TF_ASSIGN_OR_RETURN(collected_round, impl_->LastRound(b.bank_id));
  }
  TF_ASSIGN_OR_RETURN(std::int64_t task_id, impl_->GetOrCreateTask(task));
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertEpisode));
  // Session ids are random 64-bit values; SQLite stores their bits as a signed integer.
  q->Bind(1, b.bank_id).Bind(2, task_id).Bind(3, collected_round).Bind(4, std::bit_cast<std::int64_t>(session_id));
  TF_RETURN_IF_ERROR(q->Run());
  TF_ASSIGN_OR_RETURN(const std::int64_t id, impl_->db->LastInsertId());
  TF_RETURN_IF_ERROR(txn.Commit());
  return id;
}

Result<bool> TraceStore::DiscardEmptyEpisode(std::int64_t episode_id) {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(EpisodeInfo e, impl_->LoadEpisode(episode_id));
  if (e.state != EpisodeState::kRecording || e.length != 0) return false;
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlDeleteEmptyEpisode));
  q->Bind(1, episode_id);
  TF_RETURN_IF_ERROR(q->Run());
  const bool deleted = impl_->db->Changes() > 0;
  TF_RETURN_IF_ERROR(txn.Commit());
  return deleted;
}

Result<std::int64_t> TraceStore::AppendEpisodeSteps(std::int64_t episode_id, const EpisodeSteps& steps) {
  std::lock_guard lock(impl_->mu);
  // Only this episode's rows: on PostgreSQL its row lock (a label, a discard or another
  // append of the same episode waits for it, or it for them), not the store's write lock.
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kRowWrite));
  if (impl_->postgres()) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlLockEpisode));
    q->Bind(1, episode_id);
    TF_RETURN_IF_ERROR(q->Step().status());
  }
  TF_ASSIGN_OR_RETURN(EpisodeInfo e, impl_->LoadEpisode(episode_id));
  const std::string label = "episode " + std::to_string(episode_id);
  if (steps.count < 1) return Status::InvalidArgument(label + ": a RecordSteps call needs at least one step");
  if (steps.first_step < 0) return Status::InvalidArgument(label + ": first_step is negative");
  // A retried call whose steps are stored already succeeds, even after the episode was labeled.
  if (steps.first_step + steps.count <= e.length) return e.length;
  if (e.state != EpisodeState::kRecording) {
    return Status::FailedPrecondition(label + " is " + EpisodeStateName(e.state) + ": no more steps may be recorded");
  }
  // A retry whose earlier attempt was stored, extended by newer steps: the stored prefix
  // is skipped and the rest appended.
  const std::int64_t skip = std::max<std::int64_t>(0, e.length - steps.first_step);
  if (steps.first_step > e.length) {
    return Status::FailedPrecondition(label + " has " + std::to_string(e.length) + " steps; step " +
                                      std::to_string(steps.first_step) + " would leave a gap");
  }
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBankById(e.bank_row_id));
  TraceData check;  // the same rules as a trace's steps
  check.task = e.task;
  check.length = steps.count;
  check.keys = steps.keys;
  check.actions = steps.actions;
  check.gripper = steps.gripper;
  check.head_inputs = steps.head_inputs;
  TF_RETURN_IF_ERROR(ValidateTrace(b.info, check, 0).WithContext(label));
  if (e.length > 0) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlEpisodeFirstStep));
    q->Bind(1, episode_id);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (row && ((q->Int(0) != 0) != !steps.gripper.empty() || (q->Int(1) != 0) != !steps.head_inputs.empty())) {
      return Status::InvalidArgument(label + ": gripper values and head inputs must be recorded on every step or none");
    }
  }
  const auto kd = static_cast<std::size_t>(b.info.key_dim);
  const auto ad = static_cast<std::size_t>(b.info.action_dim);
  const auto hd = static_cast<std::size_t>(b.info.head_input_dim);
  std::vector<std::uint32_t> key_le, action_le, head_le;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertEpisodeStep));
    for (std::int64_t j = skip; j < steps.count; ++j) {
      const auto sj = static_cast<std::size_t>(j);
      q->Bind(1, episode_id).Bind(2, steps.first_step + j);
      if (steps.gripper.empty()) {
        q->BindNull(3);
      } else {
        q->Bind(3, static_cast<double>(steps.gripper[sj]));
      }
      q->BindBlob(4, ToLittleEndian(steps.keys.data() + sj * kd, kd, key_le), kd * sizeof(float));
      q->BindBlob(5, ToLittleEndian(steps.actions.data() + sj * ad, ad, action_le), ad * sizeof(float));
      if (steps.head_inputs.empty()) {
        q->BindNull(6);
      } else {
        q->BindBlob(6, ToLittleEndian(steps.head_inputs.data() + sj * hd, hd, head_le), hd * sizeof(float));
      }
      TF_RETURN_IF_ERROR(q->Run());
      q->Reset();
    }
  }
  const std::int64_t length = steps.first_step + steps.count;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlSetEpisodeLength));
    q->Bind(1, episode_id).Bind(2, length);
    TF_RETURN_IF_ERROR(q->Run());
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return length;
}

Result<EpisodeInfo> TraceStore::FinishEpisode(std::int64_t episode_id, Outcome outcome,
                                              const std::string& metadata_json, bool relabel,
                                              const EpisodeCompleteness& completeness) {
  if (completeness.executed_steps && *completeness.executed_steps < 0) {
    return Status::InvalidArgument("episode " + std::to_string(episode_id) + ": executed_steps must be >= 0, got " +
                                   std::to_string(*completeness.executed_steps));
  }
  if (completeness.truncated_reason.size() > 1024) {
    return Status::InvalidArgument("episode " + std::to_string(episode_id) + ": truncated_reason exceeds 1024 bytes");
  }
  if (!metadata_json.empty() && !IsJsonObject(metadata_json)) {
    return Status::InvalidArgument("episode " + std::to_string(episode_id) + ": metadata is not a JSON object");
  }
  TF_RETURN_IF_ERROR(ValidateMetadataSize(metadata_json).WithContext("episode " + std::to_string(episode_id)));
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(EpisodeInfo e, impl_->LoadEpisode(episode_id));
  const std::string label = "episode " + std::to_string(episode_id);
  if (e.state == EpisodeState::kAdmitted || e.state == EpisodeState::kRejected) {
    return Status::FailedPrecondition(label + " was already stacked (" + EpisodeStateName(e.state) +
                                      " in round " + std::to_string(e.decided_round.value_or(-1)) + ")");
  }
  if (e.state == EpisodeState::kLabeled && e.outcome != outcome && !relabel) {
    return Status::FailedPrecondition(label + " is labeled " +
                                      (e.outcome == Outcome::kSuccess ? "success" : "failure") +
                                      "; pass relabel to change it");
  }
  // Truncation is sticky: once known incomplete, an episode stays so.
  bool truncated = e.truncated;
  std::string reason = e.truncated_reason;
  std::optional<std::int64_t> executed = completeness.executed_steps ? completeness.executed_steps : e.executed_steps;
  if (!truncated && completeness.truncated) {
    truncated = true;
    reason = completeness.truncated_reason.empty() ? "marked truncated by the labeling client"
                                                   : completeness.truncated_reason;
  }
  if (!truncated && completeness.executed_steps && *completeness.executed_steps != e.length) {
    truncated = true;
    reason = "the robot executed " + std::to_string(*completeness.executed_steps) + " steps, the bank holds " +
             std::to_string(e.length);
    if (!completeness.truncated_reason.empty()) reason += " (" + completeness.truncated_reason + ")";
  }
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlLabelEpisode));
    q->Bind(1, episode_id)
        .Bind(2, static_cast<std::int64_t>(outcome))
        .Bind(3, metadata_json.empty() ? e.metadata_json : metadata_json)
        .Bind(4, static_cast<std::int64_t>(truncated ? 1 : 0));
    if (executed) {
      q->Bind(5, *executed);
    } else {
      q->BindNull(5);
    }
    q->Bind(6, reason);
    TF_RETURN_IF_ERROR(q->Run());
  }
  TF_ASSIGN_OR_RETURN(EpisodeInfo out, impl_->LoadEpisode(episode_id));
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

Result<EpisodeInfo> TraceStore::GetEpisode(std::int64_t episode_id) const {
  std::lock_guard lock(impl_->mu);
  return impl_->LoadEpisode(episode_id);
}

Result<EpisodeData> TraceStore::ReadEpisode(std::int64_t episode_id) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kRead));
  EpisodeData out;
  TF_ASSIGN_OR_RETURN(out.info, impl_->LoadEpisode(episode_id));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBankById(out.info.bank_row_id));
  const auto kd = static_cast<std::size_t>(b.info.key_dim);
  const auto ad = static_cast<std::size_t>(b.info.action_dim);
  const auto hd = static_cast<std::size_t>(b.info.head_input_dim);
  const auto L = static_cast<std::size_t>(out.info.length);
  out.keys.resize(L * kd);
  out.actions.resize(L * ad);
  std::size_t n = 0, n_gripper = 0, n_head = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGetEpisodeSteps));
    q->Bind(1, episode_id);
    for (;; ++n) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      if (n >= L || q->Int(0) != static_cast<std::int64_t>(n) || q->Bytes(2) != kd * sizeof(float) ||
          q->Bytes(3) != ad * sizeof(float) || (!q->IsNull(4) && q->Bytes(4) != hd * sizeof(float))) {
        return Status::DataLoss("episode " + std::to_string(episode_id) + ": step " + std::to_string(n) +
                                " is missing or malformed");
      }
      if (!q->IsNull(1)) {
        if (out.gripper.empty()) out.gripper.resize(L);
        out.gripper[n] = static_cast<float>(q->Double(1));
        ++n_gripper;
      }
      FromLittleEndian(q->Blob(2), kd, out.keys.data() + n * kd);
      FromLittleEndian(q->Blob(3), ad, out.actions.data() + n * ad);
      if (!q->IsNull(4)) {
        if (out.head_inputs.empty()) out.head_inputs.resize(L * hd);
        FromLittleEndian(q->Blob(4), hd, out.head_inputs.data() + n * hd);
        ++n_head;
      }
    }
  }
  if (n != L || (n_gripper != 0 && n_gripper != L) || (n_head != 0 && n_head != L)) {
    return Status::DataLoss("episode " + std::to_string(episode_id) + " has " + std::to_string(n) + " of " +
                            std::to_string(L) + " steps whole");
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

namespace {

// Binds the filter of kSqlListEpisodes / kSqlCountEpisodes / kSqlGroupEpisodes (?1..?8).
void BindEpisodeFilter(Query& q, std::int64_t bank_id, const EpisodeFilter& filter) {
  q.Bind(1, bank_id);
  q.Bind(2, std::int64_t{filter.states.empty() ? 0 : 1});
  for (int k = 0; k < 4; ++k) {
    const auto i = static_cast<std::size_t>(k);
    q.Bind(3 + k, i < filter.states.size() ? static_cast<std::int64_t>(filter.states[i]) : std::int64_t{-1});
  }
  q.Bind(7, std::int64_t{filter.collected_round.has_value() ? 1 : 0});
  q.Bind(8, filter.collected_round.value_or(0));
}

}  // namespace

Result<std::vector<EpisodeInfo>> TraceStore::ListEpisodes(const std::string& bank, const EpisodeFilter& filter) const {
  TF_ASSIGN_OR_RETURN(EpisodePage page, ListEpisodesPage(bank, filter, false));
  return std::move(page.episodes);
}

Result<EpisodePage> TraceStore::ListEpisodesPage(const std::string& bank, const EpisodeFilter& filter,
                                                 bool with_counts) const {
  if (filter.offset < 0 || (filter.limit.has_value() && *filter.limit < 0)) {
    return Status::InvalidArgument("episode offset and limit must be >= 0");
  }
  // Four states exist; a longer list repeats one (the filter is a set).
  EpisodeFilter f = filter;
  std::sort(f.states.begin(), f.states.end());
  f.states.erase(std::unique(f.states.begin(), f.states.end()), f.states.end());
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  EpisodePage out;
  if (!f.limit.has_value() || *f.limit > 0) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlListEpisodes));
    BindEpisodeFilter(*q, b.bank_id, f);
    q->Bind(9, f.limit.value_or(std::numeric_limits<std::int64_t>::max()));
    q->Bind(10, f.offset);
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      out.episodes.push_back(ReadEpisodeRow(*q));
    }
  }
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlCountEpisodes));
    BindEpisodeFilter(*q, b.bank_id, f);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    out.total = row ? q->Int(0) : 0;
  }
  if (with_counts) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGroupEpisodes));
    BindEpisodeFilter(*q, b.bank_id, f);
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      EpisodeCount c;
      c.collected_round = q->Int(0);
      c.state = static_cast<EpisodeState>(q->Int(1));
      if (!q->IsNull(2)) c.outcome = q->Int(2) != 0 ? Outcome::kSuccess : Outcome::kFailure;
      c.truncated = q->Int(3) != 0;
      c.count = q->Int(4);
      out.counts.push_back(c);
    }
    // The engines order NULLs differently: one order for both.
    auto rank = [](const EpisodeCount& c) {
      return std::make_tuple(c.collected_round, static_cast<int>(c.state),
                             c.outcome.has_value() ? 1 + static_cast<int>(*c.outcome) : 0, c.truncated);
    };
    std::sort(out.counts.begin(), out.counts.end(),
              [&](const EpisodeCount& a, const EpisodeCount& c) { return rank(a) < rank(c); });
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

}  // namespace traceflow::bank
