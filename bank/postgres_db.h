// The PostgreSQL implementation of the store's connection (sql_db.h), on libpq, and the
// listener that tells a replica another one changed a bank (LISTEN/NOTIFY). TraceStore::Open
// picks it for a postgresql:// location (docs/operations.md, "A fleet on PostgreSQL"); other
// modules use IsUrl and Redact only (the server logs its store without the password).
//
// What differs from SQLite, inside the connection:
// - the SQL constants write parameters ?N and the clock as SQLite does; the connection
//   rewrites them once per statement ($N, EXTRACT(EPOCH FROM now()));
// - a write transaction takes one transaction-level advisory lock that every TraceFlow
//   writer of the database takes (SQLite's BEGIN IMMEDIATE: one writer at a time, across
//   every replica), waiting up to lock_timeout (the store's busy timeout) → UNAVAILABLE;
// - a read transaction is REPEATABLE READ READ ONLY: one snapshot, as SQLite's;
// - a connection that broke (the server restarted, the network dropped) is re-established
//   at the start of the next transaction or statement outside one; the call that found it
//   broken fails UNAVAILABLE, so that nothing is half-written.
//
// Thread safety: a connection is used by one thread at a time (the store serializes).
#pragma once

#include <chrono>
#include <cstdint>
#include <memory>
#include <string>

#include "bank/sql_db.h"
#include "common/status.h"

namespace traceflow::bank::postgres {

// True for a location that names a PostgreSQL database: postgresql://… or postgres://….
bool IsUrl(const std::string& location);

// The URL with its password replaced by "***" (for messages and logs).
std::string Redact(const std::string& url);

struct ConnectOptions {
  int lock_timeout_ms = 5000;     // wait for the write lock (and any row lock) before UNAVAILABLE
  bool read_only = false;         // every transaction READ ONLY (the inspector's store)
  bool synchronous_commit = true; // off: a crash of the database may lose the last commits
  int connect_timeout_s = 5;      // unless the URL sets connect_timeout
};

// Connects to the database at `url` and sets the session up. UNAVAILABLE when the server
// cannot be reached, FAILED_PRECONDITION when it refuses the login or is older than 12.
Result<std::unique_ptr<sql::Connection>> Connect(const std::string& url, const ConnectOptions& options);

// The channel every change to a bank (new bank, traces, round, pin, fork, head) is
// announced on; the store sends it inside the writing transaction (delivered at commit).
inline constexpr char kChangeChannel[] = "traceflow_bank_changes";

// A connection that LISTENs on kChangeChannel.
class ChangeListener {
 public:
  static Result<std::unique_ptr<ChangeListener>> Open(const std::string& url, int connect_timeout_s = 5);
  ~ChangeListener();
  ChangeListener(const ChangeListener&) = delete;
  ChangeListener& operator=(const ChangeListener&) = delete;

  // Waits up to `timeout` for a notification. True when one (or several) arrived, false on
  // timeout; UNAVAILABLE when the connection broke (the next call reconnects: a caller
  // that polls on timeouts loses nothing but latency).
  Result<bool> Wait(std::chrono::milliseconds timeout);

 private:
  struct Impl;
  explicit ChangeListener(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace traceflow::bank::postgres
