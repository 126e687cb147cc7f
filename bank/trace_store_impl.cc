#include "bank/trace_store_impl.h"

#include <bit>
#include <cstring>

#include <nlohmann/json.hpp>

namespace traceflow::bank {

const void* ToLittleEndian(const float* x, std::size_t n, std::vector<std::uint32_t>& scratch) {
  if constexpr (std::endian::native == std::endian::little) {
    return x;
  } else {
    scratch.resize(n);
    std::memcpy(scratch.data(), x, n * sizeof(float));
    for (auto& w : scratch) w = __builtin_bswap32(w);
    return scratch.data();
  }
}

void FromLittleEndian(const void* blob, std::size_t n, float* dst) {
  std::memcpy(dst, blob, n * sizeof(float));
  if constexpr (std::endian::native != std::endian::little) {
    for (std::size_t i = 0; i < n; ++i) {
      std::uint32_t w;
      std::memcpy(&w, dst + i, sizeof(w));
      w = __builtin_bswap32(w);
      std::memcpy(dst + i, &w, sizeof(w));
    }
  }
}

bool IsJsonObject(const std::string& text) {
  const auto j = nlohmann::json::parse(text, nullptr, /*allow_exceptions=*/false);
  return !j.is_discarded() && j.is_object();
}

Status ValidateBankName(const std::string& name) {
  auto alnum = [](char c) {
    return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9');
  };
  bool ok = !name.empty() && name.size() <= 128 && alnum(name[0]);
  for (char c : name) ok = ok && (alnum(c) || c == '_' || c == '.' || c == '-');
  if (ok) return Status::Ok();
  return Status::InvalidArgument("bank name '" + name +
                                 "' must be 1-128 chars of [A-Za-z0-9_.-] starting with a letter or digit");
}

Status ValidateFingerprint(const std::string& fp) {
  bool ok = fp.size() == 64;
  for (char c : fp) ok = ok && ((c >= '0' && c <= '9') || (c >= 'a' && c <= 'f'));
  if (ok) return Status::Ok();
  return Status::InvalidArgument("head fingerprint '" + fp + "' must be 64 lowercase hex digits (SHA-256)");
}

Status ValidateRound(std::int64_t as_of_round) {
  if (as_of_round >= 0) return Status::Ok();
  return Status::InvalidArgument("as_of_round " + std::to_string(as_of_round) + " is negative");
}

std::int64_t AnchorCount(std::int64_t length, std::int64_t stride) { return (length - 1) / stride + 1; }

BankRow ReadBankRow(const Query& q) {
  BankRow row;
  row.parent_bank_id = q.Int(7);
  row.info.fork_round = q.Int(8);
  if (!q.IsNull(9)) row.info.pinned_round = q.Int(9);
  row.info.parent = q.Text(10);
  row.bank_id = q.Int(0);
  row.info.name = q.Text(1);
  row.info.key_dim = static_cast<int>(q.Int(2));
  row.info.action_dim = static_cast<int>(q.Int(3));
  row.info.anchor_stride = static_cast<int>(q.Int(4));
  row.info.head_fingerprint = q.Text(5);
  row.info.head_input_dim = static_cast<int>(q.Int(6));
  return row;
}

EpisodeInfo ReadEpisodeRow(const Query& q) {
  EpisodeInfo e;
  e.episode_id = q.Int(0);
  e.bank = q.Text(1);
  e.task = q.Text(2);
  e.collected_round = q.Int(3);
  e.session_id = std::bit_cast<std::uint64_t>(q.Int(4));
  e.state = static_cast<EpisodeState>(q.Int(5));
  if (!q.IsNull(6)) e.outcome = static_cast<Outcome>(q.Int(6));
  e.length = q.Int(7);
  e.metadata_json = q.Text(8);
  if (!q.IsNull(9)) e.decided_round = q.Int(9);
  e.trace_id = q.Int(10);
  e.reason = q.Text(11);
  e.created_unix_s = q.Int(12);
  e.updated_unix_s = q.Int(13);
  e.bank_row_id = q.Int(14);
  e.truncated = q.Int(18) != 0;
  if (!q.IsNull(19)) e.executed_steps = q.Int(19);
  e.truncated_reason = q.Text(20);
  return e;
}

std::string TraceLabel(std::size_t index, const std::string& task) {
  return "trace " + std::to_string(index) + " (task '" + task + "')";
}

Result<BankRow> TraceStore::Impl::LoadBank(const std::string& name) const {
  TF_ASSIGN_OR_RETURN(auto q, Use(kSqlGetBank));
  q->Bind(1, name);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return Status::NotFound("no bank named '" + name + "'");
  return ReadBankRow(*q);
}

Result<BankRow> TraceStore::Impl::LoadBankById(std::int64_t bank_id) const {
  TF_ASSIGN_OR_RETURN(auto q, Use(kSqlGetBankById));
  q->Bind(1, bank_id);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return Status::DataLoss("bank id " + std::to_string(bank_id) + " is missing");
  return ReadBankRow(*q);
}

Result<std::vector<LineageLink>> TraceStore::Impl::Lineage(const BankRow& bank) const {
  std::vector<LineageLink> out{{bank.bank_id, kLatestRound}};
  std::int64_t parent = bank.parent_bank_id;
  std::int64_t cap = bank.info.fork_round;
  while (parent != 0) {
    if (out.size() > 10000) return Status::DataLoss("bank '" + bank.info.name + "': fork lineage has a cycle");
    TF_ASSIGN_OR_RETURN(BankRow p, LoadBankById(parent));
    out.push_back({p.bank_id, cap});
    if (p.parent_bank_id != 0) cap = std::min(cap, p.info.fork_round);
    parent = p.parent_bank_id;
  }
  return out;
}

Result<std::int64_t> TraceStore::Impl::CountVisibleTraces(const BankRow& bank) const {
  TF_ASSIGN_OR_RETURN(std::vector<LineageLink> links, Lineage(bank));
  std::int64_t n = 0;
  for (const LineageLink& l : links) {
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlCountTraces));
    q->Bind(1, l.bank_id).Bind(2, l.max_round);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (row) n += q->Int(0);
  }
  return n;
}

