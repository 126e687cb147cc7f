#include "bank/trace_store.h"

#include <sqlite3.h>

#include <algorithm>
#include <bit>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstring>
#include <filesystem>
#include <mutex>
#include <string_view>
#include <thread>
#include <unordered_map>
#include <utility>

#include <nlohmann/json.hpp>

#include "bank/sqlite_db.h"
#include "bank/store_schema.h"
#include "common/finite.h"

namespace traceflow::bank {

using sqlite::DbPtr;
using sqlite::Exec;
using sqlite::PragmaInt;
using sqlite::PragmaText;
using sqlite::Query;
using sqlite::SqlError;
using sqlite::StmtPtr;
using sqlite::Txn;

namespace {

// ---- Float blobs: little-endian float32 --------------------------------------------

// Returns little-endian bytes of x[0..n); on a big-endian host they go through `scratch`.
const void* ToLittleEndian(const float* x, std::size_t n, std::vector<std::uint32_t>& scratch) {
  if constexpr (std::endian::native == std::endian::little) {
    return x;
  } else {
    scratch.resize(n);
    std::memcpy(scratch.data(), x, n * sizeof(float));
    for (auto& w : scratch) w = __builtin_bswap32(w);
    return scratch.data();
  }
}

// Copies n little-endian float32 values from `blob` (any alignment) into dst.
void FromLittleEndian(const void* blob, std::size_t n, float* dst) {
  std::memcpy(dst, blob, n * sizeof(float));
  if constexpr (std::endian::native != std::endian::little) {
    for (std::size_t i = 0; i < n; ++i) {
      std::uint32_t w;
      std::memcpy(&w, dst + i, sizeof(w));
      w = __builtin_bswap32(w);
      std::memcpy(dst + i, &w, sizeof(w));
    }
  }
}

// ---- Validation helpers -------------------------------------------------------------

bool IsJsonObject(const std::string& text) {
  const auto j = nlohmann::json::parse(text, nullptr, /*allow_exceptions=*/false);
  return !j.is_discarded() && j.is_object();
}

Status ValidateBankName(const std::string& name) {
  auto alnum = [](char c) {
    return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9');
  };
  bool ok = !name.empty() && name.size() <= 128 && alnum(name[0]);
  for (char c : name) ok = ok && (alnum(c) || c == '_' || c == '.' || c == '-');
  if (ok) return Status::Ok();
  return Status::InvalidArgument("bank name '" + name +
                                 "' must be 1-128 chars of [A-Za-z0-9_.-] starting with a letter or digit");
}

Status ValidateFingerprint(const std::string& fp) {
  bool ok = fp.size() == 64;
  for (char c : fp) ok = ok && ((c >= '0' && c <= '9') || (c >= 'a' && c <= 'f'));
  if (ok) return Status::Ok();
  return Status::InvalidArgument("head fingerprint '" + fp + "' must be 64 lowercase hex digits (SHA-256)");
}

Status ValidateRound(std::int64_t as_of_round) {
  if (as_of_round >= 0) return Status::Ok();
  return Status::InvalidArgument("as_of_round " + std::to_string(as_of_round) + " is negative");
}

// Anchors of a trace of length L with stride D: steps 0, D, 2D, ... < L.
std::int64_t AnchorCount(std::int64_t length, std::int64_t stride) { return (length - 1) / stride + 1; }

// ---- SQL ----------------------------------------------------------------------------

#define TRACEFLOW_BANK_COLUMNS                                                                  \
  "SELECT b.bank_id, b.name, b.key_dim, b.action_dim, b.anchor_stride, COALESCE(b.head_fingerprint, ''), " \
  "b.head_input_dim, COALESCE(b.parent_bank_id, 0), COALESCE(b.fork_round, -1), b.pinned_round, "          \
  "COALESCE(p.name, '') FROM banks b LEFT JOIN banks p ON p.bank_id = b.parent_bank_id "
constexpr char kSqlGetBank[] = TRACEFLOW_BANK_COLUMNS "WHERE b.name = ?1";
constexpr char kSqlGetBankById[] = TRACEFLOW_BANK_COLUMNS "WHERE b.bank_id = ?1";
constexpr char kSqlListBanks[] = TRACEFLOW_BANK_COLUMNS "ORDER BY b.name";
#undef TRACEFLOW_BANK_COLUMNS
constexpr char kSqlInsertBank[] =
    "INSERT INTO banks (name, key_dim, action_dim, anchor_stride, head_input_dim, head_fingerprint) "
    "VALUES (?1, ?2, ?3, ?4, ?5, ?6)";
constexpr char kSqlInsertRound[] = "INSERT INTO rounds (bank_id, round) VALUES (?1, ?2)";
constexpr char kSqlLastRound[] = "SELECT MAX(round) FROM rounds WHERE bank_id = ?1";
constexpr char kSqlRoundExists[] = "SELECT 1 FROM rounds WHERE bank_id = ?1 AND round = ?2";
constexpr char kSqlListRounds[] =
    "SELECT r.round, r.created_unix_s, COALESCE(SUM(t.outcome = 1), 0), COALESCE(SUM(t.outcome = 0), 0) "
    "FROM rounds r LEFT JOIN traces t ON t.bank_id = r.bank_id AND t.round = r.round "
    "WHERE r.bank_id = ?1 GROUP BY r.round ORDER BY r.round";
constexpr char kSqlStats[] =
    "SELECT outcome, COUNT(*), SUM(length), SUM((length - 1) / ?2 + 1) FROM traces "
    "WHERE bank_id = ?1 AND round <= ?3 GROUP BY outcome";
constexpr char kSqlCountTraces[] = "SELECT COUNT(*) FROM traces WHERE bank_id = ?1 AND round <= ?2";
constexpr char kSqlRoundCounts[] =
    "SELECT round, COALESCE(SUM(outcome = 1), 0), COALESCE(SUM(outcome = 0), 0) FROM traces "
    "WHERE bank_id = ?1 AND round <= ?2 GROUP BY round";
constexpr char kSqlRoundsOf[] = "SELECT round, created_unix_s FROM rounds WHERE bank_id = ?1 ORDER BY round";
constexpr char kSqlInsertRoundAt[] = "INSERT INTO rounds (bank_id, round, created_unix_s) VALUES (?1, ?2, ?3)";
constexpr char kSqlInsertFork[] =
    "INSERT INTO banks (name, key_dim, action_dim, anchor_stride, head_input_dim, head_fingerprint, "
    "parent_bank_id, fork_round) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)";
constexpr char kSqlCountForks[] = "SELECT COUNT(*) FROM banks WHERE parent_bank_id = ?1";
constexpr char kSqlSetPin[] = "UPDATE banks SET pinned_round = ?2 WHERE bank_id = ?1";
constexpr char kSqlInsertEpisode[] =
    "INSERT INTO episodes (bank_id, task_id, collected_round, session_id) VALUES (?1, ?2, ?3, ?4)";
#define TRACEFLOW_EPISODE_COLUMNS                                                                        \
  "SELECT e.episode_id, b.name, tk.name, e.collected_round, e.session_id, e.state, e.outcome, e.length, " \
  "e.metadata_json, e.decided_round, COALESCE(e.trace_id, 0), e.reason, e.created_unix_s, "               \
  "e.updated_unix_s, e.bank_id, b.key_dim, b.action_dim, b.head_input_dim "                               \
  "FROM episodes e JOIN banks b ON b.bank_id = e.bank_id JOIN tasks tk ON tk.task_id = e.task_id "
constexpr char kSqlGetEpisode[] = TRACEFLOW_EPISODE_COLUMNS "WHERE e.episode_id = ?1";
constexpr char kSqlListEpisodes[] = TRACEFLOW_EPISODE_COLUMNS "WHERE e.bank_id = ?1 ORDER BY e.episode_id";
#undef TRACEFLOW_EPISODE_COLUMNS
constexpr char kSqlInsertEpisodeStep[] =
    "INSERT INTO episode_steps (episode_id, step, gripper, key, action, head_input) VALUES (?1, ?2, ?3, ?4, ?5, ?6)";
constexpr char kSqlEpisodeFirstStep[] =
    "SELECT gripper IS NOT NULL, head_input IS NOT NULL FROM episode_steps WHERE episode_id = ?1 AND step = 0";
constexpr char kSqlSetEpisodeLength[] =
    "UPDATE episodes SET length = ?2, updated_unix_s = CAST(strftime('%s', 'now') AS INTEGER) "
    "WHERE episode_id = ?1";
constexpr char kSqlLabelEpisode[] =
    "UPDATE episodes SET state = 1, outcome = ?2, metadata_json = ?3, "
    "updated_unix_s = CAST(strftime('%s', 'now') AS INTEGER) WHERE episode_id = ?1";
constexpr char kSqlDecideEpisode[] =
    "UPDATE episodes SET state = ?2, decided_round = ?3, trace_id = ?4, reason = ?5, "
    "updated_unix_s = CAST(strftime('%s', 'now') AS INTEGER) WHERE episode_id = ?1";
constexpr char kSqlGetEpisodeSteps[] =
    "SELECT step, gripper, key, action, head_input FROM episode_steps WHERE episode_id = ?1 ORDER BY step";
constexpr char kSqlGetHead[] =
    "SELECT fingerprint, metadata_json, path FROM retrieval_heads WHERE fingerprint = ?1";
constexpr char kSqlInsertHead[] =
    "INSERT INTO retrieval_heads (fingerprint, metadata_json, path) VALUES (?1, ?2, ?3)";
constexpr char kSqlSetBankHead[] = "UPDATE banks SET head_fingerprint = ?2 WHERE bank_id = ?1";
constexpr char kSqlTaskByName[] = "SELECT task_id FROM tasks WHERE name = ?1";
constexpr char kSqlTaskById[] = "SELECT name FROM tasks WHERE task_id = ?1";
constexpr char kSqlInsertTask[] = "INSERT INTO tasks (name) VALUES (?1)";
constexpr char kSqlInsertTrace[] =
    "INSERT INTO traces (bank_id, round, task_id, outcome, source, length, metadata_json) "
    "VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)";
constexpr char kSqlInsertStep[] =
    "INSERT INTO steps (trace_id, step, progress, gripper, key, action, head_input) "
    "VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)";
constexpr char kSqlListTraces[] =
    "SELECT trace_id, task_id, outcome, source, round, length FROM traces "
    "WHERE bank_id = ?1 AND round <= ?2 ORDER BY trace_id";
constexpr char kSqlAnchors[] =
    "SELECT step, progress, key FROM steps WHERE trace_id = ?1 AND step % ?2 = 0 ORDER BY step";
constexpr char kSqlTraceAnchorInfo[] =
    "SELECT t.task_id, t.outcome, t.round, t.length, b.anchor_stride, b.key_dim "
    "FROM traces t JOIN banks b ON b.bank_id = t.bank_id WHERE t.trace_id = ?1";
constexpr char kSqlGetTrace[] =
    "SELECT t.task_id, t.round, t.outcome, t.source, t.length, t.metadata_json, tk.name, "
    "b.key_dim, b.action_dim, b.head_input_dim "
    "FROM traces t JOIN tasks tk ON tk.task_id = t.task_id JOIN banks b ON b.bank_id = t.bank_id "
    "WHERE t.trace_id = ?1";
constexpr char kSqlGetSteps[] =
    "SELECT step, progress, gripper, key, action, head_input FROM steps WHERE trace_id = ?1 "
    "ORDER BY step";
constexpr char kSqlBrokenTraces[] =
    "SELECT t.trace_id, t.length, COUNT(s.step), COALESCE(MIN(s.step), -1), COALESCE(MAX(s.step), -1), "
    "COALESCE(SUM(length(s.key) != 4 * b.key_dim OR length(s.action) != 4 * b.action_dim OR "
    "(s.head_input IS NOT NULL AND length(s.head_input) != 4 * b.head_input_dim)), 0) AS bad "
    "FROM traces t JOIN banks b ON b.bank_id = t.bank_id LEFT JOIN steps s ON s.trace_id = t.trace_id "
    "GROUP BY t.trace_id "
    "HAVING COUNT(s.step) != t.length OR MIN(s.step) != 0 OR MAX(s.step) != t.length - 1 OR bad > 0 "
    "LIMIT 5";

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

BankRow ReadBankRow(const Query& q) {
  BankRow row;
  row.parent_bank_id = q.Int(7);
  row.info.fork_round = q.Int(8);
  if (!q.IsNull(9)) row.info.pinned_round = q.Int(9);
  row.info.parent = q.Text(10);
  row.bank_id = q.Int(0);
  row.info.name = q.Text(1);
  row.info.key_dim = static_cast<int>(q.Int(2));
  row.info.action_dim = static_cast<int>(q.Int(3));
  row.info.anchor_stride = static_cast<int>(q.Int(4));
  row.info.head_fingerprint = q.Text(5);
  row.info.head_input_dim = static_cast<int>(q.Int(6));
  return row;
}

EpisodeInfo ReadEpisodeRow(const Query& q) {
  EpisodeInfo e;
  e.episode_id = q.Int(0);
  e.bank = q.Text(1);
  e.task = q.Text(2);
  e.collected_round = q.Int(3);
  e.session_id = std::bit_cast<std::uint64_t>(q.Int(4));
  e.state = static_cast<EpisodeState>(q.Int(5));
  if (!q.IsNull(6)) e.outcome = static_cast<Outcome>(q.Int(6));
  e.length = q.Int(7);
  e.metadata_json = q.Text(8);
  if (!q.IsNull(9)) e.decided_round = q.Int(9);
  e.trace_id = q.Int(10);
  e.reason = q.Text(11);
  e.created_unix_s = q.Int(12);
  e.updated_unix_s = q.Int(13);
  e.bank_row_id = q.Int(14);
  return e;
}

std::string TraceLabel(std::size_t index, const std::string& task) {
  return "trace " + std::to_string(index) + " (task '" + task + "')";
}

}  // namespace

// ---- Impl ---------------------------------------------------------------------------

// Prepared statements of one connection, keyed by the kSql* constant.
using StmtCache = std::unordered_map<const char*, StmtPtr>;

// A Query over `db`'s cached statement for `sql` (one of the kSql* constants).
Result<std::unique_ptr<Query>> UseOn(sqlite3* db, StmtCache& stmts, const char* sql) {
  auto it = stmts.find(sql);
  if (it == stmts.end()) {
    sqlite3_stmt* raw = nullptr;
    const int rc = sqlite3_prepare_v3(db, sql, -1, SQLITE_PREPARE_PERSISTENT, &raw, nullptr);
    if (rc != SQLITE_OK) return SqlError(db, rc, std::string("preparing '") + sql + "'");
    it = stmts.emplace(sql, StmtPtr(raw)).first;
  }
  return std::make_unique<Query>(db, it->second.get());
}

// One extra connection that only reads traces (TraceStoreOptions::read_connections).
struct ReadConnection {
  DbPtr db;
  StmtCache stmts;  // declared after db: finalized before it closes
};

struct TraceStore::Impl {
  DbPtr db;
  TraceStoreOptions options;
  mutable std::mutex mu;  // serializes every use of db and stmts
  mutable StmtCache stmts;
  mutable std::vector<std::uint32_t> le_scratch;  // big-endian hosts only
  // The read connections not in use (all of them when idle); declared after db, so they
  // close before it and the last connection to close is the one that checkpoints.
  mutable std::mutex readers_mu;
  mutable std::condition_variable readers_cv;
  mutable std::vector<std::unique_ptr<ReadConnection>> idle_readers;

