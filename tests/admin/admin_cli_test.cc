// tracebank-admin end to end: the binary is run as an operator would, on a database file
// (direct mode) and against a real tracebank-server, and its effects are read back from
// the store.
#include <unistd.h>

#include <filesystem>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <sqlite3.h>

#include "bank/trace_bank.h"
#include "client/admin/trace_files.h"
#include "tests/server/server_process.h"
#include "bank/trace_store.h"
#include "common/process/temporary_postgres.h"
#include "tests/support/random_traces.h"
#include "tests/support/temp_dir.h"

namespace traceflow {
namespace {

namespace fs = std::filesystem;
using server::testing::ReadFile;
using server::testing::RunToExit;
using server::testing::ServerProcess;

constexpr int kKeyDim = 8;
constexpr int kActionDim = 3;

class AdminCli : public ::testing::Test {
 protected:
  void SetUp() override {
    db_ = (dir_ / "bank.db").string();
  }

  // Runs tracebank-admin with `args`; returns its exit code and leaves its output in out_.
  int Admin(std::vector<std::string> args) {
    const std::string log = (dir_ / "admin.log").string();
    fs::remove(log);
    args.insert(args.begin(), TRACEFLOW_ADMIN_BINARY);
    const int rc = RunToExit(args, log, std::chrono::seconds(60));
    out_ = ReadFile(log);
    return rc;
  }
  int AdminDb(std::vector<std::string> args) {
    args.insert(args.end(), {"--db", db_});
    return Admin(std::move(args));
  }

  // Writes `n` round-0 traces of task "pack" to an HDF5 file in the import layout.
  std::string WriteDemos(int n, std::vector<bank::TraceData>* traces) {
    std::mt19937 rng(7);
    std::vector<bank::StoredTrace> stored;
    for (int i = 0; i < n; ++i) {
      bank::StoredTrace t;
      t.trace_id = i + 1;
      t.data = testing_support::RandomTrace(rng, "pack", bank::Outcome::kSuccess, 30 + i, kKeyDim, kActionDim);
      traces->push_back(t.data);
      stored.push_back(std::move(t));
    }
    const std::string path = (dir_ / "demos.h5").string();
    EXPECT_TRUE(admin::WriteHdf5Traces(path, stored, {}).ok());
    return path;
  }

