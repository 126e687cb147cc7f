// TraceStore: traces: validating and writing them (import, rounds, stacked rounds) and
// reading them back (anchors, whole traces, listings, task names).
#include "bank/trace_store_impl.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <utility>

#include "common/finite.h"

namespace traceflow::bank {

// ---- Writing traces -----------------------------------------------------------------

Status TraceStore::ValidateTrace(const BankInfo& bank, const TraceData& t, std::size_t index) {
  const std::string label = TraceLabel(index, t.task);
  auto bad = [&](const std::string& what) { return Status::InvalidArgument(label + ": " + what); };
  auto bad_step = [&](std::size_t j, const std::string& what) {
    return Status::InvalidArgument(label + ": step " + std::to_string(j) + ": " + what);
  };
  if (Status s = ValidateTaskName(t.task); !s.ok()) return bad(s.message());
  if (Status s = ValidateMetadataSize(t.metadata_json); !s.ok()) return bad(s.message());
  if (t.length < 1 || t.length > std::numeric_limits<std::int32_t>::max()) {
    return bad("length " + std::to_string(t.length) + " is not in [1, 2^31-1]");
  }
  if (t.outcome != Outcome::kSuccess && t.outcome != Outcome::kFailure) return bad("outcome is not 0 or 1");
  if (t.source != Source::kTrain && t.source != Source::kRollout) return bad("source is not train or rollout");
  const auto L = static_cast<std::size_t>(t.length);
  const auto kd = static_cast<std::size_t>(bank.key_dim);
  const auto ad = static_cast<std::size_t>(bank.action_dim);
  const auto hd = static_cast<std::size_t>(bank.head_input_dim);
  auto check_size = [&](const std::vector<float>& v, std::size_t per_step, const char* name,
                        bool optional) -> Status {
    if (optional && v.empty()) return Status::Ok();
    if (v.size() == L * per_step) return Status::Ok();
    return bad(std::string(name) + " holds " + std::to_string(v.size()) + " floats, expected length " +
               std::to_string(L) + " x " + std::to_string(per_step) + (optional ? " (or none)" : ""));
  };
  TF_RETURN_IF_ERROR(check_size(t.keys, kd, "keys", false));
  TF_RETURN_IF_ERROR(check_size(t.actions, ad, "actions", false));
  TF_RETURN_IF_ERROR(check_size(t.progress, 1, "progress", true));
  TF_RETURN_IF_ERROR(check_size(t.gripper, 1, "gripper", true));
  if (hd == 0 && !t.head_inputs.empty()) {
    return bad("head_inputs given but bank '" + bank.name + "' stores none (head_input_dim 0)");
  }
  if (hd > 0) TF_RETURN_IF_ERROR(check_size(t.head_inputs, hd, "head_inputs", true));

  for (std::size_t j = 0; j < L; ++j) {
    const float* z = t.keys.data() + j * kd;
    if (FirstNonFinite(z, kd) != kd) return bad_step(j, CheckFinite(z, kd, "key").message());
    double sq = 0.0;
    for (std::size_t i = 0; i < kd; ++i) sq += static_cast<double>(z[i]) * static_cast<double>(z[i]);
    const double norm = std::sqrt(sq);
    if (std::abs(norm - 1.0) > 1e-3) {
      return bad_step(j, "key norm " + std::to_string(norm) + " is not 1 within 1e-3 (keys are not normalized on write)");
    }
    const float* a = t.actions.data() + j * ad;
    if (FirstNonFinite(a, ad) != ad) return bad_step(j, CheckFinite(a, ad, "action").message());
    if (!t.progress.empty()) {
      const float p = t.progress[j];
      if (!(p >= 0.0f && p <= 1.0f)) return bad_step(j, "progress " + std::to_string(p) + " is not in [0,1]");
    }
    if (!t.gripper.empty() && !std::isfinite(t.gripper[j])) {
      return bad_step(j, "gripper value " + std::to_string(t.gripper[j]) + " is not finite");
    }
    if (!t.head_inputs.empty()) {
      const float* h = t.head_inputs.data() + j * hd;
      if (FirstNonFinite(h, hd) != hd) return bad_step(j, CheckFinite(h, hd, "head input").message());
    }
  }
  if (!IsJsonObject(t.metadata_json)) return bad("metadata is not a JSON object");
  return Status::Ok();
}

Result<std::vector<std::int64_t>> TraceStore::ImportTraces(const std::string& bank,
                                                           const std::vector<TraceData>& traces) {
  BankRow b;
  {
    std::lock_guard lock(impl_->mu);
    TF_ASSIGN_OR_RETURN(b, impl_->LoadBank(bank));
  }
  // The whole batch is checked before the first write: a bad trace anywhere writes nothing.
  for (std::size_t i = 0; i < traces.size(); ++i) TF_RETURN_IF_ERROR(ValidateTrace(b.info, traces[i], i));

  std::vector<std::int64_t> ids;
  ids.reserve(traces.size());
  for (std::size_t i = 0; i < traces.size(); ++i) {
    // One transaction per trace; the mutex is released between traces so that other
    // threads (and, through BEGIN IMMEDIATE, other processes) interleave.
    std::lock_guard lock(impl_->mu);
    auto one = [&]() -> Result<std::int64_t> {
      TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kWrite));
      TF_ASSIGN_OR_RETURN(std::int64_t last, impl_->LastRound(b.bank_id));
      if (last != 0) {
        return Status::FailedPrecondition("bank '" + bank + "' has committed round " + std::to_string(last) +
                                          "; round 0 is closed to imports once later rounds exist");
      }
      if (b.parent_bank_id != 0) {
        return Status::FailedPrecondition("bank '" + bank + "' is a fork of '" + b.info.parent +
                                          "': its round 0 is the parent's");
      }
      TF_ASSIGN_OR_RETURN(auto forks, impl_->Use(kSqlCountForks));
      forks->Bind(1, b.bank_id);
      TF_ASSIGN_OR_RETURN(bool has_row, forks->Step());
      if (has_row && forks->Int(0) > 0) {
        return Status::FailedPrecondition("bank '" + bank + "' has forks that share its round 0; import before forking");
      }
      TF_ASSIGN_OR_RETURN(std::int64_t id, impl_->InsertTrace(b, 0, traces[i]));
      TF_RETURN_IF_ERROR(impl_->db->AnnounceChange());
      TF_RETURN_IF_ERROR(txn.Commit());
      return id;
    };
    auto id = one();
    if (!id.ok()) {
      return id.status().WithContext("ImportTraces into '" + bank + "': " + std::to_string(i) + " of " +
                                     std::to_string(traces.size()) + " traces committed; " +
                                     TraceLabel(i, traces[i].task) + " failed");
    }
    ids.push_back(*id);
  }
  return ids;
}

