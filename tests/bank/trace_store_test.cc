// Tests of the SQLite TraceStore: schema and migrations, bit-exact round trips, input
// validation that writes nothing, anchor streaming and round visibility, a SIGKILL crash
// test, and readers running beside a writer.
#include "bank/trace_store.h"

#include <signal.h>
#include <sqlite3.h>  // raw access to the file: forge versions, damage traces, read blobs
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <cctype>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <limits>
#include <random>
#include <set>
#include <string>
#include <thread>
#include <tuple>
#include <vector>

#include <gtest/gtest.h>

#include "tests/support/temp_dir.h"

namespace traceflow::bank {
namespace {

namespace fs = std::filesystem;

using ::traceflow::testing::TempDir;

BankInfo SmallBank(const std::string& name = "bank") {
  BankInfo b;
  b.name = name;
  b.key_dim = 8;
  b.action_dim = 3;
  b.anchor_stride = 5;
  return b;
}

// A deterministic trace: unit keys and random actions drawn from `seed`.
TraceData MakeTrace(const BankInfo& bank, std::int64_t length, std::uint32_t seed, Outcome outcome = Outcome::kSuccess,
                    const std::string& task = "pick") {
  std::mt19937 rng(seed);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  TraceData t;
  t.task = task;
  t.outcome = outcome;
  t.source = Source::kTrain;
  t.length = length;
  t.metadata_json = "{\"seed\": " + std::to_string(seed) + "}";
  const auto kd = static_cast<std::size_t>(bank.key_dim);
  t.keys.resize(static_cast<std::size_t>(length) * kd);
  for (std::int64_t j = 0; j < length; ++j) {
    float* z = t.keys.data() + static_cast<std::size_t>(j) * kd;
    double sq = 0.0;
    for (std::size_t i = 0; i < kd; ++i) {
      z[i] = normal(rng);
      sq += static_cast<double>(z[i]) * z[i];
    }
    const auto inv = static_cast<float>(1.0 / std::sqrt(sq));
    for (std::size_t i = 0; i < kd; ++i) z[i] *= inv;
  }
  t.actions.resize(static_cast<std::size_t>(length) * static_cast<std::size_t>(bank.action_dim));
  for (float& a : t.actions) a = normal(rng);
  return t;
}

// Bit-exact equality of two float arrays (distinguishes -0.0 from 0.0, compares NaN bits).
::testing::AssertionResult SameBits(const std::vector<float>& a, const std::vector<float>& b) {
  if (a.size() != b.size()) {
    return ::testing::AssertionFailure() << "sizes " << a.size() << " vs " << b.size();
  }
  if (!a.empty() && std::memcmp(a.data(), b.data(), a.size() * sizeof(float)) != 0) {
    for (std::size_t i = 0; i < a.size(); ++i) {
      if (std::memcmp(&a[i], &b[i], sizeof(float)) != 0) {
        return ::testing::AssertionFailure() << "first difference at " << i << ": " << a[i] << " vs " << b[i];
      }
    }
  }
  return ::testing::AssertionSuccess();
}

// Runs SQL on the file through a separate raw connection (the test's side door).
void RawExec(const std::string& path, const std::string& sql) {
  sqlite3* db = nullptr;
  ASSERT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
  char* err = nullptr;
  const int rc = sqlite3_exec(db, sql.c_str(), nullptr, nullptr, &err);
  EXPECT_EQ(rc, SQLITE_OK) << (err ? err : "");
  sqlite3_free(err);
  sqlite3_close(db);
}

std::int64_t RawInt(const std::string& path, const std::string& sql) {
  sqlite3* db = nullptr;
  EXPECT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
  sqlite3_stmt* st = nullptr;
  EXPECT_EQ(sqlite3_prepare_v2(db, sql.c_str(), -1, &st, nullptr), SQLITE_OK) << sqlite3_errmsg(db);
  std::int64_t v = -1;
  if (sqlite3_step(st) == SQLITE_ROW) v = sqlite3_column_int64(st, 0);
  sqlite3_finalize(st);
  sqlite3_close(db);
  return v;
}

std::string RawText(const std::string& path, const std::string& sql) {
  sqlite3* db = nullptr;
  EXPECT_EQ(sqlite3_open(path.c_str(), &db), SQLITE_OK);
  sqlite3_stmt* st = nullptr;
  EXPECT_EQ(sqlite3_prepare_v2(db, sql.c_str(), -1, &st, nullptr), SQLITE_OK) << sqlite3_errmsg(db);
  std::string v;
  if (sqlite3_step(st) == SQLITE_ROW) v = reinterpret_cast<const char*>(sqlite3_column_text(st, 0));
  sqlite3_finalize(st);
  sqlite3_close(db);
  return v;
}

// The seed MakeTrace wrote into a trace's metadata.
std::uint32_t SeedOf(const TraceData& t) {
  const auto pos = t.metadata_json.find(':');
  return pos == std::string::npos ? 0u : static_cast<std::uint32_t>(std::stoul(t.metadata_json.substr(pos + 1)));
}

class TraceStoreTest : public ::testing::Test {
 protected:
  void SetUp() override { Reopen(); }
  void Reopen(const TraceStoreOptions& options = {}) {
    store_.reset();
    auto s = TraceStore::Open(path_, options);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    store_ = std::move(s).value();
  }
  std::int64_t Import(const std::string& bank, const TraceData& t) {
    auto ids = store_->ImportTraces(bank, {t});
    EXPECT_TRUE(ids.ok()) << ids.status().ToString();
    return ids.ok() ? ids->at(0) : -1;
  }

