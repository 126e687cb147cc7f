// The store's view of a database connection, with two implementations: SQLite (the
// embedded default, sqlite_db.*) and PostgreSQL (a fleet's shared store, postgres_db.*).
// TraceStore's queries are written once against this interface, in SQL both engines run
// (trace_store_impl.h); what differs (placeholders, the clock, locks, schema versions) is
// inside the connection. Internal to bank/: nothing here is part of the store's interface.
//
// Thread safety: a connection is used by one thread at a time (the store serializes).
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <utility>

#include "common/status.h"

namespace traceflow::bank::sql {

enum class Dialect { kSqlite, kPostgres };

// A column's value type in a result row (for copying rows between stores).
enum class ColumnType { kNull, kInteger, kReal, kText, kBlob };

// One use of a statement: binds, steps, reads columns. Parameters are numbered from 1 (the
// SQL writes them ?1, ?2, ...). Column reads are valid until the next Step or Reset.
class Query {
 public:
  virtual ~Query() = default;
  Query(const Query&) = delete;
  Query& operator=(const Query&) = delete;

  virtual Query& Bind(int i, std::int64_t v) = 0;
  virtual Query& Bind(int i, double v) = 0;
  virtual Query& Bind(int i, const std::string& v) = 0;
  virtual Query& BindNull(int i) = 0;
  // Borrows `bytes` until this Query is destroyed or the parameter is rebound.
  virtual Query& BindBlob(int i, const void* data, std::size_t bytes) = 0;

  // True with a row to read, false when done.
  virtual Result<bool> Step() = 0;
  // Rewinds the statement for another run; bindings stay until rebound.
  virtual void Reset() = 0;
  // Runs a statement that returns no row.
  Status Run();

  virtual std::int64_t Int(int col) const = 0;
  virtual double Double(int col) const = 0;
  virtual bool IsNull(int col) const = 0;
  virtual std::string Text(int col) const = 0;
  // The blob's bytes (valid until the next Step) and its size.
  virtual const void* Blob(int col) const = 0;
  virtual std::size_t Bytes(int col) const = 0;
  virtual int ColumnCount() const = 0;
  virtual ColumnType Type(int col) const = 0;

  // The statement's SQL, for messages.
  virtual std::string Sql() const = 0;

 protected:
  Query() = default;
};

class Connection {
 public:
  virtual ~Connection() = default;
  Connection(const Connection&) = delete;
  Connection& operator=(const Connection&) = delete;

  virtual Dialect dialect() const = 0;

  // A Query of `sql`, which must be a string constant (its statement is prepared once and
  // cached by address).
  virtual Result<std::unique_ptr<Query>> Use(const char* sql) = 0;
  // A Query of any SQL, prepared for this use only.
  virtual Result<std::unique_ptr<Query>> Prepare(const std::string& sql) = 0;
  // Runs SQL that returns no rows (may hold several statements).
  virtual Status Exec(const std::string& sql) = 0;

  // Transactions. A write transaction holds the store's one write lock (SQLite: BEGIN
  // IMMEDIATE; PostgreSQL: a transaction-level advisory lock that every writer of the
  // database takes), waiting up to the store's busy timeout, then UNAVAILABLE. A read
  // transaction reads one snapshot.
  virtual Status BeginRead() = 0;
  virtual Status BeginWrite() = 0;
  // A write transaction that touches rows of one episode only: it takes those rows' locks
  // itself (SELECT ... FOR UPDATE on PostgreSQL) instead of the store's write lock, so that
  // the steps of many robots land in parallel across replicas. SQLite: BeginWrite.
  virtual Status BeginRowWrite() { return BeginWrite(); }
  virtual Status Commit() = 0;
  virtual void Rollback() = 0;  // best effort; never fails

  // The id the last INSERT into a table with a generated key gave its row.
  virtual Result<std::int64_t> LastInsertId() = 0;
  // Rows changed by the last INSERT, UPDATE or DELETE.
  virtual std::int64_t Changes() = 0;

  // Inside a write transaction that changed what a server holds in memory (banks, traces,
  // rounds, pins, heads): tells the other servers on this database at commit (PostgreSQL's
  // NOTIFY). SQLite: nothing (other processes see changes when they poll).
  virtual Status AnnounceChange() { return Status::Ok(); }

 protected:
  Connection() = default;
};

// A transaction that rolls back unless committed.
class Txn {
 public:
  enum class Kind { kRead, kWrite, kRowWrite };
  static Result<Txn> Begin(Connection& db, Kind kind) {
    TF_RETURN_IF_ERROR(kind == Kind::kWrite      ? db.BeginWrite()
                       : kind == Kind::kRowWrite ? db.BeginRowWrite()
                                                 : db.BeginRead());
    return Txn(&db);
  }
  Txn(Txn&& other) noexcept : db_(std::exchange(other.db_, nullptr)) {}
  Txn& operator=(Txn&&) = delete;
  ~Txn() {
    if (db_ != nullptr) db_->Rollback();
  }
  // On failure the transaction stays open and rolls back on destruction.
  Status Commit() {
    TF_RETURN_IF_ERROR(db_->Commit());
    db_ = nullptr;
    return Status::Ok();
  }

 private:
  explicit Txn(Connection* db) : db_(db) {}
  Connection* db_;
};

// Runs a one-row statement (a COUNT, a PRAGMA) and returns what `read` makes of the row.
template <typename Read>
auto QueryOne(Connection& db, const std::string& sql, Read read)
    -> Result<decltype(read(std::declval<const Query&>()))> {
  TF_ASSIGN_OR_RETURN(std::unique_ptr<Query> q, db.Prepare(sql));
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return Status::Internal("no result from '" + sql + "'");
  return read(*q);
}

// Column 0 of a one-row statement, as an integer or as text.
Result<std::int64_t> QueryInt(Connection& db, const std::string& sql);
Result<std::string> QueryText(Connection& db, const std::string& sql);

// Counts one failed database call in StoreFailures() (bank/trace_store.h).
void CountFailure();

}  // namespace traceflow::bank::sql