  Result<std::unique_ptr<Query>> Use(const char* sql) const { return UseOn(db.get(), stmts, sql); }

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

  Result<BankRow> LoadBank(const std::string& name) const {
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlGetBank));
    q->Bind(1, name);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return Status::NotFound("no bank named '" + name + "'");
    return ReadBankRow(*q);
  }

  Result<BankRow> LoadBankById(std::int64_t bank_id) const {
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlGetBankById));
    q->Bind(1, bank_id);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return Status::DataLoss("bank id " + std::to_string(bank_id) + " is missing");
    return ReadBankRow(*q);
  }

  // The banks whose traces `bank` sees: itself (every round), then its parent up to the fork
  // round, the grandparent up to the smaller of the two fork rounds, and so on.
  Result<std::vector<LineageLink>> Lineage(const BankRow& bank) const {
    std::vector<LineageLink> out{{bank.bank_id, kLatestRound}};
    std::int64_t parent = bank.parent_bank_id;
    std::int64_t cap = bank.info.fork_round;
    while (parent != 0) {
      if (out.size() > 10000) return Status::DataLoss("bank '" + bank.info.name + "': fork lineage has a cycle");
      TF_ASSIGN_OR_RETURN(BankRow p, LoadBankById(parent));
      out.push_back({p.bank_id, cap});
      if (p.parent_bank_id != 0) cap = std::min(cap, p.info.fork_round);
      parent = p.parent_bank_id;
    }
    return out;
  }

  Result<std::int64_t> CountVisibleTraces(const BankRow& bank) const {
    TF_ASSIGN_OR_RETURN(std::vector<LineageLink> links, Lineage(bank));
    std::int64_t n = 0;
    for (const LineageLink& l : links) {
      TF_ASSIGN_OR_RETURN(auto q, Use(kSqlCountTraces));
      q->Bind(1, l.bank_id).Bind(2, l.max_round);
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (row) n += q->Int(0);
    }
    return n;
  }

  Result<EpisodeInfo> LoadEpisode(std::int64_t episode_id) const {
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlGetEpisode));
    q->Bind(1, episode_id);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return Status::NotFound("no episode " + std::to_string(episode_id));
    return ReadEpisodeRow(*q);
  }

  Result<std::int64_t> LastRound(std::int64_t bank_id) const {
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlLastRound));
    q->Bind(1, bank_id);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row || q->IsNull(0)) return Status::DataLoss("bank has no round 0");
    return q->Int(0);
  }

  // OK for kLatestRound or a committed round of the bank; NOT_FOUND otherwise.
  Status CheckRound(const BankRow& bank, std::int64_t as_of_round) const {
    TF_RETURN_IF_ERROR(ValidateRound(as_of_round));
    if (as_of_round == kLatestRound) return Status::Ok();
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlRoundExists));
    q->Bind(1, bank.bank_id).Bind(2, as_of_round);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) {
      return Status::NotFound("bank '" + bank.info.name + "' has no round " + std::to_string(as_of_round));
    }
    return Status::Ok();
  }

  Result<std::int64_t> GetOrCreateTask(const std::string& name) const {
    {
      TF_ASSIGN_OR_RETURN(auto q, Use(kSqlTaskByName));
      q->Bind(1, name);
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (row) return q->Int(0);
    }
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlInsertTask));
    q->Bind(1, name);
    TF_RETURN_IF_ERROR(q->Run());
    return static_cast<std::int64_t>(sqlite3_last_insert_rowid(db.get()));
  }

  // The traces `bank` sees with round <= as_of_round (its own and, for a fork, its
  // lineage's), ordered by trace id.
  Result<std::vector<TraceSummary>> ListVisibleTraces(const BankRow& bank, std::int64_t as_of_round) const {
    TF_ASSIGN_OR_RETURN(std::vector<LineageLink> links, Lineage(bank));
    std::vector<TraceSummary> out;
    for (const LineageLink& l : links) {
      TF_RETURN_IF_ERROR(AppendTraceRows(l.bank_id, std::min(l.max_round, as_of_round), out));
    }
    if (links.size() > 1) {
      std::sort(out.begin(), out.end(),
                [](const TraceSummary& a, const TraceSummary& b) { return a.trace_id < b.trace_id; });
    }
    return out;
  }

  // Appends one bank's own traces with round <= as_of_round, ordered by trace id.
  Status AppendTraceRows(std::int64_t bank_id, std::int64_t as_of_round, std::vector<TraceSummary>& out) const {
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlListTraces));
    q->Bind(1, bank_id).Bind(2, as_of_round);
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      TraceSummary s;
      s.trace_id = q->Int(0);
      s.task_id = q->Int(1);
      s.outcome = static_cast<Outcome>(q->Int(2));
      s.source = static_cast<Source>(q->Int(3));
      s.round = q->Int(4);
      s.length = q->Int(5);
      out.push_back(s);
    }
    return Status::Ok();
  }

  // Calls fn for the anchors of one trace (inside the caller's read transaction); `key`
  // holds key_dim floats of aligned scratch. DATA_LOSS if an anchor is missing or malformed.
  Status StreamAnchors(const TraceSummary& t, std::int64_t stride, std::vector<float>& key,
                       const std::function<Status(Outcome, const float*, const AnchorRef&)>& fn) const {
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlAnchors));
    q->Bind(1, t.trace_id).Bind(2, stride);
    AnchorRef ref;
    ref.trace_id = t.trace_id;
    ref.task_id = t.task_id;
    ref.round = t.round;
    std::int64_t expect = 0;
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      const std::int64_t step = q->Int(0);
      if (step != expect || q->Bytes(2) != key.size() * sizeof(float)) {
        return Status::DataLoss("trace " + std::to_string(t.trace_id) + ": anchor step " + std::to_string(step) +
                                " is missing or malformed (expected step " + std::to_string(expect) + ")");
      }
      FromLittleEndian(q->Blob(2), key.size(), key.data());  // blob pointers carry no alignment
      ref.step = static_cast<std::int32_t>(step);
      ref.progress = static_cast<float>(q->Double(1));
      TF_RETURN_IF_ERROR(fn(t.outcome, key.data(), ref));
      expect += stride;
    }
    if (expect != AnchorCount(t.length, stride) * stride) {
      return Status::DataLoss("trace " + std::to_string(t.trace_id) + " lacks anchors from step " +
                              std::to_string(expect));
    }
    return Status::Ok();
  }

  // Inserts one validated trace and its steps inside the caller's write transaction.
  Result<std::int64_t> InsertTrace(const BankRow& bank, std::int64_t round, const TraceData& t) const {
    TF_ASSIGN_OR_RETURN(std::int64_t task_id, GetOrCreateTask(t.task));
    std::int64_t trace_id = 0;
    {
      TF_ASSIGN_OR_RETURN(auto q, Use(kSqlInsertTrace));
      q->Bind(1, bank.bank_id)
          .Bind(2, round)
          .Bind(3, task_id)
          .Bind(4, static_cast<std::int64_t>(t.outcome))
          .Bind(5, static_cast<std::int64_t>(t.source))
          .Bind(6, t.length)
          .Bind(7, t.metadata_json);
      TF_RETURN_IF_ERROR(q->Run());
      trace_id = sqlite3_last_insert_rowid(db.get());
    }
    const auto kd = static_cast<std::size_t>(bank.info.key_dim);
    const auto ad = static_cast<std::size_t>(bank.info.action_dim);
    const auto hd = static_cast<std::size_t>(bank.info.head_input_dim);
    const bool has_head = !t.head_inputs.empty();
    std::vector<std::uint32_t> key_le, action_le, head_le;  // big-endian hosts only
    TF_ASSIGN_OR_RETURN(auto q, Use(kSqlInsertStep));
    for (std::int64_t j = 0; j < t.length; ++j) {
      const auto sj = static_cast<std::size_t>(j);
      // Round 0 rule: p = step/(L-1), rounded to float like every stored progress value.
      const float p = !t.progress.empty() ? t.progress[sj]
                      : t.length == 1     ? 0.0f
                                          : static_cast<float>(static_cast<double>(j) / static_cast<double>(t.length - 1));
      q->Bind(1, trace_id).Bind(2, j).Bind(3, static_cast<double>(p));
      if (t.gripper.empty()) {
        q->BindNull(4);
      } else {
        q->Bind(4, static_cast<double>(t.gripper[sj]));
      }
      q->BindBlob(5, ToLittleEndian(t.keys.data() + sj * kd, kd, key_le), kd * sizeof(float));
      q->BindBlob(6, ToLittleEndian(t.actions.data() + sj * ad, ad, action_le), ad * sizeof(float));
      if (has_head) {
        q->BindBlob(7, ToLittleEndian(t.head_inputs.data() + sj * hd, hd, head_le), hd * sizeof(float));
      } else {
        q->BindNull(7);
      }
      TF_RETURN_IF_ERROR(q->Run());
      q->Reset();
    }
    return trace_id;
  }
};

