// TraceStore's private parts, shared by its source files: trace_store.cc (open, banks,
// heads, maintenance), trace_store_traces.cc (writing and reading traces),
// trace_store_lineage.cc (pins and forks), trace_store_episodes.cc (recorded rollouts),
// trace_store_backup.cc (online backup); the helpers' bodies are in trace_store_impl.cc.
// The schema and its migrations are store_schema.* (SQLite) and store_schema_pg.cc
// (PostgreSQL); the connection interface is sql_db.h, its two engines sqlite_db.* and
// postgres_db.*. Every SQL constant below runs on both engines (the PostgreSQL connection
// rewrites ?N placeholders and the clock expression, postgres_db.cc). Not a public header:
// include it only from those files.
#pragma once

#include <condition_variable>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>

#include "bank/sql_db.h"
#include "bank/trace_store.h"

namespace traceflow::bank {

using sql::Query;
using sql::Txn;

// ---- Float blobs: little-endian float32 --------------------------------------------

// Returns little-endian bytes of x[0..n); on a big-endian host they go through `scratch`.
const void* ToLittleEndian(const float* x, std::size_t n, std::vector<std::uint32_t>& scratch);

// Copies n little-endian float32 values from `blob` (any alignment) into dst.
void FromLittleEndian(const void* blob, std::size_t n, float* dst);

// ---- Validation helpers -------------------------------------------------------------

// True when `text` parses as a JSON object.
bool IsJsonObject(const std::string& text);

// INVALID_ARGUMENT unless 1-128 chars of [A-Za-z0-9_.-] starting with a letter or digit.
Status ValidateBankName(const std::string& name);

// INVALID_ARGUMENT unless 64 lowercase hex digits (SHA-256).
Status ValidateFingerprint(const std::string& fp);

// INVALID_ARGUMENT for a negative round.
Status ValidateRound(std::int64_t as_of_round);

// Anchors of a trace of length L with stride D: steps 0, D, 2D, ... < L.
std::int64_t AnchorCount(std::int64_t length, std::int64_t stride);

// ---- SQL ----------------------------------------------------------------------------

#define TRACEFLOW_BANK_COLUMNS                                                                  \
  "SELECT b.bank_id, b.name, b.key_dim, b.action_dim, b.anchor_stride, COALESCE(b.head_fingerprint, ''), " \
  "b.head_input_dim, COALESCE(b.parent_bank_id, 0), COALESCE(b.fork_round, -1), b.pinned_round, "          \
  "COALESCE(p.name, '') FROM banks b LEFT JOIN banks p ON p.bank_id = b.parent_bank_id "
inline constexpr char kSqlGetBank[] = TRACEFLOW_BANK_COLUMNS "WHERE b.name = ?1";
inline constexpr char kSqlGetBankById[] = TRACEFLOW_BANK_COLUMNS "WHERE b.bank_id = ?1";
inline constexpr char kSqlListBanks[] = TRACEFLOW_BANK_COLUMNS "ORDER BY b.name";
#undef TRACEFLOW_BANK_COLUMNS
inline constexpr char kSqlInsertBank[] =
    "INSERT INTO banks (name, key_dim, action_dim, anchor_stride, head_input_dim, head_fingerprint) "
    "VALUES (?1, ?2, ?3, ?4, ?5, ?6)";
inline constexpr char kSqlInsertRound[] = "INSERT INTO rounds (bank_id, round) VALUES (?1, ?2)";
inline constexpr char kSqlLastRound[] = "SELECT MAX(round) FROM rounds WHERE bank_id = ?1";
inline constexpr char kSqlRoundExists[] = "SELECT 1 FROM rounds WHERE bank_id = ?1 AND round = ?2";
inline constexpr char kSqlListRounds[] =
    "SELECT r.round, r.created_unix_s, COALESCE(SUM(CASE WHEN t.outcome = 1 THEN 1 ELSE 0 END), 0), COALESCE(SUM(CASE WHEN t.outcome = 0 THEN 1 ELSE 0 END), 0) "
    "FROM rounds r LEFT JOIN traces t ON t.bank_id = r.bank_id AND t.round = r.round "
    "WHERE r.bank_id = ?1 GROUP BY r.round ORDER BY r.round";
inline constexpr char kSqlStats[] =
    "SELECT outcome, COUNT(*), SUM(length), SUM((length - 1) / ?2 + 1) FROM traces "
    "WHERE bank_id = ?1 AND round <= ?3 GROUP BY outcome";
inline constexpr char kSqlCountTraces[] = "SELECT COUNT(*) FROM traces WHERE bank_id = ?1 AND round <= ?2";
inline constexpr char kSqlRoundCounts[] =
    "SELECT round, COALESCE(SUM(CASE WHEN outcome = 1 THEN 1 ELSE 0 END), 0), COALESCE(SUM(CASE WHEN outcome = 0 THEN 1 ELSE 0 END), 0) FROM traces "
    "WHERE bank_id = ?1 AND round <= ?2 GROUP BY round";
inline constexpr char kSqlRoundsOf[] = "SELECT round, created_unix_s FROM rounds WHERE bank_id = ?1 ORDER BY round";
inline constexpr char kSqlInsertRoundAt[] = "INSERT INTO rounds (bank_id, round, created_unix_s) VALUES (?1, ?2, ?3)";
inline constexpr char kSqlInsertFork[] =
    "INSERT INTO banks (name, key_dim, action_dim, anchor_stride, head_input_dim, head_fingerprint, "
    "parent_bank_id, fork_round) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)";
inline constexpr char kSqlCountForks[] = "SELECT COUNT(*) FROM banks WHERE parent_bank_id = ?1";
inline constexpr char kSqlSetPin[] = "UPDATE banks SET pinned_round = ?2 WHERE bank_id = ?1";
inline constexpr char kSqlInsertEpisode[] =
    "INSERT INTO episodes (bank_id, task_id, collected_round, session_id) VALUES (?1, ?2, ?3, ?4)";
#define TRACEFLOW_EPISODE_COLUMNS                                                                        \
  "SELECT e.episode_id, b.name, tk.name, e.collected_round, e.session_id, e.state, e.outcome, e.length, " \
  "e.metadata_json, e.decided_round, COALESCE(e.trace_id, 0), e.reason, e.created_unix_s, "               \
  "e.updated_unix_s, e.bank_id, b.key_dim, b.action_dim, b.head_input_dim, e.truncated, e.executed_steps, " \
  "e.truncated_reason "                                                                                    \
  "FROM episodes e JOIN banks b ON b.bank_id = e.bank_id JOIN tasks tk ON tk.task_id = e.task_id "
inline constexpr char kSqlGetEpisode[] = TRACEFLOW_EPISODE_COLUMNS "WHERE e.episode_id = ?1";
// ?2: 1 when filtering by state, the states in ?3..?6 (-1 = none); ?7: 1 when filtering by
// collected round ?8; ?9 LIMIT, ?10 OFFSET. Every engine plans these with the index on
// (bank_id, state, collected_round) or the primary key.
#define TRACEFLOW_EPISODE_FILTER \
  "WHERE e.bank_id = ?1 AND (?2 = 0 OR e.state IN (?3, ?4, ?5, ?6)) AND (?7 = 0 OR e.collected_round = ?8) "
inline constexpr char kSqlListEpisodes[] =
    TRACEFLOW_EPISODE_COLUMNS TRACEFLOW_EPISODE_FILTER "ORDER BY e.episode_id LIMIT ?9 OFFSET ?10";
#undef TRACEFLOW_EPISODE_COLUMNS
inline constexpr char kSqlCountEpisodes[] = "SELECT COUNT(*) FROM episodes e " TRACEFLOW_EPISODE_FILTER;
inline constexpr char kSqlGroupEpisodes[] =
    "SELECT e.collected_round, e.state, e.outcome, e.truncated, COUNT(*) FROM episodes e " TRACEFLOW_EPISODE_FILTER
    "GROUP BY e.collected_round, e.state, e.outcome, e.truncated";
#undef TRACEFLOW_EPISODE_FILTER
// Only a pending episode without a step (state 0 = recording).
inline constexpr char kSqlDeleteEmptyEpisode[] =
    "DELETE FROM episodes WHERE episode_id = ?1 AND state = 0 AND length = 0 "
    "AND NOT EXISTS (SELECT 1 FROM episode_steps WHERE episode_id = ?1)";
// PostgreSQL only (SQLite has no FOR UPDATE; its writers are serialized anyway).
inline constexpr char kSqlLockEpisode[] = "SELECT episode_id FROM episodes WHERE episode_id = ?1 FOR UPDATE";
inline constexpr char kSqlInsertEpisodeStep[] =
    "INSERT INTO episode_steps (episode_id, step, gripper, key, action, head_input) VALUES (?1, ?2, ?3, ?4, ?5, ?6)";
inline constexpr char kSqlEpisodeFirstStep[] =
    "SELECT gripper IS NOT NULL, head_input IS NOT NULL FROM episode_steps WHERE episode_id = ?1 AND step = 0";
inline constexpr char kSqlSetEpisodeLength[] =
    "UPDATE episodes SET length = ?2, updated_unix_s = CAST(strftime('%s', 'now') AS INTEGER) "
    "WHERE episode_id = ?1";
inline constexpr char kSqlCountTruncatedEpisodes[] =
    "SELECT COUNT(*) FROM episodes WHERE bank_id = ?1 AND truncated = 1";
inline constexpr char kSqlLabelEpisode[] =
    "UPDATE episodes SET state = 1, outcome = ?2, metadata_json = ?3, truncated = ?4, executed_steps = ?5, "
    "truncated_reason = ?6, updated_unix_s = CAST(strftime('%s', 'now') AS INTEGER) WHERE episode_id = ?1";
inline constexpr char kSqlDecideEpisode[] =
    "UPDATE episodes SET state = ?2, decided_round = ?3, trace_id = ?4, reason = ?5, "
    "updated_unix_s = CAST(strftime('%s', 'now') AS INTEGER) WHERE episode_id = ?1";
inline constexpr char kSqlGetEpisodeSteps[] =
    "SELECT step, gripper, key, action, head_input FROM episode_steps WHERE episode_id = ?1 ORDER BY step";
inline constexpr char kSqlGetHead[] =
    "SELECT fingerprint, metadata_json, path FROM retrieval_heads WHERE fingerprint = ?1";
inline constexpr char kSqlInsertHead[] =
    "INSERT INTO retrieval_heads (fingerprint, metadata_json, path) VALUES (?1, ?2, ?3)";
inline constexpr char kSqlSetBankHead[] = "UPDATE banks SET head_fingerprint = ?2 WHERE bank_id = ?1";
inline constexpr char kSqlTaskByName[] = "SELECT task_id FROM tasks WHERE name = ?1";
inline constexpr char kSqlTaskById[] = "SELECT name FROM tasks WHERE task_id = ?1";
inline constexpr char kSqlInsertTask[] = "INSERT INTO tasks (name) VALUES (?1)";
inline constexpr char kSqlInsertTrace[] =
    "INSERT INTO traces (bank_id, round, task_id, outcome, source, length, metadata_json) "
    "VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)";
inline constexpr char kSqlInsertStep[] =
    "INSERT INTO steps (trace_id, step, progress, gripper, key, action, head_input) "
    "VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)";
inline constexpr char kSqlListTraces[] =
    "SELECT trace_id, task_id, outcome, source, round, length FROM traces "
    "WHERE bank_id = ?1 AND round <= ?2 ORDER BY trace_id";
inline constexpr char kSqlAnchors[] =
    "SELECT step, progress, key FROM steps WHERE trace_id = ?1 AND step % ?2 = 0 ORDER BY step";
inline constexpr char kSqlTraceAnchorInfo[] =
    "SELECT t.task_id, t.outcome, t.round, t.length, b.anchor_stride, b.key_dim "
    "FROM traces t JOIN banks b ON b.bank_id = t.bank_id WHERE t.trace_id = ?1";
inline constexpr char kSqlGetTrace[] =
    "SELECT t.task_id, t.round, t.outcome, t.source, t.length, t.metadata_json, tk.name, "
    "b.key_dim, b.action_dim, b.head_input_dim "
    "FROM traces t JOIN tasks tk ON tk.task_id = t.task_id JOIN banks b ON b.bank_id = t.bank_id "
    "WHERE t.trace_id = ?1";
inline constexpr char kSqlGetSteps[] =
    "SELECT step, progress, gripper, key, action, head_input FROM steps WHERE trace_id = ?1 "
    "ORDER BY step";
#define TRACEFLOW_BAD_BLOBS                                                                       \
  "COALESCE(SUM(CASE WHEN length(s.key) != 4 * b.key_dim OR length(s.action) != 4 * b.action_dim OR " \
  "(s.head_input IS NOT NULL AND length(s.head_input) != 4 * b.head_input_dim) THEN 1 ELSE 0 END), 0)"
inline constexpr char kSqlBrokenTraces[] =
    "SELECT t.trace_id, t.length, COUNT(s.step), COALESCE(MIN(s.step), -1), COALESCE(MAX(s.step), -1), "
    TRACEFLOW_BAD_BLOBS " "
    "FROM traces t JOIN banks b ON b.bank_id = t.bank_id LEFT JOIN steps s ON s.trace_id = t.trace_id "
    "GROUP BY t.trace_id, t.length "
    "HAVING COUNT(s.step) != t.length OR MIN(s.step) != 0 OR MAX(s.step) != t.length - 1 OR "
    TRACEFLOW_BAD_BLOBS " > 0 "
    "ORDER BY t.trace_id LIMIT 5";
#undef TRACEFLOW_BAD_BLOBS

inline constexpr char kSqlBankVersions[] =
    "SELECT b.name, (SELECT MAX(r.round) FROM rounds r WHERE r.bank_id = b.bank_id), b.pinned_round, "
    "(SELECT COUNT(*) FROM traces t WHERE t.bank_id = b.bank_id), "
    "(SELECT COALESCE(MAX(t.trace_id), 0) FROM traces t WHERE t.bank_id = b.bank_id), "
    "COALESCE(b.head_fingerprint, '') FROM banks b ORDER BY b.name";

// A bank row as the writers and readers need it.
struct BankRow {
  std::int64_t bank_id = 0;
  std::int64_t parent_bank_id = 0;  // 0 = not a fork
  BankInfo info;
};

// Traces of one bank of a fork's lineage that the fork sees: round <= max_round.
struct LineageLink {
  std::int64_t bank_id = 0;
  std::int64_t max_round = 0;
};

// A row of kSqlGetBank / kSqlGetBankById / kSqlListBanks.
BankRow ReadBankRow(const Query& q);

// A row of kSqlGetEpisode / kSqlListEpisodes.
EpisodeInfo ReadEpisodeRow(const Query& q);

// "trace <index> (task '<task>')", for messages.
std::string TraceLabel(std::size_t index, const std::string& task);

// ---- Impl ---------------------------------------------------------------------------

// One extra connection that only reads traces (TraceStoreOptions::read_connections).
struct ReadConnection {
  std::unique_ptr<sql::Connection> db;
};

struct TraceStore::Impl {
  std::unique_ptr<sql::Connection> db;
  std::string location;  // the file path, or the PostgreSQL URL without its password
  std::string url;       // PostgreSQL: the URL as given (for the change listener)
  TraceStoreOptions options;
  mutable std::mutex mu;  // serializes every use of db
  mutable std::vector<std::uint32_t> le_scratch;  // big-endian hosts only
  // The read connections not in use (all of them when idle); declared after db, so they
  // close before it and the last connection to close is the one that checkpoints.
  mutable std::mutex readers_mu;
  mutable std::condition_variable readers_cv;
  mutable std::vector<std::unique_ptr<ReadConnection>> idle_readers;

