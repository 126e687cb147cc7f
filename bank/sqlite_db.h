// Small RAII helpers over the SQLite C API, shared by the store's files (TraceStore's
// queries, its schema and migrations): owning handles, SQLite codes mapped to Status,
// one-shot statements, prepared-statement use, and transactions that roll back unless
// committed. Internal to bank/: nothing here is part of the store's interface.
//
// Thread safety: a connection is used by one thread at a time (the store serializes).
#pragma once

#include <sqlite3.h>

#include <cstdint>
#include <memory>
#include <string>
#include <string_view>
#include <utility>

#include "common/status.h"

namespace traceflow::bank::sqlite {

struct DbCloser {
  void operator()(sqlite3* db) const { sqlite3_close_v2(db); }
};
using DbPtr = std::unique_ptr<sqlite3, DbCloser>;

struct StmtFinalizer {
  void operator()(sqlite3_stmt* s) const { sqlite3_finalize(s); }
};
using StmtPtr = std::unique_ptr<sqlite3_stmt, StmtFinalizer>;

// Maps a SQLite result code to a Status with the connection's message (and counts it in
// StoreFailures(), bank/trace_store.h): BUSY/LOCKED →
// UNAVAILABLE, CORRUPT → DATA_LOSS, NOTADB/READONLY → FAILED_PRECONDITION, FULL/NOMEM →
// RESOURCE_EXHAUSTED, CANTOPEN → NOT_FOUND, anything else INTERNAL.
Status SqlError(sqlite3* db, int rc, std::string_view what);

// Runs SQL that returns no rows (may hold several statements).
Status Exec(sqlite3* db, const char* sql);

// One use of a prepared statement: binds, steps, reads columns, and on destruction resets
// the statement and clears its bindings (so no read snapshot or borrowed blob outlives it).
class Query {
 public:
  Query(sqlite3* db, sqlite3_stmt* stmt) : db_(db), stmt_(stmt) {}
  ~Query() {
    sqlite3_reset(stmt_);
    sqlite3_clear_bindings(stmt_);
  }
  Query(const Query&) = delete;
  Query& operator=(const Query&) = delete;

  Query& Bind(int i, std::int64_t v) { return Check(sqlite3_bind_int64(stmt_, i, v)); }
  Query& Bind(int i, double v) { return Check(sqlite3_bind_double(stmt_, i, v)); }
  Query& Bind(int i, const std::string& v) {
    return Check(sqlite3_bind_text(stmt_, i, v.data(), static_cast<int>(v.size()), SQLITE_TRANSIENT));
  }
  Query& BindNull(int i) { return Check(sqlite3_bind_null(stmt_, i)); }
  // Borrows `bytes` until this Query is destroyed or the parameter is rebound.
  Query& BindBlob(int i, const void* data, std::size_t bytes) {
    return Check(sqlite3_bind_blob64(stmt_, i, data, bytes, SQLITE_STATIC));
  }

  // True with a row to read, false when done.
  Result<bool> Step() {
    if (bind_rc_ != SQLITE_OK) return SqlError(db_, bind_rc_, "binding a parameter");
    const int rc = sqlite3_step(stmt_);
    if (rc == SQLITE_ROW) return true;
    if (rc == SQLITE_DONE) return false;
    return SqlError(db_, rc, std::string("running '") + sqlite3_sql(stmt_) + "'");
  }
  // Rewinds the statement for another run; bindings stay until rebound.
  void Reset() { sqlite3_reset(stmt_); }
  // Runs a statement that returns no row.
  Status Run() {
    TF_ASSIGN_OR_RETURN(bool row, Step());
    if (row) return Status::Internal(std::string("unexpected row from '") + sqlite3_sql(stmt_) + "'");
    return Status::Ok();
  }

  std::int64_t Int(int col) const { return sqlite3_column_int64(stmt_, col); }
  double Double(int col) const { return sqlite3_column_double(stmt_, col); }
  bool IsNull(int col) const { return sqlite3_column_type(stmt_, col) == SQLITE_NULL; }
  std::string Text(int col) const {
    const auto* p = sqlite3_column_text(stmt_, col);
    const int n = sqlite3_column_bytes(stmt_, col);
    return p == nullptr ? std::string() : std::string(reinterpret_cast<const char*>(p), static_cast<std::size_t>(n));
  }
  // The blob's bytes (valid until the next Step) and its size.
  const void* Blob(int col) const { return sqlite3_column_blob(stmt_, col); }
  std::size_t Bytes(int col) const { return static_cast<std::size_t>(sqlite3_column_bytes(stmt_, col)); }

 private:
  Query& Check(int rc) {
    if (rc != SQLITE_OK && bind_rc_ == SQLITE_OK) bind_rc_ = rc;
    return *this;
  }
  sqlite3* db_;
  sqlite3_stmt* stmt_;
  int bind_rc_ = SQLITE_OK;
};

// A transaction that rolls back unless committed.
class Txn {
 public:
  enum class Kind { kRead, kWrite };
  static Result<Txn> Begin(sqlite3* db, Kind kind) {
    // BEGIN IMMEDIATE takes the write lock now (waiting up to busy_timeout), so a writer
    // never fails halfway through on a lock upgrade.
    TF_RETURN_IF_ERROR(Exec(db, kind == Kind::kWrite ? "BEGIN IMMEDIATE" : "BEGIN DEFERRED"));
    return Txn(db);
  }
  Txn(Txn&& other) noexcept : db_(std::exchange(other.db_, nullptr)) {}
  Txn& operator=(Txn&&) = delete;
  ~Txn() {
    if (db_ != nullptr) sqlite3_exec(db_, "ROLLBACK", nullptr, nullptr, nullptr);
  }
  Status Commit() {
    TF_RETURN_IF_ERROR(Exec(db_, "COMMIT"));
    db_ = nullptr;
    return Status::Ok();
  }

 private:
  explicit Txn(sqlite3* db) : db_(db) {}
  sqlite3* db_;
};


// Runs a one-row statement (a PRAGMA or a COUNT) and returns column 0 read by `read`.
template <typename Read>
auto QueryOne(sqlite3* db, const char* sql, Read read) -> Result<decltype(read(std::declval<const Query&>()))> {
  sqlite3_stmt* raw = nullptr;
  const int rc = sqlite3_prepare_v2(db, sql, -1, &raw, nullptr);
  if (rc != SQLITE_OK) return SqlError(db, rc, std::string("preparing '") + sql + "'");
  StmtPtr stmt(raw);
  Query q(db, stmt.get());
  TF_ASSIGN_OR_RETURN(bool row, q.Step());
  if (!row) return Status::Internal(std::string("no result from '") + sql + "'");
  return read(q);
}

// Column 0 of a one-row statement, as an integer or as text.
Result<std::int64_t> PragmaInt(sqlite3* db, const char* sql);
Result<std::string> PragmaText(sqlite3* db, const char* sql);


}  // namespace traceflow::bank::sqlite