// ---- Open and schema ----------------------------------------------------------------

const char* SynchronousName(Synchronous s) {
  switch (s) {
    case Synchronous::kOff: return "off";
    case Synchronous::kNormal: return "normal";
    case Synchronous::kFull: return "full";
  }
  return "full";
}

int TraceStore::LatestSchemaVersion() { return store_schema::LatestVersion(); }

TraceStore::TraceStore(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
TraceStore::~TraceStore() = default;

namespace {

// A connection of the store that only reads (TraceStoreOptions::read_connections).
Result<DbPtr> OpenReadConnection(const std::string& path, const TraceStoreOptions& options) {
  const int flags = (options.read_only ? SQLITE_OPEN_READONLY : SQLITE_OPEN_READWRITE) | SQLITE_OPEN_NOMUTEX;
  sqlite3* raw = nullptr;
  const int rc = sqlite3_open_v2(path.c_str(), &raw, flags, nullptr);
  DbPtr db(raw);  // sqlite3_open_v2 allocates a handle even on failure
  if (rc != SQLITE_OK) return SqlError(db.get(), rc, "opening a read connection to '" + path + "'");
  sqlite3_extended_result_codes(db.get(), 1);
  sqlite3_busy_timeout(db.get(), options.busy_timeout_ms);
  TF_RETURN_IF_ERROR(Exec(db.get(), "PRAGMA query_only = ON"));
  return db;
}

}  // namespace

Result<std::unique_ptr<TraceStore>> TraceStore::Open(const std::string& path, const TraceStoreOptions& options) {
  if (options.busy_timeout_ms < 0) {
    return Status::InvalidArgument("busy_timeout_ms " + std::to_string(options.busy_timeout_ms) + " is negative");
  }
  if (options.read_connections < 0 || options.read_connections > kMaxReadConnections) {
    return Status::InvalidArgument("read_connections " + std::to_string(options.read_connections) +
                                   " is outside [0, " + std::to_string(kMaxReadConnections) + "]");
  }
  if (sqlite3_threadsafe() == 0) return Status::FailedPrecondition("SQLite was built without thread support");
  std::error_code ec;
  const bool exists = std::filesystem::exists(path, ec);
  if (!exists && (options.read_only || !options.create_if_missing)) {
    return Status::NotFound("no store at '" + path + "'");
  }
  const int flags = (options.read_only ? SQLITE_OPEN_READONLY : SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE) |
                    SQLITE_OPEN_NOMUTEX;  // our own mutex serializes the connection
  sqlite3* raw = nullptr;
  const int rc = sqlite3_open_v2(path.c_str(), &raw, flags, nullptr);
  DbPtr db(raw);  // sqlite3_open_v2 allocates a handle even on failure
  if (rc != SQLITE_OK) return SqlError(db.get(), rc, "opening '" + path + "'");
  sqlite3* d = db.get();
  sqlite3_extended_result_codes(d, 1);
  sqlite3_busy_timeout(d, options.busy_timeout_ms);

  // Refuse a newer or foreign file before changing anything in it (even its journal mode).
  // One read transaction, so that version and tables come from one snapshot even while
  // another process migrates the file.
  std::int64_t version = 0;
  {
    TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(d, Txn::Kind::kRead));
    TF_ASSIGN_OR_RETURN(version, PragmaInt(d, "PRAGMA user_version"));
    TF_RETURN_IF_ERROR(store_schema::CheckVersion(d, version, path));
    TF_RETURN_IF_ERROR(txn.Commit());
  }
  if (options.read_only && version < store_schema::LatestVersion()) {
    return Status::FailedPrecondition("store '" + path + "' has schema version " + std::to_string(version) + " < " +
                                      std::to_string(store_schema::LatestVersion()) + "; open it read-write once to migrate");
  }
  if (!options.read_only) {
    // Persistent in the file; set before the first table so that WAL holds from the start.
    // Switching a fresh file to WAL needs a moment of exclusive access, and SQLite answers
    // SQLITE_BUSY at once (without its busy handler) while another connection is opening
    // the same file: retry until busy_timeout_ms has passed.
    const auto give_up = std::chrono::steady_clock::now() + std::chrono::milliseconds(options.busy_timeout_ms);
    Result<std::string> switched = PragmaText(d, "PRAGMA journal_mode = WAL");
    while (!switched.ok() && switched.status().code() == StatusCode::kUnavailable &&
           std::chrono::steady_clock::now() < give_up) {
      std::this_thread::sleep_for(std::chrono::milliseconds(2));
      switched = PragmaText(d, "PRAGMA journal_mode = WAL");
    }
    TF_ASSIGN_OR_RETURN(std::string mode, std::move(switched));
    if (mode != "wal") return Status::Internal("'" + path + "' refused WAL mode (journal_mode=" + mode + ")");
  }
  const std::string sync = std::string("PRAGMA synchronous = ") + SynchronousName(options.synchronous);
  TF_RETURN_IF_ERROR(Exec(d, sync.c_str()));
  TF_RETURN_IF_ERROR(Exec(d, "PRAGMA foreign_keys = ON"));
  if (!options.read_only) TF_RETURN_IF_ERROR(store_schema::Migrate(d, path));

  auto impl = std::make_unique<Impl>();
  impl->db = std::move(db);
  impl->options = options;
  // Read connections see the file as committed (WAL: each read is one snapshot).
  for (int i = 0; i < options.read_connections; ++i) {
    auto reader = std::make_unique<ReadConnection>();
    TF_ASSIGN_OR_RETURN(reader->db, OpenReadConnection(path, options));
    impl->idle_readers.push_back(std::move(reader));
  }
  return std::unique_ptr<TraceStore>(new TraceStore(std::move(impl)));
}