Result<std::int64_t> TraceStore::CommitRound(const std::string& bank, const std::vector<TraceData>& traces) {
  std::int64_t last = 0;
  {
    std::lock_guard lock(impl_->mu);
    TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
    TF_ASSIGN_OR_RETURN(last, impl_->LastRound(b.bank_id));
  }
  TF_ASSIGN_OR_RETURN(CommittedRound committed, CommitStackedRound(bank, last, traces, {}));
  return committed.round;
}

Result<CommittedRound> TraceStore::CommitStackedRound(const std::string& bank, std::int64_t expected_last_round,
                                                      const std::vector<TraceData>& traces,
                                                      const std::vector<EpisodeDecision>& decisions) {
  BankRow b;
  {
    std::lock_guard lock(impl_->mu);
    TF_ASSIGN_OR_RETURN(b, impl_->LoadBank(bank));
  }
  for (std::size_t i = 0; i < traces.size(); ++i) {
    TF_RETURN_IF_ERROR(ValidateTrace(b.info, traces[i], i));
    if (traces[i].progress.empty()) {
      return Status::InvalidArgument(TraceLabel(i, traces[i].task) +
                                     ": progress is required outside round 0 (normalize it first)");
    }
  }
  for (const EpisodeDecision& d : decisions) {
    if (d.trace_index >= static_cast<int>(traces.size())) {
      return Status::InvalidArgument("episode " + std::to_string(d.episode_id) + ": trace index " +
                                     std::to_string(d.trace_index) + " out of range");
    }
  }
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(std::int64_t last, impl_->LastRound(b.bank_id));
  if (last != expected_last_round) {
    return Status::FailedPrecondition("bank '" + bank + "' is at round " + std::to_string(last) + ", not " +
                                      std::to_string(expected_last_round) + " (another stack committed first)");
  }
  CommittedRound out;
  out.round = last + 1;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertRound));
    q->Bind(1, b.bank_id).Bind(2, out.round);
    TF_RETURN_IF_ERROR(q->Run());
  }
  for (std::size_t i = 0; i < traces.size(); ++i) {
    auto id = impl_->InsertTrace(b, out.round, traces[i]);
    if (!id.ok()) return id.status().WithContext("CommitRound: " + TraceLabel(i, traces[i].task));
    out.trace_ids.push_back(*id);
  }
  for (const EpisodeDecision& d : decisions) {
    TF_ASSIGN_OR_RETURN(EpisodeInfo e, impl_->LoadEpisode(d.episode_id));
    if (e.bank != bank || e.state != EpisodeState::kLabeled || e.collected_round != expected_last_round) {
      return Status::FailedPrecondition("episode " + std::to_string(d.episode_id) + " (bank '" + e.bank + "', " +
                                        EpisodeStateName(e.state) + ", collected under round " +
                                        std::to_string(e.collected_round) + ") cannot be stacked into round " +
                                        std::to_string(out.round) + " of '" + bank + "'");
    }
    const bool admitted = d.trace_index >= 0;
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlDecideEpisode));
    q->Bind(1, d.episode_id)
        .Bind(2, static_cast<std::int64_t>(admitted ? EpisodeState::kAdmitted : EpisodeState::kRejected))
        .Bind(3, out.round);
    if (admitted) {
      q->Bind(4, out.trace_ids[static_cast<std::size_t>(d.trace_index)]);
    } else {
      q->BindNull(4);
    }
    q->Bind(5, d.reason);
    TF_RETURN_IF_ERROR(q->Run());
  }
  TF_RETURN_IF_ERROR(impl_->db->AnnounceChange());
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

