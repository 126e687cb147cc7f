// TraceStore: opening (schema via store_schema), banks, retrieval heads, writing and
// reading traces, maintenance. Pins and forks are in trace_store_lineage.cc, episodes in
// trace_store_episodes.cc, the online backup in trace_store_backup.cc.
#include "bank/trace_store_impl.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <string_view>
#include <thread>
#include <utility>

#include "bank/store_schema.h"
#include "common/finite.h"

namespace traceflow::bank {

// ---- Open and schema ----------------------------------------------------------------

const char* SynchronousName(Synchronous s) {
  switch (s) {
    case Synchronous::kOff: return "off";
    case Synchronous::kNormal: return "normal";
    case Synchronous::kFull: return "full";
  }
  return "full";
}

int TraceStore::LatestSchemaVersion() { return store_schema::LatestVersion(); }

TraceStore::TraceStore(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
TraceStore::~TraceStore() = default;

namespace {

// A connection of the store that only reads (TraceStoreOptions::read_connections).
Result<DbPtr> OpenReadConnection(const std::string& path, const TraceStoreOptions& options) {
  const int flags = (options.read_only ? SQLITE_OPEN_READONLY : SQLITE_OPEN_READWRITE) | SQLITE_OPEN_NOMUTEX;
  sqlite3* raw = nullptr;
  const int rc = sqlite3_open_v2(path.c_str(), &raw, flags, nullptr);
  DbPtr db(raw);  // sqlite3_open_v2 allocates a handle even on failure
  if (rc != SQLITE_OK) return SqlError(db.get(), rc, "opening a read connection to '" + path + "'");
  sqlite3_extended_result_codes(db.get(), 1);
  sqlite3_busy_timeout(db.get(), options.busy_timeout_ms);
  TF_RETURN_IF_ERROR(Exec(db.get(), "PRAGMA query_only = ON"));
  return db;
}

}  // namespace

Result<std::unique_ptr<TraceStore>> TraceStore::Open(const std::string& path, const TraceStoreOptions& options) {
  if (options.busy_timeout_ms < 0) {
    return Status::InvalidArgument("busy_timeout_ms " + std::to_string(options.busy_timeout_ms) + " is negative");
  }
  if (options.read_connections < 0 || options.read_connections > kMaxReadConnections) {
    return Status::InvalidArgument("read_connections " + std::to_string(options.read_connections) +
                                   " is outside [0, " + std::to_string(kMaxReadConnections) + "]");
  }
  if (sqlite3_threadsafe() == 0) return Status::FailedPrecondition("SQLite was built without thread support");
  std::error_code ec;
  const bool exists = std::filesystem::exists(path, ec);
  if (!exists && (options.read_only || !options.create_if_missing)) {
    return Status::NotFound("no store at '" + path + "'");
  }
  const int flags = (options.read_only ? SQLITE_OPEN_READONLY : SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE) |
                    SQLITE_OPEN_NOMUTEX;  // our own mutex serializes the connection
  sqlite3* raw = nullptr;
  const int rc = sqlite3_open_v2(path.c_str(), &raw, flags, nullptr);
  DbPtr db(raw);  // sqlite3_open_v2 allocates a handle even on failure
  if (rc != SQLITE_OK) return SqlError(db.get(), rc, "opening '" + path + "'");
  sqlite3* d = db.get();
  sqlite3_extended_result_codes(d, 1);
  sqlite3_busy_timeout(d, options.busy_timeout_ms);

  // Refuse a newer or foreign file before changing anything in it (even its journal mode).
  // One read transaction, so that version and tables come from one snapshot even while
  // another process migrates the file.
  std::int64_t version = 0;
  {
    TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(d, Txn::Kind::kRead));
    TF_ASSIGN_OR_RETURN(version, PragmaInt(d, "PRAGMA user_version"));
    TF_RETURN_IF_ERROR(store_schema::CheckVersion(d, version, path));
    TF_RETURN_IF_ERROR(txn.Commit());
  }
  if (options.read_only && version < store_schema::LatestVersion()) {
    return Status::FailedPrecondition("store '" + path + "' has schema version " + std::to_string(version) + " < " +
                                      std::to_string(store_schema::LatestVersion()) + "; open it read-write once to migrate");
  }
  if (!options.read_only) {
    // Persistent in the file; set before the first table so that WAL holds from the start.
    // Switching a fresh file to WAL needs a moment of exclusive access, and SQLite answers
    // SQLITE_BUSY at once (without its busy handler) while another connection is opening
    // the same file: retry until busy_timeout_ms has passed.
    const auto give_up = std::chrono::steady_clock::now() + std::chrono::milliseconds(options.busy_timeout_ms);
    Result<std::string> switched = PragmaText(d, "PRAGMA journal_mode = WAL");
    while (!switched.ok() && switched.status().code() == StatusCode::kUnavailable &&
           std::chrono::steady_clock::now() < give_up) {
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
      switched = PragmaText(d, "PRAGMA journal_mode = WAL");
    }
    TF_ASSIGN_OR_RETURN(std::string mode, std::move(switched));
    if (mode != "wal") return Status::Internal("'" + path + "' refused WAL mode (journal_mode=" + mode + ")");
  }
  const std::string sync = std::string("PRAGMA synchronous = ") + SynchronousName(options.synchronous);
  TF_RETURN_IF_ERROR(Exec(d, sync.c_str()));
  TF_RETURN_IF_ERROR(Exec(d, "PRAGMA foreign_keys = ON"));
  if (!options.read_only) TF_RETURN_IF_ERROR(store_schema::Migrate(d, path));

  auto impl = std::make_unique<Impl>();
  impl->db = std::move(db);
  impl->options = options;
  // Read connections see the file as committed (WAL: each read is one snapshot).
  for (int i = 0; i < options.read_connections; ++i) {
    auto reader = std::make_unique<ReadConnection>();
    TF_ASSIGN_OR_RETURN(reader->db, OpenReadConnection(path, options));
    impl->idle_readers.push_back(std::move(reader));
  }
  return std::unique_ptr<TraceStore>(new TraceStore(std::move(impl)));
}

Result<int> TraceStore::SchemaVersion() const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(std::int64_t v, PragmaInt(impl_->db.get(), "PRAGMA user_version"));
  return static_cast<int>(v);
}