  Result<std::unique_ptr<Query>> Use(const char* sql) const { return db->Use(sql); }
  bool postgres() const { return db->dialect() == sql::Dialect::kPostgres; }

  // A read connection for the caller's exclusive use, returned to the pool on destruction.
  class ReaderLease {
   public:
    explicit ReaderLease(const Impl& impl) : impl_(impl) {
      std::unique_lock lock(impl_.readers_mu);
      impl_.readers_cv.wait(lock, [&] { return !impl_.idle_readers.empty(); });
      conn_ = std::move(impl_.idle_readers.back());
      impl_.idle_readers.pop_back();
    }
    ~ReaderLease() {
      {
        std::lock_guard lock(impl_.readers_mu);
        impl_.idle_readers.push_back(std::move(conn_));
      }
      impl_.readers_cv.notify_one();
    }
    ReaderLease(const ReaderLease&) = delete;
    ReaderLease& operator=(const ReaderLease&) = delete;
    ReadConnection& operator*() const { return *conn_; }

   private:
    const Impl& impl_;
    std::unique_ptr<ReadConnection> conn_;
  };

  Result<BankRow> LoadBank(const std::string& name) const;

  Result<BankRow> LoadBankById(std::int64_t bank_id) const;

  // The banks whose traces `bank` sees: itself (every round), then its parent up to the fork
  // round, the grandparent up to the smaller of the two fork rounds, and so on.
  Result<std::vector<LineageLink>> Lineage(const BankRow& bank) const;

