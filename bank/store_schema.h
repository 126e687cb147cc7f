// The store's SQLite schema (docs/bank.md, "Schema"): forward-only migrations, the file's
// schema version and application id, and the checks that a file is a TraceFlow store this
// build can open. Internal to bank/ (TraceStore::Open applies it).
#pragma once

#include <sqlite3.h>

#include <cstdint>
#include <string>

#include "common/status.h"

namespace traceflow::bank::store_schema {

// The schema version this build writes (the number of migrations).
int LatestVersion();

// OK when a file at `version` (PRAGMA user_version) can be opened by this build:
// FAILED_PRECONDITION for a newer version, another application's file, or tables without
// a TraceFlow version.
Status CheckVersion(sqlite3* db, std::int64_t version, const std::string& path);

// Applies the missing migrations, one transaction each. The version is re-read under the
// write lock, so two processes opening a fresh file at once apply each step once.
Status Migrate(sqlite3* db, const std::string& path);

}  // namespace traceflow::bank::store_schema