// ---- Reading ------------------------------------------------------------------------

Status TraceStore::ForEachAnchor(const std::string& bank, std::int64_t as_of_round,
                                 const std::function<Status(Outcome, const float*, const AnchorRef&)>& fn) const {
  std::lock_guard lock(impl_->mu);
  // One read transaction: every anchor comes from the same snapshot.
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  TF_RETURN_IF_ERROR(impl_->CheckRound(b, as_of_round));
  TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> traces, impl_->ListVisibleTraces(b, as_of_round));
  std::vector<float> key(static_cast<std::size_t>(b.info.key_dim));
  for (const TraceSummary& t : traces) TF_RETURN_IF_ERROR(impl_->StreamAnchors(t, b.info.anchor_stride, key, fn));
  return txn.Commit();
}

Status TraceStore::ForEachAnchorOfTraces(
    const std::vector<std::int64_t>& trace_ids,
    const std::function<Status(Outcome, const float*, const AnchorRef&)>& fn) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kRead));
  struct Item {
    TraceSummary trace;
    std::int64_t stride = 1;
    std::size_t key_dim = 0;
  };
  std::vector<Item> items;  // every id is resolved before fn sees the first anchor
  items.reserve(trace_ids.size());
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlTraceAnchorInfo));
    for (std::int64_t id : trace_ids) {
      q->Bind(1, id);
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) return Status::NotFound("no trace " + std::to_string(id));
      Item it;
      it.trace.trace_id = id;
      it.trace.task_id = q->Int(0);
      it.trace.outcome = static_cast<Outcome>(q->Int(1));
      it.trace.round = q->Int(2);
      it.trace.length = q->Int(3);
      it.stride = q->Int(4);
      it.key_dim = static_cast<std::size_t>(q->Int(5));
      items.push_back(it);
      q->Reset();
    }
  }
  std::vector<float> key;
  for (const Item& it : items) {
    key.resize(it.key_dim);
    TF_RETURN_IF_ERROR(impl_->StreamAnchors(it.trace, it.stride, key, fn));
  }
  return txn.Commit();
}