Result<int> TraceStore::SchemaVersion() const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(std::int64_t v, PragmaInt(impl_->db.get(), "PRAGMA user_version"));
  return static_cast<int>(v);
}

// ---- Banks --------------------------------------------------------------------------

Status TraceStore::CreateBank(const BankInfo& info) {
  TF_RETURN_IF_ERROR(ValidateBankName(info.name));
  if (info.key_dim <= 0 || info.action_dim <= 0 || info.anchor_stride < 1 || info.head_input_dim < 0) {
    return Status::InvalidArgument("bank '" + info.name + "': key_dim " + std::to_string(info.key_dim) +
                                   " and action_dim " + std::to_string(info.action_dim) +
                                   " must be > 0, anchor_stride " + std::to_string(info.anchor_stride) +
                                   " >= 1, head_input_dim " + std::to_string(info.head_input_dim) + " >= 0");
  }
  if (!info.head_fingerprint.empty()) TF_RETURN_IF_ERROR(ValidateFingerprint(info.head_fingerprint));

  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  {
    auto existing = impl_->LoadBank(info.name);
    if (existing.ok()) return Status::AlreadyExists("bank '" + info.name + "' exists");
    if (existing.status().code() != StatusCode::kNotFound) return existing.status();
  }
  if (!info.head_fingerprint.empty()) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGetHead));
    q->Bind(1, info.head_fingerprint);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return Status::NotFound("retrieval head " + info.head_fingerprint + " is not registered");
  }
  std::int64_t bank_id = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertBank));
    q->Bind(1, info.name)
        .Bind(2, std::int64_t{info.key_dim})
        .Bind(3, std::int64_t{info.action_dim})
        .Bind(4, std::int64_t{info.anchor_stride})
        .Bind(5, std::int64_t{info.head_input_dim});
    if (info.head_fingerprint.empty()) {
      q->BindNull(6);
    } else {
      q->Bind(6, info.head_fingerprint);
    }
    TF_RETURN_IF_ERROR(q->Run());
    bank_id = sqlite3_last_insert_rowid(impl_->db.get());
  }
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertRound));
    q->Bind(1, bank_id).Bind(2, std::int64_t{0});
    TF_RETURN_IF_ERROR(q->Run());
  }
  return txn.Commit();
}

Result<BankInfo> TraceStore::GetBank(const std::string& name) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(BankRow row, impl_->LoadBank(name));
  return row.info;
}

Result<std::vector<BankInfo>> TraceStore::ListBanks() const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlListBanks));
  std::vector<BankInfo> out;
  for (;;) {
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    out.push_back(ReadBankRow(*q).info);
  }
  return out;
}

Result<std::vector<RoundInfo>> TraceStore::ListRounds(const std::string& bank) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  std::vector<RoundInfo> out;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlRoundsOf));
    q->Bind(1, b.bank_id);
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      RoundInfo r;
      r.round = q->Int(0);
      r.created_unix_s = q->Int(1);
      out.push_back(r);
    }
  }
  // A fork's rounds <= fork_round hold its parent's traces: count over the lineage.
  TF_ASSIGN_OR_RETURN(std::vector<LineageLink> links, impl_->Lineage(b));
  for (const LineageLink& l : links) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlRoundCounts));
    q->Bind(1, l.bank_id).Bind(2, l.max_round);
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      const std::int64_t round = q->Int(0);
      auto it = std::find_if(out.begin(), out.end(), [&](const RoundInfo& r) { return r.round == round; });
      if (it == out.end()) continue;
      it->traces.success += q->Int(1);
      it->traces.failure += q->Int(2);
    }
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

Result<BankStats> TraceStore::Stats(const std::string& bank, std::int64_t as_of_round) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  TF_RETURN_IF_ERROR(impl_->CheckRound(b, as_of_round));
  TF_ASSIGN_OR_RETURN(std::vector<LineageLink> links, impl_->Lineage(b));
  BankStats stats;
  for (const LineageLink& l : links) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlStats));
    q->Bind(1, l.bank_id)
        .Bind(2, std::int64_t{b.info.anchor_stride})
        .Bind(3, std::min(l.max_round, as_of_round));
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      const bool success = q->Int(0) == static_cast<std::int64_t>(Outcome::kSuccess);
      (success ? stats.traces.success : stats.traces.failure) += q->Int(1);
      (success ? stats.steps.success : stats.steps.failure) += q->Int(2);
      (success ? stats.anchors.success : stats.anchors.failure) += q->Int(3);
    }
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return stats;
}