Result<EpisodeInfo> TraceStore::Impl::LoadEpisode(std::int64_t episode_id) const {
  TF_ASSIGN_OR_RETURN(auto q, Use(kSqlGetEpisode));
  q->Bind(1, episode_id);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return Status::NotFound("no episode " + std::to_string(episode_id));
  return ReadEpisodeRow(*q);
}

Result<std::int64_t> TraceStore::Impl::LastRound(std::int64_t bank_id) const {
  TF_ASSIGN_OR_RETURN(auto q, Use(kSqlLastRound));
  q->Bind(1, bank_id);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row || q->IsNull(0)) return Status::DataLoss("bank has no round 0");
  return q->Int(0);
}

Status TraceStore::Impl::CheckRound(const BankRow& bank, std::int64_t as_of_round) const {
  TF_RETURN_IF_ERROR(ValidateRound(as_of_round));
  if (as_of_round == kLatestRound) return Status::Ok();
  TF_ASSIGN_OR_RETURN(auto q, Use(kSqlRoundExists));
  q->Bind(1, bank.bank_id).Bind(2, as_of_round);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) {
    return Status::NotFound("bank '" + bank.info.name + "' has no round " + std::to_string(as_of_round));
  }
  return Status::Ok();
}

Result<std::int64_t> TraceStore::Impl::GetOrCreateTask(const std::string& name) const {
  {
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlTaskByName));
    q->Bind(1, name);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (row) return q->Int(0);
  }
  TF_ASSIGN_OR_RETURN(auto q, Use(kSqlInsertTask));
  q->Bind(1, name);
  TF_RETURN_IF_ERROR(q->Run());
  return db->LastInsertId();
}

Result<std::vector<TraceSummary>> TraceStore::Impl::ListVisibleTraces(const BankRow& bank, std::int64_t as_of_round) const {
  TF_ASSIGN_OR_RETURN(std::vector<LineageLink> links, Lineage(bank));
  std::vector<TraceSummary> out;
  for (const LineageLink& l : links) {
    TF_RETURN_IF_ERROR(AppendTraceRows(l.bank_id, std::min(l.max_round, as_of_round), out));
  }
  if (links.size() > 1) {
    std::sort(out.begin(), out.end(),
              [](const TraceSummary& a, const TraceSummary& b) { return a.trace_id < b.trace_id; });
  }
  return out;
}

