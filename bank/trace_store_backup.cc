// TraceStore::Backup: an online copy of the database (SQLite's backup API; from PostgreSQL,
// an SQLite file written by CopyTo).
#include "bank/sqlite_db.h"
#include "bank/trace_store_impl.h"

#include <chrono>
#include <filesystem>
#include <thread>

namespace traceflow::bank {
namespace {

// Hands the finished copy `tmp` out as `path` (renamed over it) and returns its size; on a
// failed copy, or a failed rename, removes `tmp` and returns the error.
Result<std::int64_t> FinishBackup(Status status, const std::string& tmp, const std::string& path) {
  namespace fs = std::filesystem;
  std::error_code ec;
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

}  // namespace

Result<std::int64_t> TraceStore::Backup(const std::string& path) const {
  namespace fs = std::filesystem;
  std::error_code ec;
  if (fs::exists(path, ec)) return Status::AlreadyExists("backup target '" + path + "' exists");
  const std::string tmp = path + ".partial";
  fs::remove(tmp, ec);
  if (impl_->postgres()) {
    Status status = [&]() -> Status {
      TraceStoreOptions o;
      o.synchronous = Synchronous::kNormal;  // the file is synced once, when it is closed below
      TF_ASSIGN_OR_RETURN(std::unique_ptr<TraceStore> copy, TraceStore::Open(tmp, o));
      TF_RETURN_IF_ERROR(CopyTo(*copy).status());
      TF_RETURN_IF_ERROR(copy->Checkpoint());
      return Status::Ok();
    }();
    for (const char* suffix : {"-wal", "-shm"}) fs::remove(tmp + suffix, ec);
    return FinishBackup(status, tmp, path);
  }
  using sqlite::DbPtr;
  using sqlite::SqlError;
  sqlite3* raw = nullptr;
  const int rc = sqlite3_open_v2(tmp.c_str(), &raw, SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE, nullptr);
  DbPtr dest(raw);
  if (rc != SQLITE_OK) return SqlError(dest.get(), rc, "opening backup file '" + tmp + "'");
  Status status = Status::Ok();
  {
    std::lock_guard lock(impl_->mu);
    sqlite3_backup* backup = sqlite3_backup_init(dest.get(), "main", static_cast<sqlite::SqliteConnection&>(*impl_->db).handle(), "main");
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
  if (status.ok()) status = sqlite::SqliteConnection::ExecOn(dest.get(), "PRAGMA journal_mode = DELETE");
  dest.reset();
  return FinishBackup(status, tmp, path);
}

}  // namespace traceflow::bank
