#include "bank/store_schema.h"

#include <iterator>

#include "bank/sql_db.h"

namespace traceflow::bank::store_schema {
namespace {

using sql::QueryInt;
using sql::Txn;

// Forward-only migrations: kMigrations[i] brings the file from version i to i + 1, in one
// transaction that also sets PRAGMA user_version. Never edit a step that has shipped; add
// a new one. See docs/bank.md ("Schema") for the tables and how later features extend them.
constexpr const char* kMigrations[] = {
    // v1: banks, rounds, tasks, traces, steps, retrieval heads.
    R"sql(
CREATE TABLE retrieval_heads (
  fingerprint    TEXT PRIMARY KEY NOT NULL,
  metadata_json  TEXT NOT NULL DEFAULT '{}',
  path           TEXT NOT NULL DEFAULT '',
  created_unix_s INTEGER NOT NULL DEFAULT (CAST(strftime('%s', 'now') AS INTEGER))
) WITHOUT ROWID;

CREATE TABLE banks (
  bank_id          INTEGER PRIMARY KEY,
  name             TEXT NOT NULL UNIQUE,
  key_dim          INTEGER NOT NULL CHECK (key_dim > 0),
  action_dim       INTEGER NOT NULL CHECK (action_dim > 0),
  anchor_stride    INTEGER NOT NULL CHECK (anchor_stride >= 1),
  head_input_dim   INTEGER NOT NULL DEFAULT 0 CHECK (head_input_dim >= 0),
  head_fingerprint TEXT REFERENCES retrieval_heads (fingerprint),
  created_unix_s   INTEGER NOT NULL DEFAULT (CAST(strftime('%s', 'now') AS INTEGER))
);

CREATE TABLE rounds (
  bank_id        INTEGER NOT NULL REFERENCES banks (bank_id) ON DELETE CASCADE,
  round          INTEGER NOT NULL CHECK (round >= 0),
  created_unix_s INTEGER NOT NULL DEFAULT (CAST(strftime('%s', 'now') AS INTEGER)),
  PRIMARY KEY (bank_id, round)
) WITHOUT ROWID;

CREATE TABLE tasks (
  task_id INTEGER PRIMARY KEY,
  name    TEXT NOT NULL UNIQUE
);

CREATE TABLE traces (
  trace_id       INTEGER PRIMARY KEY AUTOINCREMENT,
  bank_id        INTEGER NOT NULL,
  round          INTEGER NOT NULL,
  task_id        INTEGER NOT NULL REFERENCES tasks (task_id),
  outcome        INTEGER NOT NULL CHECK (outcome IN (0, 1)),
  source         INTEGER NOT NULL CHECK (source IN (0, 1)),
  length         INTEGER NOT NULL CHECK (length >= 1),
  metadata_json  TEXT NOT NULL DEFAULT '{}',
  created_unix_s INTEGER NOT NULL DEFAULT (CAST(strftime('%s', 'now') AS INTEGER)),
  FOREIGN KEY (bank_id, round) REFERENCES rounds (bank_id, round) ON DELETE CASCADE
);
CREATE INDEX traces_by_bank_round ON traces (bank_id, round);

CREATE TABLE steps (
  trace_id   INTEGER NOT NULL REFERENCES traces (trace_id) ON DELETE CASCADE,
  step       INTEGER NOT NULL CHECK (step >= 0),
  progress   REAL NOT NULL,
  gripper    REAL,
  key        BLOB NOT NULL,
  action     BLOB NOT NULL,
  head_input BLOB,
  PRIMARY KEY (trace_id, step)
);
)sql",
    // v2: pinning and forking of banks; recorded episodes (pending rollouts) and their steps.
    R"sql(
ALTER TABLE banks ADD COLUMN parent_bank_id INTEGER REFERENCES banks (bank_id);
ALTER TABLE banks ADD COLUMN fork_round INTEGER;
ALTER TABLE banks ADD COLUMN pinned_round INTEGER;

CREATE TABLE episodes (
  episode_id      INTEGER PRIMARY KEY AUTOINCREMENT,
  bank_id         INTEGER NOT NULL REFERENCES banks (bank_id) ON DELETE CASCADE,
  task_id         INTEGER NOT NULL REFERENCES tasks (task_id),
  collected_round INTEGER NOT NULL CHECK (collected_round >= 0),
  session_id      INTEGER NOT NULL DEFAULT 0,
  state           INTEGER NOT NULL DEFAULT 0 CHECK (state IN (0, 1, 2, 3)),
  outcome         INTEGER CHECK (outcome IN (0, 1)),
  length          INTEGER NOT NULL DEFAULT 0 CHECK (length >= 0),
  metadata_json   TEXT NOT NULL DEFAULT '{}',
  decided_round   INTEGER,
  trace_id        INTEGER REFERENCES traces (trace_id) ON DELETE SET NULL,
  reason          TEXT NOT NULL DEFAULT '',
  created_unix_s  INTEGER NOT NULL DEFAULT (CAST(strftime('%s', 'now') AS INTEGER)),
  updated_unix_s  INTEGER NOT NULL DEFAULT (CAST(strftime('%s', 'now') AS INTEGER))
);
CREATE INDEX episodes_by_bank_state ON episodes (bank_id, state, collected_round);

CREATE TABLE episode_steps (
  episode_id INTEGER NOT NULL REFERENCES episodes (episode_id) ON DELETE CASCADE,
  step       INTEGER NOT NULL CHECK (step >= 0),
  gripper    REAL,
  key        BLOB NOT NULL,
  action     BLOB NOT NULL,
  head_input BLOB,
  PRIMARY KEY (episode_id, step)
);
)sql",
    // v3: truncated episodes (docs/stacking.md, "Truncated episodes"): an episode whose
    // recording is known to be incomplete (the client executed more steps than the bank
    // holds, or said so) keeps its label but is never admitted by any rule.
    R"sql(
ALTER TABLE episodes ADD COLUMN truncated INTEGER NOT NULL DEFAULT 0 CHECK (truncated IN (0, 1));
ALTER TABLE episodes ADD COLUMN executed_steps INTEGER CHECK (executed_steps IS NULL OR executed_steps >= 0);
ALTER TABLE episodes ADD COLUMN truncated_reason TEXT NOT NULL DEFAULT '';
)sql",
};
constexpr int kLatestVersion = static_cast<int>(std::size(kMigrations));
// PRAGMA application_id of a TraceFlow store: "TFlw" as a big-endian int32.
constexpr std::int64_t kApplicationId = 0x54466C77;


}  // namespace

