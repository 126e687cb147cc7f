// TraceStore: opening (schema via store_schema), banks and their rounds, retrieval heads,
// maintenance. Traces (import, rounds, reading) are in trace_store_traces.cc, pins and forks
// in trace_store_lineage.cc, episodes in trace_store_episodes.cc, the online backup in
// trace_store_backup.cc.
#include "bank/trace_store_impl.h"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <string_view>
#include <thread>
#include <utility>

#include "bank/postgres_db.h"
#include "bank/sqlite_db.h"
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

using sqlite::DbPtr;
using sqlite::SqlError;
using sqlite::SqliteConnection;

// A connection of the store that only reads (TraceStoreOptions::read_connections).
Result<std::unique_ptr<sql::Connection>> OpenReadConnection(const std::string& path, const TraceStoreOptions& options) {
  const int flags = (options.read_only ? SQLITE_OPEN_READONLY : SQLITE_OPEN_READWRITE) | SQLITE_OPEN_NOMUTEX;
  sqlite3* raw = nullptr;
  const int rc = sqlite3_open_v2(path.c_str(), &raw, flags, nullptr);
  DbPtr db(raw);  // sqlite3_open_v2 allocates a handle even on failure
  if (rc != SQLITE_OK) return SqlError(db.get(), rc, "opening a read connection to '" + path + "'");
  sqlite3_extended_result_codes(db.get(), 1);
  sqlite3_busy_timeout(db.get(), options.busy_timeout_ms);
  auto conn = std::make_unique<SqliteConnection>(std::move(db));
  TF_RETURN_IF_ERROR(conn->Exec("PRAGMA query_only = ON"));
  return std::unique_ptr<sql::Connection>(std::move(conn));
}

postgres::ConnectOptions PostgresOptions(const TraceStoreOptions& options) {
  postgres::ConnectOptions o;
  o.lock_timeout_ms = options.busy_timeout_ms;
  o.read_only = options.read_only;
  // PostgreSQL's synchronous_commit = off may lose the last commits in a crash of the
  // database and never corrupts it: SQLite's NORMAL (and OFF) promise, never less.
  o.synchronous_commit = options.synchronous == Synchronous::kFull;
  return o;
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
  if (postgres::IsUrl(path)) return OpenPostgres(path, options);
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
  sqlite3_extended_result_codes(db.get(), 1);
  sqlite3_busy_timeout(db.get(), options.busy_timeout_ms);
  auto conn = std::make_unique<SqliteConnection>(std::move(db));
  SqliteConnection& d = *conn;

  // Refuse a newer or foreign file before changing anything in it (even its journal mode).
  // One read transaction, so that version and tables come from one snapshot even while
  // another process migrates the file.
  std::int64_t version = 0;
  {
    TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(d, Txn::Kind::kRead));
    TF_ASSIGN_OR_RETURN(version, sql::QueryInt(d, "PRAGMA user_version"));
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
    Result<std::string> switched = sql::QueryText(d, "PRAGMA journal_mode = WAL");
    while (!switched.ok() && switched.status().code() == StatusCode::kUnavailable &&
           std::chrono::steady_clock::now() < give_up) {
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
      switched = sql::QueryText(d, "PRAGMA journal_mode = WAL");
    }
    TF_ASSIGN_OR_RETURN(std::string mode, std::move(switched));
    if (mode != "wal") return Status::Internal("'" + path + "' refused WAL mode (journal_mode=" + mode + ")");
  }
  const std::string sync = std::string("PRAGMA synchronous = ") + SynchronousName(options.synchronous);
  TF_RETURN_IF_ERROR(d.Exec(sync));
  TF_RETURN_IF_ERROR(d.Exec("PRAGMA foreign_keys = ON"));
  if (!options.read_only) TF_RETURN_IF_ERROR(store_schema::Migrate(d, path));

  auto impl = std::make_unique<Impl>();
  impl->db = std::move(conn);
  impl->location = path;
  impl->options = options;
  // Read connections see the file as committed (WAL: each read is one snapshot).
  for (int i = 0; i < options.read_connections; ++i) {
    auto reader = std::make_unique<ReadConnection>();
    TF_ASSIGN_OR_RETURN(reader->db, OpenReadConnection(path, options));
    impl->idle_readers.push_back(std::move(reader));
  }
  return std::unique_ptr<TraceStore>(new TraceStore(std::move(impl)));
}