  TempDir dir_;
  std::string path_ = dir_.File("bank.db");
  std::unique_ptr<TraceStore> store_;
};

// ---- Schema ------------------------------------------------------------------------

TEST_F(TraceStoreTest, MigratesAnEmptyFileAndReopens) {
  store_.reset();
  const std::string empty = dir_.File("empty.db");
  { std::FILE* f = std::fopen(empty.c_str(), "wb"); ASSERT_NE(f, nullptr); std::fclose(f); }
  auto opened = TraceStore::Open(empty);
  ASSERT_TRUE(opened.ok()) << opened.status().ToString();
  ASSERT_TRUE((*opened)->SchemaVersion().ok());
  EXPECT_EQ(*(*opened)->SchemaVersion(), TraceStore::LatestSchemaVersion());
  BankInfo b = SmallBank("b1");
  b.head_input_dim = 4;
  ASSERT_TRUE((*opened)->CreateBank(b).ok());
  opened->reset();

  EXPECT_EQ(RawInt(empty, "PRAGMA user_version"), TraceStore::LatestSchemaVersion());
  EXPECT_EQ(RawText(empty, "PRAGMA journal_mode"), "wal");

  auto again = TraceStore::Open(empty);
  ASSERT_TRUE(again.ok()) << again.status().ToString();
  auto got = (*again)->GetBank("b1");
  ASSERT_TRUE(got.ok()) << got.status().ToString();
  EXPECT_EQ(got->key_dim, 8);
  EXPECT_EQ(got->action_dim, 3);
  EXPECT_EQ(got->anchor_stride, 5);
  EXPECT_EQ(got->head_input_dim, 4);
  EXPECT_EQ(got->head_fingerprint, "");
  auto rounds = (*again)->ListRounds("b1");
  ASSERT_TRUE(rounds.ok());
  ASSERT_EQ(rounds->size(), 1u);
  EXPECT_EQ(rounds->at(0).round, 0);
  EXPECT_GT(rounds->at(0).created_unix_s, 1600000000);
}

TEST_F(TraceStoreTest, RefusesANewerSchema) {
  store_.reset();
  RawExec(path_, "PRAGMA user_version = " + std::to_string(TraceStore::LatestSchemaVersion() + 1));
  for (bool read_only : {false, true}) {
    TraceStoreOptions o;
    o.read_only = read_only;
    auto s = TraceStore::Open(path_, o);
    ASSERT_FALSE(s.ok());
    EXPECT_EQ(s.status().code(), StatusCode::kFailedPrecondition) << s.status().ToString();
    EXPECT_NE(s.status().message().find("newer"), std::string::npos) << s.status().ToString();
  }
}

TEST_F(TraceStoreTest, RefusesAnotherApplicationsFile) {
  const std::string other = dir_.File("other.db");
  RawExec(other, "CREATE TABLE foo (x INTEGER)");
  auto s = TraceStore::Open(other);
  ASSERT_FALSE(s.ok());
  EXPECT_EQ(s.status().code(), StatusCode::kFailedPrecondition) << s.status().ToString();
  EXPECT_EQ(RawInt(other, "SELECT COUNT(*) FROM sqlite_schema"), 1);  // left as it was
  EXPECT_EQ(RawText(other, "PRAGMA journal_mode"), "delete");
}

TEST_F(TraceStoreTest, MissingFileIsNotFoundUnlessCreated) {
  TraceStoreOptions no_create;
  no_create.create_if_missing = false;
  EXPECT_EQ(TraceStore::Open(dir_.File("absent.db"), no_create).status().code(), StatusCode::kNotFound);
  TraceStoreOptions ro;
  ro.read_only = true;
  EXPECT_EQ(TraceStore::Open(dir_.File("absent.db"), ro).status().code(), StatusCode::kNotFound);
  EXPECT_FALSE(fs::exists(dir_.File("absent.db")));
  EXPECT_EQ(TraceStore::Open(dir_.File("no/such/dir/x.db")).status().code(), StatusCode::kNotFound);
  TraceStoreOptions bad;
  bad.busy_timeout_ms = -1;
  EXPECT_EQ(TraceStore::Open(dir_.File("x.db"), bad).status().code(), StatusCode::kInvalidArgument);
}

TEST_F(TraceStoreTest, ConcurrentOpensOfAFreshFileMigrateOnce) {
  const std::string fresh = dir_.File("fresh.db");
  std::vector<std::thread> threads;
  std::vector<Status> results(4);
  for (std::size_t i = 0; i < results.size(); ++i) {
    threads.emplace_back([&, i] {
      auto s = TraceStore::Open(fresh);
      if (!s.ok()) {
        results[i] = s.status();
      } else if (!(*s)->SchemaVersion().ok() || *(*s)->SchemaVersion() != TraceStore::LatestSchemaVersion()) {
        results[i] = Status::Internal("wrong schema version");
      }
    });
  }
  for (auto& t : threads) t.join();
  for (const Status& r : results) EXPECT_TRUE(r.ok()) << r.ToString();
  auto s = TraceStore::Open(fresh);
  ASSERT_TRUE(s.ok());
  EXPECT_TRUE((*s)->IntegrityCheck().ok());
}

TEST_F(TraceStoreTest, ReadOnlyStoreReadsButNeverWrites) {
  ASSERT_TRUE(store_->CreateBank(SmallBank()).ok());
  Import("bank", MakeTrace(SmallBank(), 6, 1));
  TraceStoreOptions ro;
  ro.read_only = true;
  auto r = TraceStore::Open(path_, ro);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  auto listed = (*r)->ListTraces("bank");
  ASSERT_TRUE(listed.ok());
  EXPECT_EQ(listed->size(), 1u);
  EXPECT_EQ((*r)->CreateBank(SmallBank("b2")).code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ((*r)->Checkpoint().code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ((*r)->ImportTraces("bank", {MakeTrace(SmallBank(), 3, 2)}).status().code(),
            StatusCode::kFailedPrecondition);
  EXPECT_EQ(store_->ListTraces("bank")->size(), 1u);
}

// ---- Banks, heads, tasks -----------------------------------------------------------

TEST_F(TraceStoreTest, CreateBankValidatesAndRefusesDuplicates) {
  ASSERT_TRUE(store_->CreateBank(SmallBank("alpha")).ok());
  EXPECT_EQ(store_->CreateBank(SmallBank("alpha")).code(), StatusCode::kAlreadyExists);
  auto with = [](auto mutate) {
    BankInfo b = SmallBank("beta");
    mutate(b);
    return b;
  };
  const std::vector<BankInfo> bad = {
      with([](BankInfo& b) { b.key_dim = 0; }),        with([](BankInfo& b) { b.action_dim = -1; }),
      with([](BankInfo& b) { b.anchor_stride = 0; }),  with([](BankInfo& b) { b.head_input_dim = -2; }),
      with([](BankInfo& b) { b.name = ""; }),          with([](BankInfo& b) { b.name = "has space"; }),
      with([](BankInfo& b) { b.name = "-dash"; }),     with([](BankInfo& b) { b.name = std::string(129, 'a'); }),
      with([](BankInfo& b) { b.name = "x'; DROP"; }),  with([](BankInfo& b) { b.head_fingerprint = "abc"; }),
  };
  for (const BankInfo& b : bad) {
    EXPECT_EQ(store_->CreateBank(b).code(), StatusCode::kInvalidArgument) << "name=" << b.name;
  }
  EXPECT_TRUE(store_->CreateBank(SmallBank("ok_name-1.v2")).ok());
  auto banks = store_->ListBanks();
  ASSERT_TRUE(banks.ok());
  ASSERT_EQ(banks->size(), 2u);
  EXPECT_EQ(banks->at(0).name, "alpha");
  EXPECT_EQ(banks->at(1).name, "ok_name-1.v2");
  EXPECT_EQ(store_->GetBank("beta").status().code(), StatusCode::kNotFound);
  EXPECT_EQ(store_->ListRounds("beta").status().code(), StatusCode::kNotFound);
}

TEST_F(TraceStoreTest, HeadsAreRegisteredAndBoundToBanks) {
  const std::string fp(64, 'a');
  const std::string fp2 = std::string(63, 'b') + "1";
  HeadRecord head{fp, R"({"arch": "mlp", "hidden": 512})", "/models/head.safetensors"};
  BankInfo with_head = SmallBank("h");
  with_head.head_fingerprint = fp;
  EXPECT_EQ(store_->CreateBank(with_head).code(), StatusCode::kNotFound);  // not registered yet
  ASSERT_TRUE(store_->RegisterHead(head).ok());
  EXPECT_TRUE(store_->RegisterHead(head).ok());  // idempotent
  HeadRecord other_path = head;
  other_path.path = "/elsewhere";
  EXPECT_EQ(store_->RegisterHead(other_path).code(), StatusCode::kAlreadyExists);
  EXPECT_EQ(store_->RegisterHead({std::string(64, 'A'), "{}", ""}).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(store_->RegisterHead({fp2, "[1]", ""}).code(), StatusCode::kInvalidArgument);
  ASSERT_TRUE(store_->CreateBank(with_head).ok());

  ASSERT_TRUE(store_->CreateBank(SmallBank("plain")).ok());
  EXPECT_EQ(store_->SetBankHead("plain", fp2).code(), StatusCode::kNotFound);
  ASSERT_TRUE(store_->RegisterHead({fp2, "{}", "b.safetensors"}).ok());
  ASSERT_TRUE(store_->SetBankHead("plain", fp2).ok());
  Import("plain", MakeTrace(SmallBank(), 3, 1));
  EXPECT_EQ(store_->SetBankHead("plain", fp).code(), StatusCode::kFailedPrecondition);
  EXPECT_TRUE(store_->SetBankHead("plain", fp2).ok());  // same head: no change
  EXPECT_EQ(store_->SetBankHead("nobank", fp).code(), StatusCode::kNotFound);

  Reopen();
  EXPECT_EQ(store_->GetBank("h")->head_fingerprint, fp);
  EXPECT_EQ(store_->GetBank("plain")->head_fingerprint, fp2);
  auto got = store_->GetHead(fp);
  ASSERT_TRUE(got.ok());
  EXPECT_EQ(got->metadata_json, head.metadata_json);
  EXPECT_EQ(got->path, head.path);
  EXPECT_EQ(store_->GetHead(std::string(64, 'c')).status().code(), StatusCode::kNotFound);
}

TEST_F(TraceStoreTest, TaskIdsAreSharedAcrossBanksAndLookUpBothWays) {
  ASSERT_TRUE(store_->CreateBank(SmallBank("a")).ok());
  ASSERT_TRUE(store_->CreateBank(SmallBank("b")).ok());
  const std::int64_t t1 = Import("a", MakeTrace(SmallBank(), 3, 1, Outcome::kSuccess, "open drawer"));
  const std::int64_t t2 = Import("b", MakeTrace(SmallBank(), 3, 2, Outcome::kSuccess, "open drawer"));
  Import("b", MakeTrace(SmallBank(), 3, 3, Outcome::kSuccess, "close drawer"));
  auto id = store_->TaskId("open drawer");
  ASSERT_TRUE(id.ok());
  EXPECT_EQ(store_->ReadTrace(t1)->task_id, *id);
  EXPECT_EQ(store_->ReadTrace(t2)->task_id, *id);
  EXPECT_EQ(*store_->TaskName(*id), "open drawer");
  EXPECT_NE(*store_->TaskId("close drawer"), *id);
  EXPECT_EQ(store_->TaskId("fly").status().code(), StatusCode::kNotFound);
  EXPECT_EQ(store_->TaskName(9999).status().code(), StatusCode::kNotFound);
}

// ---- Round trips -------------------------------------------------------------------

TEST_F(TraceStoreTest, RoundTripsEveryFieldBitExact) {
  BankInfo b;
  b.name = "full";
  b.key_dim = 16;
  b.action_dim = 7;
  b.anchor_stride = 4;
  b.head_input_dim = 5;
  ASSERT_TRUE(store_->CreateBank(b).ok());
  TraceData t = MakeTrace(b, 13, 42, Outcome::kFailure, "stack cups");
  t.source = Source::kRollout;
  t.metadata_json = R"({"episode": 7, "note": "caf\u00e9 ü", "nested": {"a": [1, 2.5]}})";
  t.actions[0] = -0.0f;
  t.actions[1] = 1e-40f;  // subnormal
  t.actions[2] = std::numeric_limits<float>::max();
  t.actions[3] = std::numeric_limits<float>::lowest();
  t.actions[4] = std::nextafter(1.0f, 2.0f);
  t.progress.resize(13);
  for (std::size_t j = 0; j < 13; ++j) t.progress[j] = std::nextafter(static_cast<float>(j) / 13.0f, 1.0f);
  t.progress[0] = 0.0f;
  t.progress[12] = 1.0f;
  t.gripper.resize(13);
  for (std::size_t j = 0; j < 13; ++j) t.gripper[j] = static_cast<float>(j % 2) - 0.3f;
  t.head_inputs.resize(13 * 5);
  for (std::size_t i = 0; i < t.head_inputs.size(); ++i) t.head_inputs[i] = std::ldexp(static_cast<float>(i) + 0.1f, -3);
  TraceData plain = MakeTrace(b, 2, 7, Outcome::kSuccess, "stack cups");

  auto ids = store_->ImportTraces("full", {t, plain});
  ASSERT_TRUE(ids.ok()) << ids.status().ToString();
  ASSERT_EQ(ids->size(), 2u);
  EXPECT_LT(ids->at(0), ids->at(1));
  Reopen();

  auto got = store_->ReadTrace(ids->at(0));
  ASSERT_TRUE(got.ok()) << got.status().ToString();
  EXPECT_EQ(got->trace_id, ids->at(0));
  EXPECT_EQ(got->round, 0);
  EXPECT_EQ(got->task_id, *store_->TaskId("stack cups"));
  EXPECT_EQ(got->data.task, "stack cups");
  EXPECT_EQ(got->data.outcome, Outcome::kFailure);
  EXPECT_EQ(got->data.source, Source::kRollout);
  EXPECT_EQ(got->data.length, 13);
  EXPECT_EQ(got->data.metadata_json, t.metadata_json);
  EXPECT_TRUE(SameBits(got->data.keys, t.keys));
  EXPECT_TRUE(SameBits(got->data.actions, t.actions));
  EXPECT_TRUE(SameBits(got->data.progress, t.progress));
  EXPECT_TRUE(SameBits(got->data.gripper, t.gripper));
  EXPECT_TRUE(SameBits(got->data.head_inputs, t.head_inputs));

  auto got_plain = store_->ReadTrace(ids->at(1));
  ASSERT_TRUE(got_plain.ok());
  EXPECT_TRUE(SameBits(got_plain->data.keys, plain.keys));
  EXPECT_TRUE(got_plain->data.gripper.empty());
  EXPECT_TRUE(got_plain->data.head_inputs.empty());
  EXPECT_EQ(store_->ReadTrace(ids->at(1) + 100).status().code(), StatusCode::kNotFound);
  // The header alone: the same row, no arrays.
  auto header = store_->ReadTraceHeader(ids->at(0));
  ASSERT_TRUE(header.ok()) << header.status().ToString();
  EXPECT_EQ(header->trace_id, got->trace_id);
  EXPECT_EQ(header->round, got->round);
  EXPECT_EQ(header->task_id, got->task_id);
  EXPECT_EQ(header->data.task, "stack cups");
  EXPECT_EQ(header->data.outcome, Outcome::kFailure);
  EXPECT_EQ(header->data.source, Source::kRollout);
  EXPECT_EQ(header->data.length, 13);
  EXPECT_EQ(header->data.metadata_json, t.metadata_json);
  EXPECT_TRUE(header->data.keys.empty() && header->data.actions.empty() && header->data.progress.empty() &&
              header->data.gripper.empty() && header->data.head_inputs.empty());
  EXPECT_EQ(store_->ReadTraceHeader(ids->at(1) + 100).status().code(), StatusCode::kNotFound);

  auto listed = store_->ListTraces("full", 0);
  ASSERT_TRUE(listed.ok());
  ASSERT_EQ(listed->size(), 2u);
  EXPECT_EQ(listed->at(0).trace_id, ids->at(0));
  EXPECT_EQ(listed->at(0).outcome, Outcome::kFailure);
  EXPECT_EQ(listed->at(0).source, Source::kRollout);
  EXPECT_EQ(listed->at(0).length, 13);
  EXPECT_EQ(listed->at(1).outcome, Outcome::kSuccess);
  EXPECT_EQ(listed->at(1).length, 2);
}

TEST_F(TraceStoreTest, KeysAreLittleEndianFloat32Blobs) {
  ASSERT_TRUE(store_->CreateBank(SmallBank()).ok());
  TraceData t = MakeTrace(SmallBank(), 1, 5);
  const std::int64_t id = Import("bank", t);
  store_.reset();
  sqlite3* db = nullptr;
  ASSERT_EQ(sqlite3_open(path_.c_str(), &db), SQLITE_OK);
  sqlite3_stmt* st = nullptr;
  ASSERT_EQ(sqlite3_prepare_v2(db, "SELECT key FROM steps WHERE trace_id = ?1 AND step = 0", -1, &st, nullptr),
            SQLITE_OK);
  sqlite3_bind_int64(st, 1, id);
  ASSERT_EQ(sqlite3_step(st), SQLITE_ROW);
  ASSERT_EQ(sqlite3_column_bytes(st, 0), 8 * 4);
  const auto* bytes = static_cast<const unsigned char*>(sqlite3_column_blob(st, 0));
  for (int i = 0; i < 8; ++i) {
    std::uint32_t bits = 0;
    std::memcpy(&bits, &t.keys[static_cast<std::size_t>(i)], 4);
    for (int k = 0; k < 4; ++k) {
      EXPECT_EQ(bytes[4 * i + k], (bits >> (8 * k)) & 0xffu) << "float " << i << " byte " << k;
    }
  }
  sqlite3_finalize(st);
  sqlite3_close(db);
}

TEST_F(TraceStoreTest, TrainingTracesGetDefaultProgressInRoundZero) {
  ASSERT_TRUE(store_->CreateBank(SmallBank()).ok());
  const std::int64_t five = Import("bank", MakeTrace(SmallBank(), 5, 1));
  const std::int64_t one = Import("bank", MakeTrace(SmallBank(), 1, 2));
  const std::int64_t three = Import("bank", MakeTrace(SmallBank(), 3, 3));
  EXPECT_EQ(store_->ReadTrace(five)->data.progress, (std::vector<float>{0.0f, 0.25f, 0.5f, 0.75f, 1.0f}));
  EXPECT_EQ(store_->ReadTrace(one)->data.progress, (std::vector<float>{0.0f}));
  EXPECT_EQ(store_->ReadTrace(three)->data.progress, (std::vector<float>{0.0f, 0.5f, 1.0f}));
  EXPECT_EQ(store_->ReadTrace(five)->round, 0);
}

// ---- Validation --------------------------------------------------------------------

struct BadCase {
  const char* name;
  void (*mutate)(TraceData&);
  const char* step;  // expected "step N" in the message, or nullptr
  const char* what;  // expected fragment of the message
};

void PrintTo(const BadCase& c, std::ostream* os) { *os << c.name; }

const BadCase kBadCases[] = {
    {"non-unit key", [](TraceData& t) { for (int i = 0; i < 8; ++i) t.keys[3 * 8 + i] *= 1.01f; }, "step 3", "norm"},
    {"zero key", [](TraceData& t) { for (int i = 0; i < 8; ++i) t.keys[3 * 8 + i] = 0.0f; }, "step 3", "norm"},
    {"NaN key", [](TraceData& t) { t.keys[3 * 8 + 2] = std::nanf(""); }, "step 3", "key"},
    {"inf key", [](TraceData& t) { t.keys[3 * 8] = std::numeric_limits<float>::infinity(); }, "step 3", "key"},
    {"wrong key dim", [](TraceData& t) { t.keys.push_back(0.0f); }, nullptr, "keys"},
    {"NaN action", [](TraceData& t) { t.actions[3 * 3 + 1] = std::nanf(""); }, "step 3", "action"},
    {"wrong action dim", [](TraceData& t) { t.actions.pop_back(); }, nullptr, "actions"},
    {"progress above 1", [](TraceData& t) { t.progress.assign(6, 0.5f); t.progress[3] = 1.5f; }, "step 3", "progress"},
    {"negative progress", [](TraceData& t) { t.progress.assign(6, 0.5f); t.progress[3] = -0.1f; }, "step 3", "progress"},
    {"NaN progress", [](TraceData& t) { t.progress.assign(6, 0.5f); t.progress[3] = std::nanf(""); }, "step 3", "progress"},
    {"short progress", [](TraceData& t) { t.progress.assign(5, 0.5f); }, nullptr, "progress"},
    {"NaN gripper", [](TraceData& t) { t.gripper.assign(6, 0.0f); t.gripper[3] = std::nanf(""); }, "step 3", "gripper"},
    {"head inputs on a bank without", [](TraceData& t) { t.head_inputs.assign(6, 0.0f); }, nullptr, "head_inputs"},
    {"metadata array", [](TraceData& t) { t.metadata_json = "[1, 2]"; }, nullptr, "metadata"},
    {"metadata not JSON", [](TraceData& t) { t.metadata_json = "{\"a\": "; }, nullptr, "metadata"},
    {"metadata empty", [](TraceData& t) { t.metadata_json = ""; }, nullptr, "metadata"},
    {"length 0", [](TraceData& t) { t.length = 0; }, nullptr, "length"},
    {"length disagrees", [](TraceData& t) { t.length = 7; }, nullptr, "keys"},
};

class ValidationTest : public TraceStoreTest, public ::testing::WithParamInterface<BadCase> {};

TEST_P(ValidationTest, BadTraceWritesNothingAndNamesTraceAndStep) {
  const BadCase& c = GetParam();
  ASSERT_TRUE(store_->CreateBank(SmallBank()).ok());
  Import("bank", MakeTrace(SmallBank(), 4, 100));  // something already stored
  const BankStats before = *store_->Stats("bank");

  TraceData bad = MakeTrace(SmallBank(), 6, 3, Outcome::kSuccess, "bad-task");
  c.mutate(bad);
  auto r = store_->ImportTraces("bank", {MakeTrace(SmallBank(), 6, 1), MakeTrace(SmallBank(), 6, 2), bad});
  ASSERT_FALSE(r.ok()) << c.name;
  EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument);
  const std::string& msg = r.status().message();
  EXPECT_NE(msg.find("trace 2 (task 'bad-task')"), std::string::npos) << msg;
  if (c.step != nullptr) {
    EXPECT_NE(msg.find(c.step), std::string::npos) << msg;
  }
  EXPECT_NE(msg.find(c.what), std::string::npos) << msg;

  const BankStats after = *store_->Stats("bank");
  EXPECT_EQ(after.traces.success, before.traces.success);
  EXPECT_EQ(after.steps.success, before.steps.success);
  EXPECT_EQ(store_->ListTraces("bank")->size(), 1u);
  EXPECT_EQ(store_->TaskId("bad-task").status().code(), StatusCode::kNotFound);
  store_.reset();
  EXPECT_EQ(RawInt(path_, "SELECT COUNT(*) FROM steps"), 4);
  EXPECT_EQ(RawInt(path_, "SELECT COUNT(*) FROM traces"), 1);
}

INSTANTIATE_TEST_SUITE_P(AllCases, ValidationTest, ::testing::ValuesIn(kBadCases),
                         [](const ::testing::TestParamInfo<BadCase>& param_info) {
                           std::string n = param_info.param.name;
                           for (char& ch : n) {
                             if (!std::isalnum(static_cast<unsigned char>(ch))) ch = '_';
                           }
                           return n;
                         });

TEST_F(TraceStoreTest, KeyNormToleranceIsOneInAThousand) {
  ASSERT_TRUE(store_->CreateBank(SmallBank()).ok());
  TraceData near = MakeTrace(SmallBank(), 2, 1);
  for (int i = 0; i < 8; ++i) near.keys[static_cast<std::size_t>(i)] *= 1.0009f;
  EXPECT_TRUE(store_->ImportTraces("bank", {near}).ok());
  TraceData far = MakeTrace(SmallBank(), 2, 1);
  for (int i = 0; i < 8; ++i) far.keys[static_cast<std::size_t>(i)] *= 0.9988f;
  EXPECT_EQ(store_->ImportTraces("bank", {far}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(store_->ImportTraces("nobank", {near}).status().code(), StatusCode::kNotFound);
}

// ---- Rounds and anchors ------------------------------------------------------------

struct SeenAnchor {
  Outcome outcome;
  std::vector<float> key;
  AnchorRef ref;
};

std::vector<SeenAnchor> CollectAnchors(const TraceStore& store, const std::string& bank, std::int64_t as_of,
                                       int key_dim, Status* status) {
  std::vector<SeenAnchor> out;
  *status = store.ForEachAnchor(bank, as_of, [&](Outcome o, const float* key, const AnchorRef& ref) {
    out.push_back({o, std::vector<float>(key, key + key_dim), ref});
    return Status::Ok();
  });
  return out;
}

TEST_F(TraceStoreTest, AnchorsAreEveryStrideThStepOfTheVisibleRounds) {
  const BankInfo b = SmallBank();  // stride 5
  ASSERT_TRUE(store_->CreateBank(b).ok());
  std::vector<TraceData> round0 = {MakeTrace(b, 1, 1, Outcome::kSuccess, "a"), MakeTrace(b, 5, 2, Outcome::kFailure, "a"),
                                   MakeTrace(b, 6, 3, Outcome::kSuccess, "b"), MakeTrace(b, 11, 4, Outcome::kFailure, "b"),
                                   MakeTrace(b, 13, 5, Outcome::kSuccess, "a")};
  ASSERT_TRUE(store_->ImportTraces("bank", round0).ok());
  auto with_progress = [&](std::int64_t L, std::uint32_t seed, Outcome o) {
    TraceData t = MakeTrace(b, L, seed, o, "c");
    t.source = Source::kRollout;
    for (std::int64_t j = 0; j < L; ++j) t.progress.push_back(0.5f * static_cast<float>(j) / static_cast<float>(L));
    return t;
  };
  auto r1 = store_->CommitRound("bank", {with_progress(7, 6, Outcome::kSuccess), with_progress(10, 7, Outcome::kFailure)});
  ASSERT_TRUE(r1.ok()) << r1.status().ToString();
  EXPECT_EQ(*r1, 1);
  auto r2 = store_->CommitRound("bank", {with_progress(16, 8, Outcome::kFailure)});
  ASSERT_TRUE(r2.ok());
  EXPECT_EQ(*r2, 2);
  auto r3 = store_->CommitRound("bank", {});
  ASSERT_TRUE(r3.ok());
  EXPECT_EQ(*r3, 3);

  auto rounds = store_->ListRounds("bank");
  ASSERT_TRUE(rounds.ok());
  ASSERT_EQ(rounds->size(), 4u);
  EXPECT_EQ(rounds->at(0).traces.success, 3);
  EXPECT_EQ(rounds->at(0).traces.failure, 2);
  EXPECT_EQ(rounds->at(1).traces.success, 1);
  EXPECT_EQ(rounds->at(1).traces.failure, 1);
  EXPECT_EQ(rounds->at(2).traces.success, 0);
  EXPECT_EQ(rounds->at(2).traces.failure, 1);
  EXPECT_EQ(rounds->at(3).round, 3);
  EXPECT_EQ(rounds->at(3).traces.success + rounds->at(3).traces.failure, 0);

  Reopen();
  for (std::int64_t as_of : {std::int64_t{0}, std::int64_t{1}, std::int64_t{2}, kLatestRound}) {
    // Expected: from full read-backs of every listed trace.
    auto listed = store_->ListTraces("bank", as_of);
    ASSERT_TRUE(listed.ok());
    std::vector<SeenAnchor> expected;
    BankStats expect_stats;
    for (const TraceSummary& s : *listed) {
      EXPECT_LE(s.round, as_of);
      auto t = store_->ReadTrace(s.trace_id);
      ASSERT_TRUE(t.ok());
      const bool succ = s.outcome == Outcome::kSuccess;
      (succ ? expect_stats.traces.success : expect_stats.traces.failure) += 1;
      (succ ? expect_stats.steps.success : expect_stats.steps.failure) += s.length;
      for (std::int64_t j = 0; j < s.length; j += 5) {
        const auto sj = static_cast<std::size_t>(j);
        SeenAnchor a{s.outcome, std::vector<float>(t->data.keys.begin() + static_cast<std::ptrdiff_t>(sj * 8),
                                                   t->data.keys.begin() + static_cast<std::ptrdiff_t>(sj * 8 + 8)),
                     AnchorRef{s.trace_id, static_cast<std::int32_t>(j), t->data.progress[sj], s.task_id, s.round}};
        expected.push_back(a);
        (succ ? expect_stats.anchors.success : expect_stats.anchors.failure) += 1;
      }
    }
    Status st;
    auto seen = CollectAnchors(*store_, "bank", as_of, 8, &st);
    ASSERT_TRUE(st.ok()) << st.ToString();
    ASSERT_EQ(seen.size(), expected.size()) << "as_of " << as_of;
    for (std::size_t i = 0; i < seen.size(); ++i) {
      EXPECT_EQ(seen[i].outcome, expected[i].outcome);
      EXPECT_TRUE(SameBits(seen[i].key, expected[i].key)) << "anchor " << i;
      EXPECT_EQ(seen[i].ref.trace_id, expected[i].ref.trace_id);
      EXPECT_EQ(seen[i].ref.step, expected[i].ref.step);
      EXPECT_EQ(seen[i].ref.progress, expected[i].ref.progress);
      EXPECT_EQ(seen[i].ref.task_id, expected[i].ref.task_id);
      EXPECT_EQ(seen[i].ref.round, expected[i].ref.round);
    }
    auto stats = store_->Stats("bank", as_of);
    ASSERT_TRUE(stats.ok());
    EXPECT_EQ(stats->traces.success, expect_stats.traces.success);
    EXPECT_EQ(stats->traces.failure, expect_stats.traces.failure);
    EXPECT_EQ(stats->steps.success, expect_stats.steps.success);
    EXPECT_EQ(stats->steps.failure, expect_stats.steps.failure);
    EXPECT_EQ(stats->anchors.success, expect_stats.anchors.success);
    EXPECT_EQ(stats->anchors.failure, expect_stats.anchors.failure);
  }
  // Hand-computed: round 0 anchors = 1 + 1 + 2 + 3 + 3 = 10; round 1 adds 2 + 2, round 2 adds 4.
  EXPECT_EQ(store_->Stats("bank", 0)->anchors.success + store_->Stats("bank", 0)->anchors.failure, 10);
  EXPECT_EQ(store_->Stats("bank", 1)->anchors.success + store_->Stats("bank", 1)->anchors.failure, 14);
  EXPECT_EQ(store_->Stats("bank")->anchors.failure, 1 + 3 + 2 + 4);
  Status st;
  CollectAnchors(*store_, "bank", 4, 8, &st);
  EXPECT_EQ(st.code(), StatusCode::kNotFound);
  // The anchors of chosen traces, in the order asked, equal their rows in the full stream.
  auto all = CollectAnchors(*store_, "bank", kLatestRound, 8, &st);
  ASSERT_TRUE(st.ok());
  auto listed = store_->ListTraces("bank");
  ASSERT_TRUE(listed.ok());
  const std::vector<std::int64_t> chosen = {listed->at(6).trace_id, listed->at(3).trace_id};
  std::vector<SeenAnchor> some;
  st = store_->ForEachAnchorOfTraces(chosen, [&](Outcome o, const float* key, const AnchorRef& ref) {
    some.push_back({o, std::vector<float>(key, key + 8), ref});
    return Status::Ok();
  });
  ASSERT_TRUE(st.ok()) << st.ToString();
  std::vector<SeenAnchor> want;
  for (std::int64_t id : chosen) {
    for (const SeenAnchor& a : all) {
      if (a.ref.trace_id == id) want.push_back(a);
    }
  }
  ASSERT_EQ(some.size(), want.size());
  ASSERT_EQ(some.size(), 2u + 3u);  // L = 10 (round 1) and L = 11 (round 0)
  for (std::size_t i = 0; i < some.size(); ++i) {
    EXPECT_EQ(some[i].ref.trace_id, want[i].ref.trace_id);
    EXPECT_EQ(some[i].ref.step, want[i].ref.step);
    EXPECT_EQ(some[i].ref.round, want[i].ref.round);
    EXPECT_EQ(some[i].outcome, want[i].outcome);
    EXPECT_TRUE(SameBits(some[i].key, want[i].key));
  }
  int unknown_calls = 0;
  st = store_->ForEachAnchorOfTraces({chosen[0], 99999}, [&](Outcome, const float*, const AnchorRef&) {
    ++unknown_calls;
    return Status::Ok();
  });
  EXPECT_EQ(st.code(), StatusCode::kNotFound);
  EXPECT_EQ(unknown_calls, 0);

  int calls = 0;
  st = store_->ForEachAnchor("bank", kLatestRound, [&](Outcome, const float*, const AnchorRef&) {
    return ++calls == 3 ? Status::ResourceExhausted("index full") : Status::Ok();
  });
  EXPECT_EQ(st, Status::ResourceExhausted("index full"));
  EXPECT_EQ(calls, 3);
  CollectAnchors(*store_, "bank", -1, 8, &st);
  EXPECT_EQ(st.code(), StatusCode::kInvalidArgument);
  CollectAnchors(*store_, "nobank", 0, 8, &st);
  EXPECT_EQ(st.code(), StatusCode::kNotFound);
}

TEST_F(TraceStoreTest, RoundZeroClosesOnceLaterRoundsExist) {
  ASSERT_TRUE(store_->CreateBank(SmallBank()).ok());
  Import("bank", MakeTrace(SmallBank(), 3, 1));
  TraceData no_progress = MakeTrace(SmallBank(), 3, 2);
  auto refused = store_->CommitRound("bank", {no_progress});
  EXPECT_EQ(refused.status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(store_->ListRounds("bank")->size(), 1u);
  no_progress.progress = {0.0f, 0.5f, 1.0f};
  ASSERT_TRUE(store_->CommitRound("bank", {no_progress}).ok());
  auto late = store_->ImportTraces("bank", {MakeTrace(SmallBank(), 3, 3)});
  EXPECT_EQ(late.status().code(), StatusCode::kFailedPrecondition) << late.status().ToString();
  EXPECT_EQ(store_->ListTraces("bank", 0)->size(), 1u);
}

// ---- Integrity and maintenance -----------------------------------------------------

TEST_F(TraceStoreTest, IntegrityCheckCatchesATraceMissingAStep) {
  ASSERT_TRUE(store_->CreateBank(SmallBank()).ok());
  const std::int64_t keep = Import("bank", MakeTrace(SmallBank(), 7, 1));
  const std::int64_t hurt = Import("bank", MakeTrace(SmallBank(), 12, 2));
  EXPECT_TRUE(store_->IntegrityCheck().ok());
  store_.reset();
  RawExec(path_, "DELETE FROM steps WHERE trace_id = " + std::to_string(hurt) + " AND step = 5");
  Reopen();
  const Status check = store_->IntegrityCheck();
  EXPECT_EQ(check.code(), StatusCode::kDataLoss);
  EXPECT_NE(check.message().find(std::to_string(hurt) + " 12 11"), std::string::npos) << check.ToString();
  EXPECT_EQ(store_->ReadTrace(hurt).status().code(), StatusCode::kDataLoss);
  EXPECT_TRUE(store_->ReadTrace(keep).ok());
  Status st;
  CollectAnchors(*store_, "bank", 0, 8, &st);
  EXPECT_EQ(st.code(), StatusCode::kDataLoss) << st.ToString();
}

TEST_F(TraceStoreTest, CheckpointTruncatesTheWal) {
  ASSERT_TRUE(store_->CreateBank(SmallBank()).ok());
  Import("bank", MakeTrace(SmallBank(), 50, 1));
  const std::string wal = path_ + "-wal";
  ASSERT_TRUE(fs::exists(wal));
  EXPECT_GT(fs::file_size(wal), 0u);
  ASSERT_TRUE(store_->Checkpoint().ok());
  EXPECT_EQ(fs::file_size(wal), 0u);
  EXPECT_EQ(store_->ListTraces("bank")->at(0).length, 50);
}

// ---- Concurrency -------------------------------------------------------------------

// Checks a stored trace against the generator: seed from its metadata, whole and bit-exact.
::testing::AssertionResult MatchesGenerator(const BankInfo& b, const StoredTrace& s) {
  const std::uint32_t seed = SeedOf(s.data);
  const TraceData want = MakeTrace(b, 1 + seed % 40, seed);
  if (s.data.length != want.length) {
    return ::testing::AssertionFailure() << "trace " << s.trace_id << " length " << s.data.length;
  }
  auto keys = SameBits(s.data.keys, want.keys);
  if (!keys) return keys << " (keys of trace " << s.trace_id << ")";
  return SameBits(s.data.actions, want.actions) << " (actions of trace " << s.trace_id << ")";
}

// A writer thread that imports traces seeded 1..n (MatchesGenerator's), one per commit,
// once `readers` reader threads have counted themselves in `started`; `done` when it ends.
struct BackgroundImport {
  std::atomic<bool> done{false};
  std::atomic<int> started{0};
  std::atomic<int> bad{0};  // failed imports, and whatever the readers count as wrong
  std::thread thread;

  void Start(TraceStore* store, const BankInfo& b, int readers, std::uint32_t n) {
    thread = std::thread([this, store, b, readers, n] {
      while (started.load() < readers) std::this_thread::yield();  // every reader is running
      for (std::uint32_t seed = 1; seed <= n; ++seed) {
        if (!store->ImportTraces("bank", {MakeTrace(b, 1 + seed % 40, seed)}).ok()) ++bad;
      }
      done = true;
    });
  }
};

TEST_F(TraceStoreTest, ReadersSeeWholeTracesWhileAWriterImports) {
  const BankInfo b = SmallBank();
  ASSERT_TRUE(store_->CreateBank(b).ok());
  constexpr std::uint32_t kTraces = 60;
  std::atomic<std::int64_t> reads{0};
  BackgroundImport writer;
  writer.Start(store_.get(), b, 2, kTraces);
  auto reader = [&](TraceStore* s) {
    std::size_t last_seen = 0;
    ++writer.started;
    do {
      auto listed = s->ListTraces("bank");
      if (!listed.ok() || listed->size() < last_seen) {
        ++writer.bad;
        return;
      }
      last_seen = listed->size();
      for (const TraceSummary& ts : *listed) {
        auto t = s->ReadTrace(ts.trace_id);
        if (!t.ok() || !MatchesGenerator(b, *t)) ++writer.bad;
        ++reads;
      }
      std::int64_t anchors = 0;
      const Status st = s->ForEachAnchor("bank", kLatestRound,
                                         [&](Outcome, const float*, const AnchorRef& r) {
                                           anchors += r.step % 5 == 0;
                                           return Status::Ok();
                                         });
      if (!st.ok() || anchors < static_cast<std::int64_t>(last_seen)) ++writer.bad;
    } while (!writer.done.load());
  };
  auto own = TraceStore::Open(path_);  // a second connection: WAL lets it read during writes
  ASSERT_TRUE(own.ok());
  std::thread r1(reader, own->get());
  std::thread r2(reader, store_.get());  // shares the writer's connection through its mutex
  writer.thread.join();
  r1.join();
  r2.join();
  EXPECT_EQ(writer.bad.load(), 0);
  EXPECT_GT(reads.load(), 0);
  EXPECT_EQ(store_->ListTraces("bank")->size(), kTraces);
  EXPECT_TRUE(store_->IntegrityCheck().ok());
}

// Read connections (TraceStoreOptions::read_connections): more reading threads than
// connections, all through one store, while its main connection imports.
TEST_F(TraceStoreTest, ReadConnectionsServeConcurrentReadsOfWholeTracesDuringImports) {
  TraceStoreOptions options;
  options.read_connections = 2;
  Reopen(options);
  const BankInfo b = SmallBank();
  ASSERT_TRUE(store_->CreateBank(b).ok());
  constexpr std::uint32_t kTraces = 60;
  std::atomic<std::int64_t> reads{0};
  BackgroundImport writer;
  writer.Start(store_.get(), b, 3, kTraces);
  auto reader = [&] {
    ++writer.started;
    do {
      auto listed = store_->ListTraces("bank");
      if (!listed.ok()) {
        ++writer.bad;
        return;
      }
      for (const TraceSummary& ts : *listed) {
        auto t = store_->ReadTrace(ts.trace_id);  // committed before it was listed: a reader sees it
        if (!t.ok() || !MatchesGenerator(b, *t)) ++writer.bad;
        ++reads;
      }
    } while (!writer.done.load());
  };
  std::thread r1(reader), r2(reader), r3(reader);
  writer.thread.join();
  r1.join();
  r2.join();
  r3.join();
  EXPECT_EQ(writer.bad.load(), 0);
  EXPECT_GT(reads.load(), 0);
  // After the last import, every trace reads back whole through the pool.
  const auto listed = store_->ListTraces("bank");
  ASSERT_TRUE(listed.ok());
  ASSERT_EQ(listed->size(), kTraces);
  for (const TraceSummary& ts : *listed) {
    auto t = store_->ReadTrace(ts.trace_id);
    ASSERT_TRUE(t.ok()) << t.status().ToString();
    EXPECT_TRUE(MatchesGenerator(b, *t));
  }
  EXPECT_EQ(store_->ReadTrace(999999).status().code(), StatusCode::kNotFound);
  // The WAL still checkpoints: no read connection holds a read transaction when idle.
  ASSERT_TRUE(store_->Checkpoint().ok());
  EXPECT_EQ(fs::file_size(path_ + "-wal"), 0u);
}

TEST_F(TraceStoreTest, ReadConnectionsAreValidatedAndWorkReadOnly) {
  for (int bad : {-1, kMaxReadConnections + 1}) {
    TraceStoreOptions options;
    options.read_connections = bad;
    auto s = TraceStore::Open(path_, options);
    ASSERT_FALSE(s.ok()) << bad;
    EXPECT_EQ(s.status().code(), StatusCode::kInvalidArgument);
    EXPECT_NE(s.status().message().find("read_connections"), std::string::npos) << s.status().message();
  }
  const BankInfo b = SmallBank();
  ASSERT_TRUE(store_->CreateBank(b).ok());
  const std::int64_t id = Import("bank", MakeTrace(b, 1 + 17 % 40, 17));
  // A read-only store reads through read-only connections.
  TraceStoreOptions ro;
  ro.read_only = true;
  ro.read_connections = 3;
  auto readonly = TraceStore::Open(path_, ro);
  ASSERT_TRUE(readonly.ok()) << readonly.status().ToString();
  auto t = (*readonly)->ReadTrace(id);
  ASSERT_TRUE(t.ok()) << t.status().ToString();
  EXPECT_TRUE(MatchesGenerator(b, *t));
}

// ---- Crash safety ------------------------------------------------------------------

// A child process bulk-imports in a loop and is killed with SIGKILL at a random moment;
// the file must pass integrity_check, every trace must be whole, and every trace whose
// commit the child acknowledged must be present.
TEST_F(TraceStoreTest, SigkillDuringBulkImportLeavesOnlyWholeTraces) {
  BankInfo b = SmallBank();
  b.key_dim = 64;
  ASSERT_TRUE(store_->CreateBank(b).ok());
  store_.reset();  // no connection may cross fork()

  std::mt19937 rng(20240611);
  std::set<std::int64_t> acknowledged;
  std::uint32_t next_seed = 1;
  constexpr int kKills = 6;
  for (int kill_no = 0; kill_no < kKills; ++kill_no) {
    int fds[2];
    ASSERT_EQ(pipe(fds), 0);
    const std::uint32_t first_seed = next_seed;
    const pid_t pid = fork();
    ASSERT_GE(pid, 0);
    if (pid == 0) {
      close(fds[0]);
      TraceStoreOptions o;
      o.synchronous = static_cast<Synchronous>(kill_no % 3);  // process crashes are safe in every mode
      auto s = TraceStore::Open(path_, o);
      if (!s.ok()) _exit(2);
      for (std::uint32_t seed = first_seed;; seed += 4) {
        std::vector<TraceData> batch;
        for (std::uint32_t k = 0; k < 4; ++k) batch.push_back(MakeTrace(b, 1 + (seed + k) % 40, seed + k));
        auto ids = (*s)->ImportTraces("bank", batch);
        if (!ids.ok()) _exit(3);
        for (std::int64_t id : *ids) {
          if (write(fds[1], &id, sizeof(id)) != sizeof(id)) _exit(4);
        }
      }
    }
    close(fds[1]);
    std::int64_t first_id = 0;
    ASSERT_EQ(read(fds[0], &first_id, sizeof(first_id)), static_cast<ssize_t>(sizeof(first_id)));  // importing now
    acknowledged.insert(first_id);
    std::this_thread::sleep_for(std::chrono::microseconds(std::uniform_int_distribution<int>(1000, 30000)(rng)));
    ASSERT_EQ(kill(pid, SIGKILL), 0);
    int wstatus = 0;
    ASSERT_EQ(waitpid(pid, &wstatus, 0), pid);
    ASSERT_TRUE(WIFSIGNALED(wstatus)) << "child exited early with " << WEXITSTATUS(wstatus);
    std::int64_t id = 0;
    while (read(fds[0], &id, sizeof(id)) == static_cast<ssize_t>(sizeof(id))) acknowledged.insert(id);
    close(fds[0]);

    Reopen();
    ASSERT_TRUE(store_->IntegrityCheck().ok()) << store_->IntegrityCheck().ToString();
    auto listed = store_->ListTraces("bank");
    ASSERT_TRUE(listed.ok());
    std::set<std::int64_t> present;
    std::uint32_t max_seed = 0;
    for (const TraceSummary& s : *listed) {
      present.insert(s.trace_id);
      auto t = store_->ReadTrace(s.trace_id);
      ASSERT_TRUE(t.ok()) << t.status().ToString();
      ASSERT_TRUE(MatchesGenerator(b, *t));
      max_seed = std::max(max_seed, SeedOf(t->data));
    }
    for (std::int64_t a : acknowledged) EXPECT_TRUE(present.count(a)) << "acknowledged trace " << a << " lost";
    // At most the batch in flight (4 traces) is present without an acknowledgement.
    EXPECT_LE(present.size(), acknowledged.size() + 4);
    acknowledged.insert(present.begin(), present.end());
    store_.reset();
    next_seed = max_seed + 1;
  }
  EXPECT_GT(acknowledged.size(), static_cast<std::size_t>(kKills));
}

}  // namespace
}  // namespace traceflow::bank