  traceflow::testing::TempDir tmp_;  // first: removed after everything below is gone
  fs::path dir_ = tmp_.path();
  std::string db_;
  std::string out_;
};

TEST_F(AdminCli, EverySubcommandHasHelp) {
  for (const char* sub : {"create", "import", "episodes", "label", "stack", "rounds", "pin", "unpin", "fork", "stats",
                          "export", "backup", "verify", "copy", "compare"}) {
    EXPECT_EQ(Admin({sub, "--help"}), 0) << sub;
    EXPECT_NE(out_.find("Usage"), std::string::npos) << sub << ": " << out_;
  }
}

// copy and compare between an SQLite file and a PostgreSQL database this test starts.
TEST_F(AdminCli, CopyAndCompareMoveAStoreBetweenSqliteAndPostgres) {
  std::string error;
  auto pg = process::TemporaryPostgres::Start(error);
  ASSERT_NE(pg, nullptr) << error;
  {
    auto engine = bank::TraceBank::Open(db_);
    ASSERT_TRUE(engine.ok()) << engine.status().ToString();
    bank::BankInfo info;
    info.name = "b";
    info.key_dim = kKeyDim;
    info.action_dim = kActionDim;
    ASSERT_TRUE((*engine)->CreateBank(info).ok());
    std::mt19937 rng(3);
    std::vector<bank::TraceData> traces;
    for (int i = 0; i < 6; ++i) {
      traces.push_back(testing_support::RandomTrace(rng, "pack", bank::Outcome::kSuccess, 12, kKeyDim, kActionDim));
    }
    ASSERT_TRUE((*engine)->ImportTraces("b", traces).ok());
  }
  const std::string url = pg->FreshStoreUrl();
  ASSERT_EQ(Admin({"copy", "--from", db_, "--to", url}), 0) << out_;
  EXPECT_NE(out_.find("equal"), std::string::npos) << out_;
  EXPECT_EQ(Admin({"compare", db_, url}), 0) << out_;
  EXPECT_NE(out_.find("equal"), std::string::npos) << out_;
  // Back to a new file: equal too, and the server-less commands read it like any bank.
  const std::string back = (dir_ / "back.db").string();
  ASSERT_EQ(Admin({"copy", "--from", url, "--to", back}), 0) << out_;
  EXPECT_EQ(Admin({"rounds", "--bank", "b", "--db", back}), 0) << out_;
  EXPECT_EQ(Admin({"verify", "--db", url}), 0) << out_;
  // A change on one side: compare says so and exits 1.
  {
    auto store = bank::TraceStore::Open(url);
    ASSERT_TRUE(store.ok());
    ASSERT_TRUE((*store)->PinRound("b", 0).ok());
  }
  EXPECT_EQ(Admin({"compare", db_, url}), 1) << out_;
  EXPECT_NE(out_.find("DIFFERENT"), std::string::npos) << out_;
  // Into a store that is not empty, from one that does not exist: refused with one line.
  EXPECT_NE(Admin({"copy", "--from", db_, "--to", url}), 0);
  EXPECT_NE(out_.find("not empty"), std::string::npos) << out_;
  EXPECT_NE(Admin({"copy", "--from", (dir_ / "missing.db").string(), "--to", (dir_ / "x.db").string()}), 0);
  EXPECT_NE(out_.find("missing.db"), std::string::npos) << out_;
  EXPECT_FALSE(fs::exists(dir_ / "x.db")) << "no target is created when the source is absent";
  // A copy that fails half-way into a new file removes that file: a source row the target's
  // schema refuses (written past SQLite's CHECK through the side door) fails the insert.
  {
    sqlite3* raw = nullptr;
    ASSERT_EQ(sqlite3_open(db_.c_str(), &raw), SQLITE_OK);
    char* err = nullptr;
    EXPECT_EQ(sqlite3_exec(raw,
                           "PRAGMA ignore_check_constraints = ON; "
                           "INSERT INTO episodes (bank_id, task_id, collected_round, state) "
                           "SELECT bank_id, (SELECT MIN(task_id) FROM tasks), 0, 7 FROM banks LIMIT 1;",
                           nullptr, nullptr, &err),
              SQLITE_OK)
        << (err ? err : "");
    sqlite3_free(err);
    sqlite3_close(raw);
  }
  const fs::path broken = dir_ / "broken-copy.db";
  EXPECT_NE(Admin({"copy", "--from", db_, "--to", broken.string()}), 0) << out_;
  EXPECT_NE(out_.find("episodes"), std::string::npos) << out_;
  for (const char* suffix : {"", "-wal", "-shm"}) {
    EXPECT_FALSE(fs::exists(broken.string() + suffix)) << "a failed copy left " << broken.string() + suffix;
  }
}

TEST_F(AdminCli, BadInputGivesAClearErrorAndNonZeroExit) {
  EXPECT_NE(Admin({"rounds", "--bank", "x", "--db", (dir_ / "missing.db").string()}), 0);
  EXPECT_NE(out_.find("no store at"), std::string::npos) << out_;
  ASSERT_EQ(AdminDb({"create", "--bank", "b", "--action-dim", "3", "--key-dim", "8"}), 0) << out_;
  EXPECT_NE(AdminDb({"stack", "--bank", "b", "--rule", "both"}), 0);
  EXPECT_NE(out_.find("unknown admission rule 'both'"), std::string::npos) << out_;
  EXPECT_NE(AdminDb({"import", "--bank", "b", (dir_ / "none.h5").string()}), 0);
  EXPECT_NE(AdminDb({"pin", "--bank", "b", "--round", "3"}), 0);
  EXPECT_NE(out_.find("NOT_FOUND"), std::string::npos) << out_;
  EXPECT_NE(AdminDb({"label", "--episode", "1"}), 0);
  EXPECT_NE(out_.find("--success or --failure"), std::string::npos) << out_;
}

// --progress-mode (docs/trace-files.md, "Progress on large files"): plain progress never
// writes a carriage return or an escape, the summary is unchanged, and an unknown mode is
// refused. (The forms themselves are tested in tests/console/progress_line_test.cc.)
TEST_F(AdminCli, ProgressModeOption) {
  std::vector<bank::TraceData> demos;
  const std::string h5 = WriteDemos(4, &demos);
  ASSERT_EQ(AdminDb({"create", "--bank", "b", "--action-dim", "3", "--key-dim", "8"}), 0) << out_;
  ASSERT_EQ(AdminDb({"--progress-mode", "plain", "import", "--bank", "b", h5, "--progress", "progress"}), 0) << out_;
  EXPECT_NE(out_.find("imported 4 traces"), std::string::npos) << out_;
  EXPECT_EQ(out_.find('\r'), std::string::npos) << out_;
  EXPECT_EQ(out_.find('\x1b'), std::string::npos) << out_;
  ASSERT_EQ(AdminDb({"--progress-mode", "off", "verify"}), 0) << out_;
  EXPECT_NE(out_.find(": ok"), std::string::npos) << out_;
  EXPECT_NE(AdminDb({"--progress-mode", "bar", "verify"}), 0);
  EXPECT_NE(out_.find("--progress-mode"), std::string::npos) << out_;
}

// The round life cycle on a database file: import, recorded episodes, label, dry run,
// stack, rounds, fork, pin, verify, export.
TEST_F(AdminCli, RoundLifeCycleInDirectMode) {
  std::vector<bank::TraceData> demos;
  const std::string h5 = WriteDemos(4, &demos);
  ASSERT_EQ(AdminDb({"create", "--bank", "b", "--action-dim", "3", "--key-dim", "8"}), 0) << out_;
  ASSERT_EQ(AdminDb({"import", "--bank", "b", h5, "--progress", "progress"}), 0) << out_;
  EXPECT_NE(out_.find("imported 4 traces"), std::string::npos) << out_;

  // Three rollouts recorded through the engine (as the server does for the sidecar): two
  // follow demos (one labeled success, one failure), one is left unlabeled.
  std::vector<std::int64_t> episode_ids;
  {
    auto engine = bank::TraceBank::Open(db_);
    ASSERT_TRUE(engine.ok()) << engine.status().ToString();
    for (int e = 0; e < 3; ++e) {
      bank::SessionOptions record;
      record.record = true;
      auto s = (*engine)->OpenSession("b", "pack", record);
      ASSERT_TRUE(s.ok()) << s.status().ToString();
      bank::RecordRequest r;
      r.episode_id = s->episode_id;
      r.actions = demos[e].actions;
      r.keys = demos[e].keys;
      ASSERT_TRUE((*engine)->RecordSteps(r).ok());
      episode_ids.push_back(s->episode_id);
      ASSERT_TRUE((*engine)->CloseSession(s->session_id).ok());
    }
  }
  ASSERT_EQ(AdminDb({"episodes", "--bank", "b"}), 0) << out_;
  EXPECT_NE(out_.find("3 episodes: 3 unfinished"), std::string::npos) << out_;
  ASSERT_EQ(AdminDb({"label", "--episode", std::to_string(episode_ids[0]), "--success"}), 0) << out_;
  ASSERT_EQ(AdminDb({"label", "--episode", std::to_string(episode_ids[1]), "--failure"}), 0) << out_;
  EXPECT_NE(AdminDb({"label", "--episode", std::to_string(episode_ids[1]), "--success"}), 0);  // needs --relabel

  ASSERT_EQ(AdminDb({"stack", "--bank", "b", "--rule", "success", "--dry-run"}), 0) << out_;
  EXPECT_NE(out_.find("1 of 2 labeled episodes would be admitted; 0 truncated (never admitted); 1 still recording (not stacked"), std::string::npos) << out_;
  {
    bank::TraceStoreOptions ro;
    ro.read_only = true;
    auto store = bank::TraceStore::Open(db_, ro);
    ASSERT_TRUE(store.ok());
    auto rounds = (*store)->ListRounds("b");
    ASSERT_TRUE(rounds.ok());
    EXPECT_EQ(rounds->size(), 1u) << "a dry run must not commit";
  }
  ASSERT_EQ(AdminDb({"stack", "--bank", "b", "--rule", "joint", "--expected-round", "0"}), 0) << out_;
  EXPECT_NE(out_.find("2 of 2 labeled episodes admitted"), std::string::npos) << out_;
  EXPECT_NE(AdminDb({"stack", "--bank", "b", "--rule", "joint", "--expected-round", "0"}), 0);

  ASSERT_EQ(AdminDb({"fork", "--bank", "b", "--round", "0", "--name", "b0"}), 0) << out_;
  ASSERT_EQ(AdminDb({"pin", "--bank", "b", "--round", "0"}), 0) << out_;
  ASSERT_EQ(AdminDb({"verify"}), 0) << out_;
  EXPECT_NE(out_.find("verified 2 banks"), std::string::npos) << out_;
  const std::string exported = (dir_ / "round1.h5").string();
  ASSERT_EQ(AdminDb({"export", "--bank", "b", "--round", "1", "--out", exported}), 0) << out_;

  // Read back what the commands did.
  bank::TraceStoreOptions ro;
  ro.read_only = true;
  auto store = bank::TraceStore::Open(db_, ro);
  ASSERT_TRUE(store.ok());
  auto info = (*store)->GetBank("b");
  ASSERT_TRUE(info.ok());
  EXPECT_EQ(info->pinned_round, std::optional<std::int64_t>(0));
  auto rounds = (*store)->ListRounds("b");
  ASSERT_TRUE(rounds.ok());
  ASSERT_EQ(rounds->size(), 2u);
  EXPECT_EQ((*rounds)[1].traces.success, 1);
  EXPECT_EQ((*rounds)[1].traces.failure, 1);
  auto fork_traces = (*store)->ListTraces("b0");
  ASSERT_TRUE(fork_traces.ok());
  EXPECT_EQ(fork_traces->size(), 4u) << "the fork at round 0 sees the four demos only";
  auto pending = (*store)->GetEpisode(episode_ids[2]);
  ASSERT_TRUE(pending.ok());
  EXPECT_EQ(pending->state, bank::EpisodeState::kRecording);

  admin::TraceFileOptions opts;
  opts.hdf5.progress = "progress";
  auto back = admin::ReadTraceFile(exported, opts);
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  ASSERT_EQ(back->size(), 2u);
  for (const bank::TraceData& t : *back) {
    EXPECT_EQ(t.source, bank::Source::kTrain);  // an import reads the layout as training data
    ASSERT_FALSE(t.progress.empty());
    if (t.outcome == bank::Outcome::kSuccess) {
      EXPECT_FLOAT_EQ(t.progress.front(), 0.0f);
      EXPECT_FLOAT_EQ(t.progress.back(), 1.0f);
    }
  }
}

// Against a running server: create, import, stats, backup (written by the server).
TEST_F(AdminCli, TalksToARunningServer) {
  ServerProcess server(dir_.string());
  ASSERT_TRUE(server.Start({}));
  const std::vector<std::string> at = {"--server", server.endpoint(), "--deadline-ms", "20000"};
  auto admin = [&](std::vector<std::string> args) {
    args.insert(args.end(), at.begin(), at.end());
    return Admin(std::move(args));
  };
  std::vector<bank::TraceData> demos;
  const std::string h5 = WriteDemos(3, &demos);
  ASSERT_EQ(admin({"create", "--bank", "live", "--action-dim", "3", "--key-dim", "8"}), 0) << out_;
  ASSERT_EQ(admin({"import", "--bank", "live", h5, "--batch", "2"}), 0) << out_;
  ASSERT_EQ(admin({"stats", "--bank", "live"}), 0) << out_;
  EXPECT_NE(out_.find("traces: 3 success, 0 failure"), std::string::npos) << out_;
  EXPECT_NE(out_.find("traceflow.v1.TraceBank/ImportTraces"), std::string::npos) << out_;
  const std::string backup = (dir_ / "backup.db").string();
  ASSERT_EQ(admin({"backup", "--out", backup}), 0) << out_;
  EXPECT_NE(admin({"backup", "--out", backup}), 0) << "an existing backup must not be overwritten";
  EXPECT_EQ(server.Stop(), 0);

  bank::TraceStoreOptions ro;
  ro.read_only = true;
  auto copy = bank::TraceStore::Open(backup, ro);
  ASSERT_TRUE(copy.ok()) << copy.status().ToString();
  EXPECT_TRUE((*copy)->IntegrityCheck().ok());
  auto traces = (*copy)->ListTraces("live");
  ASSERT_TRUE(traces.ok());
  EXPECT_EQ(traces->size(), 3u);
}

}  // namespace
}  // namespace traceflow
