// Tests of the TraceStore's schema v2 (SPEC §3, §6): the v1 → v2 migration of a file made
// by hand with the v1 schema; pending episodes (create, append bit-exact, idempotent
// retries, gaps refused, overlaps appending their tail, bad input that writes nothing, labeling) that are
// never retrievable; CommitStackedRound's all-or-nothing decisions; pinning; forking (a
// fork sees exactly its parent's rounds <= the fork round, never what either commits
// later); online backups; durability of pending episodes across a crash.
#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <limits>
#include <random>
#include <set>
#include <string>
#include <tuple>
#include <vector>

#include <gtest/gtest.h>
#include <signal.h>
#include <sqlite3.h>  // the test's side door: a v1 file made by hand, raw row counts
#include <sys/wait.h>
#include <unistd.h>

#include "bank/trace_store.h"
#include "tests/support/temp_dir.h"

namespace traceflow::bank {
namespace {

namespace fs = std::filesystem;

constexpr int kKeyDim = 8;
constexpr int kActionDim = 3;
constexpr int kHeadDim = 4;

using ::traceflow::testing::TempDir;

BankInfo Bank(const std::string& name, int head_input_dim = 0) {
  BankInfo b;
  b.name = name;
  b.key_dim = kKeyDim;
  b.action_dim = kActionDim;
  b.anchor_stride = 5;
  b.head_input_dim = head_input_dim;
  return b;
}

std::vector<float> UnitKey(std::mt19937& rng) {
  std::normal_distribution<float> n(0.0f, 1.0f);
  std::vector<float> z(kKeyDim);
  double sq = 0.0;
  for (float& x : z) {
    x = n(rng);
    sq += static_cast<double>(x) * x;
  }
  for (float& x : z) x = static_cast<float>(x / std::sqrt(sq));
  return z;
}

// n steps from `seed`; actions include values whose bits a lossy store would change.
EpisodeSteps Steps(std::int64_t first_step, std::int64_t n, std::uint32_t seed, bool gripper = false,
                   bool head = false) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  EpisodeSteps s;
  s.first_step = first_step;
  s.count = n;
  for (std::int64_t j = 0; j < n; ++j) {
    const std::vector<float> z = UnitKey(rng);
    s.keys.insert(s.keys.end(), z.begin(), z.end());
    for (int c = 0; c < kActionDim; ++c) s.actions.push_back(normal(rng));
    if (gripper) s.gripper.push_back(normal(rng));
    if (head) {
      for (int c = 0; c < kHeadDim; ++c) s.head_inputs.push_back(normal(rng));
    }
  }
  s.actions[0] = -0.0f;
  if (s.actions.size() > 1) s.actions[1] = std::numeric_limits<float>::denorm_min();
  if (s.actions.size() > 2) s.actions[2] = std::nextafter(1.0f, 2.0f);
  return s;
}

// A trace of `length` steps with progress (so that it may be committed to a later round).
TraceData Trace(std::int64_t length, std::uint32_t seed, Outcome outcome = Outcome::kSuccess,
                const std::string& task = "pick", bool with_progress = true) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  TraceData t;
  t.task = task;
  t.outcome = outcome;
  t.source = Source::kRollout;
  t.length = length;
  t.metadata_json = "{\"seed\": " + std::to_string(seed) + "}";
  for (std::int64_t j = 0; j < length; ++j) {
    const std::vector<float> z = UnitKey(rng);
    t.keys.insert(t.keys.end(), z.begin(), z.end());
    for (int c = 0; c < kActionDim; ++c) t.actions.push_back(normal(rng));
    if (with_progress)
      t.progress.push_back(length == 1 ? 0.0f : static_cast<float>(j) / static_cast<float>(length - 1));
  }
  return t;
}

::testing::AssertionResult SameBits(const std::vector<float>& a, const std::vector<float>& b) {
  if (a.size() != b.size())
    return ::testing::AssertionFailure() << "sizes " << a.size() << " vs " << b.size();
  for (std::size_t i = 0; i < a.size(); ++i) {
    if (std::memcmp(&a[i], &b[i], sizeof(float)) != 0) {
      return ::testing::AssertionFailure() << "first difference at " << i << ": " << a[i] << " vs " << b[i];
    }
  }
  return ::testing::AssertionSuccess();
}

template <typename T>
std::vector<T> Concat(std::vector<T> a, const std::vector<T>& b) {
  a.insert(a.end(), b.begin(), b.end());
  return a;
}

std::int64_t RawInt(const std::string& path, const std::string& sql) {
  sqlite3* db = nullptr;
  EXPECT_EQ(sqlite3_open_v2(path.c_str(), &db, SQLITE_OPEN_READONLY, nullptr), SQLITE_OK);
  sqlite3_stmt* st = nullptr;
  EXPECT_EQ(sqlite3_prepare_v2(db, sql.c_str(), -1, &st, nullptr), SQLITE_OK) << sqlite3_errmsg(db);
  std::int64_t v = -1;
  if (st != nullptr && sqlite3_step(st) == SQLITE_ROW) v = sqlite3_column_int64(st, 0);
  sqlite3_finalize(st);
  sqlite3_close(db);
  return v;
}

// Every anchor a ForEachAnchor call streams: (trace, step, round, progress, key).
using AnchorRow = std::tuple<std::int64_t, std::int32_t, std::int64_t, float, std::vector<float>>;
std::vector<AnchorRow> Anchors(const TraceStore& store, const std::string& bank, std::int64_t as_of) {
  std::vector<AnchorRow> out;
  const Status s = store.ForEachAnchor(bank, as_of, [&](Outcome, const float* key, const AnchorRef& ref) {
    out.emplace_back(ref.trace_id, ref.step, ref.round, ref.progress, std::vector<float>(key, key + kKeyDim));
    return Status::Ok();
  });
  EXPECT_TRUE(s.ok()) << s.ToString();
  return out;
}

std::vector<std::int64_t> Ids(const Result<std::vector<TraceSummary>>& traces) {
  std::vector<std::int64_t> ids;
  EXPECT_TRUE(traces.ok()) << traces.status().ToString();
  if (traces.ok()) {
    for (const TraceSummary& t : *traces) ids.push_back(t.trace_id);
  }
  return ids;
}

std::vector<std::int64_t> EpisodeIds(const Result<std::vector<EpisodeInfo>>& episodes) {
  std::vector<std::int64_t> ids;
  EXPECT_TRUE(episodes.ok()) << episodes.status().ToString();
  if (episodes.ok()) {
    for (const EpisodeInfo& e : *episodes) ids.push_back(e.episode_id);
  }
  return ids;
}

void ExpectSameStats(const BankStats& a, const BankStats& b, const std::string& what) {
  EXPECT_EQ(a.traces.success, b.traces.success) << what;
  EXPECT_EQ(a.traces.failure, b.traces.failure) << what;
  EXPECT_EQ(a.steps.success, b.steps.success) << what;
  EXPECT_EQ(a.steps.failure, b.steps.failure) << what;
  EXPECT_EQ(a.anchors.success, b.anchors.success) << what;
  EXPECT_EQ(a.anchors.failure, b.anchors.failure) << what;
}

class EpisodeStoreTest : public ::testing::Test {
 protected:
  void SetUp() override {
    Reopen();
    ASSERT_TRUE(store_->CreateBank(Bank("bank", kHeadDim)).ok());
  }
  void Reopen() {
    store_.reset();
    auto s = TraceStore::Open(path_);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    store_ = std::move(s).value();
  }
  std::int64_t NewEpisode(const std::string& bank = "bank", std::int64_t round = 0,
                          const std::string& task = "pick") {
    auto id = store_->CreateEpisode(bank, task, round, 7);
    EXPECT_TRUE(id.ok()) << id.status().ToString();
    return id.ok() ? *id : -1;
  }
  std::int64_t Length(std::int64_t episode_id) {
    auto e = store_->GetEpisode(episode_id);
    EXPECT_TRUE(e.ok()) << e.status().ToString();
    return e.ok() ? e->length : -1;
  }
  std::int64_t StepRows(std::int64_t episode_id) {
    return RawInt(path_,
                  "SELECT COUNT(*) FROM episode_steps WHERE episode_id = " + std::to_string(episode_id));
  }
  EpisodeState State(std::int64_t episode_id) {
    auto e = store_->GetEpisode(episode_id);
    EXPECT_TRUE(e.ok()) << e.status().ToString();
    return e.ok() ? e->state : EpisodeState::kRecording;
  }

  TempDir dir_;
  std::string path_ = dir_.File("bank.db");
  std::unique_ptr<TraceStore> store_;
};

