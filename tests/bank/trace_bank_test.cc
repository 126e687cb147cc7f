// Tests of the TraceBank facade: import → retrieve through the store-backed engine, equal to
// the gate and tracker driven directly in the test; persistence across reopen; sessions,
// rounds, scopes, token and head checks.
#include "tests/support/random_head.h"
#include "bank/trace_bank.h"

#include <unistd.h>

#include <chrono>
#include <cmath>
#include <filesystem>
#include <limits>
#include <map>
#include <random>
#include <thread>

#include <gtest/gtest.h>

#include "bank/safetensors.h"
#include "tests/support/random_traces.h"
#include "tests/support/temp_dir.h"

namespace traceflow::bank {
namespace {

namespace fs = std::filesystem;

constexpr int kKeyDim = 16;
constexpr int kActionDim = 3;

using testing_support::UnitVector;

TraceData RandomTrace(std::mt19937& rng, const std::string& task, Outcome outcome, int length) {
  return testing_support::RandomTrace(rng, task, outcome, length, kKeyDim, kActionDim);
}

class TraceBankTest : public ::testing::Test {
 protected:
  void SetUp() override {
    db_ = (dir_ / "bank.db").string();
  }

  std::unique_ptr<TraceBank> OpenBank(TraceBankOptions options = {}) {
    auto bank = TraceBank::Open(db_, options);
    EXPECT_TRUE(bank.ok()) << bank.status().ToString();
    return bank.ok() ? std::move(bank).value() : nullptr;
  }

  static BankInfo Info(const std::string& name = "b") {
    BankInfo info;
    info.name = name;
    info.key_dim = kKeyDim;
    info.action_dim = kActionDim;
    info.anchor_stride = 5;
    return info;
  }

  // Imports a mix of tasks and outcomes; returns the traces in id order.
  std::map<std::int64_t, TraceData> ImportMix(TraceBank& bank, std::mt19937& rng, int n) {
    std::vector<TraceData> traces;
    std::uniform_int_distribution<int> len(8, 40);
    for (int i = 0; i < n; ++i) {
      traces.push_back(RandomTrace(rng, i % 3 == 0 ? "place" : "pick", i % 4 == 1 ? Outcome::kFailure : Outcome::kSuccess,
                                   len(rng)));
    }
    auto ids = bank.ImportTraces("b", traces);
    EXPECT_TRUE(ids.ok()) << ids.status().ToString();
    std::map<std::int64_t, TraceData> out;
    for (std::size_t i = 0; ids.ok() && i < ids->size(); ++i) out[(*ids)[i]] = traces[i];
    return out;
  }

  traceflow::testing::TempDir tmp_;
  fs::path dir_ = tmp_.path();
  std::string db_;
};

// The engine driven directly: a gate built from the imported data and a provider over it.
class DirectEngine : public TraceProvider {
 public:
  DirectEngine(const std::map<std::int64_t, TraceData>& traces, const std::map<std::string, std::int64_t>& task_ids)
      : gate_(kKeyDim) {
    for (const auto& [id, t] : traces) {
      TraceSteps s;
      s.trace_id = id;
      s.length = static_cast<std::int32_t>(t.length);
      s.key_dim = kKeyDim;
      s.keys = t.keys.data();
      progress_[id].resize(t.length);
      for (int j = 0; j < t.length; ++j) {
        progress_[id][j] = t.length == 1 ? 0.0f : static_cast<float>(static_cast<double>(j) / (t.length - 1));
      }
      s.progress = progress_[id].data();
      s.action_dim = kActionDim;
      s.actions = t.actions.data();
      steps_[id] = s;
      for (int j = 0; j < t.length; j += 5) {
        AnchorRef ref{id, j, progress_[id][j], task_ids.at(t.task), 0};
        EXPECT_TRUE(gate_.Append(t.outcome, &t.keys[static_cast<std::size_t>(j) * kKeyDim], kKeyDim, ref).ok());
      }
    }
  }
  const TraceSteps* Find(std::int64_t id) const override {
    auto it = steps_.find(id);
    return it == steps_.end() ? nullptr : &it->second;
  }
  const SimilarityGate& gate() const { return gate_; }