// ---- Banks --------------------------------------------------------------------------

Status TraceStore::CreateBank(const BankInfo& info) {
  TF_RETURN_IF_ERROR(ValidateBankName(info.name));
  if (info.key_dim <= 0 || info.action_dim <= 0 || info.anchor_stride < 1 || info.head_input_dim < 0) {
    return Status::InvalidArgument("bank '" + info.name + "': key_dim " + std::to_string(info.key_dim) +
                                   " and action_dim " + std::to_string(info.action_dim) +
                                   " must be > 0, anchor_stride " + std::to_string(info.anchor_stride) +
                                   " >= 1, head_input_dim " + std::to_string(info.head_input_dim) + " >= 0");
  }
  if (!info.head_fingerprint.empty()) TF_RETURN_IF_ERROR(ValidateFingerprint(info.head_fingerprint));

  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  {
    auto existing = impl_->LoadBank(info.name);
    if (existing.ok()) return Status::AlreadyExists("bank '" + info.name + "' exists");
    if (existing.status().code() != StatusCode::kNotFound) return existing.status();
  }
  if (!info.head_fingerprint.empty()) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGetHead));
    q->Bind(1, info.head_fingerprint);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return Status::NotFound("retrieval head " + info.head_fingerprint + " is not registered");
  }
  std::int64_t bank_id = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertBank));
    q->Bind(1, info.name)
        .Bind(2, std::int64_t{info.key_dim})
        .Bind(3, std::int64_t{info.action_dim})
        .Bind(4, std::int64_t{info.anchor_stride})
        .Bind(5, std::int64_t{info.head_input_dim});
    if (info.head_fingerprint.empty()) {
      q->BindNull(6);
    } else {
      q->Bind(6, info.head_fingerprint);
    }
    TF_RETURN_IF_ERROR(q->Run());
    bank_id = sqlite3_last_insert_rowid(impl_->db.get());
  }
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertRound));
    q->Bind(1, bank_id).Bind(2, std::int64_t{0});
    TF_RETURN_IF_ERROR(q->Run());
  }
  return txn.Commit();
}

