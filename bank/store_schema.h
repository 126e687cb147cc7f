// The store's schema (docs/bank.md, "Schema"): forward-only migrations, the schema version
// and application id, and the checks that a file or database is a TraceFlow store this
// build can open. SQLite in store_schema.cc, PostgreSQL in store_schema_pg.cc (the same
// tables and version numbers). Internal to bank/ (TraceStore::Open applies it).
#pragma once

#include <cstdint>
#include <string>

#include "bank/sql_db.h"
#include "common/status.h"

namespace traceflow::bank::store_schema {

// The schema version this build writes (the number of migrations).
int LatestVersion();

// OK when a file at `version` (PRAGMA user_version) can be opened by this build:
// FAILED_PRECONDITION for a newer version, another application's file, or tables without
// a TraceFlow version.
Status CheckVersion(sql::Connection& db, std::int64_t version, const std::string& path);

// Applies the missing migrations, one transaction each. The version is re-read under the
// write lock, so two processes opening a fresh file at once apply each step once.
Status Migrate(sql::Connection& db, const std::string& path);

// PostgreSQL: the schema version of the database behind `db` (0 when it holds no TraceFlow
// schema), FAILED_PRECONDITION for a database that holds other tables in the schema but no
// TraceFlow version, or a newer version than this build's.
Result<std::int64_t> PostgresVersion(sql::Connection& db, const std::string& location);

// PostgreSQL: creates or migrates the schema, under an advisory lock, so that replicas
// starting at once apply each step once.
Status MigratePostgres(sql::Connection& db, const std::string& location);

}  // namespace traceflow::bank::store_schema