// ---- Retrieval heads ----------------------------------------------------------------

Status TraceStore::RegisterHead(const HeadRecord& head) {
  TF_RETURN_IF_ERROR(ValidateFingerprint(head.fingerprint));
  if (!IsJsonObject(head.metadata_json)) {
    return Status::InvalidArgument("head " + head.fingerprint + ": metadata is not a JSON object");
  }
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGetHead));
    q->Bind(1, head.fingerprint);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (row) {
      if (q->Text(1) == head.metadata_json && q->Text(2) == head.path) return Status::Ok();
      return Status::AlreadyExists("head " + head.fingerprint + " is registered with another path or metadata");
    }
  }
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertHead));
    q->Bind(1, head.fingerprint).Bind(2, head.metadata_json).Bind(3, head.path);
    TF_RETURN_IF_ERROR(q->Run());
  }
  return txn.Commit();
}

Result<HeadRecord> TraceStore::GetHead(const std::string& fingerprint) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGetHead));
  q->Bind(1, fingerprint);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return Status::NotFound("retrieval head " + fingerprint + " is not registered");
  HeadRecord h;
  h.fingerprint = q->Text(0);
  h.metadata_json = q->Text(1);
  h.path = q->Text(2);
  return h;
}

Status TraceStore::SetBankHead(const std::string& bank, const std::string& fingerprint) {
  TF_RETURN_IF_ERROR(ValidateFingerprint(fingerprint));
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  if (b.info.head_fingerprint == fingerprint) return Status::Ok();
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGetHead));
    q->Bind(1, fingerprint);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return Status::NotFound("retrieval head " + fingerprint + " is not registered");
  }
  {
    TF_ASSIGN_OR_RETURN(std::int64_t n, impl_->CountVisibleTraces(b));
    if (n > 0) {
      return Status::FailedPrecondition("bank '" + bank + "' holds " + std::to_string(n) +
                                        " traces keyed by another head; re-keying is not supported");
    }
  }
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlSetBankHead));
    q->Bind(1, b.bank_id).Bind(2, fingerprint);
    TF_RETURN_IF_ERROR(q->Run());
  }
  return txn.Commit();
}

// ---- Writing traces -----------------------------------------------------------------

Status TraceStore::ValidateTrace(const BankInfo& bank, const TraceData& t, std::size_t index) {
  const std::string label = TraceLabel(index, t.task);
  auto bad = [&](const std::string& what) { return Status::InvalidArgument(label + ": " + what); };
  auto bad_step = [&](std::size_t j, const std::string& what) {
    return Status::InvalidArgument(label + ": step " + std::to_string(j) + ": " + what);
  };
  if (Status s = ValidateTaskName(t.task); !s.ok()) return bad(s.message());
  if (Status s = ValidateMetadataSize(t.metadata_json); !s.ok()) return bad(s.message());
  if (t.length < 1 || t.length > std::numeric_limits<std::int32_t>::max()) {
    return bad("length " + std::to_string(t.length) + " is not in [1, 2^31-1]");
  }
  if (t.outcome != Outcome::kSuccess && t.outcome != Outcome::kFailure) return bad("outcome is not 0 or 1");
  if (t.source != Source::kTrain && t.source != Source::kRollout) return bad("source is not train or rollout");
  const auto L = static_cast<std::size_t>(t.length);
  const auto kd = static_cast<std::size_t>(bank.key_dim);
  const auto ad = static_cast<std::size_t>(bank.action_dim);
  const auto hd = static_cast<std::size_t>(bank.head_input_dim);
  auto check_size = [&](const std::vector<float>& v, std::size_t per_step, const char* name,
                        bool optional) -> Status {
    if (optional && v.empty()) return Status::Ok();
    if (v.size() == L * per_step) return Status::Ok();
    return bad(std::string(name) + " holds " + std::to_string(v.size()) + " floats, expected length " +
               std::to_string(L) + " x " + std::to_string(per_step) + (optional ? " (or none)" : ""));
  };
  TF_RETURN_IF_ERROR(check_size(t.keys, kd, "keys", false));
  TF_RETURN_IF_ERROR(check_size(t.actions, ad, "actions", false));
  TF_RETURN_IF_ERROR(check_size(t.progress, 1, "progress", true));
  TF_RETURN_IF_ERROR(check_size(t.gripper, 1, "gripper", true));
  if (hd == 0 && !t.head_inputs.empty()) {
    return bad("head_inputs given but bank '" + bank.name + "' stores none (head_input_dim 0)");
  }
  if (hd > 0) TF_RETURN_IF_ERROR(check_size(t.head_inputs, hd, "head_inputs", true));

  for (std::size_t j = 0; j < L; ++j) {
    const float* z = t.keys.data() + j * kd;
    if (FirstNonFinite(z, kd) != kd) return bad_step(j, CheckFinite(z, kd, "key").message());
    double sq = 0.0;
    for (std::size_t i = 0; i < kd; ++i) sq += static_cast<double>(z[i]) * static_cast<double>(z[i]);
    const double norm = std::sqrt(sq);
    if (std::abs(norm - 1.0) > 1e-3) {
      return bad_step(j, "key norm " + std::to_string(norm) + " is not 1 within 1e-3 (keys are not normalized on write)");
    }
    const float* a = t.actions.data() + j * ad;
    if (FirstNonFinite(a, ad) != ad) return bad_step(j, CheckFinite(a, ad, "action").message());
    if (!t.progress.empty()) {
      const float p = t.progress[j];
      if (!(p >= 0.0f && p <= 1.0f)) return bad_step(j, "progress " + std::to_string(p) + " is not in [0,1]");
    }
    if (!t.gripper.empty() && !std::isfinite(t.gripper[j])) {
      return bad_step(j, "gripper value " + std::to_string(t.gripper[j]) + " is not finite");
    }
    if (!t.head_inputs.empty()) {
      const float* h = t.head_inputs.data() + j * hd;
      if (FirstNonFinite(h, hd) != hd) return bad_step(j, CheckFinite(h, hd, "head input").message());
    }
  }
  if (!IsJsonObject(t.metadata_json)) return bad("metadata is not a JSON object");
  return Status::Ok();
}

Result<std::vector<std::int64_t>> TraceStore::ImportTraces(const std::string& bank,
                                                           const std::vector<TraceData>& traces) {
  BankRow b;
  {
    std::lock_guard lock(impl_->mu);
    TF_ASSIGN_OR_RETURN(b, impl_->LoadBank(bank));
  }
  // The whole batch is checked before the first write: a bad trace anywhere writes nothing.
  for (std::size_t i = 0; i < traces.size(); ++i) TF_RETURN_IF_ERROR(ValidateTrace(b.info, traces[i], i));

  std::vector<std::int64_t> ids;
  ids.reserve(traces.size());
  for (std::size_t i = 0; i < traces.size(); ++i) {
    // One transaction per trace; the mutex is released between traces so that other
    // threads (and, through BEGIN IMMEDIATE, other processes) interleave.
    std::lock_guard lock(impl_->mu);
    auto one = [&]() -> Result<std::int64_t> {
      TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
      TF_ASSIGN_OR_RETURN(std::int64_t last, impl_->LastRound(b.bank_id));
      if (last != 0) {
        return Status::FailedPrecondition("bank '" + bank + "' has committed round " + std::to_string(last) +
                                          "; round 0 is closed to imports once later rounds exist");
      }
      if (b.parent_bank_id != 0) {
        return Status::FailedPrecondition("bank '" + bank + "' is a fork of '" + b.info.parent +
                                          "': its round 0 is the parent's");
      }
      TF_ASSIGN_OR_RETURN(auto forks, impl_->Use(kSqlCountForks));
      forks->Bind(1, b.bank_id);
      TF_ASSIGN_OR_RETURN(bool has_row, forks->Step());
      if (has_row && forks->Int(0) > 0) {
        return Status::FailedPrecondition("bank '" + bank + "' has forks that share its round 0; import before forking");
      }
      TF_ASSIGN_OR_RETURN(std::int64_t id, impl_->InsertTrace(b, 0, traces[i]));
      TF_RETURN_IF_ERROR(txn.Commit());
      return id;
    };
    auto id = one();
    if (!id.ok()) {
      return id.status().WithContext("ImportTraces into '" + bank + "': " + std::to_string(i) + " of " +
                                     std::to_string(traces.size()) + " traces committed; " +
                                     TraceLabel(i, traces[i].task) + " failed");
    }
    ids.push_back(*id);
  }
  return ids;
}