// ---- Schema v2 ---------------------------------------------------------------------

TEST_F(EpisodeStoreTest, AFreshFileIsAtSchemaV2WithTheEpisodeTables) {
  EXPECT_EQ(TraceStore::LatestSchemaVersion(), 3);
  auto v = store_->SchemaVersion();
  ASSERT_TRUE(v.ok());
  EXPECT_EQ(*v, 3);
  EXPECT_EQ(RawInt(path_, "PRAGMA user_version"), 3);
  EXPECT_EQ(RawInt(path_,
                   "SELECT COUNT(*) FROM sqlite_schema WHERE type = 'table' AND name IN "
                   "('episodes', 'episode_steps')"),
            2);
  EXPECT_EQ(RawInt(path_,
                   "SELECT COUNT(*) FROM pragma_table_info('banks') WHERE name IN "
                   "('parent_bank_id', 'fork_round', 'pinned_round')"),
            3);
  auto b = store_->GetBank("bank");
  ASSERT_TRUE(b.ok());
  EXPECT_FALSE(b->pinned_round.has_value());
  EXPECT_EQ(b->parent, "");
  EXPECT_EQ(b->fork_round, -1);
}

// The v1 schema exactly as it shipped (bank/trace_store.cc, kMigrations[0]).
constexpr char kV1Schema[] = R"sql(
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
)sql";

TEST(EpisodeStoreMigrationTest, AV1FileMigratesToV2AndKeepsItsTraces) {
  TempDir dir;
  const std::string path = dir.File("v1.db");
  const TraceData t = Trace(7, 11, Outcome::kFailure, "pour", /*with_progress=*/true);
  {
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
    const std::string setup =
        std::string("BEGIN;") + kV1Schema + "PRAGMA application_id = " + std::to_string(0x54466C77) +
        "; PRAGMA user_version = 1;"
        "INSERT INTO banks (bank_id, name, key_dim, action_dim, anchor_stride) "
        "VALUES (1, 'old', 8, 3, 5);"
        "INSERT INTO rounds (bank_id, round) VALUES (1, 0);"
        "INSERT INTO tasks (task_id, name) VALUES (1, 'pour');"
        "INSERT INTO traces (trace_id, bank_id, round, task_id, outcome, source, length) "
        "VALUES (1, 1, 0, 1, 0, 0, 7); COMMIT;";
    char* err = nullptr;
    ASSERT_EQ(sqlite3_exec(db, setup.c_str(), nullptr, nullptr, &err), SQLITE_OK) << (err ? err : "");
    sqlite3_stmt* st = nullptr;
    ASSERT_EQ(sqlite3_prepare_v2(
                  db, "INSERT INTO steps (trace_id, step, progress, key, action) VALUES (1, ?, ?, ?, ?)", -1,
                  &st, nullptr),
              SQLITE_OK);
    for (int j = 0; j < 7; ++j) {
      sqlite3_bind_int(st, 1, j);
      sqlite3_bind_double(st, 2, static_cast<double>(t.progress[static_cast<std::size_t>(j)]));
      sqlite3_bind_blob(st, 3, t.keys.data() + j * kKeyDim, kKeyDim * 4, SQLITE_TRANSIENT);
      sqlite3_bind_blob(st, 4, t.actions.data() + j * kActionDim, kActionDim * 4, SQLITE_TRANSIENT);
      ASSERT_EQ(sqlite3_step(st), SQLITE_DONE) << sqlite3_errmsg(db);
      sqlite3_reset(st);
    }
    sqlite3_finalize(st);
    sqlite3_close(db);
  }
  ASSERT_EQ(RawInt(path, "PRAGMA user_version"), 1);
  // A read-only open refuses to migrate.
  TraceStoreOptions ro;
  ro.read_only = true;
  EXPECT_EQ(TraceStore::Open(path, ro).status().code(), StatusCode::kFailedPrecondition);

  auto opened = TraceStore::Open(path);
  ASSERT_TRUE(opened.ok()) << opened.status().ToString();
  TraceStore& store = **opened;
  EXPECT_EQ(*store.SchemaVersion(), TraceStore::LatestSchemaVersion());
  EXPECT_EQ(RawInt(path, "PRAGMA user_version"), TraceStore::LatestSchemaVersion());
  auto bank = store.GetBank("old");
  ASSERT_TRUE(bank.ok()) << bank.status().ToString();
  EXPECT_FALSE(bank->pinned_round.has_value());
  EXPECT_EQ(bank->parent, "");
  EXPECT_EQ(bank->fork_round, -1);
  auto read = store.ReadTrace(1);
  ASSERT_TRUE(read.ok()) << read.status().ToString();
  EXPECT_EQ(read->data.task, "pour");
  EXPECT_EQ(read->data.outcome, Outcome::kFailure);
  EXPECT_TRUE(SameBits(read->data.keys, t.keys));
  EXPECT_TRUE(SameBits(read->data.actions, t.actions));
  EXPECT_TRUE(SameBits(read->data.progress, t.progress));
  EXPECT_TRUE(store.IntegrityCheck().ok());
  // The new features work on the migrated bank.
  auto e = store.CreateEpisode("old", "pour", 0, 1);
  ASSERT_TRUE(e.ok()) << e.status().ToString();
  EpisodeSteps s = Steps(0, 3, 5);
  auto len = store.AppendEpisodeSteps(*e, s);
  ASSERT_TRUE(len.ok()) << len.status().ToString();
  EXPECT_EQ(*len, 3);
  EXPECT_TRUE(store.PinRound("old", 0).ok());
  EXPECT_TRUE(store.ForkBank("old", 0, "old-fork").ok());
  EXPECT_EQ(Ids(store.ListTraces("old-fork")), std::vector<std::int64_t>{1});
  opened->reset();
  // Reopening a v2 file applies nothing twice.
  auto again = TraceStore::Open(path);
  ASSERT_TRUE(again.ok()) << again.status().ToString();
  EXPECT_EQ(*(*again)->SchemaVersion(), TraceStore::LatestSchemaVersion());
  EXPECT_EQ((*again)->GetBank("old")->pinned_round, std::optional<std::int64_t>(0));
}

// ---- Creating and appending ---------------------------------------------------------

