// TraceStore::CopyTo (a whole store into an empty one, SQLite ↔ PostgreSQL), ContentDigest
// (what `tracebank-admin copy` and `compare` check) and BankVersions (what a replica polls).
#include <cstring>

#include "bank/safetensors.h"
#include "bank/trace_store_impl.h"

namespace traceflow::bank {
namespace {

// Every table and column of the schema at its latest version, in an order that satisfies
// the foreign keys (a fork's parent bank has the smaller id; episodes point at traces).
// A migration that adds a column adds it here too (the copy test compares digests).
struct TableSpec {
  const char* name;
  const char* columns;
  const char* order_by;
};
constexpr TableSpec kTables[] = {
    {"retrieval_heads", "fingerprint, metadata_json, path, created_unix_s", "fingerprint"},
    {"banks",
     "bank_id, name, key_dim, action_dim, anchor_stride, head_input_dim, head_fingerprint, created_unix_s, "
     "parent_bank_id, fork_round, pinned_round",
     "bank_id"},
    {"rounds", "bank_id, round, created_unix_s", "bank_id, round"},
    {"tasks", "task_id, name", "task_id"},
    {"traces", "trace_id, bank_id, round, task_id, outcome, source, length, metadata_json, created_unix_s",
     "trace_id"},
    {"steps", "trace_id, step, progress, gripper, key, action, head_input", "trace_id, step"},
    {"episodes",
     "episode_id, bank_id, task_id, collected_round, session_id, state, outcome, length, metadata_json, "
     "decided_round, trace_id, reason, created_unix_s, updated_unix_s, truncated, executed_steps, truncated_reason",
     "episode_id"},
    {"episode_steps", "episode_id, step, gripper, key, action, head_input", "episode_id, step"},
};

// PostgreSQL's identity columns, moved past the copied ids.
constexpr const char* kIdentities[][2] = {
    {"banks", "bank_id"}, {"tasks", "task_id"}, {"traces", "trace_id"}, {"episodes", "episode_id"}};

std::string SelectAll(const TableSpec& t) {
  return std::string("SELECT ") + t.columns + " FROM " + t.name + " ORDER BY " + t.order_by;
}

int CountColumns(const char* columns) {
  int n = 1;
  for (const char* c = columns; *c != '\0'; ++c) n += *c == ',';
  return n;
}

// Binds column c of `from` as parameter c + 1 of `to`, by its type in `from`.
void BindColumn(const Query& from, int c, Query& to) {
  switch (from.Type(c)) {
    case sql::ColumnType::kNull: to.BindNull(c + 1); break;
    case sql::ColumnType::kInteger: to.Bind(c + 1, from.Int(c)); break;
    case sql::ColumnType::kReal: to.Bind(c + 1, from.Double(c)); break;
    case sql::ColumnType::kText: to.Bind(c + 1, from.Text(c)); break;
    case sql::ColumnType::kBlob: to.BindBlob(c + 1, from.Blob(c), from.Bytes(c)); break;
  }
}

}  // namespace

Result<std::int64_t> TraceStore::CopyTo(TraceStore& dest) const {
  if (&dest == this || dest.impl_->location == impl_->location) {
    return Status::InvalidArgument("copy of '" + impl_->location + "' onto itself");
  }
  std::scoped_lock lock(impl_->mu, dest.impl_->mu);
  sql::Connection& src = *impl_->db;
  sql::Connection& dst = *dest.impl_->db;
  TF_ASSIGN_OR_RETURN(Txn read, Txn::Begin(src, Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(Txn write, Txn::Begin(dst, Txn::Kind::kWrite));
  for (const char* table : {"banks", "retrieval_heads", "tasks", "episodes"}) {
    TF_ASSIGN_OR_RETURN(std::int64_t n, sql::QueryInt(dst, std::string("SELECT COUNT(*) FROM ") + table));
    if (n != 0) {
      return Status::FailedPrecondition("copy target '" + dest.impl_->location + "' is not empty (" +
                                        std::to_string(n) + " rows in " + table + ")");
    }
  }
  std::int64_t rows = 0;
  for (const TableSpec& t : kTables) {
    const int n = CountColumns(t.columns);
    std::string insert = std::string("INSERT INTO ") + t.name + " (" + t.columns + ") VALUES (";
    for (int c = 0; c < n; ++c) insert += (c ? ", ?" : "?") + std::to_string(c + 1);
    insert += ")";
    TF_ASSIGN_OR_RETURN(std::unique_ptr<Query> in, src.Prepare(SelectAll(t)));
    TF_ASSIGN_OR_RETURN(std::unique_ptr<Query> out, dst.Prepare(insert));
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, in->Step());
      if (!row) break;
      for (int c = 0; c < n; ++c) BindColumn(*in, c, *out);
      TF_RETURN_IF_ERROR(out->Run().WithContext(std::string("copying a row of ") + t.name));
      out->Reset();
      ++rows;
    }
  }
  if (dest.impl_->postgres()) {
    for (const auto& id : kIdentities) {
      const std::string sql = std::string("SELECT setval(pg_get_serial_sequence('") + id[0] + "', '" + id[1] +
                              "'), COALESCE(MAX(" + id[1] + "), 1), MAX(" + id[1] + ") IS NOT NULL) FROM " + id[0];
      TF_RETURN_IF_ERROR(sql::QueryInt(dst, sql).status());
    }
    TF_RETURN_IF_ERROR(dst.AnnounceChange());
  }
  TF_RETURN_IF_ERROR(write.Commit());
  TF_RETURN_IF_ERROR(read.Commit());
  return rows;
}

Result<std::string> TraceStore::ContentDigest() const {
  std::lock_guard lock(impl_->mu);
  sql::Connection& db = *impl_->db;
  TF_ASSIGN_OR_RETURN(Txn read, Txn::Begin(db, Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(Sha256Stream hash, Sha256Stream::Start());
  auto put = [&](const void* data, std::size_t n) { return hash.Update(data, n); };
  for (const TableSpec& t : kTables) {
    TF_RETURN_IF_ERROR(put(t.name, std::strlen(t.name) + 1));
    const int n = CountColumns(t.columns);
    TF_ASSIGN_OR_RETURN(std::unique_ptr<Query> q, db.Prepare(SelectAll(t)));
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      for (int c = 0; c < n; ++c) {
        const sql::ColumnType type = q->Type(c);
        const char tag = "NIRTB"[static_cast<int>(type)];
        TF_RETURN_IF_ERROR(put(&tag, 1));
        switch (type) {
          case sql::ColumnType::kNull: break;
          case sql::ColumnType::kInteger: {
            const std::int64_t v = q->Int(c);
            TF_RETURN_IF_ERROR(put(&v, sizeof v));
            break;
          }
          case sql::ColumnType::kReal: {
            const double v = q->Double(c);
            TF_RETURN_IF_ERROR(put(&v, sizeof v));
            break;
          }
          case sql::ColumnType::kText: {
            const std::string v = q->Text(c);
            const std::uint64_t len = v.size();
            TF_RETURN_IF_ERROR(put(&len, sizeof len));
            TF_RETURN_IF_ERROR(put(v.data(), v.size()));
            break;
          }
          case sql::ColumnType::kBlob: {
            const std::uint64_t len = q->Bytes(c);
            TF_RETURN_IF_ERROR(put(&len, sizeof len));
            TF_RETURN_IF_ERROR(put(q->Blob(c), q->Bytes(c)));
            break;
          }
        }
      }
    }
  }
  TF_RETURN_IF_ERROR(read.Commit());
  return hash.Finish();
}

Result<std::vector<TraceStore::BankVersion>> TraceStore::BankVersions() const {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn read, Txn::Begin(*impl_->db, Txn::Kind::kRead));
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlBankVersions));
  std::vector<BankVersion> out;
  for (;;) {
    TF_ASSIGN_OR_RETURN(bool row, q->Step());
    if (!row) break;
    BankVersion v;
    v.name = q->Text(0);
    v.last_round = q->Int(1);
    if (!q->IsNull(2)) v.pinned_round = q->Int(2);
    v.own_traces = q->Int(3);
    v.max_trace_id = q->Int(4);
    v.head_fingerprint = q->Text(5);
    out.push_back(std::move(v));
  }
  q.reset();
  TF_RETURN_IF_ERROR(read.Commit());
  return out;
}

const std::string& TraceStore::PostgresUrl() const { return impl_->url; }

}  // namespace traceflow::bank
