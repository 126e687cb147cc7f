#include "bank/sqlite_db.h"

#include <atomic>

#include "bank/trace_store.h"

namespace traceflow::bank {
namespace {

std::atomic<std::uint64_t> g_store_failures{0};

}  // namespace

std::uint64_t StoreFailures() { return g_store_failures.load(std::memory_order_relaxed); }

namespace sql {

void CountFailure() { g_store_failures.fetch_add(1, std::memory_order_relaxed); }

Status Query::Run() {
  TF_ASSIGN_OR_RETURN(bool row, Step());
  if (row) return Status::Internal("unexpected row from '" + Sql() + "'");
  return Status::Ok();
}

Result<std::int64_t> QueryInt(Connection& db, const std::string& sql) {
  return QueryOne(db, sql, [](const Query& q) { return q.Int(0); });
}

Result<std::string> QueryText(Connection& db, const std::string& sql) {
  return QueryOne(db, sql, [](const Query& q) { return q.Text(0); });
}

}  // namespace sql

namespace sqlite {

Status SqlError(sqlite3* db, int rc, std::string_view what) {
  sql::CountFailure();
  std::string msg(what);
  msg += ": ";
  msg += db != nullptr ? sqlite3_errmsg(db) : sqlite3_errstr(rc);
  msg += " (";
  msg += sqlite3_errstr(rc);
  msg += ")";
  switch (rc & 0xff) {
    case SQLITE_BUSY:
    case SQLITE_LOCKED:
      return Status::Unavailable(std::move(msg));
    case SQLITE_CORRUPT:
      return Status::DataLoss(std::move(msg));
    case SQLITE_NOTADB:
    case SQLITE_READONLY:
      return Status::FailedPrecondition(std::move(msg));
    case SQLITE_FULL:
    case SQLITE_NOMEM:
      return Status::ResourceExhausted(std::move(msg));
    case SQLITE_CANTOPEN:
      return Status::NotFound(std::move(msg));
    default:
      return Status::Internal(std::move(msg));
  }
}

Result<bool> SqliteQuery::Step() {
  if (bind_rc_ != SQLITE_OK) return SqlError(db_, bind_rc_, "binding a parameter");
  const int rc = sqlite3_step(stmt_);
  if (rc == SQLITE_ROW) return true;
  if (rc == SQLITE_DONE) return false;
  return SqlError(db_, rc, std::string("running '") + sqlite3_sql(stmt_) + "'");
}

std::string SqliteQuery::Text(int col) const {
  const auto* p = sqlite3_column_text(stmt_, col);
  const int n = sqlite3_column_bytes(stmt_, col);
  return p == nullptr ? std::string() : std::string(reinterpret_cast<const char*>(p), static_cast<std::size_t>(n));
}

sql::ColumnType SqliteQuery::Type(int col) const {
  switch (sqlite3_column_type(stmt_, col)) {
    case SQLITE_INTEGER: return sql::ColumnType::kInteger;
    case SQLITE_FLOAT: return sql::ColumnType::kReal;
    case SQLITE_TEXT: return sql::ColumnType::kText;
    case SQLITE_BLOB: return sql::ColumnType::kBlob;
    default: return sql::ColumnType::kNull;
  }
}

Result<std::unique_ptr<sql::Query>> SqliteConnection::Use(const char* sql) {
  auto it = stmts_.find(sql);
  if (it == stmts_.end()) {
    sqlite3_stmt* raw = nullptr;
    const int rc = sqlite3_prepare_v3(db_.get(), sql, -1, SQLITE_PREPARE_PERSISTENT, &raw, nullptr);
    if (rc != SQLITE_OK) return SqlError(db_.get(), rc, std::string("preparing '") + sql + "'");
    it = stmts_.emplace(sql, StmtPtr(raw)).first;
  }
  return std::unique_ptr<sql::Query>(std::make_unique<SqliteQuery>(db_.get(), it->second.get()));
}

Result<std::unique_ptr<sql::Query>> SqliteConnection::Prepare(const std::string& sql) {
  sqlite3_stmt* raw = nullptr;
  const int rc = sqlite3_prepare_v2(db_.get(), sql.c_str(), -1, &raw, nullptr);
  if (rc != SQLITE_OK) return SqlError(db_.get(), rc, "preparing '" + sql + "'");
  StmtPtr owned(raw);
  return std::unique_ptr<sql::Query>(std::make_unique<SqliteQuery>(db_.get(), raw, std::move(owned)));
}

Status SqliteConnection::ExecOn(sqlite3* db, const std::string& sql) {
  const int rc = sqlite3_exec(db, sql.c_str(), nullptr, nullptr, nullptr);
  if (rc != SQLITE_OK) return SqlError(db, rc, "executing '" + sql.substr(0, 80) + "'");
  return Status::Ok();
}

Status SqliteConnection::Exec(const std::string& sql) { return ExecOn(db_.get(), sql); }

}  // namespace sqlite
}  // namespace traceflow::bank