Result<BankInfo> TraceStore::GetBank(const std::string& name) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(BankRow row, impl_->LoadBank(name));
  return row.info;
}

Result<std::vector<BankInfo>> TraceStore::ListBanks() const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlListBanks));
  std::vector<BankInfo> out;
  for (;;) {
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    out.push_back(ReadBankRow(*q).info);
  }
  return out;
}

Result<std::vector<RoundInfo>> TraceStore::ListRounds(const std::string& bank) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  std::vector<RoundInfo> out;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlRoundsOf));
    q->Bind(1, b.bank_id);
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      RoundInfo r;
      r.round = q->Int(0);
      r.created_unix_s = q->Int(1);
      out.push_back(r);
    }
  }
  // A fork's rounds <= fork_round hold its parent's traces: count over the lineage.
  TF_ASSIGN_OR_RETURN(std::vector<LineageLink> links, impl_->Lineage(b));
  for (const LineageLink& l : links) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlRoundCounts));
    q->Bind(1, l.bank_id).Bind(2, l.max_round);
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      const std::int64_t round = q->Int(0);
      auto it = std::find_if(out.begin(), out.end(), [&](const RoundInfo& r) { return r.round == round; });
      if (it == out.end()) continue;
      it->traces.success += q->Int(1);
      it->traces.failure += q->Int(2);
    }
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

Result<BankStats> TraceStore::Stats(const std::string& bank, std::int64_t as_of_round) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  TF_RETURN_IF_ERROR(impl_->CheckRound(b, as_of_round));
  TF_ASSIGN_OR_RETURN(std::vector<LineageLink> links, impl_->Lineage(b));
  BankStats stats;
  for (const LineageLink& l : links) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlStats));
    q->Bind(1, l.bank_id)
        .Bind(2, std::int64_t{b.info.anchor_stride})
        .Bind(3, std::min(l.max_round, as_of_round));
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      const bool success = q->Int(0) == static_cast<std::int64_t>(Outcome::kSuccess);
      (success ? stats.traces.success : stats.traces.failure) += q->Int(1);
      (success ? stats.steps.success : stats.steps.failure) += q->Int(2);
      (success ? stats.anchors.success : stats.anchors.failure) += q->Int(3);
    }
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return stats;
}

// ---- Retrieval heads ----------------------------------------------------------------

Status TraceStore::RegisterHead(const HeadRecord& head) {
  TF_RETURN_IF_ERROR(ValidateFingerprint(head.fingerprint));
  if (!IsJsonObject(head.metadata_json)) {
    return Status::InvalidArgument("head " + head.fingerprint + ": metadata is not a JSON object");
  }
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGetHead));
    q->Bind(1, head.fingerprint);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (row) {
      if (q->Text(1) == head.metadata_json && q->Text(2) == head.path) return Status::Ok();
      return Status::AlreadyExists("head " + head.fingerprint + " is registered with another path or metadata");
    }
  }
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertHead));
    q->Bind(1, head.fingerprint).Bind(2, head.metadata_json).Bind(3, head.path);
    TF_RETURN_IF_ERROR(q->Run());
  }
  return txn.Commit();
}

Result<HeadRecord> TraceStore::GetHead(const std::string& fingerprint) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGetHead));
  q->Bind(1, fingerprint);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return Status::NotFound("retrieval head " + fingerprint + " is not registered");
  HeadRecord h;
  h.fingerprint = q->Text(0);
  h.metadata_json = q->Text(1);
  h.path = q->Text(2);
  return h;
}

Status TraceStore::SetBankHead(const std::string& bank, const std::string& fingerprint) {
  TF_RETURN_IF_ERROR(ValidateFingerprint(fingerprint));
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  if (b.info.head_fingerprint == fingerprint) return Status::Ok();
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGetHead));
    q->Bind(1, fingerprint);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return Status::NotFound("retrieval head " + fingerprint + " is not registered");
  }
  {
    TF_ASSIGN_OR_RETURN(std::int64_t n, impl_->CountVisibleTraces(b));
    if (n > 0) {
      return Status::FailedPrecondition("bank '" + bank + "' holds " + std::to_string(n) +
                                        " traces keyed by another head; re-keying is not supported");
    }
  }
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlSetBankHead));
    q->Bind(1, b.bank_id).Bind(2, fingerprint);
    TF_RETURN_IF_ERROR(q->Run());
  }
  return txn.Commit();
}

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
      TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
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
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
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
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