int LatestVersion() { return kLatestVersion; }

Status CheckVersion(sql::Connection& db, std::int64_t version, const std::string& path) {
  if (version > kLatestVersion) {
    return Status::FailedPrecondition("store '" + path + "' has schema version " + std::to_string(version) +
                                      ", newer than this build's " + std::to_string(kLatestVersion) +
                                      "; open it with a newer TraceFlow");
  }
  if (version > 0) {
    TF_ASSIGN_OR_RETURN(std::int64_t app_id, QueryInt(db, "PRAGMA application_id"));
    if (app_id != kApplicationId) {
      return Status::FailedPrecondition("'" + path + "' is an SQLite file of another application (application_id " +
                                        std::to_string(app_id) + ")");
    }
  } else {
    TF_ASSIGN_OR_RETURN(std::int64_t objects, QueryInt(db, "SELECT COUNT(*) FROM sqlite_schema"));
    if (objects > 0) {
      return Status::FailedPrecondition("'" + path + "' holds tables but no TraceFlow schema version");
    }
  }
  return Status::Ok();
}

Status Migrate(sql::Connection& db, const std::string& path) {
  for (;;) {
    TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(db, Txn::Kind::kWrite));
    TF_ASSIGN_OR_RETURN(std::int64_t version, QueryInt(db, "PRAGMA user_version"));
    TF_RETURN_IF_ERROR(CheckVersion(db, version, path));
    if (version == kLatestVersion) return txn.Commit();
    TF_RETURN_IF_ERROR(db.Exec(kMigrations[version]).WithContext("migration to v" + std::to_string(version + 1)));
    if (version == 0) {
      TF_RETURN_IF_ERROR(db.Exec("PRAGMA application_id = " + std::to_string(kApplicationId)));
    }
    TF_RETURN_IF_ERROR(db.Exec("PRAGMA user_version = " + std::to_string(version + 1)));
    TF_RETURN_IF_ERROR(txn.Commit());
  }
}


}  // namespace traceflow::bank::store_schema
