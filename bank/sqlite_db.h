// The SQLite implementation of the store's connection (sql_db.h): owning handles, SQLite
// codes mapped to Status, cached prepared statements, transactions. Internal to bank/.
//
// Thread safety: a connection is used by one thread at a time (the store serializes).
#pragma once

#include <sqlite3.h>

#include <cstdint>
#include <memory>
#include <string>
#include <string_view>
#include <unordered_map>

#include "bank/sql_db.h"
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

// One use of a prepared statement; on destruction it resets the statement and clears its
// bindings (so no read snapshot or borrowed blob outlives it). `owned` is set for a
// statement prepared for this use only (finalized with the Query).
class SqliteQuery final : public sql::Query {
 public:
  SqliteQuery(sqlite3* db, sqlite3_stmt* stmt, StmtPtr owned = nullptr)
      : db_(db), stmt_(stmt), owned_(std::move(owned)) {}
  ~SqliteQuery() override {
    sqlite3_reset(stmt_);
    sqlite3_clear_bindings(stmt_);
  }

  Query& Bind(int i, std::int64_t v) override { return Check(sqlite3_bind_int64(stmt_, i, v)); }
  Query& Bind(int i, double v) override { return Check(sqlite3_bind_double(stmt_, i, v)); }
  Query& Bind(int i, const std::string& v) override {
    return Check(sqlite3_bind_text(stmt_, i, v.data(), static_cast<int>(v.size()), SQLITE_TRANSIENT));
  }
  Query& BindNull(int i) override { return Check(sqlite3_bind_null(stmt_, i)); }
  Query& BindBlob(int i, const void* data, std::size_t bytes) override {
    return Check(sqlite3_bind_blob64(stmt_, i, data, bytes, SQLITE_STATIC));
  }

  Result<bool> Step() override;
  void Reset() override { sqlite3_reset(stmt_); }

  std::int64_t Int(int col) const override { return sqlite3_column_int64(stmt_, col); }
  double Double(int col) const override { return sqlite3_column_double(stmt_, col); }
  bool IsNull(int col) const override { return sqlite3_column_type(stmt_, col) == SQLITE_NULL; }
  std::string Text(int col) const override;
  const void* Blob(int col) const override { return sqlite3_column_blob(stmt_, col); }
  std::size_t Bytes(int col) const override { return static_cast<std::size_t>(sqlite3_column_bytes(stmt_, col)); }
  int ColumnCount() const override { return sqlite3_column_count(stmt_); }
  sql::ColumnType Type(int col) const override;
  std::string Sql() const override { return sqlite3_sql(stmt_); }

 private:
  Query& Check(int rc) {
    if (rc != SQLITE_OK && bind_rc_ == SQLITE_OK) bind_rc_ = rc;
    return *this;
  }
  sqlite3* db_;
  sqlite3_stmt* stmt_;
  StmtPtr owned_;
  int bind_rc_ = SQLITE_OK;
};

class SqliteConnection final : public sql::Connection {
 public:
  explicit SqliteConnection(DbPtr db) : db_(std::move(db)) {}
  ~SqliteConnection() override { stmts_.clear(); }  // finalized before the handle closes

  sql::Dialect dialect() const override { return sql::Dialect::kSqlite; }
  Result<std::unique_ptr<sql::Query>> Use(const char* sql) override;
  Result<std::unique_ptr<sql::Query>> Prepare(const std::string& sql) override;
  Status Exec(const std::string& sql) override;
  // BEGIN IMMEDIATE takes the write lock now (waiting up to busy_timeout), so a writer
  // never fails halfway through on a lock upgrade.
  Status BeginRead() override { return Exec("BEGIN DEFERRED"); }
  Status BeginWrite() override { return Exec("BEGIN IMMEDIATE"); }
  Status Commit() override { return Exec("COMMIT"); }
  void Rollback() override { sqlite3_exec(db_.get(), "ROLLBACK", nullptr, nullptr, nullptr); }
  Result<std::int64_t> LastInsertId() override { return sqlite3_last_insert_rowid(db_.get()); }
  std::int64_t Changes() override { return sqlite3_changes64(db_.get()); }

  sqlite3* handle() const { return db_.get(); }
  // Runs SQL that returns no rows on a handle of its own (a backup's target file).
  static Status ExecOn(sqlite3* db, const std::string& sql);

 private:
  DbPtr db_;
  std::unordered_map<const char*, StmtPtr> stmts_;  // keyed by the SQL constant's address
};

}  // namespace traceflow::bank::sqlite
