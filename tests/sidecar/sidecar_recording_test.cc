// The sidecar's recording (SPEC §6, §10) against the real tracebank-server, a child process
// on a loopback port with a temporary database. Every query records the steps the robot
// executed of the previous chunk (its first n_exec rows, unnormalized to robot units, or
// the executed actions the caller passes), keyed by that query's token, inside the query's
// own deadline; EndEpisode records the last chunk's steps and flushes. What the server
// stored is read back through ListEpisodes and, for the per-step values, straight from the
// server's SQLite file (libsqlite3 opened with dlopen: this test links no SQLite). While
// the bank is down, queries still return within their deadline and steps stay buffered.
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <memory>
#include <random>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <dlfcn.h>
#include <gtest/gtest.h>
#include <sqlite3.h>  // types and constants only; the functions come from dlopen

#include "guidance/sidecar/sidecar.h"
#include "proto/status_codec.h"
#include "proto/tensor_codec.h"
#include "tests/client/fake_server.h"
#include "tests/client/timing.h"
#include "tests/sidecar/sidecar_test_util.h"
#include "tests/support/temp_dir.h"

#ifdef TRACEFLOW_SERVER_BINARY
#include "common/process/temporary_postgres.h"
#include "tests/server/server_process.h"
#endif

namespace traceflow::sidecar {
namespace {

#ifdef TRACEFLOW_SERVER_BINARY

namespace fs = std::filesystem;
using std::chrono::milliseconds;
using Clock = std::chrono::steady_clock;

constexpr milliseconds kDeadline{20};  // SPEC §10's default, for the timing checks
constexpr milliseconds kRelaxed{400};  // behaviour tests: no load makes them miss
constexpr std::chrono::microseconds kSlack = testing::kDeadlineOvershoot;  // the documented bound (charged time)
const std::vector<float> kMean = {0.5f, -1.0f, 2.0f, 0.0f};
const std::vector<float> kStd = {2.0f, 0.5f, 1.0f, 3.0f};

using ::traceflow::testing::TempDir;
using sidecar_test::Key;
using sidecar_test::kKeyDim;
using sidecar_test::kShape;
using sidecar_test::Noise;

// The velocity of a point mass at a per-query target: every query's chunk is different.
guidance::VelocityFn PointMass(float value) {
  return [value](const float* a, float t, float* v) {
    for (std::size_t i = 0; i < kShape.size(); ++i)
      v[i] = (a[i] - (value + 0.001f * static_cast<float>(i))) / t;
    return Status::Ok();
  };
}

// The stored steps of one episode, read straight from the server's database file.
struct StoredSteps {
  std::vector<std::int64_t> steps;
  std::vector<std::vector<float>> keys, actions;
  std::vector<std::optional<double>> gripper;
  std::string error;  // empty when the read worked
};

// libsqlite3, opened at run time (the sidecar's test target links no SQLite).
class DlSqlite {
 public:
  DlSqlite() : lib_(dlopen("libsqlite3.so.0", RTLD_NOW | RTLD_LOCAL)) {
    if (lib_ == nullptr) return;
    open_ = Sym<decltype(&sqlite3_open_v2)>("sqlite3_open_v2");
    close_ = Sym<decltype(&sqlite3_close)>("sqlite3_close");
    prepare_ = Sym<decltype(&sqlite3_prepare_v2)>("sqlite3_prepare_v2");
    step_ = Sym<decltype(&sqlite3_step)>("sqlite3_step");
    finalize_ = Sym<decltype(&sqlite3_finalize)>("sqlite3_finalize");
    bind_int64_ = Sym<decltype(&sqlite3_bind_int64)>("sqlite3_bind_int64");
    column_int64_ = Sym<decltype(&sqlite3_column_int64)>("sqlite3_column_int64");
    column_blob_ = Sym<decltype(&sqlite3_column_blob)>("sqlite3_column_blob");
    column_bytes_ = Sym<decltype(&sqlite3_column_bytes)>("sqlite3_column_bytes");
    column_type_ = Sym<decltype(&sqlite3_column_type)>("sqlite3_column_type");
    column_double_ = Sym<decltype(&sqlite3_column_double)>("sqlite3_column_double");
  }
  ~DlSqlite() {
    if (lib_ != nullptr) dlclose(lib_);
  }
  DlSqlite(const DlSqlite&) = delete;
  DlSqlite& operator=(const DlSqlite&) = delete;

  bool ok() const {
    return lib_ != nullptr && open_ && close_ && prepare_ && step_ && finalize_ && bind_int64_ &&
           column_int64_ && column_blob_ && column_bytes_ && column_type_ && column_double_;
  }

  StoredSteps ReadEpisode(const std::string& db_path, std::int64_t episode_id) const {
    StoredSteps out;
    if (!ok()) {
      out.error = "libsqlite3.so.0 is not loadable";
      return out;
    }
    sqlite3* db = nullptr;
    if (open_(db_path.c_str(), &db, SQLITE_OPEN_READWRITE, nullptr) != SQLITE_OK) {
      out.error = "cannot open " + db_path;
      close_(db);
      return out;
    }
    sqlite3_stmt* st = nullptr;
    if (prepare_(db, "SELECT step, key, action, gripper FROM episode_steps WHERE episode_id = ?1 ORDER BY step", -1,
                 &st, nullptr) != SQLITE_OK) {
      out.error = "cannot prepare the query";
      close_(db);
      return out;
    }
    bind_int64_(st, 1, episode_id);
    int rc = SQLITE_ROW;
    while ((rc = step_(st)) == SQLITE_ROW) {
      out.steps.push_back(column_int64_(st, 0));
      for (int col : {1, 2}) {
        const auto n = static_cast<std::size_t>(column_bytes_(st, col)) / sizeof(float);
        std::vector<float> v(n);
        if (n > 0) std::memcpy(v.data(), column_blob_(st, col), n * sizeof(float));
        (col == 1 ? out.keys : out.actions).push_back(std::move(v));
      }
      if (column_type_(st, 3) == SQLITE_NULL) {
        out.gripper.emplace_back();
      } else {
        out.gripper.emplace_back(column_double_(st, 3));
      }
    }
    if (rc != SQLITE_DONE) out.error = "step failed with " + std::to_string(rc);
    finalize_(st);
    close_(db);
    return out;
  }