  Result<std::int64_t> CountVisibleTraces(const BankRow& bank) const;

  Result<EpisodeInfo> LoadEpisode(std::int64_t episode_id) const;

  Result<std::int64_t> LastRound(std::int64_t bank_id) const;

  // OK for kLatestRound or a committed round of the bank; NOT_FOUND otherwise.
  Status CheckRound(const BankRow& bank, std::int64_t as_of_round) const;

  Result<std::int64_t> GetOrCreateTask(const std::string& name) const;

  // The traces `bank` sees with round <= as_of_round (its own and, for a fork, its
  // lineage's), ordered by trace id.
  Result<std::vector<TraceSummary>> ListVisibleTraces(const BankRow& bank, std::int64_t as_of_round) const;

  // Appends one bank's own traces with round <= as_of_round, ordered by trace id.
  Status AppendTraceRows(std::int64_t bank_id, std::int64_t as_of_round, std::vector<TraceSummary>& out) const;

  // Calls fn for the anchors of one trace (inside the caller's read transaction); `key`
  // holds key_dim floats of aligned scratch. DATA_LOSS if an anchor is missing or malformed.
  Status StreamAnchors(const TraceSummary& t, std::int64_t stride, std::vector<float>& key,
                       const std::function<Status(Outcome, const float*, const AnchorRef&)>& fn) const;

  // Inserts one validated trace and its steps inside the caller's write transaction.
  Result<std::int64_t> InsertTrace(const BankRow& bank, std::int64_t round, const TraceData& t) const;
};

}  // namespace traceflow::bank
