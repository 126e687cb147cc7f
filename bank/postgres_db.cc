#include "bank/postgres_db.h"

#include <libpq-fe.h>
#include <poll.h>

#include <cerrno>
#include <cstdlib>
#include <cstring>
#include <string_view>
#include <unordered_map>
#include <vector>

namespace traceflow::bank::postgres {
namespace {

// The advisory lock every TraceFlow writer of a database takes ("TFwr").
constexpr std::int64_t kWriteLock = 0x54467772;

// PostgreSQL type oids (catalog/pg_type_d.h; stable across versions).
constexpr Oid kBoolOid = 16;
constexpr Oid kByteaOid = 17;
constexpr Oid kInt8Oid = 20;
constexpr Oid kInt2Oid = 21;
constexpr Oid kInt4Oid = 23;
constexpr Oid kOidOid = 26;
constexpr Oid kFloat4Oid = 700;
constexpr Oid kFloat8Oid = 701;
constexpr Oid kNumericOid = 1700;

struct ResultFree {
  void operator()(PGresult* r) const { PQclear(r); }
};
using ResultPtr = std::unique_ptr<PGresult, ResultFree>;

std::string Trimmed(const char* msg) {
  std::string s = msg != nullptr ? msg : "";
  while (!s.empty() && (s.back() == '\n' || s.back() == ' ')) s.pop_back();
  return s;
}

// Maps a failed call to a Status by its SQLSTATE (and counts it in StoreFailures()):
// connection and shutdown classes, lock timeouts, serialization failures and deadlocks →
// UNAVAILABLE (retry later); out of resources → RESOURCE_EXHAUSTED; bad data → INVALID_ARGUMENT;
// a read-only transaction or insufficient privilege → FAILED_PRECONDITION; corruption →
// DATA_LOSS; anything else INTERNAL.
Status PgError(PGconn* conn, const PGresult* res, std::string_view what) {
  sql::CountFailure();
  const char* state = res != nullptr ? PQresultErrorField(res, PG_DIAG_SQLSTATE) : nullptr;
  std::string msg(what);
  msg += ": ";
  msg += res != nullptr ? Trimmed(PQresultErrorMessage(res)) : Trimmed(PQerrorMessage(conn));
  if (state == nullptr || PQstatus(conn) != CONNECTION_OK) {
    return Status::Unavailable(msg + (state != nullptr ? std::string(" (SQLSTATE ") + state + ")" : ""));
  }
  const std::string_view s(state);
  msg += " (SQLSTATE ";
  msg += state;
  msg += ")";
  if (s.substr(0, 2) == "08" || s.substr(0, 3) == "57P" || s == "55P03" || s == "40001" || s == "40P01" ||
      s == "57014") {
    return Status::Unavailable(std::move(msg));
  }
  if (s.substr(0, 2) == "53") return Status::ResourceExhausted(std::move(msg));
  if (s.substr(0, 2) == "22") return Status::InvalidArgument(std::move(msg));
  if (s == "25006" || s.substr(0, 2) == "28" || s == "42501") return Status::FailedPrecondition(std::move(msg));
  if (s == "XX001" || s == "XX002") return Status::DataLoss(std::move(msg));
  return Status::Internal(std::move(msg));
}

// SQLite's SQL as PostgreSQL runs it: ?N → $N, SQLite's clock → PostgreSQL's. Returns the
// highest parameter number in `params`. Quoted text is copied as it is.
std::string Translate(std::string_view in, int& params) {
  static constexpr std::string_view kSqliteNow = "CAST(strftime('%s', 'now') AS INTEGER)";
  static constexpr std::string_view kPgNow = "CAST(EXTRACT(EPOCH FROM now()) AS BIGINT)";
  std::string out;
  out.reserve(in.size() + 16);
  params = 0;
  bool quoted = false;
  for (std::size_t i = 0; i < in.size(); ++i) {
    const char c = in[i];
    if (!quoted && in.substr(i, kSqliteNow.size()) == kSqliteNow) {
      out += kPgNow;
      i += kSqliteNow.size() - 1;
      continue;
    }
    if (c == '\'') quoted = !quoted;
    if (!quoted && c == '?' && i + 1 < in.size() && in[i + 1] >= '0' && in[i + 1] <= '9') {
      out += '$';
      int n = 0;
      while (i + 1 < in.size() && in[i + 1] >= '0' && in[i + 1] <= '9') {
        n = n * 10 + (in[i + 1] - '0');
        out += in[++i];
      }
      params = std::max(params, n);
      continue;
    }
    out += c;
  }
  return out;
}

int HexValue(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

class PgConnection;

// A statement with its text-format parameters (blobs in binary) and its whole result.
class PgQuery final : public sql::Query {
 public:
  PgQuery(PgConnection& conn, const std::string& sql, int params, const std::string* prepared_name)
      : conn_(conn), sql_(sql), prepared_name_(prepared_name), params_(static_cast<std::size_t>(params)) {}

  Query& Bind(int i, std::int64_t v) override { return SetText(i, std::to_string(v)); }
  Query& Bind(int i, double v) override {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%.17g", v);
    return SetText(i, buf);
  }
  Query& Bind(int i, const std::string& v) override { return SetText(i, v); }
  Query& BindNull(int i) override {
    if (Param* p = At(i)) *p = Param{};
    return *this;
  }
  Query& BindBlob(int i, const void* data, std::size_t bytes) override {
    if (Param* p = At(i)) {
      *p = Param{};
      p->kind = Param::kBlob;
      p->blob = data;
      p->bytes = bytes;
    }
    return *this;
  }

  Result<bool> Step() override;
  void Reset() override {
    result_.reset();
    row_ = -1;
    blobs_row_ = -1;  // decoded blobs belong to the result just dropped
  }

  std::int64_t Int(int col) const override {
    const char* v = Value(col);
    if (v == nullptr) return 0;
    if (v[0] == 't' && v[1] == '\0') return 1;
    if (v[0] == 'f' && v[1] == '\0') return 0;
    return std::strtoll(v, nullptr, 10);
  }
  double Double(int col) const override {
    const char* v = Value(col);
    return v == nullptr ? 0.0 : std::strtod(v, nullptr);
  }
  bool IsNull(int col) const override { return Value(col) == nullptr; }
  std::string Text(int col) const override {
    const char* v = Value(col);
    return v == nullptr ? std::string() : std::string(v, static_cast<std::size_t>(PQgetlength(result_.get(), row_, col)));
  }
  const void* Blob(int col) const override;
  std::size_t Bytes(int col) const override;
  int ColumnCount() const override { return result_ != nullptr ? PQnfields(result_.get()) : 0; }
  sql::ColumnType Type(int col) const override;
  std::string Sql() const override { return sql_; }

 private:
  struct Param {
    enum Kind { kNull, kText, kBlob } kind = kNull;
    std::string text;
    const void* blob = nullptr;
    std::size_t bytes = 0;
  };
  Param* At(int i) {
    if (i < 1 || static_cast<std::size_t>(i) > params_.size()) {
      if (bind_error_.empty()) bind_error_ = "parameter " + std::to_string(i) + " is out of range";
      return nullptr;
    }
    return &params_[static_cast<std::size_t>(i - 1)];
  }
  Query& SetText(int i, std::string v) {
    if (Param* p = At(i)) {
      *p = Param{};
      p->kind = Param::kText;
      p->text = std::move(v);
    }
    return *this;
  }
  const char* Value(int col) const {
    if (result_ == nullptr || PQgetisnull(result_.get(), row_, col)) return nullptr;
    return PQgetvalue(result_.get(), row_, col);
  }
  bool IsBytea(int col) const { return PQftype(result_.get(), col) == kByteaOid; }

  PgConnection& conn_;
  std::string sql_;
  const std::string* prepared_name_;  // null: run unprepared
  std::vector<Param> params_;
  std::string bind_error_;
  ResultPtr result_;
  int row_ = -1;
  // Decoded bytea columns of the current row (hex text → bytes), by column.
  mutable std::vector<std::vector<unsigned char>> blobs_;
  mutable int blobs_row_ = -1;
};

class PgConnection final : public sql::Connection {
 public:
  PgConnection(PGconn* conn, std::string url, ConnectOptions options)
      : conn_(conn), url_(std::move(url)), options_(options) {}
  ~PgConnection() override {
    if (conn_ != nullptr) PQfinish(conn_);
  }

  Status Setup() {
    if (PQserverVersion(conn_) < 120000) {
      return Status::FailedPrecondition("PostgreSQL at '" + Redact(url_) + "' is version " +
                                        std::to_string(PQserverVersion(conn_)) + "; TraceFlow needs 12 or newer");
    }
    std::string set = "SET client_min_messages = warning; SET bytea_output = 'hex'; SET extra_float_digits = 1; ";
    set += "SET lock_timeout = " + std::to_string(options_.lock_timeout_ms) + "; ";
    set += std::string("SET synchronous_commit = ") + (options_.synchronous_commit ? "on" : "off") + "; ";
    set += std::string("SET default_transaction_read_only = ") + (options_.read_only ? "on" : "off");
    return ExecRaw(set);
  }

  sql::Dialect dialect() const override { return sql::Dialect::kPostgres; }

  Result<std::unique_ptr<sql::Query>> Use(const char* sql) override {
    auto it = statements_.find(sql);
    if (it == statements_.end()) {
      Statement st;
      st.sql = Translate(sql, st.params);
      st.name = "tf" + std::to_string(statements_.size());
      it = statements_.emplace(sql, std::move(st)).first;
    }
    return std::unique_ptr<sql::Query>(
        std::make_unique<PgQuery>(*this, it->second.sql, it->second.params, &it->second.name));
  }

  Result<std::unique_ptr<sql::Query>> Prepare(const std::string& sql) override {
    int params = 0;
    std::string translated = Translate(sql, params);
    return std::unique_ptr<sql::Query>(std::make_unique<PgQuery>(*this, translated, params, nullptr));
  }

  Status Exec(const std::string& sql) override {
    int params = 0;
    const std::string translated = Translate(sql, params);
    if (!in_txn_) TF_RETURN_IF_ERROR(EnsureConnected());
    return ExecRaw(translated);
  }

  Status BeginRead() override {
    TF_RETURN_IF_ERROR(EnsureConnected());
    TF_RETURN_IF_ERROR(ExecRaw("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY"));
    in_txn_ = true;
    return Status::Ok();
  }
  Status BeginWrite() override {
    if (options_.read_only) return Status::FailedPrecondition("the store is open read-only");
    TF_RETURN_IF_ERROR(EnsureConnected());
    TF_RETURN_IF_ERROR(ExecRaw("BEGIN ISOLATION LEVEL READ COMMITTED"));
    in_txn_ = true;
    const Status locked = ExecRaw("SELECT pg_advisory_xact_lock(" + std::to_string(kWriteLock) + ")");
    if (!locked.ok()) {
      Rollback();
      return locked.code() == StatusCode::kUnavailable
                 ? locked
                 : Status::Unavailable("taking the store's write lock: " + locked.message());
    }
    return Status::Ok();
  }
  Status BeginRowWrite() override {
    if (options_.read_only) return Status::FailedPrecondition("the store is open read-only");
    TF_RETURN_IF_ERROR(EnsureConnected());
    TF_RETURN_IF_ERROR(ExecRaw("BEGIN ISOLATION LEVEL READ COMMITTED"));
    in_txn_ = true;
    return Status::Ok();
  }
  Status Commit() override {
    ResultPtr res(PQexec(conn_, "COMMIT"));
    if (PQresultStatus(res.get()) != PGRES_COMMAND_OK) return PgError(conn_, res.get(), "COMMIT");
    in_txn_ = false;
    // COMMIT of a transaction that already failed answers ROLLBACK, without an error.
    if (std::string_view(PQcmdStatus(res.get())) != "COMMIT") {
      sql::CountFailure();
      return Status::Unavailable("the transaction was rolled back by the database");
    }
    return Status::Ok();
  }
  void Rollback() override {
    if (in_txn_ && PQstatus(conn_) == CONNECTION_OK) ResultPtr(PQexec(conn_, "ROLLBACK"));
    in_txn_ = false;
  }

  Result<std::int64_t> LastInsertId() override { return sql::QueryInt(*this, "SELECT lastval()"); }
  std::int64_t Changes() override { return changes_; }

  Status AnnounceChange() override {
    return ExecRaw(std::string("SELECT pg_notify('") + kChangeChannel + "', '')");
  }

  // Re-establishes a broken connection (outside a transaction). The call that finds it
  // broken inside a transaction fails; the transaction is gone with the connection.
  Status EnsureConnected() {
    if (PQstatus(conn_) == CONNECTION_OK) return Status::Ok();
    if (in_txn_) {
      sql::CountFailure();
      return Status::Unavailable("lost the connection to '" + Redact(url_) + "' inside a transaction");
    }
    PQreset(conn_);
    prepared_.clear();  // prepared statements die with the session
    if (PQstatus(conn_) != CONNECTION_OK) {
      sql::CountFailure();
      return Status::Unavailable("reconnecting to '" + Redact(url_) + "': " + Trimmed(PQerrorMessage(conn_)));
    }
    return Setup();
  }

  bool in_txn() const { return in_txn_; }
  PGconn* raw() const { return conn_; }
  void set_changes(std::int64_t n) { changes_ = n; }

  // Prepares `name` once per session.
  Status EnsurePrepared(const std::string& name, const std::string& sql, int params) {
    if (prepared_.count(name) != 0) return Status::Ok();
    ResultPtr res(PQprepare(conn_, name.c_str(), sql.c_str(), params, nullptr));
    if (PQresultStatus(res.get()) != PGRES_COMMAND_OK) return PgError(conn_, res.get(), "preparing '" + sql + "'");
    prepared_.emplace(name, true);
    return Status::Ok();
  }

 private:
  Status ExecRaw(const std::string& sql) {
    ResultPtr res(PQexec(conn_, sql.c_str()));
    const ExecStatusType st = PQresultStatus(res.get());
    if (st != PGRES_COMMAND_OK && st != PGRES_TUPLES_OK) {
      return PgError(conn_, res.get(), "executing '" + sql.substr(0, 80) + "'");
    }
    return Status::Ok();
  }

  struct Statement {
    std::string sql;
    std::string name;
    int params = 0;
  };
  PGconn* conn_;
  std::string url_;
  ConnectOptions options_;
  bool in_txn_ = false;
  std::int64_t changes_ = 0;
  std::unordered_map<const char*, Statement> statements_;  // keyed by the SQL constant's address
  std::unordered_map<std::string, bool> prepared_;         // names prepared in this session
};

Result<bool> PgQuery::Step() {
  if (!bind_error_.empty()) return Status::Internal("binding '" + sql_ + "': " + bind_error_);
  if (result_ != nullptr) {
    if (row_ + 1 < PQntuples(result_.get())) {
      ++row_;
      return true;
    }
    row_ = PQntuples(result_.get());
    return false;
  }
  if (!conn_.in_txn()) TF_RETURN_IF_ERROR(conn_.EnsureConnected());
  blobs_row_ = -1;
  const std::size_t n = params_.size();
  std::vector<const char*> values(n, nullptr);
  std::vector<int> lengths(n, 0), formats(n, 0);
  for (std::size_t i = 0; i < n; ++i) {
    const Param& p = params_[i];
    if (p.kind == Param::kText) {
      values[i] = p.text.c_str();
    } else if (p.kind == Param::kBlob) {
      static const char kEmpty = 0;
      values[i] = p.bytes == 0 ? &kEmpty : static_cast<const char*>(p.blob);
      lengths[i] = static_cast<int>(p.bytes);
      formats[i] = 1;
    }
  }
  PGconn* raw = conn_.raw();
  if (prepared_name_ != nullptr) {
    TF_RETURN_IF_ERROR(conn_.EnsurePrepared(*prepared_name_, sql_, static_cast<int>(n)));
    result_.reset(PQexecPrepared(raw, prepared_name_->c_str(), static_cast<int>(n), values.data(), lengths.data(),
                                 formats.data(), 0));
  } else {
    result_.reset(PQexecParams(raw, sql_.c_str(), static_cast<int>(n), nullptr, values.data(), lengths.data(),
                               formats.data(), 0));
  }
  const ExecStatusType st = PQresultStatus(result_.get());
  if (st == PGRES_COMMAND_OK) {
    conn_.set_changes(std::strtoll(PQcmdTuples(result_.get()), nullptr, 10));
    row_ = 0;
    return false;
  }
  if (st != PGRES_TUPLES_OK) {
    Status s = PgError(raw, result_.get(), "running '" + sql_ + "'");
    result_.reset();
    return s;
  }
  conn_.set_changes(PQntuples(result_.get()));
  if (PQntuples(result_.get()) == 0) return false;
  row_ = 0;
  return true;
}

const void* PgQuery::Blob(int col) const {
  const char* v = Value(col);
  if (v == nullptr) return nullptr;
  if (!IsBytea(col)) return v;
  if (blobs_row_ != row_) {
    for (auto& b : blobs_) b.clear();
    blobs_row_ = row_;
  }
  if (blobs_.size() <= static_cast<std::size_t>(col)) blobs_.resize(static_cast<std::size_t>(col) + 1);
  auto& out = blobs_[static_cast<std::size_t>(col)];
  if (out.empty()) {
    const std::size_t len = static_cast<std::size_t>(PQgetlength(result_.get(), row_, col));
    // bytea_output = 'hex' (set for every session): "\x" then two digits a byte.
    if (len < 2 || v[0] != '\\' || v[1] != 'x') return nullptr;
    out.resize((len - 2) / 2);
    for (std::size_t i = 0; i < out.size(); ++i) {
      const int hi = HexValue(v[2 + 2 * i]), lo = HexValue(v[3 + 2 * i]);
      if (hi < 0 || lo < 0) return nullptr;
      out[i] = static_cast<unsigned char>(hi * 16 + lo);
    }
    if (out.empty()) return v;  // an empty blob: any non-null pointer
  }
  return out.data();
}

std::size_t PgQuery::Bytes(int col) const {
  const char* v = Value(col);
  if (v == nullptr) return 0;
  const auto len = static_cast<std::size_t>(PQgetlength(result_.get(), row_, col));
  if (!IsBytea(col)) return len;
  return len >= 2 ? (len - 2) / 2 : 0;
}

sql::ColumnType PgQuery::Type(int col) const {
  if (IsNull(col)) return sql::ColumnType::kNull;
  switch (PQftype(result_.get(), col)) {
    case kBoolOid:
    case kInt2Oid:
    case kInt4Oid:
    case kInt8Oid:
    case kOidOid: return sql::ColumnType::kInteger;
    case kFloat4Oid:
    case kFloat8Oid:
    case kNumericOid: return sql::ColumnType::kReal;
    case kByteaOid: return sql::ColumnType::kBlob;
    default: return sql::ColumnType::kText;
  }
}

// Opens a libpq connection: defaults first, so that the URL's own parameters win. TCP
// keepalives and a user timeout make a database host that vanished without a reset (power,
// network) a broken connection within about 20 s instead of a call that hangs with the
// store's lock held.
Result<PGconn*> OpenRaw(const std::string& url, int connect_timeout_s, const char* application) {
  const std::string timeout = std::to_string(connect_timeout_s);
  const char* keys[] = {"connect_timeout", "application_name", "keepalives", "keepalives_idle", "keepalives_interval",
                        "keepalives_count", "tcp_user_timeout", "dbname", nullptr};
  const char* values[] = {timeout.c_str(), application, "1", "10", "3", "3", "20000", url.c_str(), nullptr};
  PGconn* conn = PQconnectdbParams(keys, values, 1);
  if (conn == nullptr) return Status::ResourceExhausted("libpq could not allocate a connection");
  if (PQstatus(conn) != CONNECTION_OK) {
    std::string msg = Trimmed(PQerrorMessage(conn));
    PQfinish(conn);
    sql::CountFailure();
    const bool refused_login = msg.find("authentication") != std::string::npos ||
                               msg.find("does not exist") != std::string::npos ||
                               msg.find("permission denied") != std::string::npos;
    std::string what = "connecting to '" + Redact(url) + "': " + msg;
    return refused_login ? Status::FailedPrecondition(std::move(what)) : Status::Unavailable(std::move(what));
  }
  return conn;
}

}  // namespace

bool IsUrl(const std::string& location) {
  return location.rfind("postgresql://", 0) == 0 || location.rfind("postgres://", 0) == 0;
}

std::string Redact(const std::string& url) {
  const std::size_t scheme = url.find("://");
  if (scheme == std::string::npos) return url;
  const std::size_t at = url.find('@', scheme + 3);
  if (at == std::string::npos) return url;
  const std::size_t colon = url.find(':', scheme + 3);
  if (colon == std::string::npos || colon > at) return url;
  return url.substr(0, colon + 1) + "***" + url.substr(at);
}

Result<std::unique_ptr<sql::Connection>> Connect(const std::string& url, const ConnectOptions& options) {
  TF_ASSIGN_OR_RETURN(PGconn * raw, OpenRaw(url, options.connect_timeout_s, "traceflow"));
  auto conn = std::make_unique<PgConnection>(raw, url, options);
  TF_RETURN_IF_ERROR(conn->Setup());
  return std::unique_ptr<sql::Connection>(std::move(conn));
}

// ---- ChangeListener -------------------------------------------------------------------

struct ChangeListener::Impl {
  std::string url;
  int connect_timeout_s = 5;
  PGconn* conn = nullptr;
  ~Impl() {
    if (conn != nullptr) PQfinish(conn);
  }
  Status Listen() {
    if (conn != nullptr && PQstatus(conn) == CONNECTION_OK) return Status::Ok();
    if (conn != nullptr) PQfinish(conn);
    conn = nullptr;
    TF_ASSIGN_OR_RETURN(conn, OpenRaw(url, connect_timeout_s, "traceflow-listener"));
    ResultPtr res(PQexec(conn, (std::string("LISTEN ") + kChangeChannel).c_str()));
    if (PQresultStatus(res.get()) != PGRES_COMMAND_OK) return PgError(conn, res.get(), "LISTEN");
    return Status::Ok();
  }
};

ChangeListener::ChangeListener(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
ChangeListener::~ChangeListener() = default;

Result<std::unique_ptr<ChangeListener>> ChangeListener::Open(const std::string& url, int connect_timeout_s) {
  auto impl = std::make_unique<Impl>();
  impl->url = url;
  impl->connect_timeout_s = connect_timeout_s;
  TF_RETURN_IF_ERROR(impl->Listen());
  return std::unique_ptr<ChangeListener>(new ChangeListener(std::move(impl)));
}

Result<bool> ChangeListener::Wait(std::chrono::milliseconds timeout) {
  TF_RETURN_IF_ERROR(impl_->Listen());
  PGconn* conn = impl_->conn;
  auto drain = [&]() {
    bool any = false;
    while (PGnotify* n = PQnotifies(conn)) {
      any = true;
      PQfreemem(n);
    }
    return any;
  };
  if (PQconsumeInput(conn) == 0) return PgError(conn, nullptr, "reading notifications");
  if (drain()) return true;
  pollfd p{PQsocket(conn), POLLIN, 0};
  const int ready = ::poll(&p, 1, static_cast<int>(timeout.count()));
  if (ready < 0 && errno != EINTR) return Status::Unavailable(std::string("poll: ") + std::strerror(errno));
  if (ready <= 0) return false;
  if (PQconsumeInput(conn) == 0) return PgError(conn, nullptr, "reading notifications");
  return drain();
}

}  // namespace traceflow::bank::postgres