Result<std::int64_t> TraceStore::CommitRound(const std::string& bank, const std::vector<TraceData>& traces) {
  std::int64_t last = 0;
  {
    std::lock_guard lock(impl_->mu);
    TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
    TF_ASSIGN_OR_RETURN(last, impl_->LastRound(b.bank_id));
  }
  TF_ASSIGN_OR_RETURN(CommittedRound committed, CommitStackedRound(bank, last, traces, {}));
  return committed.round;
}

Result<CommittedRound> TraceStore::CommitStackedRound(const std::string& bank, std::int64_t expected_last_round,
                                                      const std::vector<TraceData>& traces,
                                                      const std::vector<EpisodeDecision>& decisions) {
  BankRow b;
  {
    std::lock_guard lock(impl_->mu);
    TF_ASSIGN_OR_RETURN(b, impl_->LoadBank(bank));
  }
  for (std::size_t i = 0; i < traces.size(); ++i) {
    TF_RETURN_IF_ERROR(ValidateTrace(b.info, traces[i], i));
    if (traces[i].progress.empty()) {
      return Status::InvalidArgument(TraceLabel(i, traces[i].task) +
                                     ": progress is required outside round 0 (normalize it first)");
    }
  }
  for (const EpisodeDecision& d : decisions) {
    if (d.trace_index >= static_cast<int>(traces.size())) {
      return Status::InvalidArgument("episode " + std::to_string(d.episode_id) + ": trace index " +
                                     std::to_string(d.trace_index) + " out of range");
    }
  }
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(std::int64_t last, impl_->LastRound(b.bank_id));
  if (last != expected_last_round) {
    return Status::FailedPrecondition("bank '" + bank + "' is at round " + std::to_string(last) + ", not " +
                                      std::to_string(expected_last_round) + " (another stack committed first)");
  }
  CommittedRound out;
  out.round = last + 1;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertRound));
    q->Bind(1, b.bank_id).Bind(2, out.round);
    TF_RETURN_IF_ERROR(q->Run());
  }
  for (std::size_t i = 0; i < traces.size(); ++i) {
    auto id = impl_->InsertTrace(b, out.round, traces[i]);
    if (!id.ok()) return id.status().WithContext("CommitRound: " + TraceLabel(i, traces[i].task));
    out.trace_ids.push_back(*id);
  }
  for (const EpisodeDecision& d : decisions) {
    TF_ASSIGN_OR_RETURN(EpisodeInfo e, impl_->LoadEpisode(d.episode_id));
    if (e.bank != bank || e.state != EpisodeState::kLabeled || e.collected_round != expected_last_round) {
      return Status::FailedPrecondition("episode " + std::to_string(d.episode_id) + " (bank '" + e.bank + "', " +
                                        EpisodeStateName(e.state) + ", collected under round " +
                                        std::to_string(e.collected_round) + ") cannot be stacked into round " +
                                        std::to_string(out.round) + " of '" + bank + "'");
    }
    const bool admitted = d.trace_index >= 0;
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlDecideEpisode));
    q->Bind(1, d.episode_id)
        .Bind(2, static_cast<std::int64_t>(admitted ? EpisodeState::kAdmitted : EpisodeState::kRejected))
        .Bind(3, out.round);
    if (admitted) {
      q->Bind(4, out.trace_ids[static_cast<std::size_t>(d.trace_index)]);
    } else {
      q->BindNull(4);
    }
    q->Bind(5, d.reason);
    TF_RETURN_IF_ERROR(q->Run());
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

// ---- Pinning and forking ------------------------------------------------------------

Status TraceStore::PinRound(const std::string& bank, std::optional<std::int64_t> round) {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  if (round.has_value()) {
    if (*round == kLatestRound) return Status::InvalidArgument("pin a committed round, not 'latest'");
    TF_RETURN_IF_ERROR(impl_->CheckRound(b, *round));
  }
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlSetPin));
  q->Bind(1, b.bank_id);
  if (round.has_value()) {
    q->Bind(2, *round);
  } else {
    q->BindNull(2);
  }
  TF_RETURN_IF_ERROR(q->Run());
  return txn.Commit();
}

Status TraceStore::ForkBank(const std::string& bank, std::int64_t round, const std::string& new_name) {
  TF_RETURN_IF_ERROR(ValidateBankName(new_name));
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  if (round == kLatestRound) {
    TF_ASSIGN_OR_RETURN(round, impl_->LastRound(b.bank_id));
  }
  TF_RETURN_IF_ERROR(impl_->CheckRound(b, round));
  {
    auto existing = impl_->LoadBank(new_name);
    if (existing.ok()) return Status::AlreadyExists("bank '" + new_name + "' exists");
    if (existing.status().code() != StatusCode::kNotFound) return existing.status();
  }
  std::int64_t fork_id = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertFork));
    q->Bind(1, new_name)
        .Bind(2, std::int64_t{b.info.key_dim})
        .Bind(3, std::int64_t{b.info.action_dim})
        .Bind(4, std::int64_t{b.info.anchor_stride})
        .Bind(5, std::int64_t{b.info.head_input_dim});
    if (b.info.head_fingerprint.empty()) {
      q->BindNull(6);
    } else {
      q->Bind(6, b.info.head_fingerprint);
    }
    q->Bind(7, b.bank_id).Bind(8, round);
    TF_RETURN_IF_ERROR(q->Run());
    fork_id = sqlite3_last_insert_rowid(impl_->db.get());
  }
  // The fork's rounds 0..round are the parent's: same numbers and commit times.
  std::vector<std::pair<std::int64_t, std::int64_t>> rounds;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlRoundsOf));
    q->Bind(1, b.bank_id);
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      if (q->Int(0) <= round) rounds.emplace_back(q->Int(0), q->Int(1));
    }
  }
  for (const auto& [r, created] : rounds) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertRoundAt));
    q->Bind(1, fork_id).Bind(2, r).Bind(3, created);
    TF_RETURN_IF_ERROR(q->Run());
  }
  return txn.Commit();
}

// ---- Episodes -----------------------------------------------------------------------

const char* EpisodeStateName(EpisodeState state) {
  switch (state) {
    case EpisodeState::kRecording: return "recording";
    case EpisodeState::kLabeled: return "labeled";
    case EpisodeState::kAdmitted: return "admitted";
    case EpisodeState::kRejected: return "rejected";
  }
  return "recording";
}

Result<std::int64_t> TraceStore::CreateEpisode(const std::string& bank, const std::string& task,
                                               std::int64_t collected_round, std::uint64_t session_id) {
  TF_RETURN_IF_ERROR(ValidateTaskName(task).WithContext("an episode"));
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  TF_RETURN_IF_ERROR(impl_->CheckRound(b, collected_round));
  if (collected_round == kLatestRound) {
    TF_ASSIGN_OR_RETURN(collected_round, impl_->LastRound(b.bank_id));
  }
  TF_ASSIGN_OR_RETURN(std::int64_t task_id, impl_->GetOrCreateTask(task));
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertEpisode));
  // Session ids are random 64-bit values; SQLite stores their bits as a signed integer.
  q->Bind(1, b.bank_id).Bind(2, task_id).Bind(3, collected_round).Bind(4, std::bit_cast<std::int64_t>(session_id));
  TF_RETURN_IF_ERROR(q->Run());
  const std::int64_t id = sqlite3_last_insert_rowid(impl_->db.get());
  TF_RETURN_IF_ERROR(txn.Commit());
  return id;
}