 private:
  template <typename F>
  F Sym(const char* name) {
    return reinterpret_cast<F>(dlsym(lib_, name));
  }
  void* lib_;
  decltype(&sqlite3_open_v2) open_ = nullptr;
  decltype(&sqlite3_close) close_ = nullptr;
  decltype(&sqlite3_column_type) column_type_ = nullptr;
  decltype(&sqlite3_column_double) column_double_ = nullptr;
  decltype(&sqlite3_prepare_v2) prepare_ = nullptr;
  decltype(&sqlite3_step) step_ = nullptr;
  decltype(&sqlite3_finalize) finalize_ = nullptr;
  decltype(&sqlite3_bind_int64) bind_int64_ = nullptr;
  decltype(&sqlite3_column_int64) column_int64_ = nullptr;
  decltype(&sqlite3_column_blob) column_blob_ = nullptr;
  decltype(&sqlite3_column_bytes) column_bytes_ = nullptr;
};

// The robot-unit rows a z-score policy executed: the first `rows` rows of a normalized
// chunk, active columns only, x = y (std + 1e-6) + mean (by hand, in double).
std::vector<std::vector<float>> Unnormalized(const std::vector<float>& chunk, int rows) {
  std::vector<std::vector<float>> out;
  for (int h = 0; h < rows; ++h) {
    std::vector<float> row;
    for (int j = 0; j < kShape.robot_dim; ++j) {
      const double y = chunk[static_cast<std::size_t>(h * kShape.dim + j)];
      row.push_back(static_cast<float>(y * (static_cast<double>(kStd[j]) + 1e-6) + kMean[j]));
    }
    out.push_back(std::move(row));
  }
  return out;
}

void ExpectRowsNear(const std::vector<float>& got, const std::vector<float>& want, const std::string& what) {
  ASSERT_EQ(got.size(), want.size()) << what;
  for (std::size_t i = 0; i < got.size(); ++i) {
    EXPECT_NEAR(got[i], want[i], 1e-5 * std::max(1.0f, std::fabs(want[i]))) << what << " [" << i << "]";
  }
}

class SidecarRecordingTest : public ::testing::Test {
 protected:
  void SetUp() override { StartServer({}); }

  void StartServer(const std::vector<std::string>& extra, const std::string& subdir = "") {
    std::string dir = dir_.path().string();
    if (!subdir.empty()) {
      dir += "/" + subdir;
      fs::create_directories(dir);
    }
    server_ = std::make_unique<server::testing::ServerProcess>(dir);
    ASSERT_TRUE(server_->Start(extra));
    client::ClientOptions o;
    o.endpoint = server_->endpoint();
    o.deadline = milliseconds(5000);
    auto admin = client::TraceBankClient::Create(o);
    ASSERT_TRUE(admin.ok()) << admin.status().ToString();
    admin_ = std::make_unique<client::TraceBankClient>(std::move(admin).value());
    ASSERT_TRUE(admin_->Health().ok()) << server::testing::ReadFile(server_->log());
    ASSERT_TRUE(sidecar_test::CreateBankOfThreeTraces(*admin_, "rec"));
  }

  SidecarConfig Config(const std::string& endpoint, milliseconds deadline = kRelaxed) const {
    SidecarConfig c;
    c.client.endpoint = endpoint;
    c.bank = "rec";
    c.task = "pick";
    c.deadline = deadline;
    c.session_deadline = milliseconds(deadline >= kRelaxed ? 1000 : 200);
    c.shape = kShape;
    c.record = true;
    c.normalization = guidance::NormalizationKind::kZScore;
    c.norm_stats.mean = kMean;
    c.norm_stats.std = kStd;
    return c;
  }

  static Sidecar Make(const SidecarConfig& c) {
    auto s = Sidecar::Create(c);
    EXPECT_TRUE(s.ok()) << s.status().ToString();
    return std::move(s).value();
  }

  // One query with the token of `step`; returns the chunk (normalized, as produced).
  std::vector<float> QueryOnce(Sidecar& sidecar, int step, int n_exec, const float* executed = nullptr,
                               QueryDiagnostics* diag_out = nullptr, testing::CallTiming* timing = nullptr) {
    const std::vector<float> token = Key(step);
    QueryInput in;
    in.token = token.data();
    in.token_size = token.size();
    in.n_exec = n_exec;
    in.executed_actions = executed;
    const std::vector<float> noise = Noise(static_cast<unsigned>(step));
    std::vector<float> chunk(kShape.size());
    QueryDiagnostics diag;
    Status s;
    const testing::CallTiming t = testing::TimeCall([&] {
      s = sidecar.Query(in, PointMass(0.1f * static_cast<float>(step % 7)), noise.data(), chunk.data(),
                        &diag);
    });
    EXPECT_TRUE(s.ok()) << s.ToString();
    if (diag_out != nullptr) *diag_out = diag;
    if (timing != nullptr) *timing = t;
    return chunk;
  }

  std::vector<v1::Episode> Episodes() {
    v1::ListEpisodesRequest req;
    req.set_bank("rec");
    auto r = admin_->ListEpisodes(req);
    EXPECT_TRUE(r.ok()) << r.status().ToString();
    std::vector<v1::Episode> out;
    if (r.ok()) out.assign(r->episodes().begin(), r->episodes().end());
    return out;
  }

  std::optional<v1::Episode> EpisodeById(std::int64_t id) {
    for (const v1::Episode& e : Episodes()) {
      if (e.episode_id() == id) return e;
    }
    return std::nullopt;
  }