Status TraceStore::Impl::AppendTraceRows(std::int64_t bank_id, std::int64_t as_of_round, std::vector<TraceSummary>& out) const {
  TF_ASSIGN_OR_RETURN(auto q, Use(kSqlListTraces));
  q->Bind(1, bank_id).Bind(2, as_of_round);
  for (;;) {
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    TraceSummary s;
    s.trace_id = q->Int(0);
    s.task_id = q->Int(1);
    s.outcome = static_cast<Outcome>(q->Int(2));
    s.source = static_cast<Source>(q->Int(3));
    s.round = q->Int(4);
    s.length = q->Int(5);
    out.push_back(s);
  }
  return Status::Ok();
}

Status TraceStore::Impl::StreamAnchors(const TraceSummary& t, std::int64_t stride, std::vector<float>& key,
                     const std::function<Status(Outcome, const float*, const AnchorRef&)>& fn) const {
  TF_ASSIGN_OR_RETURN(auto q, Use(kSqlAnchors));
  q->Bind(1, t.trace_id).Bind(2, stride);
  AnchorRef ref;
  ref.trace_id = t.trace_id;
  ref.task_id = t.task_id;
  ref.round = t.round;
  std::int64_t expect = 0;
  for (;;) {
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    const std::int64_t step = q->Int(0);
    if (step != expect || q->Bytes(2) != key.size() * sizeof(float)) {
      return Status::DataLoss("trace " + std::to_string(t.trace_id) + ": anchor step " + std::to_string(step) +
                              " is missing or malformed (expected step " + std::to_string(expect) + ")");
    }
    FromLittleEndian(q->Blob(2), key.size(), key.data());  // blob pointers carry no alignment
    ref.step = static_cast<std::int32_t>(step);
    ref.progress = static_cast<float>(q->Double(1));
    TF_RETURN_IF_ERROR(fn(t.outcome, key.data(), ref));
    expect += stride;
  }
  if (expect != AnchorCount(t.length, stride) * stride) {
    return Status::DataLoss("trace " + std::to_string(t.trace_id) + " lacks anchors from step " +
                            std::to_string(expect));
  }
  return Status::Ok();
}

Result<std::int64_t> TraceStore::Impl::InsertTrace(const BankRow& bank, std::int64_t round, const TraceData& t) const {
  TF_ASSIGN_OR_RETURN(std::int64_t task_id, GetOrCreateTask(t.task));
  std::int64_t trace_id = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlInsertTrace));
    q->Bind(1, bank.bank_id)
        .Bind(2, round)
        .Bind(3, task_id)
        .Bind(4, static_cast<std::int64_t>(t.outcome))
        .Bind(5, static_cast<std::int64_t>(t.source))
        .Bind(6, t.length)
        .Bind(7, t.metadata_json);
    TF_RETURN_IF_ERROR(q->Run());
    TF_ASSIGN_OR_RETURN(trace_id, db->LastInsertId());
  }
  const auto kd = static_cast<std::size_t>(bank.info.key_dim);
  const auto ad = static_cast<std::size_t>(bank.info.action_dim);
  const auto hd = static_cast<std::size_t>(bank.info.head_input_dim);
  const bool has_head = !t.head_inputs.empty();
  std::vector<std::uint32_t> key_le, action_le, head_le;  // big-endian hosts only
  TF_ASSIGN_OR_RETURN(auto q, Use(kSqlInsertStep));
  for (std::int64_t j = 0; j < t.length; ++j) {
    const auto sj = static_cast<std::size_t>(j);
    // Round 0 rule: p = step/(L-1), rounded to float like every stored progress value.
    const float p = !t.progress.empty() ? t.progress[sj]
                    : t.length == 1     ? 0.0f
                                        : static_cast<float>(static_cast<double>(j) / static_cast<double>(t.length - 1));
    q->Bind(1, trace_id).Bind(2, j).Bind(3, static_cast<double>(p));
    if (t.gripper.empty()) {
      q->BindNull(4);
    } else {
      q->Bind(4, static_cast<double>(t.gripper[sj]));
    }
    q->BindBlob(5, ToLittleEndian(t.keys.data() + sj * kd, kd, key_le), kd * sizeof(float));
    q->BindBlob(6, ToLittleEndian(t.actions.data() + sj * ad, ad, action_le), ad * sizeof(float));
    if (has_head) {
      q->BindBlob(7, ToLittleEndian(t.head_inputs.data() + sj * hd, hd, head_le), hd * sizeof(float));
    } else {
      q->BindNull(7);
    }
    TF_RETURN_IF_ERROR(q->Run());
    q->Reset();
  }
  return trace_id;
}

}  // namespace traceflow::bank