Result<std::int64_t> TraceStore::AppendEpisodeSteps(std::int64_t episode_id, const EpisodeSteps& steps) {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(EpisodeInfo e, impl_->LoadEpisode(episode_id));
  const std::string label = "episode " + std::to_string(episode_id);
  if (steps.count < 1) return Status::InvalidArgument(label + ": a RecordSteps call needs at least one step");
  if (steps.first_step < 0) return Status::InvalidArgument(label + ": first_step is negative");
  // A retried call whose steps are stored already succeeds, even after the episode was labeled.
  if (steps.first_step + steps.count <= e.length) return e.length;
  if (e.state != EpisodeState::kRecording) {
    return Status::FailedPrecondition(label + " is " + EpisodeStateName(e.state) + ": no more steps may be recorded");
  }
  // A retry whose earlier attempt was stored, extended by newer steps: the stored prefix
  // is skipped and the rest appended.
  const std::int64_t skip = std::max<std::int64_t>(0, e.length - steps.first_step);
  if (steps.first_step > e.length) {
    return Status::FailedPrecondition(label + " has " + std::to_string(e.length) + " steps; step " +
                                      std::to_string(steps.first_step) + " would leave a gap");
  }
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBankById(e.bank_row_id));
  TraceData check;  // the same rules as a trace's steps
  check.task = e.task;
  check.length = steps.count;
  check.keys = steps.keys;
  check.actions = steps.actions;
  check.gripper = steps.gripper;
  check.head_inputs = steps.head_inputs;
  TF_RETURN_IF_ERROR(ValidateTrace(b.info, check, 0).WithContext(label));
  if (e.length > 0) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlEpisodeFirstStep));
    q->Bind(1, episode_id);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (row && ((q->Int(0) != 0) != !steps.gripper.empty() || (q->Int(1) != 0) != !steps.head_inputs.empty())) {
      return Status::InvalidArgument(label + ": gripper values and head inputs must be recorded on every step or none");
    }
  }
  const auto kd = static_cast<std::size_t>(b.info.key_dim);
  const auto ad = static_cast<std::size_t>(b.info.action_dim);
  const auto hd = static_cast<std::size_t>(b.info.head_input_dim);
  std::vector<std::uint32_t> key_le, action_le, head_le;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertEpisodeStep));
    for (std::int64_t j = skip; j < steps.count; ++j) {
      const auto sj = static_cast<std::size_t>(j);
      q->Bind(1, episode_id).Bind(2, steps.first_step + j);
      if (steps.gripper.empty()) {
        q->BindNull(3);
      } else {
        q->Bind(3, static_cast<double>(steps.gripper[sj]));
      }
      q->BindBlob(4, ToLittleEndian(steps.keys.data() + sj * kd, kd, key_le), kd * sizeof(float));
      q->BindBlob(5, ToLittleEndian(steps.actions.data() + sj * ad, ad, action_le), ad * sizeof(float));
      if (steps.head_inputs.empty()) {
        q->BindNull(6);
      } else {
        q->BindBlob(6, ToLittleEndian(steps.head_inputs.data() + sj * hd, hd, head_le), hd * sizeof(float));
      }
      TF_RETURN_IF_ERROR(q->Run());
      q->Reset();
    }
  }
  const std::int64_t length = steps.first_step + steps.count;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlSetEpisodeLength));
    q->Bind(1, episode_id).Bind(2, length);
    TF_RETURN_IF_ERROR(q->Run());
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return length;
}

Result<EpisodeInfo> TraceStore::FinishEpisode(std::int64_t episode_id, Outcome outcome,
                                              const std::string& metadata_json, bool relabel) {
  if (!metadata_json.empty() && !IsJsonObject(metadata_json)) {
    return Status::InvalidArgument("episode " + std::to_string(episode_id) + ": metadata is not a JSON object");
  }
  TF_RETURN_IF_ERROR(ValidateMetadataSize(metadata_json).WithContext("episode " + std::to_string(episode_id)));
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(EpisodeInfo e, impl_->LoadEpisode(episode_id));
  const std::string label = "episode " + std::to_string(episode_id);
  if (e.state == EpisodeState::kAdmitted || e.state == EpisodeState::kRejected) {
    return Status::FailedPrecondition(label + " was already stacked (" + EpisodeStateName(e.state) +
                                      " in round " + std::to_string(e.decided_round.value_or(-1)) + ")");
  }
  if (e.state == EpisodeState::kLabeled && e.outcome != outcome && !relabel) {
    return Status::FailedPrecondition(label + " is labeled " +
                                      (e.outcome == Outcome::kSuccess ? "success" : "failure") +
                                      "; pass relabel to change it");
  }
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlLabelEpisode));
    q->Bind(1, episode_id)
        .Bind(2, static_cast<std::int64_t>(outcome))
        .Bind(3, metadata_json.empty() ? e.metadata_json : metadata_json);
    TF_RETURN_IF_ERROR(q->Run());
  }
  TF_ASSIGN_OR_RETURN(EpisodeInfo out, impl_->LoadEpisode(episode_id));
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

Result<EpisodeInfo> TraceStore::GetEpisode(std::int64_t episode_id) const {
  std::lock_guard lock(impl_->mu);
  return impl_->LoadEpisode(episode_id);
}

Result<EpisodeData> TraceStore::ReadEpisode(std::int64_t episode_id) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
  EpisodeData out;
  TF_ASSIGN_OR_RETURN(out.info, impl_->LoadEpisode(episode_id));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBankById(out.info.bank_row_id));
  const auto kd = static_cast<std::size_t>(b.info.key_dim);
  const auto ad = static_cast<std::size_t>(b.info.action_dim);
  const auto hd = static_cast<std::size_t>(b.info.head_input_dim);
  const auto L = static_cast<std::size_t>(out.info.length);
  out.keys.resize(L * kd);
  out.actions.resize(L * ad);
  std::size_t n = 0, n_gripper = 0, n_head = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlGetEpisodeSteps));
    q->Bind(1, episode_id);
    for (;; ++n) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      if (n >= L || q->Int(0) != static_cast<std::int64_t>(n) || q->Bytes(2) != kd * sizeof(float) ||
          q->Bytes(3) != ad * sizeof(float) || (!q->IsNull(4) && q->Bytes(4) != hd * sizeof(float))) {
        return Status::DataLoss("episode " + std::to_string(episode_id) + ": step " + std::to_string(n) +
                                " is missing or malformed");
      }
      if (!q->IsNull(1)) {
        if (out.gripper.empty()) out.gripper.resize(L);
        out.gripper[n] = static_cast<float>(q->Double(1));
        ++n_gripper;
      }
      FromLittleEndian(q->Blob(2), kd, out.keys.data() + n * kd);
      FromLittleEndian(q->Blob(3), ad, out.actions.data() + n * ad);
      if (!q->IsNull(4)) {
        if (out.head_inputs.empty()) out.head_inputs.resize(L * hd);
        FromLittleEndian(q->Blob(4), hd, out.head_inputs.data() + n * hd);
        ++n_head;
      }
    }
  }
  if (n != L || (n_gripper != 0 && n_gripper != L) || (n_head != 0 && n_head != L)) {
    return Status::DataLoss("episode " + std::to_string(episode_id) + " has " + std::to_string(n) + " of " +
                            std::to_string(L) + " steps whole");
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

Result<std::vector<EpisodeInfo>> TraceStore::ListEpisodes(const std::string& bank, const EpisodeFilter& filter) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  std::vector<EpisodeInfo> out;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlListEpisodes));
    q->Bind(1, b.bank_id);
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      EpisodeInfo e = ReadEpisodeRow(*q);
      if (!filter.states.empty() && std::find(filter.states.begin(), filter.states.end(), e.state) == filter.states.end()) {
        continue;
      }
      if (filter.collected_round.has_value() && e.collected_round != *filter.collected_round) continue;
      out.push_back(std::move(e));
    }
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

// ---- Reading ------------------------------------------------------------------------

Status TraceStore::ForEachAnchor(const std::string& bank, std::int64_t as_of_round,
                                 const std::function<Status(Outcome, const float*, const AnchorRef&)>& fn) const {
  std::lock_guard lock(impl_->mu);
  // One read transaction: every anchor comes from the same snapshot.
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  TF_RETURN_IF_ERROR(impl_->CheckRound(b, as_of_round));
  TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> traces, impl_->ListVisibleTraces(b, as_of_round));
  std::vector<float> key(static_cast<std::size_t>(b.info.key_dim));
  for (const TraceSummary& t : traces) TF_RETURN_IF_ERROR(impl_->StreamAnchors(t, b.info.anchor_stride, key, fn));
  return txn.Commit();
}

Status TraceStore::ForEachAnchorOfTraces(
    const std::vector<std::int64_t>& trace_ids,
    const std::function<Status(Outcome, const float*, const AnchorRef&)>& fn) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
  struct Item {
    TraceSummary trace;
    std::int64_t stride = 1;
    std::size_t key_dim = 0;
  };
  std::vector<Item> items;  // every id is resolved before fn sees the first anchor
  items.reserve(trace_ids.size());
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlTraceAnchorInfo));
    for (std::int64_t id : trace_ids) {
      q->Bind(1, id);
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) return Status::NotFound("no trace " + std::to_string(id));
      Item it;
      it.trace.trace_id = id;
      it.trace.task_id = q->Int(0);
      it.trace.outcome = static_cast<Outcome>(q->Int(1));
      it.trace.round = q->Int(2);
      it.trace.length = q->Int(3);
      it.stride = q->Int(4);
      it.key_dim = static_cast<std::size_t>(q->Int(5));
      items.push_back(it);
      q->Reset();
    }
  }
  std::vector<float> key;
  for (const Item& it : items) {
    key.resize(it.key_dim);
    TF_RETURN_IF_ERROR(impl_->StreamAnchors(it.trace, it.stride, key, fn));
  }
  return txn.Commit();
}

