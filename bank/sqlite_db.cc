#include "bank/sqlite_db.h"

#include <atomic>

#include "bank/trace_store.h"

namespace traceflow::bank {
namespace {

std::atomic<std::uint64_t> g_store_failures{0};

}  // namespace

std::uint64_t StoreFailures() { return g_store_failures.load(std::memory_order_relaxed); }

namespace sqlite {

Status SqlError(sqlite3* db, int rc, std::string_view what) {
  g_store_failures.fetch_add(1, std::memory_order_relaxed);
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

Status Exec(sqlite3* db, const char* sql) {
  const int rc = sqlite3_exec(db, sql, nullptr, nullptr, nullptr);
  if (rc != SQLITE_OK) return SqlError(db, rc, "executing '" + std::string(sql).substr(0, 80) + "'");
  return Status::Ok();
}

Result<std::int64_t> PragmaInt(sqlite3* db, const char* sql) {
  return QueryOne(db, sql, [](const Query& q) { return q.Int(0); });
}

Result<std::string> PragmaText(sqlite3* db, const char* sql) {
  return QueryOne(db, sql, [](const Query& q) { return q.Text(0); });
}

}  // namespace sqlite
}  // namespace traceflow::bank