TEST_F(EpisodeStoreTest, StepsAppendedInPiecesReadBackBitExact) {
  const std::uint64_t session = 0xfedcba9876543210ull;  // the high bit must survive SQLite's int64
  auto id = store_->CreateEpisode("bank", "pick", 0, session);
  ASSERT_TRUE(id.ok()) << id.status().ToString();
  auto fresh = store_->GetEpisode(*id);
  ASSERT_TRUE(fresh.ok());
  EXPECT_EQ(fresh->bank, "bank");
  EXPECT_EQ(fresh->task, "pick");
  EXPECT_EQ(fresh->collected_round, 0);
  EXPECT_EQ(fresh->session_id, session);
  EXPECT_EQ(fresh->state, EpisodeState::kRecording);
  EXPECT_FALSE(fresh->outcome.has_value());
  EXPECT_EQ(fresh->length, 0);
  EXPECT_EQ(fresh->trace_id, 0);
  EXPECT_FALSE(fresh->decided_round.has_value());
  EXPECT_GT(fresh->created_unix_s, 1600000000);

  const EpisodeSteps a = Steps(0, 4, 1, /*gripper=*/true, /*head=*/true);
  const EpisodeSteps b = Steps(4, 3, 2, true, true);
  auto la = store_->AppendEpisodeSteps(*id, a);
  ASSERT_TRUE(la.ok()) << la.status().ToString();
  EXPECT_EQ(*la, 4);
  auto lb = store_->AppendEpisodeSteps(*id, b);
  ASSERT_TRUE(lb.ok()) << lb.status().ToString();
  EXPECT_EQ(*lb, 7);

  auto data = store_->ReadEpisode(*id);
  ASSERT_TRUE(data.ok()) << data.status().ToString();
  EXPECT_EQ(data->info.length, 7);
  EXPECT_EQ(data->info.state, EpisodeState::kRecording);
  EXPECT_TRUE(SameBits(data->keys, Concat(a.keys, b.keys)));
  EXPECT_TRUE(SameBits(data->actions, Concat(a.actions, b.actions)));
  EXPECT_TRUE(SameBits(data->gripper, Concat(a.gripper, b.gripper)));
  EXPECT_TRUE(SameBits(data->head_inputs, Concat(a.head_inputs, b.head_inputs)));
  EXPECT_EQ(StepRows(*id), 7);

  // Another episode of the same bank is independent; an episode without gripper reads none.
  const std::int64_t other = NewEpisode();
  ASSERT_TRUE(store_->AppendEpisodeSteps(other, Steps(0, 2, 3)).ok());
  auto od = store_->ReadEpisode(other);
  ASSERT_TRUE(od.ok());
  EXPECT_TRUE(od->gripper.empty());
  EXPECT_TRUE(od->head_inputs.empty());
  EXPECT_TRUE(SameBits(od->keys, Steps(0, 2, 3).keys));
  EXPECT_EQ(Length(*id), 7);

  EXPECT_EQ(store_->GetEpisode(999999).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(store_->ReadEpisode(999999).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(store_->AppendEpisodeSteps(999999, Steps(0, 1, 1)).status().code(), StatusCode::kNotFound);
}

TEST_F(EpisodeStoreTest, CreateEpisodeChecksBankTaskAndRound) {
  EXPECT_EQ(store_->CreateEpisode("nope", "pick", 0, 1).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(store_->CreateEpisode("bank", "", 0, 1).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(store_->CreateEpisode("bank", "pick", 1, 1).status().code(), StatusCode::kNotFound)
      << "round 1 is not committed";
  EXPECT_FALSE(store_->CreateEpisode("bank", "pick", -1, 1).ok());
  auto all = store_->ListEpisodes("bank");
  ASSERT_TRUE(all.ok());
  EXPECT_TRUE(all->empty()) << "a refused CreateEpisode leaves no episode";
  // kLatestRound names the bank's last round.
  ASSERT_TRUE(store_->CommitRound("bank", {Trace(3, 1)}).ok());
  auto latest = store_->CreateEpisode("bank", "pick", kLatestRound, 1);
  ASSERT_TRUE(latest.ok()) << latest.status().ToString();
  EXPECT_EQ(store_->GetEpisode(*latest)->collected_round, 1);
}

TEST_F(EpisodeStoreTest, RetriesWriteNothingGapsAreRefusedOverlapsAppendTheirTail) {
  const std::int64_t id = NewEpisode();
  const EpisodeSteps first = Steps(0, 5, 1);
  ASSERT_EQ(*store_->AppendEpisodeSteps(id, first), 5);

  // A retried call (same first step) with other data: nothing is written, the length stands.
  EpisodeSteps retry = Steps(0, 5, 99);
  auto r = store_->AppendEpisodeSteps(id, retry);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_EQ(*r, 5);
  // A retry of a stored sub-range, too.
  auto sub = store_->AppendEpisodeSteps(id, Steps(2, 3, 98));
  ASSERT_TRUE(sub.ok()) << sub.status().ToString();
  EXPECT_EQ(*sub, 5);

  // A gap is refused.
  auto gap = store_->AppendEpisodeSteps(id, Steps(6, 2, 2));
  EXPECT_EQ(gap.status().code(), StatusCode::kFailedPrecondition) << gap.status().ToString();
  EXPECT_EQ(store_->AppendEpisodeSteps(id, Steps(-1, 2, 4)).status().code(), StatusCode::kInvalidArgument);
  EpisodeSteps none = Steps(5, 1, 5);
  none.count = 0;
  none.keys.clear();
  none.actions.clear();
  EXPECT_EQ(store_->AppendEpisodeSteps(id, none).status().code(), StatusCode::kInvalidArgument);

  auto data = store_->ReadEpisode(id);
  ASSERT_TRUE(data.ok());
  EXPECT_EQ(data->info.length, 5);
  EXPECT_EQ(StepRows(id), 5);
  EXPECT_TRUE(SameBits(data->keys, first.keys));
  EXPECT_TRUE(SameBits(data->actions, first.actions));

  // The next contiguous range is accepted.
  const EpisodeSteps next = Steps(5, 2, 6);
  ASSERT_EQ(*store_->AppendEpisodeSteps(id, next), 7);
  auto after = store_->ReadEpisode(id);
  ASSERT_TRUE(after.ok());
  EXPECT_TRUE(SameBits(after->keys, Concat(first.keys, next.keys)));

  // A retry extended by newer steps (5..8 over stored 0..6): only steps 7 and 8 are new.
  const EpisodeSteps extended = Steps(5, 4, 7);
  auto grown = store_->AppendEpisodeSteps(id, extended);
  ASSERT_TRUE(grown.ok()) << grown.status().ToString();
  EXPECT_EQ(*grown, 9);
  const std::size_t kd = extended.keys.size() / 4;
  const std::vector<float> tail(extended.keys.begin() + static_cast<std::ptrdiff_t>(2 * kd), extended.keys.end());
  auto final_data = store_->ReadEpisode(id);
  ASSERT_TRUE(final_data.ok());
  EXPECT_TRUE(SameBits(final_data->keys, Concat(Concat(first.keys, next.keys), tail)));
  EXPECT_EQ(StepRows(id), 9);
}

TEST_F(EpisodeStoreTest, BadStepsAreInvalidArgumentAndWriteNothing) {
  const std::int64_t id = NewEpisode();
  const EpisodeSteps good = Steps(0, 3, 1, /*gripper=*/true);
  ASSERT_EQ(*store_->AppendEpisodeSteps(id, good), 3);

  std::vector<std::pair<std::string, EpisodeSteps>> bad;
  auto add = [&](const std::string& what, auto change) {
    EpisodeSteps s = Steps(3, 4, 2, true);
    change(s);
    bad.emplace_back(what, s);
  };
  add("NaN in the last key", [](EpisodeSteps& s) { s.keys[s.keys.size() - 1] = std::nanf(""); });
  add("Inf action", [](EpisodeSteps& s) { s.actions[5] = std::numeric_limits<float>::infinity(); });
  add("NaN gripper", [](EpisodeSteps& s) { s.gripper[3] = std::nanf(""); });
  add("non-unit key", [](EpisodeSteps& s) {
    for (int c = 0; c < kKeyDim; ++c) s.keys[static_cast<std::size_t>(kKeyDim + c)] *= 1.01f;
  });
  add("zero key", [](EpisodeSteps& s) { std::fill(s.keys.begin(), s.keys.begin() + kKeyDim, 0.0f); });
  add("keys one float short", [](EpisodeSteps& s) { s.keys.pop_back(); });
  add("one action row missing", [](EpisodeSteps& s) { s.actions.resize(s.actions.size() - kActionDim); });
  add("count larger than the rows", [](EpisodeSteps& s) { s.count = 5; });
  add("gripper on some steps of the batch", [](EpisodeSteps& s) { s.gripper.pop_back(); });
  add("gripper dropped after steps that had it", [](EpisodeSteps& s) { s.gripper.clear(); });
  add("head inputs after steps without", [](EpisodeSteps& s) { s.head_inputs.assign(4 * kHeadDim, 0.5f); });
  add("head inputs of the wrong width",
      [](EpisodeSteps& s) { s.head_inputs.assign(4 * (kHeadDim + 1), 0.5f); });
  for (const auto& [what, s] : bad) {
    auto r = store_->AppendEpisodeSteps(id, s);
    EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument) << what << ": " << r.status().ToString();
    EXPECT_EQ(Length(id), 3) << what;
    EXPECT_EQ(StepRows(id), 3) << what;
  }
  auto data = store_->ReadEpisode(id);
  ASSERT_TRUE(data.ok()) << data.status().ToString();
  EXPECT_TRUE(SameBits(data->keys, good.keys));
  EXPECT_TRUE(SameBits(data->gripper, good.gripper));
  EXPECT_TRUE(data->head_inputs.empty());

  // The other direction: no gripper first, then gripper values.
  const std::int64_t plain = NewEpisode();
  ASSERT_EQ(*store_->AppendEpisodeSteps(plain, Steps(0, 2, 7)), 2);
  EXPECT_EQ(store_->AppendEpisodeSteps(plain, Steps(2, 2, 8, /*gripper=*/true)).status().code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(Length(plain), 2);
  // Head inputs into a bank that stores none.
  ASSERT_TRUE(store_->CreateBank(Bank("nohead")).ok());
  const std::int64_t nh = NewEpisode("nohead");
  EXPECT_EQ(store_->AppendEpisodeSteps(nh, Steps(0, 2, 9, false, /*head=*/true)).status().code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(Length(nh), 0);
  EXPECT_EQ(StepRows(nh), 0);
}

// ---- Labeling -------------------------------------------------------------------------

TEST_F(EpisodeStoreTest, FinishEpisodeIsIdempotentForTheSameBitAndRelabelsOnlyWhenAsked) {
  const std::int64_t id = NewEpisode();
  ASSERT_TRUE(store_->AppendEpisodeSteps(id, Steps(0, 4, 1)).ok());
  EXPECT_EQ(store_->FinishEpisode(999999, Outcome::kSuccess, "", false).status().code(),
            StatusCode::kNotFound);
  EXPECT_EQ(store_->FinishEpisode(id, Outcome::kSuccess, "[1, 2]", false).status().code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(State(id), EpisodeState::kRecording) << "bad metadata labels nothing";

  auto labeled = store_->FinishEpisode(id, Outcome::kSuccess, R"({"operator": "ana"})", false);
  ASSERT_TRUE(labeled.ok()) << labeled.status().ToString();
  auto got = store_->GetEpisode(id);
  ASSERT_TRUE(got.ok());
  EXPECT_EQ(got->state, EpisodeState::kLabeled);
  EXPECT_EQ(got->outcome, std::optional<Outcome>(Outcome::kSuccess));
  EXPECT_EQ(got->metadata_json, R"({"operator": "ana"})");
  EXPECT_EQ(got->length, 4);

  // Same bit again, empty metadata: OK, the metadata stays.
  ASSERT_TRUE(store_->FinishEpisode(id, Outcome::kSuccess, "", false).ok());
  EXPECT_EQ(store_->GetEpisode(id)->metadata_json, R"({"operator": "ana"})");
  // The other bit needs relabel.
  EXPECT_EQ(store_->FinishEpisode(id, Outcome::kFailure, "", false).status().code(),
            StatusCode::kFailedPrecondition);
  EXPECT_EQ(store_->GetEpisode(id)->outcome, std::optional<Outcome>(Outcome::kSuccess));
  auto relabeled = store_->FinishEpisode(id, Outcome::kFailure, "", true);
  ASSERT_TRUE(relabeled.ok()) << relabeled.status().ToString();
  EXPECT_EQ(store_->GetEpisode(id)->outcome, std::optional<Outcome>(Outcome::kFailure));
  EXPECT_EQ(store_->GetEpisode(id)->state, EpisodeState::kLabeled);
  // No more steps once labeled.
  EXPECT_EQ(store_->AppendEpisodeSteps(id, Steps(4, 1, 2)).status().code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(Length(id), 4);

  // Once stacked, the label is final, even with relabel or the same bit.
  auto committed = store_->CommitStackedRound("bank", 0, {}, {{id, -1, "rule 'success'"}});
  ASSERT_TRUE(committed.ok()) << committed.status().ToString();
  for (bool relabel : {false, true}) {
    for (Outcome o : {Outcome::kFailure, Outcome::kSuccess}) {
      EXPECT_EQ(store_->FinishEpisode(id, o, "", relabel).status().code(), StatusCode::kFailedPrecondition);
    }
  }
  got = store_->GetEpisode(id);
  EXPECT_EQ(got->state, EpisodeState::kRejected);
  EXPECT_EQ(got->outcome, std::optional<Outcome>(Outcome::kFailure));
}

EpisodeCompleteness Executed(std::int64_t n) {
  EpisodeCompleteness c;
  c.executed_steps = n;
  return c;
}

// Episode integrity (docs/stacking.md, "Truncated episodes"): the labeling client's
// executed-step count against what the bank stored; a mismatch, or the client's own mark,
// makes the episode truncated: it keeps its label, the mark is sticky, and the stats count it.
TEST_F(EpisodeStoreTest, FinishEpisodeMarksAnIncompleteRecordingTruncated) {
  const std::int64_t whole = NewEpisode();
  ASSERT_TRUE(store_->AppendEpisodeSteps(whole, Steps(0, 4, 1)).ok());
  auto w = store_->FinishEpisode(whole, Outcome::kSuccess, "", false, Executed(4));
  ASSERT_TRUE(w.ok()) << w.status().ToString();
  EXPECT_FALSE(w->truncated);
  EXPECT_EQ(w->executed_steps, std::optional<std::int64_t>(4));

  // The robot executed 44 rows, the bank holds 39 (the issue's case, scaled down: 6 vs 4).
  const std::int64_t partial = NewEpisode();
  ASSERT_TRUE(store_->AppendEpisodeSteps(partial, Steps(0, 4, 2)).ok());
  auto p = store_->FinishEpisode(partial, Outcome::kSuccess, "", false, Executed(6));
  ASSERT_TRUE(p.ok()) << p.status().ToString();
  EXPECT_TRUE(p->truncated);
  EXPECT_EQ(p->state, EpisodeState::kLabeled);
  EXPECT_EQ(p->outcome, std::optional<Outcome>(Outcome::kSuccess));
  EXPECT_NE(p->truncated_reason.find("executed 6 steps, the bank holds 4"), std::string::npos) << p->truncated_reason;
  // Sticky: relabeling with a matching count does not clear it.
  auto again = store_->FinishEpisode(partial, Outcome::kFailure, "", true, Executed(4));
  ASSERT_TRUE(again.ok());
  EXPECT_TRUE(again->truncated);
  EXPECT_TRUE(store_->GetEpisode(partial)->truncated);

  // The client's own mark (its end_episode was never acknowledged).
  const std::int64_t marked = NewEpisode();
  ASSERT_TRUE(store_->AppendEpisodeSteps(marked, Steps(0, 2, 3)).ok());
  auto m = store_->FinishEpisode(marked, Outcome::kFailure, "", false,
                                 {std::nullopt, true, "no end"});
  ASSERT_TRUE(m.ok());
  EXPECT_TRUE(m->truncated);
  EXPECT_EQ(m->truncated_reason, "no end");
  EXPECT_FALSE(m->executed_steps.has_value());

  EXPECT_EQ(store_->FinishEpisode(NewEpisode(), Outcome::kSuccess, "", false, Executed(-1)).status().code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(store_->Stats("bank")->truncated_episodes, 2);
  // A legacy label (no count, no mark) is as before.
  const std::int64_t legacy = NewEpisode();
  ASSERT_TRUE(store_->AppendEpisodeSteps(legacy, Steps(0, 3, 4)).ok());
  EXPECT_FALSE(store_->FinishEpisode(legacy, Outcome::kSuccess, "", false)->truncated);
}

// A v2 file (before truncation existed) migrates to v3: its episodes read as not truncated.
TEST(EpisodeStoreMigrationTest, AV2FileMigratesToV3WithItsEpisodesNotTruncated) {
  TempDir dir;
  const std::string path = dir.File("v2.db");
  std::int64_t id = 0;
  {
    auto fresh = TraceStore::Open(path);
    ASSERT_TRUE(fresh.ok());
    ASSERT_TRUE((*fresh)->CreateBank(Bank("old")).ok());
    auto e = (*fresh)->CreateEpisode("old", "pour", 0, 1);
    ASSERT_TRUE(e.ok()) << e.status().ToString();
    id = *e;
    ASSERT_TRUE((*fresh)->AppendEpisodeSteps(id, Steps(0, 3, 9)).ok());
    ASSERT_TRUE((*fresh)->FinishEpisode(id, Outcome::kSuccess, "", false).ok());
  }
  {
    // Back to v2: the columns v3 added dropped.
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
    char* err = nullptr;
    ASSERT_EQ(sqlite3_exec(db,
                           "BEGIN; ALTER TABLE episodes DROP COLUMN truncated_reason; "
                           "ALTER TABLE episodes DROP COLUMN executed_steps; ALTER TABLE episodes DROP COLUMN truncated; "
                           "PRAGMA user_version = 2; COMMIT;",
                           nullptr, nullptr, &err),
              SQLITE_OK)
        << (err ? err : "");
    sqlite3_close(db);
  }
  ASSERT_EQ(RawInt(path, "PRAGMA user_version"), 2);
  auto opened = TraceStore::Open(path);
  ASSERT_TRUE(opened.ok()) << opened.status().ToString();
  EXPECT_EQ(*(*opened)->SchemaVersion(), 3);
  auto e = (*opened)->GetEpisode(id);
  ASSERT_TRUE(e.ok()) << e.status().ToString();
  EXPECT_FALSE(e->truncated);
  EXPECT_EQ(e->length, 3);
  EXPECT_EQ(e->state, EpisodeState::kLabeled);
  EXPECT_TRUE((*opened)->IntegrityCheck().ok());
}

TEST_F(EpisodeStoreTest, ListEpisodesFiltersByStateAndCollectedRound) {
  ASSERT_TRUE(store_->CreateBank(Bank("other", kHeadDim)).ok());
  const std::int64_t rec0 = NewEpisode();
  const std::int64_t lab0 = NewEpisode();
  const std::int64_t elsewhere = NewEpisode("other");
  ASSERT_TRUE(store_->FinishEpisode(lab0, Outcome::kFailure, "", false).ok());
  ASSERT_TRUE(store_->CommitRound("bank", {Trace(4, 1)}).ok());
  const std::int64_t rec1 = NewEpisode("bank", 1, "place");
  const std::int64_t lab1 = NewEpisode("bank", 1);
  ASSERT_TRUE(store_->FinishEpisode(lab1, Outcome::kSuccess, "", false).ok());

  EXPECT_EQ(EpisodeIds(store_->ListEpisodes("bank")), (std::vector<std::int64_t>{rec0, lab0, rec1, lab1}));
  EXPECT_EQ(EpisodeIds(store_->ListEpisodes("bank", {{EpisodeState::kRecording}, {}})),
            (std::vector<std::int64_t>{rec0, rec1}));
  EXPECT_EQ(EpisodeIds(store_->ListEpisodes("bank", {{EpisodeState::kLabeled}, {}})),
            (std::vector<std::int64_t>{lab0, lab1}));
  EXPECT_EQ(EpisodeIds(store_->ListEpisodes("bank", {{}, 1})), (std::vector<std::int64_t>{rec1, lab1}));
  EXPECT_EQ(EpisodeIds(store_->ListEpisodes("bank", {{EpisodeState::kLabeled}, 0})),
            (std::vector<std::int64_t>{lab0}));
  EXPECT_EQ(EpisodeIds(store_->ListEpisodes("bank", {{EpisodeState::kRecording, EpisodeState::kLabeled}, 1})),
            (std::vector<std::int64_t>{rec1, lab1}));
  EXPECT_TRUE(
      EpisodeIds(store_->ListEpisodes("bank", {{EpisodeState::kAdmitted, EpisodeState::kRejected}, {}}))
          .empty());
  EXPECT_TRUE(EpisodeIds(store_->ListEpisodes("bank", {{}, 5})).empty());
  EXPECT_EQ(EpisodeIds(store_->ListEpisodes("other")), std::vector<std::int64_t>{elsewhere});
  EXPECT_EQ(store_->ListEpisodes("nope").status().code(), StatusCode::kNotFound);
  auto listed = store_->ListEpisodes("bank", {{}, 1});
  ASSERT_TRUE(listed.ok());
  EXPECT_EQ(listed->at(0).task, "place");
  EXPECT_EQ(listed->at(1).outcome, std::optional<Outcome>(Outcome::kSuccess));
}

TEST_F(EpisodeStoreTest, ListEpisodesPagesInIdOrderWithTotalsAndCounts) {
  std::vector<std::int64_t> ids;
  for (int i = 0; i < 7; ++i) ids.push_back(NewEpisode());
  ASSERT_TRUE(store_->FinishEpisode(ids[1], Outcome::kSuccess, "", false).ok());
  ASSERT_TRUE(store_->FinishEpisode(ids[2], Outcome::kFailure, "", false).ok());
  ASSERT_TRUE(store_->FinishEpisode(ids[4], Outcome::kSuccess, "", false).ok());
  ASSERT_TRUE(store_->CommitRound("bank", {Trace(4, 1)}).ok());
  const std::int64_t later = NewEpisode("bank", 1);
  ASSERT_TRUE(store_->FinishEpisode(later, Outcome::kSuccess, "", false, {std::nullopt, true, "cut"}).ok());

  EpisodeFilter page;
  page.offset = 2;
  page.limit = 3;
  auto p = store_->ListEpisodesPage("bank", page, false);
  ASSERT_TRUE(p.ok()) << p.status().ToString();
  std::vector<std::int64_t> got;
  for (const EpisodeInfo& e : p->episodes) got.push_back(e.episode_id);
  EXPECT_EQ(got, (std::vector<std::int64_t>{ids[2], ids[3], ids[4]}));
  EXPECT_EQ(p->total, 8);
  EXPECT_TRUE(p->counts.empty());  // not asked

  // Past the end: no rows, the total still counts every match.
  page.offset = 8;
  p = store_->ListEpisodesPage("bank", page, false);
  ASSERT_TRUE(p.ok());
  EXPECT_TRUE(p->episodes.empty());
  EXPECT_EQ(p->total, 8);

  // Counts only (limit 0), with a filter; a state named twice is one state.
  EpisodeFilter labeled;
  labeled.states = {EpisodeState::kLabeled, EpisodeState::kLabeled};
  labeled.limit = 0;
  p = store_->ListEpisodesPage("bank", labeled, true);
  ASSERT_TRUE(p.ok());
  EXPECT_TRUE(p->episodes.empty());
  EXPECT_EQ(p->total, 4);
  ASSERT_EQ(p->counts.size(), 3u);
  EXPECT_EQ(p->counts[0].collected_round, 0);
  EXPECT_EQ(p->counts[0].outcome, std::optional<Outcome>(Outcome::kFailure));
  EXPECT_EQ(p->counts[0].count, 1);
  EXPECT_EQ(p->counts[1].outcome, std::optional<Outcome>(Outcome::kSuccess));
  EXPECT_EQ(p->counts[1].count, 2);
  EXPECT_FALSE(p->counts[1].truncated);
  EXPECT_EQ(p->counts[2].collected_round, 1);
  EXPECT_TRUE(p->counts[2].truncated);
  EXPECT_EQ(p->counts[2].count, 1);

  // Every state: the unlabeled ones group with no outcome, first in their round.
  EpisodeFilter all;
  all.limit = 0;
  p = store_->ListEpisodesPage("bank", all, true);
  ASSERT_TRUE(p.ok());
  ASSERT_FALSE(p->counts.empty());
  EXPECT_EQ(p->counts[0].state, EpisodeState::kRecording);
  EXPECT_FALSE(p->counts[0].outcome.has_value());
  EXPECT_EQ(p->counts[0].count, 4);
  std::int64_t sum = 0;
  for (const EpisodeCount& c : p->counts) sum += c.count;
  EXPECT_EQ(sum, p->total);

  EpisodeFilter bad;
  bad.offset = -1;
  EXPECT_EQ(store_->ListEpisodesPage("bank", bad, false).status().code(), StatusCode::kInvalidArgument);
  bad.offset = 0;
  bad.limit = -2;
  EXPECT_EQ(store_->ListEpisodesPage("bank", bad, false).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(store_->ListEpisodesPage("nope", all, true).status().code(), StatusCode::kNotFound);
}

TEST_F(EpisodeStoreTest, PendingEpisodesAreNeverRetrievable) {
  ASSERT_TRUE(store_
                  ->ImportTraces("bank", {Trace(12, 1, Outcome::kSuccess, "pick", false),
                                          Trace(6, 2, Outcome::kFailure, "pick", false)})
                  .ok());
  auto stats_before = store_->Stats("bank");
  ASSERT_TRUE(stats_before.ok());
  const std::vector<AnchorRow> anchors_before = Anchors(*store_, "bank", kLatestRound);
  ASSERT_EQ(anchors_before.size(), 3u + 2u);
  const std::vector<std::int64_t> traces_before = Ids(store_->ListTraces("bank"));

  const std::int64_t recording = NewEpisode();
  ASSERT_TRUE(store_->AppendEpisodeSteps(recording, Steps(0, 11, 3)).ok());
  const std::int64_t labeled = NewEpisode();
  ASSERT_TRUE(store_->AppendEpisodeSteps(labeled, Steps(0, 20, 4)).ok());
  ASSERT_TRUE(store_->FinishEpisode(labeled, Outcome::kSuccess, "", false).ok());

  for (std::int64_t as_of : {std::int64_t{0}, kLatestRound}) {
    auto stats = store_->Stats("bank", as_of);
    ASSERT_TRUE(stats.ok());
    ExpectSameStats(*stats, *stats_before, "pending episodes counted in Stats");
    EXPECT_EQ(Anchors(*store_, "bank", as_of), anchors_before);
    EXPECT_EQ(Ids(store_->ListTraces("bank", as_of)), traces_before);
  }
  auto rounds = store_->ListRounds("bank");
  ASSERT_TRUE(rounds.ok());
  ASSERT_EQ(rounds->size(), 1u);
  EXPECT_EQ(rounds->at(0).traces.success, 1);
  EXPECT_EQ(rounds->at(0).traces.failure, 1);
  // Even their keys are nowhere among the anchors.
  auto data = store_->ReadEpisode(labeled);
  ASSERT_TRUE(data.ok());
  for (const AnchorRow& a : anchors_before) {
    EXPECT_NE(std::get<4>(a), std::vector<float>(data->keys.begin(), data->keys.begin() + kKeyDim));
  }
  EXPECT_TRUE(store_->IntegrityCheck().ok());
}

// ---- CommitStackedRound -----------------------------------------------------------------

TEST_F(EpisodeStoreTest, CommitStackedRoundIsAllOrNothing) {
  ASSERT_TRUE(store_->ImportTraces("bank", {Trace(10, 1, Outcome::kSuccess, "pick", false)}).ok());
  ASSERT_TRUE(store_->CreateBank(Bank("other", kHeadDim)).ok());
  const std::int64_t a = NewEpisode(), b = NewEpisode(), recording = NewEpisode();
  const std::int64_t foreign = NewEpisode("other");
  for (std::int64_t id : {a, b, foreign}) {
    ASSERT_TRUE(store_->AppendEpisodeSteps(id, Steps(0, 6, static_cast<std::uint32_t>(id))).ok());
    ASSERT_TRUE(store_->FinishEpisode(id, id == b ? Outcome::kFailure : Outcome::kSuccess, "", false).ok());
  }
  const std::vector<std::int64_t> traces_before = Ids(store_->ListTraces("bank"));
  const BankStats stats_before = *store_->Stats("bank");
  const std::int64_t max_trace_before = RawInt(path_, "SELECT COALESCE(MAX(trace_id), 0) FROM traces");
  auto expect_unchanged = [&](const std::string& what) {
    auto rounds = store_->ListRounds("bank");
    ASSERT_TRUE(rounds.ok());
    EXPECT_EQ(rounds->size(), 1u) << what << ": a round was left behind";
    EXPECT_EQ(Ids(store_->ListTraces("bank")), traces_before) << what;
    ExpectSameStats(*store_->Stats("bank"), stats_before, what);
    EXPECT_EQ(RawInt(path_, "SELECT COALESCE(MAX(trace_id), 0) FROM traces"), max_trace_before) << what;
    EXPECT_EQ(RawInt(path_, "SELECT COUNT(*) FROM traces WHERE round > 0"), 0) << what;
    EXPECT_EQ(State(a), EpisodeState::kLabeled) << what;
    EXPECT_EQ(State(b), EpisodeState::kLabeled) << what;
    EXPECT_EQ(State(recording), EpisodeState::kRecording) << what;
    EXPECT_EQ(State(foreign), EpisodeState::kLabeled) << what;
    EXPECT_EQ(store_->GetEpisode(a)->trace_id, 0) << what;
    EXPECT_FALSE(store_->GetEpisode(a)->decided_round.has_value()) << what;
  };
  const std::vector<TraceData> traces = {Trace(5, 20), Trace(4, 21, Outcome::kFailure)};

  // A decision naming an episode that is still recording: the admitted one listed before it
  // must not stay admitted, and no round or trace may remain.
  auto r1 = store_->CommitStackedRound("bank", 0, traces, {{a, 0, ""}, {b, 1, ""}, {recording, -1, "x"}});
  EXPECT_EQ(r1.status().code(), StatusCode::kFailedPrecondition) << r1.status().ToString();
  expect_unchanged("a recording episode");
  // An episode of another bank.
  auto r2 = store_->CommitStackedRound("bank", 0, traces, {{a, 0, ""}, {foreign, 1, ""}});
  EXPECT_EQ(r2.status().code(), StatusCode::kFailedPrecondition) << r2.status().ToString();
  expect_unchanged("another bank's episode");
  // An unknown episode.
  EXPECT_FALSE(store_->CommitStackedRound("bank", 0, traces, {{a, 0, ""}, {987654, -1, "x"}}).ok());
  expect_unchanged("an unknown episode");
  // Another stack won the race.
  EXPECT_EQ(store_->CommitStackedRound("bank", 1, traces, {{a, 0, ""}}).status().code(),
            StatusCode::kFailedPrecondition);
  expect_unchanged("expected_last_round 1");
  // A trace index out of range, a trace without progress, a bad trace.
  EXPECT_EQ(store_->CommitStackedRound("bank", 0, traces, {{a, 2, ""}}).status().code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(
      store_->CommitStackedRound("bank", 0, {Trace(5, 22, Outcome::kSuccess, "pick", false)}, {{a, 0, ""}})
          .status()
          .code(),
      StatusCode::kInvalidArgument);
  std::vector<TraceData> nan_trace = traces;
  nan_trace[1].actions[2] = std::nanf("");
  EXPECT_EQ(store_->CommitStackedRound("bank", 0, nan_trace, {{a, 0, ""}, {b, 1, ""}}).status().code(),
            StatusCode::kInvalidArgument);
  expect_unchanged("bad traces");

  // The real stack: a admitted (trace 0), b admitted (trace 1).
  auto ok = store_->CommitStackedRound("bank", 0, traces, {{a, 0, ""}, {b, 1, ""}});
  ASSERT_TRUE(ok.ok()) << ok.status().ToString();
  EXPECT_EQ(ok->round, 1);
  ASSERT_EQ(ok->trace_ids.size(), 2u);
  auto ea = store_->GetEpisode(a);
  EXPECT_EQ(ea->state, EpisodeState::kAdmitted);
  EXPECT_EQ(ea->trace_id, ok->trace_ids[0]);
  EXPECT_EQ(ea->decided_round, std::optional<std::int64_t>(1));
  EXPECT_EQ(store_->GetEpisode(b)->trace_id, ok->trace_ids[1]);
  EXPECT_EQ(State(recording), EpisodeState::kRecording);
  auto t1 = store_->ReadTrace(ok->trace_ids[1]);
  ASSERT_TRUE(t1.ok());
  EXPECT_EQ(t1->round, 1);
  EXPECT_EQ(t1->data.outcome, Outcome::kFailure);
  EXPECT_TRUE(SameBits(t1->data.progress, traces[1].progress));
  auto rounds = store_->ListRounds("bank");
  ASSERT_EQ(rounds->size(), 2u);
  EXPECT_EQ(rounds->at(1).traces.success, 1);
  EXPECT_EQ(rounds->at(1).traces.failure, 1);

  // Round 2: an episode collected under round 0 (labeled late) may not enter it, nor an
  // episode already admitted.
  const std::int64_t late = NewEpisode("bank", 0);
  ASSERT_TRUE(store_->FinishEpisode(late, Outcome::kSuccess, "", false).ok());
  const std::int64_t current = NewEpisode("bank", 1);
  ASSERT_TRUE(store_->FinishEpisode(current, Outcome::kSuccess, "", false).ok());
  EXPECT_EQ(store_->CommitStackedRound("bank", 1, {}, {{current, -1, "r"}, {late, -1, "r"}}).status().code(),
            StatusCode::kFailedPrecondition);
  EXPECT_EQ(store_->CommitStackedRound("bank", 1, {}, {{a, -1, "r"}}).status().code(),
            StatusCode::kFailedPrecondition);
  EXPECT_EQ(store_->ListRounds("bank")->size(), 2u);
  EXPECT_EQ(State(current), EpisodeState::kLabeled);
  EXPECT_EQ(State(late), EpisodeState::kLabeled);
  auto r3 =
      store_->CommitStackedRound("bank", 1, {}, {{current, -1, "rule 'failure' does not admit successes"}});
  ASSERT_TRUE(r3.ok()) << r3.status().ToString();
  EXPECT_EQ(r3->round, 2);
  EXPECT_TRUE(r3->trace_ids.empty());
  auto ec = store_->GetEpisode(current);
  EXPECT_EQ(ec->state, EpisodeState::kRejected);
  EXPECT_EQ(ec->reason, "rule 'failure' does not admit successes");
  EXPECT_EQ(ec->trace_id, 0);
  EXPECT_EQ(ec->decided_round, std::optional<std::int64_t>(2));
  EXPECT_TRUE(store_->IntegrityCheck().ok());
}

// ---- Pinning ------------------------------------------------------------------------------

TEST_F(EpisodeStoreTest, PinRoundPinsAndUnpinsCommittedRoundsOnly) {
  ASSERT_TRUE(store_->CommitRound("bank", {Trace(3, 1)}).ok());
  EXPECT_EQ(store_->PinRound("nope", 0).code(), StatusCode::kNotFound);
  EXPECT_EQ(store_->PinRound("bank", 2).code(), StatusCode::kNotFound);
  EXPECT_FALSE(store_->PinRound("bank", -1).ok());
  EXPECT_FALSE(store_->PinRound("bank", kLatestRound).ok());
  EXPECT_FALSE(store_->GetBank("bank")->pinned_round.has_value()) << "refused pins change nothing";

  ASSERT_TRUE(store_->PinRound("bank", 0).ok());
  EXPECT_EQ(store_->GetBank("bank")->pinned_round, std::optional<std::int64_t>(0));
  ASSERT_TRUE(store_->PinRound("bank", 1).ok());
  EXPECT_EQ(store_->GetBank("bank")->pinned_round, std::optional<std::int64_t>(1));
  auto banks = store_->ListBanks();
  ASSERT_TRUE(banks.ok());
  ASSERT_EQ(banks->size(), 1u);
  EXPECT_EQ(banks->at(0).pinned_round, std::optional<std::int64_t>(1));
  Reopen();
  EXPECT_EQ(store_->GetBank("bank")->pinned_round, std::optional<std::int64_t>(1));
  ASSERT_TRUE(store_->PinRound("bank", std::nullopt).ok());
  EXPECT_FALSE(store_->GetBank("bank")->pinned_round.has_value());
  Reopen();
  EXPECT_FALSE(store_->GetBank("bank")->pinned_round.has_value());
}

// ---- Forking ------------------------------------------------------------------------------

class ForkTest : public EpisodeStoreTest {
 protected:
  // Rounds 0 (3 traces), 1 (2 traces), 2 (2 traces) of "bank".
  void SetUp() override {
    EpisodeStoreTest::SetUp();
    auto r0 = store_->ImportTraces("bank", {Trace(11, 1, Outcome::kSuccess, "pick", false),
                                            Trace(7, 2, Outcome::kFailure, "pick", false),
                                            Trace(9, 3, Outcome::kSuccess, "place", false)});
    ASSERT_TRUE(r0.ok()) << r0.status().ToString();
    ASSERT_EQ(*store_->CommitRound("bank", {Trace(6, 4), Trace(5, 5, Outcome::kFailure)}), 1);
    ASSERT_EQ(*store_->CommitRound("bank", {Trace(8, 6), Trace(12, 7)}), 2);
  }
};

TEST_F(ForkTest, AForkSeesExactlyItsParentsRoundsUpToTheForkRound) {
  ASSERT_TRUE(store_->ForkBank("bank", 1, "fork").ok());
  auto info = store_->GetBank("fork");
  ASSERT_TRUE(info.ok());
  EXPECT_EQ(info->parent, "bank");
  EXPECT_EQ(info->fork_round, 1);
  EXPECT_EQ(info->key_dim, kKeyDim);
  EXPECT_EQ(info->action_dim, kActionDim);
  EXPECT_EQ(info->head_input_dim, kHeadDim);
  EXPECT_FALSE(info->pinned_round.has_value());

  EXPECT_EQ(Ids(store_->ListTraces("fork")), Ids(store_->ListTraces("bank", 1)));
  EXPECT_EQ(Ids(store_->ListTraces("fork", 0)), Ids(store_->ListTraces("bank", 0)));
  ExpectSameStats(*store_->Stats("fork"), *store_->Stats("bank", 1), "fork vs parent at 1");
  ExpectSameStats(*store_->Stats("fork", 0), *store_->Stats("bank", 0), "fork vs parent at 0");
  EXPECT_EQ(Anchors(*store_, "fork", kLatestRound), Anchors(*store_, "bank", 1));
  EXPECT_EQ(Anchors(*store_, "fork", 0), Anchors(*store_, "bank", 0));
  EXPECT_EQ(store_->Stats("fork", 2).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(store_->ListTraces("fork", 2).status().code(), StatusCode::kNotFound);
  auto fr = store_->ListRounds("fork");
  auto pr = store_->ListRounds("bank");
  ASSERT_TRUE(fr.ok() && pr.ok());
  ASSERT_EQ(fr->size(), 2u);
  ASSERT_EQ(pr->size(), 3u);
  for (std::size_t i = 0; i < 2; ++i) {
    EXPECT_EQ(fr->at(i).round, pr->at(i).round);
    EXPECT_EQ(fr->at(i).created_unix_s, pr->at(i).created_unix_s);
    EXPECT_EQ(fr->at(i).traces.success, pr->at(i).traces.success) << i;
    EXPECT_EQ(fr->at(i).traces.failure, pr->at(i).traces.failure) << i;
  }

  // A round committed to the fork is the fork's alone.
  const std::vector<std::int64_t> parent_traces = Ids(store_->ListTraces("bank"));
  const BankStats parent_stats = *store_->Stats("bank");
  auto fork_round = store_->CommitStackedRound("fork", 1, {Trace(10, 8, Outcome::kFailure)}, {});
  ASSERT_TRUE(fork_round.ok()) << fork_round.status().ToString();
  EXPECT_EQ(fork_round->round, 2);
  const std::int64_t fork_trace = fork_round->trace_ids.at(0);
  EXPECT_EQ(Ids(store_->ListTraces("bank")), parent_traces);
  ExpectSameStats(*store_->Stats("bank"), parent_stats, "parent after the fork's commit");
  for (const AnchorRow& a : Anchors(*store_, "bank", kLatestRound)) EXPECT_NE(std::get<0>(a), fork_trace);
  std::vector<std::int64_t> expect_fork = Ids(store_->ListTraces("bank", 1));
  expect_fork.push_back(fork_trace);
  EXPECT_EQ(Ids(store_->ListTraces("fork")), expect_fork);
  auto fork_rounds = store_->ListRounds("fork");
  ASSERT_EQ(fork_rounds->size(), 3u);
  EXPECT_EQ(fork_rounds->at(2).traces.failure, 1);
  EXPECT_EQ(fork_rounds->at(2).traces.success, 0) << "the parent's round 2 is not the fork's";
  EXPECT_EQ(store_->Stats("fork")->traces.failure, store_->Stats("bank", 1)->traces.failure + 1);
  // The parent keeps growing; the fork never sees it.
  ASSERT_EQ(*store_->CommitRound("bank", {Trace(4, 9)}), 3);
  EXPECT_EQ(Ids(store_->ListTraces("fork")), expect_fork);
  EXPECT_EQ(store_->Stats("fork", 3).status().code(), StatusCode::kNotFound);

  // A fork of the fork, at the fork's own round 2 and at round 1.
  ASSERT_TRUE(store_->ForkBank("fork", 2, "grandchild").ok());
  ASSERT_TRUE(store_->ForkBank("fork", 1, "early").ok());
  EXPECT_EQ(store_->GetBank("grandchild")->parent, "fork");
  EXPECT_EQ(Ids(store_->ListTraces("grandchild")), expect_fork);
  EXPECT_EQ(Anchors(*store_, "grandchild", kLatestRound), Anchors(*store_, "fork", kLatestRound));
  ExpectSameStats(*store_->Stats("grandchild"), *store_->Stats("fork"), "grandchild vs fork");
  EXPECT_EQ(Ids(store_->ListTraces("early")), Ids(store_->ListTraces("bank", 1)));
  ExpectSameStats(*store_->Stats("early"), *store_->Stats("bank", 1), "early vs parent at 1");
  auto gc_round = store_->CommitRound("grandchild", {Trace(3, 10)});
  ASSERT_TRUE(gc_round.ok()) << gc_round.status().ToString();
  EXPECT_EQ(*gc_round, 3);
  EXPECT_EQ(Ids(store_->ListTraces("fork")), expect_fork) << "the grandchild's round is its own";
  EXPECT_EQ(Ids(store_->ListTraces("grandchild")).size(), expect_fork.size() + 1);
  EXPECT_EQ(store_->ListTraces("bank")->size(), parent_traces.size() + 1);

  // Episodes belong to their own bank.
  const std::int64_t fe = NewEpisode("fork", 2);
  EXPECT_EQ(EpisodeIds(store_->ListEpisodes("fork")), std::vector<std::int64_t>{fe});
  EXPECT_TRUE(EpisodeIds(store_->ListEpisodes("bank")).empty());
  EXPECT_TRUE(store_->IntegrityCheck().ok());

  // Everything survives a reopen.
  const std::vector<AnchorRow> gc_anchors = Anchors(*store_, "grandchild", kLatestRound);
  Reopen();
  EXPECT_EQ(store_->GetBank("fork")->fork_round, 1);
  EXPECT_EQ(store_->GetBank("grandchild")->fork_round, 2);
  EXPECT_EQ(Ids(store_->ListTraces("fork")), expect_fork);
  EXPECT_EQ(Anchors(*store_, "grandchild", kLatestRound), gc_anchors);
}

TEST_F(ForkTest, ForkBankValidatesAndImportsIntoForksOrForkedBanksAreRefused) {
  EXPECT_EQ(store_->ForkBank("nope", 0, "f").code(), StatusCode::kNotFound);
  EXPECT_EQ(store_->ForkBank("bank", 3, "f").code(), StatusCode::kNotFound);
  EXPECT_EQ(store_->ForkBank("bank", 0, "bad name!").code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(store_->ForkBank("bank", 0, "bank").code(), StatusCode::kAlreadyExists);
  EXPECT_EQ(store_->ListBanks()->size(), 1u) << "refused forks create nothing";
  ASSERT_TRUE(store_->ForkBank("bank", kLatestRound, "latest").ok());
  EXPECT_EQ(store_->GetBank("latest")->fork_round, 2);
  EXPECT_EQ(store_->ForkBank("bank", 0, "latest").code(), StatusCode::kAlreadyExists);

  // A bank still at round 0, forked at 0: neither it nor its fork may import (they share
  // round 0).
  ASSERT_TRUE(store_->CreateBank(Bank("base", kHeadDim)).ok());
  ASSERT_TRUE(store_->ImportTraces("base", {Trace(5, 30, Outcome::kSuccess, "pick", false)}).ok());
  ASSERT_TRUE(store_->ForkBank("base", 0, "base-fork").ok());
  const std::vector<std::int64_t> before = Ids(store_->ListTraces("base"));
  auto into_fork = store_->ImportTraces("base-fork", {Trace(5, 31, Outcome::kSuccess, "pick", false)});
  EXPECT_EQ(into_fork.status().code(), StatusCode::kFailedPrecondition) << into_fork.status().ToString();
  auto into_parent = store_->ImportTraces("base", {Trace(5, 32, Outcome::kSuccess, "pick", false)});
  EXPECT_EQ(into_parent.status().code(), StatusCode::kFailedPrecondition) << into_parent.status().ToString();
  EXPECT_EQ(Ids(store_->ListTraces("base")), before);
  EXPECT_EQ(Ids(store_->ListTraces("base-fork")), before);
  EXPECT_EQ(store_->Stats("base-fork")->traces.success, 1);
  // Pins of a fork are its own, and only on its own rounds.
  EXPECT_EQ(store_->PinRound("base-fork", 1).code(), StatusCode::kNotFound);
  ASSERT_TRUE(store_->PinRound("base-fork", 0).ok());
  EXPECT_FALSE(store_->GetBank("base")->pinned_round.has_value());
}

// ---- Backup and durability ------------------------------------------------------------------

TEST_F(ForkTest, BackupIsAWholeConsistentCopyAndRefusesAnExistingTarget) {
  ASSERT_TRUE(store_->ForkBank("bank", 1, "fork").ok());
  ASSERT_TRUE(store_->PinRound("bank", 1).ok());
  const std::int64_t ep = NewEpisode("bank", 2);
  const EpisodeSteps steps = Steps(0, 6, 40, true, true);
  ASSERT_TRUE(store_->AppendEpisodeSteps(ep, steps).ok());
  ASSERT_TRUE(store_->FinishEpisode(ep, Outcome::kSuccess, R"({"k": 1})", false).ok());

  const std::string target = dir_.File("backup.db");
  auto bytes = store_->Backup(target);
  ASSERT_TRUE(bytes.ok()) << bytes.status().ToString();
  EXPECT_GT(*bytes, 0);
  EXPECT_EQ(static_cast<std::uintmax_t>(*bytes), fs::file_size(target));
  EXPECT_FALSE(fs::exists(target + ".partial"));
  EXPECT_FALSE(fs::exists(target + "-wal")) << "the backup is one self-contained file";
  EXPECT_EQ(store_->Backup(target).status().code(), StatusCode::kAlreadyExists);
  EXPECT_EQ(static_cast<std::uintmax_t>(*bytes), fs::file_size(target)) << "a refused backup leaves the file";

  // Later writes to the source are not in the backup.
  ASSERT_TRUE(store_->CommitRound("bank", {Trace(3, 50)}).ok());

  // Moved elsewhere on its own (no -wal, no -shm), it opens read-only and holds everything.
  const std::string moved = dir_.File("moved.db");
  fs::rename(target, moved);
  TraceStoreOptions ro;
  ro.read_only = true;
  auto copy = TraceStore::Open(moved, ro);
  ASSERT_TRUE(copy.ok()) << copy.status().ToString();
  TraceStore& c = **copy;
  EXPECT_TRUE(c.IntegrityCheck().ok());
  EXPECT_EQ(*c.SchemaVersion(), TraceStore::LatestSchemaVersion());
  for (const std::string& name : {std::string("bank"), std::string("fork")}) {
    for (std::int64_t as_of : {std::int64_t{0}, std::int64_t{1}}) {
      EXPECT_EQ(Ids(c.ListTraces(name, as_of)), Ids(store_->ListTraces(name, as_of))) << name;
      EXPECT_EQ(Anchors(c, name, as_of), Anchors(*store_, name, as_of)) << name;
    }
  }
  EXPECT_EQ(c.ListRounds("bank")->size(), 3u) << "round 3 came after the backup";
  EXPECT_EQ(Ids(c.ListTraces("bank")), Ids(store_->ListTraces("bank", 2)));
  for (std::int64_t id : Ids(c.ListTraces("bank"))) {
    auto a = c.ReadTrace(id);
    auto b = store_->ReadTrace(id);
    ASSERT_TRUE(a.ok() && b.ok());
    EXPECT_TRUE(SameBits(a->data.keys, b->data.keys));
    EXPECT_TRUE(SameBits(a->data.actions, b->data.actions));
    EXPECT_TRUE(SameBits(a->data.progress, b->data.progress));
    EXPECT_EQ(a->data.metadata_json, b->data.metadata_json);
  }
  EXPECT_EQ(c.GetBank("bank")->pinned_round, std::optional<std::int64_t>(1));
  EXPECT_EQ(c.GetBank("fork")->parent, "bank");
  auto e = c.ReadEpisode(ep);
  ASSERT_TRUE(e.ok()) << e.status().ToString();
  EXPECT_EQ(e->info.state, EpisodeState::kLabeled);
  EXPECT_EQ(e->info.metadata_json, R"({"k": 1})");
  EXPECT_TRUE(SameBits(e->keys, steps.keys));
  EXPECT_TRUE(SameBits(e->actions, steps.actions));
  EXPECT_TRUE(SameBits(e->gripper, steps.gripper));
  EXPECT_TRUE(SameBits(e->head_inputs, steps.head_inputs));
  EXPECT_FALSE(store_->Backup(dir_.File("no/such/dir/b.db")).ok());
}

TEST_F(EpisodeStoreTest, PendingEpisodesSurviveAReopenAndAProcessCrash) {
  const std::int64_t id = NewEpisode();
  const EpisodeSteps a = Steps(0, 5, 1, true);
  ASSERT_TRUE(store_->AppendEpisodeSteps(id, a).ok());
  Reopen();
  auto data = store_->ReadEpisode(id);
  ASSERT_TRUE(data.ok()) << data.status().ToString();
  EXPECT_TRUE(SameBits(data->keys, a.keys));
  EXPECT_TRUE(SameBits(data->gripper, a.gripper));
  EXPECT_EQ(data->info.state, EpisodeState::kRecording);

  // A child process appends, labels another episode, and is killed without closing anything.
  const std::int64_t other = NewEpisode();
  const EpisodeSteps b = Steps(5, 3, 2, true);
  store_.reset();
  const pid_t pid = fork();
  ASSERT_GE(pid, 0);
  if (pid == 0) {
    auto s = TraceStore::Open(path_);
    if (!s.ok()) _exit(2);
    if (!(*s)->AppendEpisodeSteps(id, b).ok()) _exit(3);
    if (!(*s)->FinishEpisode(other, Outcome::kFailure, "", false).ok()) _exit(4);
    raise(SIGKILL);
    _exit(5);
  }
  int status = 0;
  ASSERT_EQ(waitpid(pid, &status, 0), pid);
  ASSERT_TRUE(WIFSIGNALED(status)) << "child exited with " << WEXITSTATUS(status);
  Reopen();
  auto after = store_->ReadEpisode(id);
  ASSERT_TRUE(after.ok()) << after.status().ToString();
  EXPECT_EQ(after->info.length, 8);
  EXPECT_TRUE(SameBits(after->keys, Concat(a.keys, b.keys)));
  EXPECT_TRUE(SameBits(after->actions, Concat(a.actions, b.actions)));
  EXPECT_EQ(store_->GetEpisode(other)->state, EpisodeState::kLabeled);
  EXPECT_EQ(store_->GetEpisode(other)->outcome, std::optional<Outcome>(Outcome::kFailure));
  EXPECT_TRUE(store_->IntegrityCheck().ok());
}

}  // namespace
}  // namespace traceflow::bank