// ---- Reading ------------------------------------------------------------------------

Status TraceStore::ForEachAnchor(const std::string& bank, std::int64_t as_of_round,
                                 const std::function<Status(Outcome, const float*, const AnchorRef&)>& fn) const {
  std::lock_guard lock(impl_->mu);
  // One read transaction: every anchor comes from the same snapshot.
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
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
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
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
Result<StoredTrace> ReadTraceOn(sqlite3* db, StmtCache& stmts, std::int64_t trace_id) {
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(db, Txn::Kind::kRead));
  StoredTrace out;
  out.trace_id = trace_id;
  TraceData& t = out.data;
  std::size_t kd = 0, ad = 0, hd = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, UseOn(db, stmts, kSqlGetTrace));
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
  const auto L = static_cast<std::size_t>(t.length);
  t.keys.resize(L * kd);
  t.actions.resize(L * ad);
  t.progress.resize(L);
  std::size_t n_gripper = 0, n_head = 0, n = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, UseOn(db, stmts, kSqlGetSteps));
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
    return ReadTraceOn((*lease).db.get(), (*lease).stmts, trace_id);
  }
  std::lock_guard lock(impl_->mu);
  return ReadTraceOn(impl_->db.get(), impl_->stmts, trace_id);
}

Result<std::vector<TraceSummary>> TraceStore::ListTraces(const std::string& bank, std::int64_t as_of_round) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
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

// ---- Maintenance --------------------------------------------------------------------

Status TraceStore::IntegrityCheck() const {
  std::lock_guard lock(impl_->mu);
  sqlite3* db = impl_->db.get();
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(db, Txn::Kind::kRead));
  auto collect = [&](const char* sql, int columns) -> Result<std::vector<std::string>> {
    sqlite3_stmt* raw = nullptr;
    const int rc = sqlite3_prepare_v2(db, sql, -1, &raw, nullptr);
    if (rc != SQLITE_OK) return SqlError(db, rc, std::string("preparing '") + sql + "'");
    StmtPtr stmt(raw);
    Query q(db, stmt.get());
    std::vector<std::string> rows;
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q.Step());
      if (!row || rows.size() >= 5) break;
      std::string line;
      for (int c = 0; c < columns; ++c) line += (c ? " " : "") + q.Text(c);
      rows.push_back(std::move(line));
    }
    return rows;
  };
  auto join = [](const std::vector<std::string>& rows) {
    std::string s;
    for (const auto& r : rows) s += (s.empty() ? "" : "; ") + r;
    return s;
  };
  TF_ASSIGN_OR_RETURN(auto integrity, collect("PRAGMA integrity_check", 1));
  if (integrity.size() != 1 || integrity[0] != "ok") {
    return Status::DataLoss("integrity_check: " + join(integrity));
  }
  TF_ASSIGN_OR_RETURN(auto fk, collect("PRAGMA foreign_key_check", 4));
  if (!fk.empty()) return Status::DataLoss("foreign_key_check (table rowid parent fkid): " + join(fk));
  TF_ASSIGN_OR_RETURN(auto broken, collect(kSqlBrokenTraces, 6));
  if (!broken.empty()) {
    return Status::DataLoss("traces not whole (trace_id length steps min max bad_blobs): " + join(broken));
  }
  return txn.Commit();
}

Status TraceStore::Checkpoint() {
  std::lock_guard lock(impl_->mu);
  if (impl_->options.read_only) return Status::FailedPrecondition("Checkpoint on a read-only store");
  int log_frames = 0, done_frames = 0;
  const int rc = sqlite3_wal_checkpoint_v2(impl_->db.get(), nullptr, SQLITE_CHECKPOINT_TRUNCATE, &log_frames,
                                           &done_frames);
  if (rc != SQLITE_OK) return SqlError(impl_->db.get(), rc, "WAL checkpoint (TRUNCATE)");
  return Status::Ok();
}

}  // namespace traceflow::bank