  TempDir dir_;
  std::unique_ptr<server::testing::ServerProcess> server_;
  std::unique_ptr<client::TraceBankClient> admin_;
  DlSqlite sqlite_;
};

TEST_F(SidecarRecordingTest, EveryExecutedStepIsRecordedUnnormalizedAndKeyedByItsQuery) {
  ASSERT_TRUE(sqlite_.ok()) << "libsqlite3.so.0: " << dlerror();
  Sidecar sidecar = Make(Config(server_->endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::int64_t episode = sidecar.episode_id();
  ASSERT_NE(episode, 0);
  constexpr int kQueries = 6;
  constexpr int kExec = 5;
  std::vector<std::vector<float>> chunks;
  for (int k = 0; k < kQueries; ++k) {
    QueryDiagnostics diag;
    chunks.push_back(QueryOnce(sidecar, k, kExec, nullptr, &diag));
    EXPECT_TRUE(diag.guided) << UnguidedReasonName(diag.reason) << " " << diag.retrieval_status.ToString();
    EXPECT_EQ(sidecar.recorded_steps(), kExec * k) << "query " << k;
    EXPECT_EQ(sidecar.buffered_steps(), 0u) << "query " << k;
  }
  ASSERT_TRUE(sidecar.EndEpisode(3).ok());
  const std::int64_t total = kExec * (kQueries - 1) + 3;
  EXPECT_EQ(sidecar.recorded_steps(), total);
  EXPECT_EQ(sidecar.counters().steps_recorded, static_cast<std::uint64_t>(total));
  EXPECT_EQ(sidecar.counters().record_failures, 0u);
  EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u);
  EXPECT_EQ(sidecar.episode_id(), episode) << "the episode outlives its session";

  // What the server says.
  std::optional<v1::Episode> e = EpisodeById(episode);
  ASSERT_TRUE(e.has_value());
  EXPECT_EQ(e->length(), total);
  EXPECT_EQ(e->state(), v1::EPISODE_STATE_RECORDING);
  EXPECT_EQ(e->task(), "pick");
  EXPECT_EQ(e->collected_round(), 0);
  EXPECT_TRUE(e->unfinished()) << "its session is closed and no bit is set yet";
  EXPECT_EQ(Episodes().size(), 1u);

  // What it stored, step by step.
  const StoredSteps stored = sqlite_.ReadEpisode(server_->db(), episode);
  ASSERT_TRUE(stored.error.empty()) << stored.error;
  ASSERT_EQ(stored.steps.size(), static_cast<std::size_t>(total));
  for (std::size_t j = 0; j < stored.steps.size(); ++j) {
    EXPECT_EQ(stored.steps[j], static_cast<std::int64_t>(j));
    const int query = static_cast<int>(j) / kExec;  // the chunk (and token) the step came from
    const int row = static_cast<int>(j) % kExec;
    const std::string what = "step " + std::to_string(j) + " (query " + std::to_string(query) + ", row " +
                             std::to_string(row) + ")";
    EXPECT_EQ(stored.keys[j], Key(query)) << what;
    ExpectRowsNear(stored.actions[j], Unnormalized(chunks[static_cast<std::size_t>(query)], row + 1).back(),
                   what);
  }

  // Labeling: idempotent for the same bit, refused for the other.
  ASSERT_TRUE(sidecar.LabelEpisode(true, R"({"operator": "test"})").ok());
  e = EpisodeById(episode);
  ASSERT_TRUE(e.has_value());
  EXPECT_EQ(e->state(), v1::EPISODE_STATE_LABELED);
  EXPECT_TRUE(e->has_success());
  EXPECT_TRUE(e->success());
  EXPECT_EQ(e->metadata_json(), R"({"operator": "test"})");
  EXPECT_FALSE(e->unfinished());
  EXPECT_TRUE(sidecar.LabelEpisode(true).ok());
  EXPECT_EQ(sidecar.LabelEpisode(false).code(), StatusCode::kFailedPrecondition);
  EXPECT_TRUE(EpisodeById(episode)->success());

  // The next episode is a new one.
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  EXPECT_NE(sidecar.episode_id(), episode);
  EXPECT_NE(sidecar.episode_id(), 0);
  EXPECT_EQ(sidecar.recorded_steps(), 0);
  (void)QueryOnce(sidecar, 0, 0);
  (void)QueryOnce(sidecar, 1, 2);
  ASSERT_TRUE(sidecar.EndEpisode().ok());
  EXPECT_EQ(EpisodeById(sidecar.episode_id())->length(), 2);
  EXPECT_EQ(EpisodeById(episode)->length(), total) << "the old episode is untouched";
}

// Issue 25: a bad key (norm 2, a unit token of the wrong size) mid-episode was sent, refused
// by the bank, its chunk's rows recorded under it, refused again, and the recording
// abandoned (3 of 8 rows stored). Now the key check refuses it before anything is sent
// (invalid_input, not a miss), the query runs unguided, and its chunk's rows are recorded
// under the episode's last good key. EndEpisode with NaN executed actions changes nothing.
TEST_F(SidecarRecordingTest, ABadKeyMidEpisodeCostsNoExecutedStep) {
  ASSERT_TRUE(sqlite_.ok()) << "libsqlite3.so.0: " << dlerror();
  Sidecar sidecar = Make(Config(server_->endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::int64_t episode = sidecar.episode_id();
  ASSERT_NE(episode, 0);
  const std::vector<float> norm2 = {2.0f, 0.0f, 0.0f, 0.0f};
  const std::vector<float> short_unit = {0.6f, 0.8f, 0.0f};  // the bank's key_dim is 4
  std::vector<float> chunk(kShape.size());
  const std::vector<float> noise = Noise(7);
  for (int k = 0; k < 5; ++k) {
    const std::vector<float> good = Key(k);
    const std::vector<float>& token = k == 2 ? norm2 : k == 3 ? short_unit : good;
    QueryInput in;
    in.token = token.data();
    in.token_size = token.size();
    in.n_exec = k == 0 ? 0 : 2;
    QueryDiagnostics diag;
    ASSERT_TRUE(sidecar.Query(in, PointMass(0.1f), noise.data(), chunk.data(), &diag).ok());
    const bool bad = k == 2 || k == 3;
    EXPECT_EQ(diag.guided, !bad) << "query " << k << ": " << diag.retrieval_status.ToString();
    if (bad) {
      EXPECT_EQ(diag.reason, UnguidedReason::kInvalidInput) << "query " << k;
      EXPECT_EQ(diag.retrieval_status.code(), StatusCode::kInvalidArgument) << "query " << k;
    }
  }
  EXPECT_EQ(sidecar.counters().misses(), 0u) << "a bad key is not the bank's fault";
  EXPECT_EQ(sidecar.counters().count(UnguidedReason::kInvalidInput), 2u);
  std::vector<float> nan_rows(2 * static_cast<std::size_t>(kShape.robot_dim), 0.1f);
  nan_rows[3] = NAN;
  EXPECT_EQ(sidecar.EndEpisode(2, nan_rows.data()).code(), StatusCode::kInvalidArgument);
  EXPECT_NE(sidecar.session_id(), 0u) << "a refused EndEpisode leaves the episode open";
  ASSERT_TRUE(sidecar.EndEpisode(2).ok());
  EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u);
  EXPECT_EQ(sidecar.recorded_steps(), 10);
  const StoredSteps stored = sqlite_.ReadEpisode(server_->db(), episode);
  ASSERT_TRUE(stored.error.empty()) << stored.error;
  ASSERT_EQ(stored.steps.size(), 10u) << "every executed row is stored";
  // Rows of chunks 0, 1 are keyed by their queries; those of the refused queries 2 and 3 by
  // the last good key, query 1's; those of chunk 4 by query 4.
  const int key_of_chunk[] = {0, 1, 1, 1, 4};
  for (std::size_t j = 0; j < stored.steps.size(); ++j) {
    EXPECT_EQ(stored.keys[j], Key(key_of_chunk[j / 2])) << "step " << j;
  }
  EXPECT_TRUE(sidecar.LabelEpisode(true).ok());
}

// BeginEpisode(task, /*open_session=*/false) waits on nothing; the first query opens the
// session inside its own budget, also when it retrieves nothing (k_pos = k_neg = 0, an
// unguided A/B arm), so the recording streams as with an eagerly opened session.
TEST_F(SidecarRecordingTest, AnEpisodeBegunWithoutOpeningRecordsFromItsFirstQuery) {
  for (bool disabled : {false, true}) {
    SCOPED_TRACE(disabled ? "no retrieval" : "retrieval");
    SidecarConfig c = Config(server_->endpoint());
    if (disabled) c.guidance.k_pos = c.guidance.k_neg = 0;
    Sidecar sidecar = Make(c);
    const auto t0 = Clock::now();
    ASSERT_TRUE(sidecar.BeginEpisode("pick", /*open_session=*/false).ok());
    EXPECT_LT(Clock::now() - t0, milliseconds(5)) << "nothing waits on the bank";
    EXPECT_EQ(sidecar.session_id(), 0u);
    (void)QueryOnce(sidecar, 0, 0);
    EXPECT_NE(sidecar.session_id(), 0u);
    EXPECT_NE(sidecar.episode_id(), 0);
    (void)QueryOnce(sidecar, 1, 3);
    EXPECT_EQ(sidecar.recorded_steps(), 3) << "recorded inside the query, not at the end";
    ASSERT_TRUE(sidecar.EndEpisode(2).ok());
    EXPECT_EQ(EpisodeById(sidecar.episode_id())->length(), 5);
  }
}

TEST_F(SidecarRecordingTest, ExecutedActionsAreRecordedExactlyAsTheRobotReportsThem) {
  ASSERT_TRUE(sqlite_.ok());
  Sidecar sidecar = Make(Config(server_->endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  auto rows = [](int n, float base) {
    std::vector<float> v;
    for (int i = 0; i < n * kShape.robot_dim; ++i) v.push_back(base + 0.125f * static_cast<float>(i));
    return v;
  };
  const std::vector<float> e1 = rows(5, 3.0f), e2 = rows(12, -7.0f), e3 = rows(2, 40.0f);
  (void)QueryOnce(sidecar, 0, 0);
  (void)QueryOnce(sidecar, 1, 5, e1.data());
  (void)QueryOnce(sidecar, 2, 12, e2.data());  // more than the chunk's H: the robot says so
  EXPECT_EQ(sidecar.recorded_steps(), 17);
  ASSERT_TRUE(sidecar.EndEpisode(2, e3.data()).ok());
  EXPECT_EQ(sidecar.recorded_steps(), 19);
  const StoredSteps stored = sqlite_.ReadEpisode(server_->db(), sidecar.episode_id());
  ASSERT_TRUE(stored.error.empty()) << stored.error;
  ASSERT_EQ(stored.actions.size(), 19u);
  std::vector<float> all = e1;
  all.insert(all.end(), e2.begin(), e2.end());
  all.insert(all.end(), e3.begin(), e3.end());
  for (std::size_t j = 0; j < 19; ++j) {
    const std::vector<float> want(all.begin() + static_cast<std::ptrdiff_t>(j * kShape.robot_dim),
                                  all.begin() + static_cast<std::ptrdiff_t>((j + 1) * kShape.robot_dim));
    EXPECT_EQ(stored.actions[j], want) << "step " << j;
    EXPECT_EQ(stored.keys[j], Key(j < 5 ? 0 : j < 17 ? 1 : 2)) << "step " << j;
  }
  EXPECT_EQ(EpisodeById(sidecar.episode_id())->length(), 19);
  for (const auto& g : stored.gripper) EXPECT_FALSE(g.has_value()) << "no gripper_column: no gripper values";
}

TEST_F(SidecarRecordingTest, AGripperColumnIsRecordedAsEachStepsGripperValue) {
  ASSERT_TRUE(sqlite_.ok());
  SidecarConfig config = Config(server_->endpoint());
  config.gripper_column = kShape.robot_dim - 1;
  Sidecar sidecar = Make(config);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  for (int k = 0; k < 4; ++k) (void)QueryOnce(sidecar, k, k == 0 ? 0 : 5);
  ASSERT_TRUE(sidecar.EndEpisode(3).ok());
  const StoredSteps stored = sqlite_.ReadEpisode(server_->db(), sidecar.episode_id());
  ASSERT_TRUE(stored.error.empty()) << stored.error;
  ASSERT_EQ(stored.actions.size(), 18u);
  for (std::size_t j = 0; j < stored.actions.size(); ++j) {
    ASSERT_TRUE(stored.gripper[j].has_value()) << "step " << j;
    EXPECT_EQ(static_cast<float>(*stored.gripper[j]), stored.actions[j][static_cast<std::size_t>(config.gripper_column)])
        << "step " << j;
  }
  config.gripper_column = kShape.robot_dim;
  EXPECT_EQ(config.Validate().code(), StatusCode::kInvalidArgument);
}

TEST_F(SidecarRecordingTest, WithoutABankQueriesKeepTheirDeadlineAndStepsStayBuffered) {
  Sidecar sidecar = Make(Config(testing::UnusedEndpoint(), kDeadline));
  EXPECT_EQ(sidecar.BeginEpisode().code(), StatusCode::kUnavailable);
  testing::WorstOver worst{kDeadline};
  int late = 0;
  for (int k = 0; k < 6; ++k) {
    QueryDiagnostics diag;
    testing::CallTiming t;
    (void)QueryOnce(sidecar, k, 5, nullptr, &diag, &t);
    worst.Add(t);
    late += t.charged() > kDeadline + kSlack ? 1 : 0;  // one scheduling hiccup is tolerated (sidecar_test.cc)
    EXPECT_LE(t.charged(), 2 * kDeadline + kSlack) << "query " << k << ": " << t.ToString();
    EXPECT_FALSE(diag.guided);
    EXPECT_TRUE(IsMiss(diag.reason)) << UnguidedReasonName(diag.reason);
    EXPECT_EQ(sidecar.buffered_steps(), static_cast<std::size_t>(5 * k)) << "query " << k;
    EXPECT_EQ(sidecar.recorded_steps(), 0);
  }
  worst.Print("bank absent");
  EXPECT_LE(late, 1) << "queries later than the deadline + slack";
  EXPECT_EQ(sidecar.episode_id(), 0);
  EXPECT_EQ(sidecar.counters().steps_recorded, 0u);
  const auto t0 = Clock::now();
  EXPECT_FALSE(sidecar.EndEpisode(2).ok()) << "the steps could not be delivered";
  EXPECT_LE(Clock::now() - t0, 2 * sidecar.config().session_deadline + milliseconds(50));
  EXPECT_EQ(sidecar.recorded_steps(), 0);
}

TEST_F(SidecarRecordingTest, AKilledBankLeavesStepsBufferedAndCountsTheFailedFlush) {
  Sidecar sidecar = Make(Config(server_->endpoint(), kDeadline));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::int64_t episode = sidecar.episode_id();
  ASSERT_NE(episode, 0);
  for (int k = 0; k < 3; ++k) (void)QueryOnce(sidecar, k, 5);
  // A loaded machine may push a flush to the next query; nothing is lost either way.
  EXPECT_EQ(sidecar.recorded_steps() + static_cast<std::int64_t>(sidecar.buffered_steps()), 10);
  const std::int64_t recorded = sidecar.recorded_steps();
  const std::size_t buffered = sidecar.buffered_steps();

  ASSERT_EQ(server_->Stop(SIGKILL), 128 + SIGKILL);
  testing::WorstOver worst{kDeadline};
  int late = 0;
  for (int k = 3; k < 7; ++k) {
    QueryDiagnostics diag;
    testing::CallTiming t;
    (void)QueryOnce(sidecar, k, 5, nullptr, &diag, &t);
    worst.Add(t);
    late += t.charged() > kDeadline + kSlack ? 1 : 0;  // one scheduling hiccup is tolerated (sidecar_test.cc)
    EXPECT_LE(t.charged(), 2 * kDeadline + kSlack) << "query " << k << ": " << t.ToString();
    EXPECT_FALSE(diag.guided);
    EXPECT_EQ(sidecar.recorded_steps(), recorded);
    EXPECT_EQ(sidecar.buffered_steps(), buffered + static_cast<std::size_t>(5 * (k - 2))) << "query " << k;
  }
  worst.Print("bank killed");
  EXPECT_LE(late, 1) << "queries later than the deadline + slack";
  const std::uint64_t failures_before = sidecar.counters().record_failures;
  EXPECT_FALSE(sidecar.EndEpisode(1).ok());
  EXPECT_GT(sidecar.counters().record_failures, failures_before) << "the final flush failed and is counted";
  EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u) << "an unreachable bank is no reason to give up";
  EXPECT_EQ(sidecar.recorded_steps(), recorded);
  std::printf("record failures: %llu (steps buffered %zu)\n",
              static_cast<unsigned long long>(sidecar.counters().record_failures), sidecar.buffered_steps());
  // What the bank had confirmed is durable in its file.
  if (sqlite_.ok()) {
    const StoredSteps stored = sqlite_.ReadEpisode(server_->db(), episode);
    ASSERT_TRUE(stored.error.empty()) << stored.error;
    EXPECT_EQ(static_cast<std::int64_t>(stored.steps.size()), recorded);
  }
}

// A proxy in front of the real server that forwards every request, but drops the replies
// to the first RecordSteps call (to every attempt the client makes within its deadline)
// after forwarding them: the server has stored the steps, the sidecar never heard so, as
// when a slow commit answers after the query's deadline. The sidecar's next flush repeats
// those steps together with the new ones.
TEST_F(SidecarRecordingTest, ALostRecordStepsReplyLosesNoStep) {
  client::ClientOptions o;
  o.endpoint = server_->endpoint();
  o.deadline = milliseconds(3000);
  auto forward = client::TraceBankClient::Create(o);
  ASSERT_TRUE(forward.ok());
  auto upstream = std::make_shared<client::TraceBankClient>(std::move(forward).value());
  auto first_payload = std::make_shared<std::string>();
  auto dropped = std::make_shared<int>(0);
  testing::FakeServer proxy([upstream, first_payload, dropped](const v1::RequestEnvelope& req, int) {
    auto reply = upstream->Call(req.method(), req.payload(), /*idempotent=*/false);
    if (!reply.ok())
      return testing::ErrorReply(req, proto::ToWire(reply.status().code()), reply.status().message());
    if (req.method().ends_with("/RecordSteps")) {
      if (first_payload->empty()) *first_payload = req.payload();
      if (req.payload() == *first_payload) {
        ++*dropped;
        return testing::Drop();
      }
    }
    testing::FakeAction a;
    auto& env = a.replies.emplace_back();
    env.set_request_id(req.request_id());
    env.set_code(v1::OK);
    env.set_payload(*reply);
    return a;
  });
  SidecarConfig c = Config(proxy.endpoint(), milliseconds(300));
  Sidecar sidecar = Make(c);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::int64_t episode = sidecar.episode_id();
  ASSERT_NE(episode, 0);
  for (int k = 0; k < 5; ++k) (void)QueryOnce(sidecar, k, 5);
  EXPECT_TRUE(sidecar.EndEpisode().ok());
  EXPECT_GE(*dropped, 1);
  EXPECT_GE(sidecar.counters().record_failures, 1u) << "the lost replies make a failed call";
  std::optional<v1::Episode> e = EpisodeById(episode);
  ASSERT_TRUE(e.has_value());
  EXPECT_EQ(e->length(), 20) << "4 queries x 5 executed steps were executed and must all be in the episode";
  EXPECT_EQ(sidecar.recorded_steps(), 20);
  EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u) << "a retried range must not abandon the recording";
}

// A session that expires mid-episode is reopened by the next query and recording goes on
// into the same episode. The rollout began at round 0 (its episode is collected under 0),
// so after the reopen it must still see round 0, not a round stacked in the meantime.
TEST_F(SidecarRecordingTest, AReopenedSessionKeepsItsEpisodeAndItsRound) {
  server_->Kill();
  StartServer({"--session-ttl-s", "1"}, "ttl");
  Sidecar sidecar = Make(Config(server_->endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::int64_t episode = sidecar.episode_id();
  QueryDiagnostics diag;
  (void)QueryOnce(sidecar, 0, 0, nullptr, &diag);
  EXPECT_EQ(diag.round, 0);
  (void)QueryOnce(sidecar, 1, 5, nullptr, &diag);
  EXPECT_EQ(sidecar.recorded_steps(), 5);

  // Another rollout of round 0, labeled, and round 1 stacked from it.
  v1::OpenSessionRequest open;
  open.set_bank("rec");
  open.set_task("pick");
  open.set_record(true);
  auto other = admin_->OpenSession(open);
  ASSERT_TRUE(other.ok()) << other.status().ToString();
  v1::RecordStepsRequest rec;
  rec.set_episode_id(other->episode_id());
  std::vector<float> keys, actions;
  for (int s = 0; s < 30; ++s) {
    const auto k = Key(s);
    keys.insert(keys.end(), k.begin(), k.end());
    for (int j = 0; j < kShape.robot_dim; ++j) actions.push_back(1.0f + 0.01f * static_cast<float>(s));
  }
  proto::EncodeTensor(keys, {30, kKeyDim}, rec.mutable_keys());
  proto::EncodeTensor(actions, {30, kShape.robot_dim}, rec.mutable_actions());
  ASSERT_TRUE(admin_->RecordSteps(rec).ok());
  v1::FinishEpisodeRequest fin;
  fin.set_episode_id(other->episode_id());
  fin.set_success(true);
  ASSERT_TRUE(admin_->FinishEpisode(fin).ok());
  v1::StackRoundRequest stack;
  stack.set_bank("rec");
  stack.set_rule(v1::ADMISSION_RULE_JOINT);
  auto stacked = admin_->StackRound(stack);
  ASSERT_TRUE(stacked.ok()) << stacked.status().ToString();
  ASSERT_EQ(stacked->round(), 1);
  ASSERT_TRUE(stacked->committed());

  // The sidecar's session expires (idle for longer than the server's TTL).
  std::this_thread::sleep_for(milliseconds(2200));
  int lost = 0;
  for (int k = 2; k < 6; ++k) {
    (void)QueryOnce(sidecar, k, 5, nullptr, &diag);
    lost += diag.reason == UnguidedReason::kSessionLost;
    if (diag.round >= 0) {
      EXPECT_EQ(diag.round, 0) << "query " << k << ": the rollout of round 0 saw round " << diag.round;
    }
  }
  EXPECT_EQ(lost, 1);
  EXPECT_EQ(sidecar.episode_id(), episode);
  EXPECT_EQ(sidecar.recorded_steps(), 25);
  std::optional<v1::Episode> e = EpisodeById(episode);
  ASSERT_TRUE(e.has_value());
  EXPECT_EQ(e->length(), 25);
  EXPECT_FALSE(e->unfinished()) << "the sidecar is still recording it through its reopened session";
  ASSERT_TRUE(sidecar.EndEpisode().ok());
  EXPECT_EQ(Episodes().size(), 2u) << "no second episode was started by the reopen";
}

// A fleet: two replicas on one PostgreSQL store, the sidecar configured with both
// ("A,B"). Its replica is SIGKILLed mid-episode: the sidecar's next queries move to the
// other one, reopen the session there with the episode (resume), and every executed step
// is recorded once; the episode ends whole on the survivor.
TEST_F(SidecarRecordingTest, ARobotWhoseReplicaDiesGoesOnWithItsEpisodeOnTheOther) {
  server_->Kill();
  std::string error;
  auto pg = process::TemporaryPostgres::Start(error);
  ASSERT_NE(pg, nullptr) << error;
  const std::string url = pg->FreshStoreUrl();
  fs::create_directories(dir_.path() / "a");
  fs::create_directories(dir_.path() / "b");
  server::testing::ServerProcess a((dir_.path() / "a").string()), b((dir_.path() / "b").string());
  a.set_store(url);
  b.set_store(url);
  ASSERT_TRUE(a.Start({"--store-sync-ms", "500"}));
  ASSERT_TRUE(b.Start({"--store-sync-ms", "500"}));
  {
    client::ClientOptions o;
    o.endpoint = a.endpoint();
    o.deadline = milliseconds(5000);
    auto admin = client::TraceBankClient::Create(o);
    ASSERT_TRUE(admin.ok());
    ASSERT_TRUE(sidecar_test::CreateBankOfThreeTraces(*admin, "rec"));
  }
  SidecarConfig config = Config(a.endpoint() + "," + b.endpoint());
  config.client.heartbeat_interval = milliseconds(50);
  Sidecar sidecar = Make(config);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::int64_t episode = sidecar.episode_id();
  ASSERT_GT(episode, 0);
  QueryDiagnostics diag;
  (void)QueryOnce(sidecar, 0, 0, nullptr, &diag);
  for (int k = 1; k <= 3; ++k) (void)QueryOnce(sidecar, k, 5, nullptr, &diag);
  EXPECT_EQ(sidecar.recorded_steps(), 15);
  a.Kill();
  int unguided = 0;
  for (int k = 4; k <= 12; ++k) {
    std::this_thread::sleep_for(milliseconds(100));  // a robot at 10 Hz (the breaker probes every 50 ms)
    (void)QueryOnce(sidecar, k, 5, nullptr, &diag);
    unguided += diag.reason != UnguidedReason::kNone;
  }
  std::printf("failover: %d of 9 queries unguided after the replica died\n", unguided);
  EXPECT_LE(unguided, 4) << "the gap is a few queries (the miss, a breaker probe), not the rest of the episode";
  EXPECT_EQ(sidecar.counters().sessions_moved, 1u) << "reopened on the survivor as soon as the client moved";
  EXPECT_EQ(sidecar.counters().unguided[static_cast<int>(UnguidedReason::kSessionLost)], 0u)
      << "no query lost to NOT_FOUND on the new replica";
  EXPECT_EQ(diag.reason, UnguidedReason::kNone) << "guided again on the survivor";
  EXPECT_EQ(sidecar.episode_id(), episode);
  EXPECT_EQ(sidecar.recorded_steps(), 60) << "every executed step recorded once";
  ASSERT_TRUE(sidecar.EndEpisode().ok());
  // On the survivor (and so in the database): one episode, whole, not truncated.
  client::ClientOptions o;
  o.endpoint = b.endpoint();
  o.deadline = milliseconds(5000);
  auto survivor = client::TraceBankClient::Create(o);
  ASSERT_TRUE(survivor.ok());
  v1::ListEpisodesRequest list;
  list.set_bank("rec");
  auto listed = survivor->ListEpisodes(list);
  ASSERT_TRUE(listed.ok()) << listed.status().ToString();
  ASSERT_EQ(listed->episodes_size(), 1);
  EXPECT_EQ(listed->episodes(0).episode_id(), episode);
  EXPECT_EQ(listed->episodes(0).length(), 60);
  EXPECT_FALSE(listed->episodes(0).truncated());
}

// A T-input head (SPEC §8: states at frame offsets [-20, -10, 0]) as a safetensors file
// written by hand: u64 header length, JSON header, little-endian F32 data.
std::string WriteHead(const std::string& path, int state_dim, int hidden, int out, bool t_input = true) {
  const int in = (t_input ? 3 : 1) * state_dim;
  std::mt19937 rng(17);
  std::normal_distribution<float> n(0.0f, 0.5f);
  const std::vector<std::pair<std::string, std::vector<int>>> tensors = {
      {"fc1.weight", {hidden, in}}, {"fc1.bias", {hidden}},        {"fc2.weight", {hidden, hidden}},
      {"fc2.bias", {hidden}},       {"fc3.weight", {out, hidden}}, {"fc3.bias", {out}}};
  std::string header = "{", data;
  for (const auto& [name, shape] : tensors) {
    std::size_t count = 1;
    for (int d : shape) count *= static_cast<std::size_t>(d);
    const std::size_t begin = data.size();
    for (std::size_t i = 0; i < count; ++i) {
      const float v = n(rng);
      data.append(reinterpret_cast<const char*>(&v), sizeof(v));
    }
    std::string dims;
    for (std::size_t i = 0; i < shape.size(); ++i) dims += (i ? "," : "") + std::to_string(shape[i]);
    header += "\"" + name + "\":{\"dtype\":\"F32\",\"shape\":[" + dims + "],\"data_offsets\":[" +
              std::to_string(begin) + "," + std::to_string(data.size()) + "]},";
  }
  header += std::string(R"("__metadata__":{"traceflow.arch":"mlp3",)") +
            (t_input ? R"("traceflow.input":"T","traceflow.frame_offsets":"[-20,-10,0]",)" : R"("traceflow.input":"S",)") +
            R"("traceflow.state_dim":")" + std::to_string(state_dim) + "\"}}";
  std::string bytes(8, '\0');
  const std::uint64_t len = header.size();
  std::memcpy(bytes.data(), &len, sizeof(len));
  bytes += header + data;
  std::FILE* f = std::fopen(path.c_str(), "wb");
  EXPECT_NE(f, nullptr);
  if (f != nullptr) {
    std::fwrite(bytes.data(), 1, bytes.size(), f);
    std::fclose(f);
  }
  return path;
}

// With a T-input head a session sends one state per query (the bank keeps the frame
// history); the sidecar records those queries' steps like any others.
TEST_F(SidecarRecordingTest, QueriesWithOneStateOfATInputHeadAreRecorded) {
  constexpr int kState = 2;
  const std::string head = WriteHead(dir_.File("t_head.safetensors"), kState, 5, kKeyDim);
  v1::CreateBankRequest create;
  create.set_name("thead");
  create.set_action_dim(static_cast<std::uint32_t>(kShape.robot_dim));
  create.set_anchor_stride(5);
  create.set_head_path(head);
  auto created = admin_->CreateBank(create);
  ASSERT_TRUE(created.ok()) << created.status().ToString();
  ASSERT_EQ(created->bank().head_input_dim(), 3 * kState);
  v1::ImportTracesRequest import;
  import.set_bank("thead");
  v1::Trace* t = import.add_traces();
  t->set_task("pick");
  t->set_success(true);
  std::vector<float> inputs, actions;
  for (int s = 0; s < 30; ++s) {
    for (int c = 0; c < 3 * kState; ++c)
      inputs.push_back(0.1f * static_cast<float>(s) + 0.2f * static_cast<float>(c));
    for (int j = 0; j < kShape.robot_dim; ++j) actions.push_back(0.05f * static_cast<float>(s));
  }
  proto::EncodeTensor(inputs, {30, 3 * kState}, t->mutable_head_inputs());
  proto::EncodeTensor(actions, {30, kShape.robot_dim}, t->mutable_actions());
  auto imported = admin_->ImportTraces(import);
  ASSERT_TRUE(imported.ok()) << imported.status().ToString();

  SidecarConfig c = Config(server_->endpoint());
  c.bank = "thead";
  Sidecar sidecar = Make(c);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::int64_t episode = sidecar.episode_id();
  ASSERT_NE(episode, 0);
  for (int k = 0; k < 4; ++k) {
    const std::vector<float> state = {0.3f * static_cast<float>(k), -0.1f * static_cast<float>(k)};
    QueryInput in;
    in.head_input = state.data();
    in.head_input_size = state.size();
    in.n_exec = 5;
    const std::vector<float> noise = Noise(static_cast<unsigned>(k));
    std::vector<float> chunk(kShape.size());
    QueryDiagnostics diag;
    ASSERT_TRUE(sidecar.Query(in, PointMass(0.2f), noise.data(), chunk.data(), &diag).ok());
    EXPECT_NE(diag.reason, UnguidedReason::kBankError)
        << "query " << k
        << ": one state per query is how a session uses a T head: " << diag.retrieval_status.ToString();
  }
  EXPECT_TRUE(sidecar.EndEpisode(2).ok());
  EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u);
  EXPECT_EQ(sidecar.recorded_steps(), 3 * 5 + 2);
  v1::ListEpisodesRequest req;
  req.set_bank("thead");
  auto listed = admin_->ListEpisodes(req);
  ASSERT_TRUE(listed.ok());
  ASSERT_EQ(listed->episodes_size(), 1);
  EXPECT_EQ(listed->episodes(0).length(), 3 * 5 + 2) << "steps of one-state queries were not recorded";
}

// Head inputs (the head's full input) key every step of an episode the same way, whether
// the bank answered the query or not: a query that misses its deadline in the middle of an
// episode must not make the bank refuse the episode (it stores head inputs on every step
// or none) and the sidecar abandon it.
TEST_F(SidecarRecordingTest, AMissedQueryWithHeadInputsLosesNoStep) {
  constexpr int kState = 3;
  const std::string head = WriteHead(dir_.File("s_head.safetensors"), kState, 5, kKeyDim, /*t_input=*/false);
  v1::CreateBankRequest create;
  create.set_name("shead");
  create.set_action_dim(static_cast<std::uint32_t>(kShape.robot_dim));
  create.set_head_path(head);
  ASSERT_TRUE(admin_->CreateBank(create).ok());
  v1::ImportTracesRequest import;
  import.set_bank("shead");
  v1::Trace* t = import.add_traces();
  t->set_task("pick");
  t->set_success(true);
  std::vector<float> inputs, actions;
  for (int s = 0; s < 30; ++s) {
    for (int c = 0; c < kState; ++c) inputs.push_back(0.1f * static_cast<float>(s) - 0.3f * static_cast<float>(c));
    for (int j = 0; j < kShape.robot_dim; ++j) actions.push_back(0.05f * static_cast<float>(s));
  }
  proto::EncodeTensor(inputs, {30, kState}, t->mutable_head_inputs());
  proto::EncodeTensor(actions, {30, kShape.robot_dim}, t->mutable_actions());
  ASSERT_TRUE(admin_->ImportTraces(import).ok());

  SidecarConfig c = Config(server_->endpoint(), milliseconds(60));
  c.bank = "shead";
  c.session_deadline = milliseconds(2000);
  Sidecar sidecar = Make(c);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::int64_t episode = sidecar.episode_id();
  int missed = 0;
  for (int k = 0; k < 5; ++k) {
    if (k == 2) {
      ASSERT_TRUE(server::testing::FreezeProcess(server_->pid()));
    }
    const std::vector<float> state = {0.2f * static_cast<float>(k), 0.1f, -0.1f * static_cast<float>(k)};
    QueryInput in;
    in.head_input = state.data();
    in.head_input_size = state.size();
    in.n_exec = k == 0 ? 0 : 5;
    const std::vector<float> noise = Noise(static_cast<unsigned>(k));
    std::vector<float> chunk(kShape.size());
    QueryDiagnostics diag;
    ASSERT_TRUE(sidecar.Query(in, PointMass(0.2f), noise.data(), chunk.data(), &diag).ok());
    if (k == 2) {
      missed += diag.guided ? 0 : 1;
      ASSERT_EQ(kill(server_->pid(), SIGCONT), 0);
      std::this_thread::sleep_for(milliseconds(50));
    }
  }
  EXPECT_EQ(missed, 1) << "the stopped bank answered";
  ASSERT_TRUE(sidecar.EndEpisode(2).ok());
  EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u);
  EXPECT_EQ(sidecar.recorded_steps(), 4 * 5 + 2);
  v1::ListEpisodesRequest req;
  req.set_bank("shead");
  auto listed = admin_->ListEpisodes(req);
  ASSERT_TRUE(listed.ok());
  ASSERT_EQ(listed->episodes_size(), 1);
  EXPECT_EQ(listed->episodes(0).episode_id(), episode);
  EXPECT_EQ(listed->episodes(0).length(), 4 * 5 + 2) << "steps around the missed query were lost";
}

#else

TEST(SidecarRecordingTest, NeedsTheServer) { GTEST_SKIP() << "tracebank-server is not built"; }

#endif

}  // namespace
}  // namespace traceflow::sidecar