Result<std::unique_ptr<TraceStore>> TraceStore::OpenPostgres(const std::string& url, const TraceStoreOptions& options) {
  const std::string location = postgres::Redact(url);
  TF_ASSIGN_OR_RETURN(std::unique_ptr<sql::Connection> conn, postgres::Connect(url, PostgresOptions(options)));
  TF_ASSIGN_OR_RETURN(std::int64_t version, store_schema::PostgresVersion(*conn, location));
  if (version == 0 && (options.read_only || !options.create_if_missing)) {
    return Status::NotFound("no TraceFlow store in '" + location + "'");
  }
  if (options.read_only && version < store_schema::LatestVersion()) {
    return Status::FailedPrecondition("store '" + location + "' has schema version " + std::to_string(version) +
                                      " < " + std::to_string(store_schema::LatestVersion()) +
                                      "; open it read-write once to migrate");
  }
  if (!options.read_only) TF_RETURN_IF_ERROR(store_schema::MigratePostgres(*conn, location));
  auto impl = std::make_unique<Impl>();
  impl->db = std::move(conn);
  impl->location = location;
  impl->url = url;
  impl->options = options;
  for (int i = 0; i < options.read_connections; ++i) {
    auto reader = std::make_unique<ReadConnection>();
    postgres::ConnectOptions ro = PostgresOptions(options);
    ro.read_only = true;
    TF_ASSIGN_OR_RETURN(reader->db, postgres::Connect(url, ro));
    impl->idle_readers.push_back(std::move(reader));
  }
  return std::unique_ptr<TraceStore>(new TraceStore(std::move(impl)));
}

bool TraceStore::IsPostgres() const { return impl_->postgres(); }

const std::string& TraceStore::Location() const { return impl_->location; }

Result<int> TraceStore::SchemaVersion() const {
  std::lock_guard lock(impl_->mu);
  if (impl_->postgres()) {
    TF_ASSIGN_OR_RETURN(std::int64_t v, store_schema::PostgresVersion(*impl_->db, impl_->location));
    return static_cast<int>(v);
  }
  TF_ASSIGN_OR_RETURN(std::int64_t v, sql::QueryInt(*impl_->db, "PRAGMA user_version"));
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
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kWrite));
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
    TF_ASSIGN_OR_RETURN(bank_id, impl_->db->LastInsertId());
  }
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertRound));
    q->Bind(1, bank_id).Bind(2, std::int64_t{0});
    TF_RETURN_IF_ERROR(q->Run());
  }
  TF_RETURN_IF_ERROR(impl_->db->AnnounceChange());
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
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kRead));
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
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kRead));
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
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlCountTruncatedEpisodes));
    q->Bind(1, b.bank_id);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (row) stats.truncated_episodes = q->Int(0);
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
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kWrite));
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
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kWrite));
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
  TF_RETURN_IF_ERROR(impl_->db->AnnounceChange());
  return txn.Commit();
}

// ---- Maintenance --------------------------------------------------------------------

Status TraceStore::IntegrityCheck() const {
  std::lock_guard lock(impl_->mu);
  sql::Connection& db = *impl_->db;
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(db, Txn::Kind::kRead));
  auto collect = [&](const char* sql, int columns) -> Result<std::vector<std::string>> {
    TF_ASSIGN_OR_RETURN(std::unique_ptr<Query> q, db.Prepare(sql));
    std::vector<std::string> rows;
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row || rows.size() >= 5) break;
      std::string line;
      for (int c = 0; c < columns; ++c) line += (c ? " " : "") + q->Text(c);
      rows.push_back(std::move(line));
    }
    return rows;
  };
  auto join = [](const std::vector<std::string>& rows) {
    std::string s;
    for (const auto& r : rows) s += (s.empty() ? "" : "; ") + r;
    return s;
  };
  // PostgreSQL checks its own pages and enforces foreign keys on every write; SQLite is
  // asked to check both.
  if (!impl_->postgres()) {
    TF_ASSIGN_OR_RETURN(auto integrity, collect("PRAGMA integrity_check", 1));
    if (integrity.size() != 1 || integrity[0] != "ok") {
      return Status::DataLoss("integrity_check: " + join(integrity));
    }
    TF_ASSIGN_OR_RETURN(auto fk, collect("PRAGMA foreign_key_check", 4));
    if (!fk.empty()) return Status::DataLoss("foreign_key_check (table rowid parent fkid): " + join(fk));
  }
  TF_ASSIGN_OR_RETURN(auto broken, collect(kSqlBrokenTraces, 6));
  if (!broken.empty()) {
    return Status::DataLoss("traces not whole (trace_id length steps min max bad_blobs): " + join(broken));
  }
  return txn.Commit();
}

Status TraceStore::Checkpoint() {
  std::lock_guard lock(impl_->mu);
  if (impl_->options.read_only) return Status::FailedPrecondition("Checkpoint on a read-only store");
  if (impl_->postgres()) return Status::Ok();  // no WAL file of ours: the database checkpoints itself
  sqlite3* handle = static_cast<SqliteConnection&>(*impl_->db).handle();
  int log_frames = 0, done_frames = 0;
  const int rc = sqlite3_wal_checkpoint_v2(handle, nullptr, SQLITE_CHECKPOINT_TRUNCATE, &log_frames, &done_frames);
  if (rc != SQLITE_OK) return SqlError(handle, rc, "WAL checkpoint (TRUNCATE)");
  return Status::Ok();
}

}  // namespace traceflow::bank