 private:
  SimilarityGate gate_;
  std::map<std::int64_t, TraceSteps> steps_;
  std::map<std::int64_t, std::vector<float>> progress_;
};

void ExpectSameWindows(const std::vector<RetrievedWindow>& a, const std::vector<RetrievedWindow>& b) {
  ASSERT_EQ(a.size(), b.size());
  for (std::size_t i = 0; i < a.size(); ++i) {
    EXPECT_EQ(a[i].trace_id, b[i].trace_id) << i;
    EXPECT_EQ(a[i].anchor_step, b[i].anchor_step) << i;
    EXPECT_EQ(a[i].start_step, b[i].start_step) << i;
    EXPECT_FLOAT_EQ(a[i].similarity, b[i].similarity) << i;
    EXPECT_EQ(a[i].window, b[i].window) << i;
  }
}

TEST_F(TraceBankTest, SessionRetrievalEqualsTheEngineDrivenDirectlyAndSurvivesReopen) {
  std::mt19937 rng(1);
  std::map<std::int64_t, TraceData> traces;
  std::vector<std::vector<float>> queries;
  std::vector<SessionRetrieval> first;
  {
    auto bank = OpenBank();
    ASSERT_TRUE(bank->CreateBank(Info()).ok());
    traces = ImportMix(*bank, rng, 30);
    ASSERT_EQ(traces.size(), 30u);
    std::map<std::string, std::int64_t> task_ids = {{"pick", *bank->store().TaskId("pick")},
                                                    {"place", *bank->store().TaskId("place")}};
    DirectEngine direct(traces, task_ids);
    ProgressTracker direct_session;
    auto session = bank->OpenSession("b", "pick");
    ASSERT_TRUE(session.ok());
    const std::vector<std::int64_t> pick = {task_ids["pick"]};
    // Queries near a stored trajectory, so that cursors advance along it.
    const TraceData& guide = traces.begin()->second;
    for (int q = 0; q < 6; ++q) {
      std::vector<float> z(guide.keys.begin() + std::min<int>(q * 5, guide.length - 1) * kKeyDim,
                           guide.keys.begin() + (std::min<int>(q * 5, guide.length - 1) + 1) * kKeyDim);
      queries.push_back(z);
      RetrieveRequest r;
      r.session_id = session->session_id;
      r.token = z;
      r.n_exec = q == 0 ? 0 : 5;
      r.k_pos = 4;
      r.k_neg = 3;
      r.horizon = 6;
      auto got = bank->Retrieve(r);
      ASSERT_TRUE(got.ok()) << got.status().ToString();
      RetrievalParams params;
      params.k_pos = 4;
      params.k_neg = 3;
      params.horizon = 6;
      params.filter.task_ids = pick;
      params.filter.as_of_round = 0;
      auto want = RetrieveForSession(direct.gate(), direct, &direct_session, z.data(), kKeyDim, r.n_exec, params);
      ASSERT_TRUE(want.ok());
      ExpectSameWindows(got->windows.success, want->success);
      ExpectSameWindows(got->windows.failure, want->failure);
      EXPECT_EQ(got->windows.progress, want->progress);
      EXPECT_EQ(got->action_dim, kActionDim);
      for (const RetrievedWindow& w : got->windows.success) {
        EXPECT_NE(traces.at(w.trace_id).task, "place");
        EXPECT_EQ(traces.at(w.trace_id).outcome, Outcome::kSuccess);
      }
      for (const RetrievedWindow& w : got->windows.failure) EXPECT_EQ(traces.at(w.trace_id).outcome, Outcome::kFailure);
      first.push_back(got->windows);
    }
    auto info = bank->GetSession(session->session_id);
    ASSERT_TRUE(info.ok());
    EXPECT_EQ(info->queries, 6);
    EXPECT_GT(info->tracked_traces, 0u);
  }
  // After reopening, the same queries in a fresh session give the same answers.
  auto bank = OpenBank();
  auto session = bank->OpenSession("b", "pick");
  ASSERT_TRUE(session.ok());
  for (std::size_t q = 0; q < queries.size(); ++q) {
    RetrieveRequest r;
    r.session_id = session->session_id;
    r.token = queries[q];
    r.n_exec = q == 0 ? 0 : 5;
    r.k_pos = 4;
    r.k_neg = 3;
    r.horizon = 6;
    auto got = bank->Retrieve(r);
    ASSERT_TRUE(got.ok());
    ExpectSameWindows(got->windows.success, first[q].success);
    ExpectSameWindows(got->windows.failure, first[q].failure);
  }
}

TEST_F(TraceBankTest, CombinedConcurrentRetrievesEqualSequentialOnes) {
  // Eight robots follow eight stored traces; run one by one without combining, then all at
  // once through a combiner with one slot (so their searches queue and share passes): every
  // reply must be the same.
  constexpr int kRobots = 8;
  constexpr int kQueries = 6;
  std::mt19937 rng(3);
  std::map<std::int64_t, TraceData> traces;
  {
    auto bank = OpenBank();
    ASSERT_TRUE(bank->CreateBank(Info()).ok());
    traces = ImportMix(*bank, rng, 40);
  }
  std::vector<std::vector<std::vector<float>>> queries(kRobots);
  auto guide = traces.begin();
  for (int r = 0; r < kRobots; ++r, ++guide) {
    for (int q = 0; q < kQueries; ++q) {
      const int step = std::min<int>(q * 5, guide->second.length - 1);
      queries[r].emplace_back(guide->second.keys.begin() + step * kKeyDim,
                              guide->second.keys.begin() + (step + 1) * kKeyDim);
    }
  }
  auto run_robot = [&](TraceBank& bank, int r, std::vector<RetrieveResult>* out) {
    auto session = bank.OpenSession("b", "pick");
    ASSERT_TRUE(session.ok());
    for (int q = 0; q < kQueries; ++q) {
      RetrieveRequest req;
      req.session_id = session->session_id;
      req.token = queries[r][q];
      req.n_exec = q == 0 ? 0 : 5;
      req.k_pos = 4;
      req.k_neg = 3;
      req.horizon = 6;
      auto got = bank.Retrieve(req);
      ASSERT_TRUE(got.ok()) << got.status().ToString();
      out->push_back(std::move(got).value());
    }
  };
  std::vector<std::vector<RetrieveResult>> want(kRobots);
  {
    auto bank = OpenBank();
    EXPECT_FALSE(bank->SearchCombinerStats().has_value());  // combining is off by default
    for (int r = 0; r < kRobots; ++r) run_robot(*bank, r, &want[r]);
  }
  TraceBankOptions combined;
  combined.search_slots = 1;
  combined.search_batch = 4;
  auto bank = OpenBank(combined);
  std::vector<std::vector<RetrieveResult>> got(kRobots);
  std::vector<std::thread> threads;
  for (int r = 0; r < kRobots; ++r) threads.emplace_back([&, r] { run_robot(*bank, r, &got[r]); });
  for (auto& t : threads) t.join();
  for (int r = 0; r < kRobots; ++r) {
    ASSERT_EQ(got[r].size(), want[r].size());
    for (int q = 0; q < kQueries; ++q) {
      SCOPED_TRACE(::testing::Message() << "robot " << r << " query " << q);
      ExpectSameWindows(got[r][q].windows.success, want[r][q].windows.success);
      ExpectSameWindows(got[r][q].windows.failure, want[r][q].windows.failure);
      EXPECT_EQ(got[r][q].windows.progress, want[r][q].windows.progress);
    }
  }
  const auto stats = bank->SearchCombinerStats();
  ASSERT_TRUE(stats.has_value());
  EXPECT_EQ(stats->searches, static_cast<std::uint64_t>(kRobots * kQueries * 2));  // success + failure
  EXPECT_LE(stats->largest_batch, 4u);

  // A query whose deadline has passed is refused and leaves the session as it was: the
  // same query after it, with no deadline, gets exactly the first reply.
  {
    auto session = bank->OpenSession("b", "pick");
    ASSERT_TRUE(session.ok());
    RetrieveRequest req;
    req.session_id = session->session_id;
    req.token = queries[0][0];
    req.k_pos = 4;
    req.k_neg = 3;
    req.horizon = 6;
    req.deadline = std::chrono::steady_clock::now() - std::chrono::milliseconds(1);
    auto late = bank->Retrieve(req);
    EXPECT_EQ(late.status().code(), StatusCode::kDeadlineExceeded) << late.status().ToString();
    auto info = bank->GetSession(session->session_id);
    ASSERT_TRUE(info.ok());
    EXPECT_EQ(info->queries, 0);
    EXPECT_EQ(info->tracked_traces, 0u);
    req.deadline.reset();
    auto fresh = bank->Retrieve(req);
    ASSERT_TRUE(fresh.ok());
    ExpectSameWindows(fresh->windows.success, want[0][0].windows.success);
    ExpectSameWindows(fresh->windows.failure, want[0][0].windows.failure);
  }

  TraceBankOptions bad;
  bad.search_batch = 17;
  EXPECT_EQ(TraceBank::Open(db_, bad).status().code(), StatusCode::kInvalidArgument);
}

TEST_F(TraceBankTest, ScopesFilterByTask) {
  std::mt19937 rng(2);
  auto bank = OpenBank();
  ASSERT_TRUE(bank->CreateBank(Info()).ok());
  auto traces = ImportMix(*bank, rng, 24);
  const std::vector<float> z = UnitVector(rng, kKeyDim);
  RetrieveRequest r;
  r.bank = "b";
  r.token = z;
  r.k_pos = 50;
  r.k_neg = 50;
  r.scope = TaskScope::kWholeBank;
  auto all = bank->Retrieve(r);
  ASSERT_TRUE(all.ok()) << all.status().ToString();
  std::size_t successes = 0;
  for (const auto& [id, t] : traces) successes += t.outcome == Outcome::kSuccess;
  EXPECT_EQ(all->windows.success.size(), successes);

  r.scope = TaskScope::kTasks;
  r.tasks = {"place"};
  auto place = bank->Retrieve(r);
  ASSERT_TRUE(place.ok());
  EXPECT_GT(place->windows.success.size(), 0u);
  for (const auto& w : place->windows.success) EXPECT_EQ(traces.at(w.trace_id).task, "place");
  for (const auto& w : place->windows.failure) EXPECT_EQ(traces.at(w.trace_id).task, "place");

  r.tasks = {"never-seen"};
  auto none = bank->Retrieve(r);
  ASSERT_TRUE(none.ok());
  EXPECT_TRUE(none->windows.success.empty() && none->windows.failure.empty());

  r.scope = TaskScope::kSameTask;
  EXPECT_EQ(bank->Retrieve(r).status().code(), StatusCode::kInvalidArgument);  // stateless
}

TEST_F(TraceBankTest, ASessionSeesOnlyTheRoundsCommittedBeforeItOpened) {
  std::mt19937 rng(3);
  auto bank = OpenBank();
  ASSERT_TRUE(bank->CreateBank(Info()).ok());
  ImportMix(*bank, rng, 6);
  auto early = bank->OpenSession("b", "pick");
  ASSERT_TRUE(early.ok());
  EXPECT_EQ(early->as_of_round, 0);

  TraceData rollout = RandomTrace(rng, "pick", Outcome::kSuccess, 20);
  rollout.source = Source::kRollout;
  for (int j = 0; j < 20; ++j) rollout.progress.push_back(j / 19.0f);
  auto round = bank->CommitRound("b", {rollout});
  ASSERT_TRUE(round.ok()) << round.status().ToString();
  EXPECT_EQ(*round, 1);
  // Query with the rollout's own first key: a perfect match once visible.
  const std::vector<float> z(rollout.keys.begin(), rollout.keys.begin() + kKeyDim);
  auto late = bank->OpenSession("b", "pick");
  ASSERT_TRUE(late.ok());
  EXPECT_EQ(late->as_of_round, 1);
  RetrieveRequest r;
  r.token = z;
  r.k_pos = 1;
  r.session_id = early->session_id;
  auto seen_early = bank->Retrieve(r);
  r.session_id = late->session_id;
  auto seen_late = bank->Retrieve(r);
  ASSERT_TRUE(seen_early.ok() && seen_late.ok());
  ASSERT_EQ(seen_late->windows.success.size(), 1u);
  EXPECT_NEAR(seen_late->windows.success[0].similarity, 1.0f, 1e-5f);
  EXPECT_EQ(seen_late->round, 1);
  ASSERT_EQ(seen_early->windows.success.size(), 1u);
  EXPECT_LT(seen_early->windows.success[0].similarity, 0.99f);
  EXPECT_EQ(seen_early->round, 0);
  // Stateless retrieval may name any committed round.
  r.session_id = 0;
  r.bank = "b";
  r.scope = TaskScope::kTasks;
  r.tasks = {"pick"};
  r.as_of_round = 0;
  auto at0 = bank->Retrieve(r);
  ASSERT_TRUE(at0.ok());
  EXPECT_EQ(at0->windows.success[0].trace_id, seen_early->windows.success[0].trace_id);
  r.as_of_round = kLatestRound;
  auto latest = bank->Retrieve(r);
  ASSERT_TRUE(latest.ok());
  EXPECT_EQ(latest->windows.success[0].trace_id, seen_late->windows.success[0].trace_id);
}

TEST_F(TraceBankTest, BadTokensAndRequestsAreRejected) {
  std::mt19937 rng(4);
  auto bank = OpenBank();
  ASSERT_TRUE(bank->CreateBank(Info()).ok());
  ImportMix(*bank, rng, 4);
  RetrieveRequest good;
  good.bank = "b";
  good.scope = TaskScope::kWholeBank;
  good.token = UnitVector(rng, kKeyDim);
  ASSERT_TRUE(bank->Retrieve(good).ok());

  auto code = [&](auto mutate) {
    RetrieveRequest r = good;
    mutate(r);
    return bank->Retrieve(r).status().code();
  };
  EXPECT_EQ(code([](RetrieveRequest& r) { r.token[3] = std::numeric_limits<float>::quiet_NaN(); }),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(code([](RetrieveRequest& r) { r.token.pop_back(); }), StatusCode::kInvalidArgument);
  EXPECT_EQ(code([](RetrieveRequest& r) { r.token[0] += 0.5f; }), StatusCode::kInvalidArgument);  // not unit
  EXPECT_EQ(code([](RetrieveRequest& r) { r.token.clear(); }), StatusCode::kInvalidArgument);
  EXPECT_EQ(code([](RetrieveRequest& r) { r.head_input = {1.0f}; }), StatusCode::kInvalidArgument);  // both
  EXPECT_EQ(code([](RetrieveRequest& r) { r.token.clear(); r.head_input = {1.0f, 2.0f}; }),
            StatusCode::kFailedPrecondition);  // no head
  EXPECT_EQ(code([](RetrieveRequest& r) { r.token_fingerprint = std::string(64, 'a'); }),
            StatusCode::kFailedPrecondition);
  EXPECT_EQ(code([](RetrieveRequest& r) { r.k_pos = -1; }), StatusCode::kInvalidArgument);
  EXPECT_EQ(code([](RetrieveRequest& r) { r.horizon = 0; }), StatusCode::kInvalidArgument);
  EXPECT_EQ(code([](RetrieveRequest& r) { r.n_exec = -2; }), StatusCode::kInvalidArgument);
  EXPECT_EQ(code([](RetrieveRequest& r) { r.bank = "nope"; }), StatusCode::kNotFound);
  EXPECT_EQ(code([](RetrieveRequest& r) { r.session_id = 12345; }), StatusCode::kNotFound);
  auto other = bank->OpenSession("b", "pick");
  ASSERT_TRUE(bank->CreateBank(Info("c")).ok());
  EXPECT_EQ(code([&](RetrieveRequest& r) {
              r.session_id = other->session_id;
              r.bank = "c";
            }),
            StatusCode::kFailedPrecondition);

  // A rejected import leaves retrieval as it was.
  auto before = bank->Retrieve(good);
  TraceData bad = RandomTrace(rng, "pick", Outcome::kSuccess, 10);
  bad.keys[5] = std::numeric_limits<float>::infinity();
  EXPECT_EQ(bank->ImportTraces("b", {RandomTrace(rng, "pick", Outcome::kSuccess, 10), bad}).status().code(),
            StatusCode::kInvalidArgument);
  auto after = bank->Retrieve(good);
  ASSERT_TRUE(before.ok() && after.ok());
  ExpectSameWindows(before->windows.success, after->windows.success);
  EXPECT_EQ(bank->store().ListTraces("b")->size(), 4u);
}

TEST_F(TraceBankTest, IdleSessionsExpireAndClosedOnesAreGone) {
  TraceBankOptions options;
  options.session_ttl_ms = 50;
  auto bank = OpenBank(options);
  ASSERT_TRUE(bank->CreateBank(Info()).ok());
  auto s1 = bank->OpenSession("b", "pick");
  auto s2 = bank->OpenSession("b", "pick");
  ASSERT_TRUE(s1.ok() && s2.ok());
  EXPECT_NE(s1->session_id, s2->session_id);
  EXPECT_EQ(bank->SessionCount(), 2u);
  EXPECT_TRUE(bank->CloseSession(s1->session_id).ok());
  EXPECT_EQ(bank->CloseSession(s1->session_id).code(), StatusCode::kNotFound);
  std::this_thread::sleep_for(std::chrono::milliseconds(120));
  EXPECT_EQ(bank->GetSession(s2->session_id).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(bank->SessionCount(), 0u);
  EXPECT_EQ(bank->OpenSession("nope", "pick").status().code(), StatusCode::kNotFound);
  EXPECT_EQ(bank->OpenSession("b", "").status().code(), StatusCode::kInvalidArgument);
}

// Issue 25: a recording session closed before any step leaves no 0-step pending episode
// (a connection whose first request failed after its session opened); one with steps, or
// whose episode another session still records into (a resume), keeps it.
TEST_F(TraceBankTest, ClosingARecordingSessionWithoutStepsLeavesNoEpisode) {
  auto bank = OpenBank();
  ASSERT_TRUE(bank->CreateBank(Info()).ok());
  SessionOptions record;
  record.record = true;
  const auto episodes = [&] {
    auto listed = bank->ListEpisodes("b");
    EXPECT_TRUE(listed.ok()) << listed.status().ToString();
    std::vector<std::int64_t> ids;
    if (listed.ok()) {
      for (const EpisodeInfo& e : *listed) ids.push_back(e.episode_id);
    }
    return ids;
  };
  auto empty = bank->OpenSession("b", "pick", record);
  ASSERT_TRUE(empty.ok()) << empty.status().ToString();
  EXPECT_EQ(episodes(), std::vector<std::int64_t>{empty->episode_id});
  ASSERT_TRUE(bank->CloseSession(empty->session_id).ok());
  EXPECT_TRUE(episodes().empty());

  // With one step recorded the episode stays (pending, awaiting its label).
  auto stepped = bank->OpenSession("b", "pick", record);
  ASSERT_TRUE(stepped.ok());
  RecordRequest r;
  r.episode_id = stepped->episode_id;
  r.actions.assign(static_cast<std::size_t>(Info().action_dim), 0.1f);
  std::mt19937 rng(3);
  r.keys = UnitVector(rng, kKeyDim);
  auto n = bank->RecordSteps(r);
  ASSERT_TRUE(n.ok()) << n.status().ToString();
  ASSERT_TRUE(bank->CloseSession(stepped->session_id).ok());
  EXPECT_EQ(episodes(), std::vector<std::int64_t>{stepped->episode_id});

  // An empty episode resumed by a second session survives the first one's close, and goes
  // with the last session that records into it.
  auto first = bank->OpenSession("b", "pick", record);
  ASSERT_TRUE(first.ok());
  SessionOptions resume;
  resume.resume_episode_id = first->episode_id;
  auto second = bank->OpenSession("b", "pick", resume);
  ASSERT_TRUE(second.ok()) << second.status().ToString();
  ASSERT_TRUE(bank->CloseSession(first->session_id).ok());
  EXPECT_EQ(episodes().size(), 2u);
  ASSERT_TRUE(bank->CloseSession(second->session_id).ok());
  EXPECT_EQ(episodes(), std::vector<std::int64_t>{stepped->episode_id});
}

using testing_support::WriteHead;

TEST_F(TraceBankTest, RawHeadInputsAreKeyedByTheBanksHeadAndAChangedHeadFileIsRefused) {
  const std::string head_path = WriteHead(dir_ / "head.safetensors", 8, 12, kKeyDim, 5);
  std::mt19937 rng(6);
  std::normal_distribution<float> n(0.0f, 1.0f);
  std::vector<float> state(8);
  for (float& x : state) x = n(rng);
  std::vector<float> token;
  std::string fingerprint;
  {
    auto bank = OpenBank();
    BankInfo info = Info();
    info.key_dim = 0;  // taken from the head
    ASSERT_TRUE(bank->CreateBank(info, head_path).ok());
    auto stored = bank->GetBank("b");
    ASSERT_TRUE(stored.ok());
    EXPECT_EQ(stored->key_dim, kKeyDim);
    EXPECT_EQ(stored->head_input_dim, 8);
    fingerprint = stored->head_fingerprint;
    EXPECT_EQ(fingerprint, *Sha256File(head_path));

    // Import traces that carry head inputs only: the bank keys them with its head.
    TraceData t;
    t.task = "pick";
    t.length = 12;
    for (int s = 0; s < 12; ++s) {
      for (int c = 0; c < 8; ++c) t.head_inputs.push_back(n(rng));
      for (int c = 0; c < kActionDim; ++c) t.actions.push_back(0.1f * s);
    }
    ASSERT_TRUE(bank->ImportTraces("b", {t}).ok());

    RetrieveRequest r;
    r.bank = "b";
    r.scope = TaskScope::kWholeBank;
    r.head_input = state;
    r.k_pos = 1;
    auto by_input = bank->Retrieve(r);
    ASSERT_TRUE(by_input.ok()) << by_input.status().ToString();
    token = by_input->token;
    std::vector<float> expected(kKeyDim);
    ASSERT_TRUE(bank->Head("b")->Apply(state.data(), expected.data()).ok());
    EXPECT_EQ(token, expected);
    // Step 0 of the imported trace, keyed by the head, is an exact match for its own input.
    r.head_input.assign(t.head_inputs.begin(), t.head_inputs.begin() + 8);
    auto self = bank->Retrieve(r);
    ASSERT_TRUE(self.ok());
    ASSERT_EQ(self->windows.success.size(), 1u);
    EXPECT_NEAR(self->windows.success[0].similarity, 1.0f, 1e-5f);

    r.head_input.clear();
    r.token = token;
    r.token_fingerprint = fingerprint;
    auto by_token = bank->Retrieve(r);
    ASSERT_TRUE(by_token.ok());
    ExpectSameWindows(by_token->windows.success, by_input->windows.success);
    r.token_fingerprint = "";
    EXPECT_EQ(bank->Retrieve(r).status().code(), StatusCode::kFailedPrecondition);
  }
  // The head file changes on disk: the bank still opens, takes tokens, refuses raw inputs.
  WriteHead(dir_ / "head.safetensors", 8, 12, kKeyDim, 99);
  auto bank = OpenBank();
  EXPECT_EQ(bank->Head("b"), nullptr);
  RetrieveRequest r;
  r.bank = "b";
  r.scope = TaskScope::kWholeBank;
  r.head_input = state;
  EXPECT_EQ(bank->Retrieve(r).status().code(), StatusCode::kFailedPrecondition);
  r.head_input.clear();
  r.token = token;
  r.token_fingerprint = fingerprint;
  EXPECT_TRUE(bank->Retrieve(r).ok());
}

TEST_F(TraceBankTest, ConcurrentRetrievalsAndAnImportDoNotInterfere) {
  std::mt19937 rng(7);
  auto bank = OpenBank();
  ASSERT_TRUE(bank->CreateBank(Info()).ok());
  ImportMix(*bank, rng, 10);
  std::vector<std::vector<float>> queries;
  for (int i = 0; i < 4; ++i) queries.push_back(UnitVector(rng, kKeyDim));
  std::atomic<int> failures{0};
  std::vector<std::thread> threads;
  for (int i = 0; i < 4; ++i) {
    threads.emplace_back([&, i] {
      auto session = bank->OpenSession("b", "pick");
      if (!session.ok()) {
        ++failures;
        return;
      }
      for (int q = 0; q < 50; ++q) {
        RetrieveRequest r;
        r.session_id = session->session_id;
        r.token = queries[i];
        r.n_exec = q == 0 ? 0 : 1;
        if (!bank->Retrieve(r).ok()) ++failures;
      }
    });
  }
  std::mt19937 rng2(8);
  for (int i = 0; i < 5; ++i) {
    if (!bank->ImportTraces("b", {RandomTrace(rng2, "pick", Outcome::kSuccess, 15)}).ok()) ++failures;
  }
  for (auto& t : threads) t.join();
  EXPECT_EQ(failures.load(), 0);
  EXPECT_EQ(bank->store().ListTraces("b")->size(), 15u);
}

}  // namespace
}  // namespace traceflow::bank