namespace {

// ReadTrace on one connection; the caller has it to itself.
Result<StoredTrace> ReadTraceOn(sqlite3* db, StmtCache& stmts, std::int64_t trace_id) {
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(db, Txn::Kind::kRead));
  StoredTrace out;
  out.trace_id = trace_id;
  TraceData& t = out.data;
  std::size_t kd = 0, ad = 0, hd = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, UseOn(db, stmts, kSqlGetTrace));
    q->Bind(1, trace_id);
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) return Status::NotFound("no trace " + std::to_string(trace_id));
    out.task_id = q->Int(0);
    out.round = q->Int(1);
    t.outcome = static_cast<Outcome>(q->Int(2));
    t.source = static_cast<Source>(q->Int(3));
    t.length = q->Int(4);
    t.metadata_json = q->Text(5);
    t.task = q->Text(6);
    kd = static_cast<std::size_t>(q->Int(7));
    ad = static_cast<std::size_t>(q->Int(8));
    hd = static_cast<std::size_t>(q->Int(9));
  }
  const auto L = static_cast<std::size_t>(t.length);
  t.keys.resize(L * kd);
  t.actions.resize(L * ad);
  t.progress.resize(L);
  std::size_t n_gripper = 0, n_head = 0, n = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, UseOn(db, stmts, kSqlGetSteps));
    q->Bind(1, trace_id);
    for (;; ++n) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      auto broken = [&](const std::string& what) {
        return Status::DataLoss("trace " + std::to_string(trace_id) + ": step " + std::to_string(n) + ": " + what);
      };
      if (n >= L || q->Int(0) != static_cast<std::int64_t>(n)) return broken("unexpected step " + std::to_string(q->Int(0)));
      if (q->Bytes(3) != kd * sizeof(float) || q->Bytes(4) != ad * sizeof(float)) return broken("malformed key or action");
      t.progress[n] = static_cast<float>(q->Double(1));
      if (!q->IsNull(2)) {
        if (t.gripper.empty()) t.gripper.resize(L);
        t.gripper[n] = static_cast<float>(q->Double(2));
        ++n_gripper;
      }
      FromLittleEndian(q->Blob(3), kd, t.keys.data() + n * kd);
      FromLittleEndian(q->Blob(4), ad, t.actions.data() + n * ad);
      if (!q->IsNull(5)) {
        if (q->Bytes(5) != hd * sizeof(float)) return broken("malformed head input");
        if (t.head_inputs.empty()) t.head_inputs.resize(L * hd);
        FromLittleEndian(q->Blob(5), hd, t.head_inputs.data() + n * hd);
        ++n_head;
      }
    }
  }
  if (n != L) {
    return Status::DataLoss("trace " + std::to_string(trace_id) + " has " + std::to_string(n) + " of " +
                            std::to_string(L) + " steps");
  }
  if ((n_gripper != 0 && n_gripper != L) || (n_head != 0 && n_head != L)) {
    return Status::DataLoss("trace " + std::to_string(trace_id) + " has gripper or head input on some steps only");
  }
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

}  // namespace

Result<StoredTrace> TraceStore::ReadTrace(std::int64_t trace_id) const {
  if (impl_->options.read_connections > 0) {
    const Impl::ReaderLease lease(*impl_);
    return ReadTraceOn((*lease).db.get(), (*lease).stmts, trace_id);
  }
  std::lock_guard lock(impl_->mu);
  return ReadTraceOn(impl_->db.get(), impl_->stmts, trace_id);
}

Result<std::vector<TraceSummary>> TraceStore::ListTraces(const std::string& bank, std::int64_t as_of_round) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(impl_->db.get(), Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  TF_RETURN_IF_ERROR(impl_->CheckRound(b, as_of_round));
  TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> out, impl_->ListVisibleTraces(b, as_of_round));
  TF_RETURN_IF_ERROR(txn.Commit());
  return out;
}

Result<std::int64_t> TraceStore::TaskId(const std::string& name) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlTaskByName));
  q->Bind(1, name);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return Status::NotFound("no task named '" + name + "'");
  return q->Int(0);
}

Result<std::string> TraceStore::TaskName(std::int64_t task_id) const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlTaskById));
  q->Bind(1, task_id);
  TF_ASSIGN_OR_RETURN(bool row, q->Step());
  if (!row) return Status::NotFound("no task " + std::to_string(task_id));
  return q->Text(0);
}

// ---- Maintenance --------------------------------------------------------------------

Status TraceStore::IntegrityCheck() const {
  std::lock_guard lock(impl_->mu);
  sqlite3* db = impl_->db.get();
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(db, Txn::Kind::kRead));
  auto collect = [&](const char* sql, int columns) -> Result<std::vector<std::string>> {
    sqlite3_stmt* raw = nullptr;
    const int rc = sqlite3_prepare_v2(db, sql, -1, &raw, nullptr);
    if (rc != SQLITE_OK) return SqlError(db, rc, std::string("preparing '") + sql + "'");
    StmtPtr stmt(raw);
    Query q(db, stmt.get());
    std::vector<std::string> rows;
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q.Step());
      if (!row || rows.size() >= 5) break;
      std::string line;
      for (int c = 0; c < columns; ++c) line += (c ? " " : "") + q.Text(c);
      rows.push_back(std::move(line));
    }
    return rows;
  };
  auto join = [](const std::vector<std::string>& rows) {
    std::string s;
    for (const auto& r : rows) s += (s.empty() ? "" : "; ") + r;
    return s;
  };
  TF_ASSIGN_OR_RETURN(auto integrity, collect("PRAGMA integrity_check", 1));
  if (integrity.size() != 1 || integrity[0] != "ok") {
    return Status::DataLoss("integrity_check: " + join(integrity));
  }
  TF_ASSIGN_OR_RETURN(auto fk, collect("PRAGMA foreign_key_check", 4));
  if (!fk.empty()) return Status::DataLoss("foreign_key_check (table rowid parent fkid): " + join(fk));
  TF_ASSIGN_OR_RETURN(auto broken, collect(kSqlBrokenTraces, 6));
  if (!broken.empty()) {
    return Status::DataLoss("traces not whole (trace_id length steps min max bad_blobs): " + join(broken));
  }
  return txn.Commit();
}

Result<std::int64_t> TraceStore::Backup(const std::string& path) const {
  namespace fs = std::filesystem;
  std::error_code ec;
  if (fs::exists(path, ec)) return Status::AlreadyExists("backup target '" + path + "' exists");
  const std::string tmp = path + ".partial";
  fs::remove(tmp, ec);
  sqlite3* raw = nullptr;
  const int rc = sqlite3_open_v2(tmp.c_str(), &raw, SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE, nullptr);
  DbPtr dest(raw);
  if (rc != SQLITE_OK) return SqlError(dest.get(), rc, "opening backup file '" + tmp + "'");
  Status status = Status::Ok();
  {
    std::lock_guard lock(impl_->mu);
    sqlite3_backup* backup = sqlite3_backup_init(dest.get(), "main", impl_->db.get(), "main");
    if (backup == nullptr) {
      status = SqlError(dest.get(), sqlite3_errcode(dest.get()), "starting the backup");
    } else {
      // One step copies every page from one read snapshot of the source.
      const int step = sqlite3_backup_step(backup, -1);
      const int finish = sqlite3_backup_finish(backup);
      if (step != SQLITE_DONE) {
        status = SqlError(dest.get(), step, "copying pages");
      } else if (finish != SQLITE_OK) {
        status = SqlError(dest.get(), finish, "finishing the backup");
      }
    }
  }
  // The copy keeps WAL mode; fold everything into the one file before it is handed out.
  if (status.ok()) status = Exec(dest.get(), "PRAGMA journal_mode = DELETE");
  dest.reset();
  if (status.ok()) {
    fs::rename(tmp, path, ec);
    if (ec) status = Status::Unavailable("renaming '" + tmp + "' to '" + path + "': " + ec.message());
  }
  if (!status.ok()) {
    fs::remove(tmp, ec);
    return status;
  }
  const auto bytes = fs::file_size(path, ec);
  if (ec) return Status::Unavailable("backup '" + path + "': " + ec.message());
  return static_cast<std::int64_t>(bytes);
}

Status TraceStore::Checkpoint() {
  std::lock_guard lock(impl_->mu);
  if (impl_->options.read_only) return Status::FailedPrecondition("Checkpoint on a read-only store");
  int log_frames = 0, done_frames = 0;
  const int rc = sqlite3_wal_checkpoint_v2(impl_->db.get(), nullptr, SQLITE_CHECKPOINT_TRUNCATE, &log_frames,
                                           &done_frames);
  if (rc != SQLITE_OK) return SqlError(impl_->db.get(), rc, "WAL checkpoint (TRUNCATE)");
  return Status::Ok();
}

}  // namespace traceflow::bank