namespace {

// ReadTrace on one connection; the caller has it to itself.
Result<StoredTrace> ReadTraceOn(sql::Connection& db, std::int64_t trace_id, bool steps = true) {
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(db, Txn::Kind::kRead));
  StoredTrace out;
  out.trace_id = trace_id;
  TraceData& t = out.data;
  std::size_t kd = 0, ad = 0, hd = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, db.Use(kSqlGetTrace));
    q->Bind(1, trace_id);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return Status::NotFound("no trace " + std::to_string(trace_id));
    out.task_id = q->Int(0);
    out.round = q->Int(1);
    t.outcome = static_cast<Outcome>(q->Int(2));
    t.source = static_cast<Source>(q->Int(3));
    t.length = q->Int(4);
    t.metadata_json = q->Text(5);
    t.task = q->Text(6);
    kd = static_cast<std::size_t>(q->Int(7));
    ad = static_cast<std::size_t>(q->Int(8));
    hd = static_cast<std::size_t>(q->Int(9));
  }
  if (!steps) {
    TF_RETURN_IF_ERROR(txn.Commit());
    return out;
  }
  const auto L = static_cast<std::size_t>(t.length);
  t.keys.resize(L * kd);
  t.actions.resize(L * ad);
  t.progress.resize(L);
  std::size_t n_gripper = 0, n_head = 0, n = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, db.Use(kSqlGetSteps));
    q->Bind(1, trace_id);
    for (;; ++n) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      auto broken = [&](const std::string& what) {
        return Status::DataLoss("trace " + std::to_string(trace_id) + ": step " + std::to_string(n) + ": " + what);
      };
      if (n >= L || q->Int(0) != static_cast<std::int64_t>(n)) return broken("unexpected step " + std::to_string(q->Int(0)));
      if (q->Bytes(3) != kd * sizeof(float) || q->Bytes(4) != ad * sizeof(float)) return broken("malformed key or action");
      t.progress[n] = static_cast<float>(q->Double(1));
      if (!q->IsNull(2)) {
        if (t.gripper.empty()) t.gripper.resize(L);
        t.gripper[n] = static_cast<float>(q->Double(2));
        ++n_gripper;
      }
      FromLittleEndian(q->Blob(3), kd, t.keys.data() + n * kd);
      FromLittleEndian(q->Blob(4), ad, t.actions.data() + n * ad);
      if (!q->IsNull(5)) {
        if (q->Bytes(5) != hd * sizeof(float)) return broken("malformed head input");
        if (t.head_inputs.empty()) t.head_inputs.resize(L * hd);
        FromLittleEndian(q->Blob(5), hd, t.head_inputs.data() + n * hd);
        ++n_head;
      }
    }
  }
  if (n != L) {
    return Status::DataLoss("trace " + std::to_string(trace_id) + " has " + std::to_string(n) + " of " +
                            std::to_string(L) + " steps");
  }
  if ((n_gripper != 0 && n_gripper != L) || (n_head != 0 && n_head != L)) {
    return Status::DataLoss("trace " + std::to_string(trace_id) + " has gripper or head input on some steps only");
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

}  // namespace

Result<StoredTrace> TraceStore::ReadTrace(std::int64_t trace_id) const {
  if (impl_->options.read_connections > 0) {
    const Impl::ReaderLease lease(*impl_);
    return ReadTraceOn(*(*lease).db, trace_id);
  }
  std::lock_guard lock(impl_->mu);
  return ReadTraceOn(*impl_->db, trace_id);
}

Result<StoredTrace> TraceStore::ReadTraceHeader(std::int64_t trace_id) const {
  if (impl_->options.read_connections > 0) {
    const Impl::ReaderLease lease(*impl_);
    return ReadTraceOn(*(*lease).db, trace_id, /*steps=*/false);
  }
  std::lock_guard lock(impl_->mu);
  return ReadTraceOn(*impl_->db, trace_id, /*steps=*/false);
}

Result<std::vector<TraceSummary>> TraceStore::ListTraces(const std::string& bank, std::int64_t as_of_round) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  TF_RETURN_IF_ERROR(impl_->CheckRound(b, as_of_round));
  TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> out, impl_->ListVisibleTraces(b, as_of_round));
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

Result<std::int64_t> TraceStore::TaskId(const std::string& name) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlTaskByName));
  q->Bind(1, name);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return Status::NotFound("no task named '" + name + "'");
  return q->Int(0);
}

Result<std::string> TraceStore::TaskName(std::int64_t task_id) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlTaskById));
  q->Bind(1, task_id);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return Status::NotFound("no task " + std::to_string(task_id));
  return q->Text(0);
}

}  // namespace traceflow::bank
