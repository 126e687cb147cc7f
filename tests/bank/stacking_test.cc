// Tests of recording, stacking, pinning and forking through the TraceBank engine (SPEC §5-7).
//
// The synthetic task: a key is a smooth curve on the unit sphere as a function of progress
// (Gaussian bumps along the dimensions, plus small noise), so that round-0 anchors that
// match a state best are those at the same progress. Round 0 holds traces of that task;
// rollouts are recorded as slowed, sub-sampled or truncated copies of the same path, and
// the tests check what the rules admit, what Align_[0,1] made of it (read back from the
// store), which rounds a rollout can retrieve, and that everything survives a reopen.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <map>
#include <random>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include "tests/support/random_head.h"
#include "bank/retrieval_head.h"
#include "bank/safetensors.h"
#include "bank/trace_bank.h"
#include "tests/support/temp_dir.h"

namespace traceflow::bank {
namespace {

namespace fs = std::filesystem;

constexpr int kKeyDim = 16;
constexpr int kActionDim = 3;
constexpr int kStride = 5;
constexpr std::int32_t kAll = 1024;  // K+ / K− large enough to return every candidate

// The key of a state at progress p: bumps centred along [0,1], noise, then unit norm.
std::vector<float> KeyAt(double p, std::mt19937& rng, double noise) {
  std::normal_distribution<double> gauss(0.0, noise);
  std::vector<double> k(kKeyDim);
  double sq = 0.0;
  for (int c = 0; c < kKeyDim; ++c) {
    const double centre = static_cast<double>(c) / (kKeyDim - 1);
    k[c] = std::exp(-(p - centre) * (p - centre) / (2.0 * 0.08 * 0.08)) + (noise > 0.0 ? gauss(rng) : 0.0);
    sq += k[c] * k[c];
  }
  std::vector<float> out(kKeyDim);
  for (int c = 0; c < kKeyDim; ++c) out[c] = static_cast<float>(k[c] / std::sqrt(sq));
  return out;
}

// A smooth action path: consecutive steps differ by much more than the hold tolerance.
std::vector<float> ActionAt(double p) {
  return {static_cast<float>(p), static_cast<float>(std::sin(3.0 * p)),
          static_cast<float>(std::cos(2.0 * p))};
}

// n progress values from `first` to `last`.
std::vector<double> Linspace(double first, double last, int n) {
  std::vector<double> p;
  for (int j = 0; j < n; ++j)
    p.push_back(first + (last - first) * (n > 1 ? static_cast<double>(j) / (n - 1) : 0.0));
  return p;
}

// Round-0 lengths: 40, 43, 46, 40, 43, 46, 40, 43 → L_ref = 43.
std::vector<int> RoundZeroLengths() {
  std::vector<int> l;
  for (int i = 0; i < 8; ++i) l.push_back(40 + (i * 3) % 9);
  return l;
}

std::int64_t MedianLength(std::vector<int> l) {
  std::sort(l.begin(), l.end());
  const std::size_t n = l.size();
  if (n % 2 == 1) return l[n / 2];
  return (l[n / 2 - 1] + l[n / 2] + 1) / 2;
}

std::vector<TraceData> RoundZero(std::mt19937& rng) {
  std::vector<TraceData> out;
  for (int L : RoundZeroLengths()) {
    TraceData t;
    t.task = "pick";
    t.outcome = Outcome::kSuccess;
    t.length = L;
    for (int s = 0; s < L; ++s) {
      const double p = static_cast<double>(s) / (L - 1);
      const std::vector<float> k = KeyAt(p, rng, 0.02);
      t.keys.insert(t.keys.end(), k.begin(), k.end());
      const std::vector<float> a = ActionAt(p);
      t.actions.insert(t.actions.end(), a.begin(), a.end());
    }
    out.push_back(std::move(t));
  }
  return out;
}

using testing_support::WriteHead;

// Every trace id a retrieval returned, success and failure.
std::set<std::int64_t> RetrievedIds(const RetrieveResult& r) {
  std::set<std::int64_t> ids;
  for (const RetrievedWindow& w : r.windows.success) ids.insert(w.trace_id);
  for (const RetrievedWindow& w : r.windows.failure) ids.insert(w.trace_id);
  return ids;
}

float BestSimilarity(const RetrieveResult& r) {
  float best = -2.0f;
  for (const RetrievedWindow& w : r.windows.success) best = std::max(best, w.similarity);
  for (const RetrievedWindow& w : r.windows.failure) best = std::max(best, w.similarity);
  return best;
}

std::map<std::int64_t, EpisodeState> States(TraceBank& bank, const std::string& name) {
  auto list = bank.ListEpisodes(name);
  EXPECT_TRUE(list.ok()) << list.status().ToString();
  std::map<std::int64_t, EpisodeState> out;
  if (list.ok()) {
    for (const EpisodeInfo& e : *list) out[e.episode_id] = e.state;
  }
  return out;
}

std::set<std::int64_t> TraceIdsOfRound(const TraceBank& bank, const std::string& name, std::int64_t round) {
  auto traces = bank.store().ListTraces(name);
  EXPECT_TRUE(traces.ok()) << traces.status().ToString();
  std::set<std::int64_t> out;
  if (traces.ok()) {
    for (const TraceSummary& t : *traces) {
      if (t.round == round) out.insert(t.trace_id);
    }
  }
  return out;
}

class StackingTest : public ::testing::Test {
 protected:
  void SetUp() override {
    db_ = (dir_ / "bank.db").string();
    bank_ = OpenBank();
    ASSERT_NE(bank_, nullptr);
  }

  std::unique_ptr<TraceBank> OpenBank(TraceBankOptions options = {}) {
    auto bank = TraceBank::Open(db_, options);
    EXPECT_TRUE(bank.ok()) << bank.status().ToString();
    return bank.ok() ? std::move(bank).value() : nullptr;
  }

  static BankInfo Info(const std::string& name) {
    BankInfo info;
    info.name = name;
    info.key_dim = kKeyDim;
    info.action_dim = kActionDim;
    info.anchor_stride = kStride;
    return info;
  }

  // A bank with the round-0 traces of the synthetic task.
  void MakeBank(const std::string& name, unsigned seed = 1) {
    ASSERT_TRUE(bank_->CreateBank(Info(name)).ok());
    std::mt19937 rng(seed);
    auto ids = bank_->ImportTraces(name, RoundZero(rng));
    ASSERT_TRUE(ids.ok()) << ids.status().ToString();
  }

  // Opens a recording session and records the states at `progress` (keys with `noise`),
  // in calls of up to 7 steps. Returns the session.
  SessionInfo RecordRollout(const std::string& bank, const std::vector<double>& progress, unsigned seed,
                            double noise = 0.02, const std::string& task = "pick") {
    auto session = bank_->OpenSession(bank, task, {.record = true, .as_of_round = std::nullopt});
    EXPECT_TRUE(session.ok()) << session.status().ToString();
    if (!session.ok()) return {};
    EXPECT_NE(session->episode_id, 0);
    std::mt19937 rng(seed);
    std::int64_t length = 0;
    for (std::size_t at = 0; at < progress.size(); at += 7) {
      RecordRequest r;
      r.episode_id = session->episode_id;
      r.first_step = length;
      for (std::size_t j = at; j < std::min(progress.size(), at + 7); ++j) {
        const std::vector<float> k = KeyAt(progress[j], rng, noise);
        r.keys.insert(r.keys.end(), k.begin(), k.end());
        const std::vector<float> a = ActionAt(progress[j]);
        r.actions.insert(r.actions.end(), a.begin(), a.end());
      }
      auto got = bank_->RecordSteps(r);
      EXPECT_TRUE(got.ok()) << got.status().ToString();
      length = got.ok() ? *got : length;
    }
    EXPECT_EQ(length, static_cast<std::int64_t>(progress.size()));
    return *session;
  }

  std::int64_t Recorded(const std::string& bank, const std::vector<double>& progress, unsigned seed,
                        std::optional<Outcome> label, const std::string& task = "pick") {
    const SessionInfo s = RecordRollout(bank, progress, seed, 0.02, task);
    EXPECT_TRUE(bank_->CloseSession(s.session_id).ok());
    if (label) {
      EXPECT_TRUE(bank_->FinishEpisode(s.episode_id, *label).ok());
    }
    return s.episode_id;
  }

  RetrieveResult Retrieve(const std::string& bank, std::uint64_t session, const std::vector<float>& token,
                          std::int64_t as_of = kLatestRound) {
    RetrieveRequest r;
    r.bank = session == 0 ? bank : "";
    r.session_id = session;
    r.token = token;
    r.k_pos = kAll;
    r.k_neg = kAll;
    r.scope = TaskScope::kWholeBank;
    r.as_of_round = as_of;
    auto got = bank_->Retrieve(r);
    EXPECT_TRUE(got.ok()) << got.status().ToString();
    return got.ok() ? std::move(got).value() : RetrieveResult{};
  }

  void ExpectVerified(TraceBank& bank) {
    auto v = bank.Verify();
    ASSERT_TRUE(v.ok()) << v.status().ToString();
    std::string all;
    for (const std::string& p : v->problems) all += p + "\n";
    EXPECT_TRUE(v->problems.empty()) << all;
  }

  traceflow::testing::TempDir tmp_;  // first: removed after the bank is closed
  fs::path dir_ = tmp_.path();
  std::string db_;
  std::unique_ptr<TraceBank> bank_;
};

// ---- Recording --------------------------------------------------------------------------

TEST_F(StackingTest, RecordingSessionsGetAnEpisodeCollectedUnderTheirRound) {
  MakeBank("b");
  auto plain = bank_->OpenSession("b", "pick");
  ASSERT_TRUE(plain.ok());
  EXPECT_EQ(plain->episode_id, 0);
  EXPECT_TRUE(bank_->ListEpisodes("b")->empty()) << "a session without record starts no episode";

  auto rec = bank_->OpenSession("b", "pick", {.record = true, .as_of_round = std::nullopt});
  ASSERT_TRUE(rec.ok()) << rec.status().ToString();
  ASSERT_NE(rec->episode_id, 0);
  EXPECT_EQ(rec->as_of_round, 0);
  auto e = bank_->store().GetEpisode(rec->episode_id);
  ASSERT_TRUE(e.ok()) << e.status().ToString();
  EXPECT_EQ(e->collected_round, 0);
  EXPECT_EQ(e->session_id, rec->session_id);
  EXPECT_EQ(e->task, "pick");
  EXPECT_EQ(e->bank, "b");
  EXPECT_EQ(e->state, EpisodeState::kRecording);
  EXPECT_EQ(bank_->GetSession(rec->session_id)->episode_id, rec->episode_id);

  // One key row broadcast over four executed actions.
  std::mt19937 rng(3);
  const std::vector<float> key = KeyAt(0.2, rng, 0.02);
  RecordRequest r;
  r.episode_id = rec->episode_id;
  r.first_step = 0;
  r.keys = key;
  for (int j = 0; j < 4; ++j) {
    const std::vector<float> a = ActionAt(0.2 + 0.01 * j);
    r.actions.insert(r.actions.end(), a.begin(), a.end());
  }
  auto n = bank_->RecordSteps(r);
  ASSERT_TRUE(n.ok()) << n.status().ToString();
  EXPECT_EQ(*n, 4);
  // Two more steps with a key each.
  RecordRequest r2;
  r2.episode_id = rec->episode_id;
  r2.first_step = 4;
  std::vector<float> keys2;
  for (double p : {0.3, 0.31}) {
    const std::vector<float> k = KeyAt(p, rng, 0.02);
    keys2.insert(keys2.end(), k.begin(), k.end());
    const std::vector<float> a = ActionAt(p);
    r2.actions.insert(r2.actions.end(), a.begin(), a.end());
  }
  r2.keys = keys2;
  ASSERT_EQ(*bank_->RecordSteps(r2), 6);
  // A retry of the first call writes nothing.
  ASSERT_EQ(*bank_->RecordSteps(r), 6);

  auto data = bank_->store().ReadEpisode(rec->episode_id);
  ASSERT_TRUE(data.ok()) << data.status().ToString();
  ASSERT_EQ(data->info.length, 6);
  for (int j = 0; j < 4; ++j) {
    EXPECT_EQ(std::vector<float>(data->keys.begin() + j * kKeyDim, data->keys.begin() + (j + 1) * kKeyDim),
              key)
        << j;
  }
  EXPECT_EQ(std::vector<float>(data->keys.begin() + 4 * kKeyDim, data->keys.end()), keys2);
  std::vector<float> actions = r.actions;
  actions.insert(actions.end(), r2.actions.begin(), r2.actions.end());
  EXPECT_EQ(data->actions, actions);
  EXPECT_TRUE(data->gripper.empty());

  // Refusals write nothing.
  RecordRequest bad = r2;
  bad.first_step = 6;
  auto refuse = [&](RecordRequest req, StatusCode code, const char* what) {
    auto got = bank_->RecordSteps(req);
    EXPECT_EQ(got.status().code(), code) << what << ": " << got.status().ToString();
    EXPECT_EQ(bank_->store().GetEpisode(rec->episode_id)->length, 6) << what;
  };
  {
    RecordRequest q = bad;
    q.keys.resize(kKeyDim * 3);  // 3 rows for 2 actions
    refuse(q, StatusCode::kInvalidArgument, "3 key rows for 2 steps");
  }
  {
    RecordRequest q = bad;
    q.actions.pop_back();
    refuse(q, StatusCode::kInvalidArgument, "actions not a multiple of action_dim");
  }
  {
    RecordRequest q = bad;
    q.actions.clear();
    refuse(q, StatusCode::kInvalidArgument, "no actions");
  }
  {
    RecordRequest q = bad;
    q.keys.clear();
    refuse(q, StatusCode::kInvalidArgument, "no keys and no head inputs");
  }
  {
    RecordRequest q = bad;
    q.head_inputs.assign(8, 0.1f);
    refuse(q, StatusCode::kInvalidArgument, "keys and head inputs");
  }
  {
    RecordRequest q = bad;
    q.keys.clear();
    q.head_inputs.assign(8, 0.1f);
    refuse(q, StatusCode::kFailedPrecondition, "head inputs without a head");
  }
  {
    RecordRequest q = bad;
    q.token_fingerprint = std::string(64, 'a');
    refuse(q, StatusCode::kFailedPrecondition, "keys of another head");
  }
  {
    RecordRequest q = bad;
    q.actions[1] = std::nanf("");
    refuse(q, StatusCode::kInvalidArgument, "NaN action");
  }
  {
    RecordRequest q = bad;
    for (int c = 0; c < kKeyDim; ++c) q.keys[static_cast<std::size_t>(c)] *= 1.01f;
    refuse(q, StatusCode::kInvalidArgument, "non-unit key");
  }
  {
    RecordRequest q = bad;
    q.gripper = {0.5f, 0.5f};
    refuse(q, StatusCode::kInvalidArgument, "gripper on the later steps only");
  }
  {
    RecordRequest q = bad;
    q.first_step = 9;
    refuse(q, StatusCode::kFailedPrecondition, "a gap");
  }
  {
    RecordRequest q = bad;
    q.episode_id = 424242;
    EXPECT_EQ(bank_->RecordSteps(q).status().code(), StatusCode::kNotFound);
  }
  // An explicit round the bank does not have.
  EXPECT_EQ(bank_->OpenSession("b", "pick", {.record = true, .as_of_round = 3}).status().code(),
            StatusCode::kNotFound);
}

TEST_F(StackingTest, HeadInputsAreKeyedByTheBanksHead) {
  const std::string head_path = WriteHead(dir_ / "head.safetensors", 6, 10, kKeyDim, 5);
  BankInfo info = Info("h");
  info.key_dim = 0;
  ASSERT_TRUE(bank_->CreateBank(info, head_path).ok());
  auto stored = bank_->GetBank("h");
  ASSERT_TRUE(stored.ok());
  ASSERT_EQ(stored->head_input_dim, 6);
  auto head = bank_->Head("h");
  ASSERT_NE(head, nullptr);

  auto s = bank_->OpenSession("h", "pick", {.record = true, .as_of_round = std::nullopt});
  ASSERT_TRUE(s.ok()) << s.status().ToString();
  std::mt19937 rng(8);
  std::normal_distribution<float> n(0.0f, 1.0f);
  RecordRequest r;
  r.episode_id = s->episode_id;
  r.first_step = 0;
  for (int j = 0; j < 3 * 6; ++j) r.head_inputs.push_back(n(rng));
  for (int j = 0; j < 3 * kActionDim; ++j) r.actions.push_back(n(rng));
  ASSERT_EQ(*bank_->RecordSteps(r), 3);
  // One head-input row broadcast over two steps.
  RecordRequest one;
  one.episode_id = s->episode_id;
  one.first_step = 3;
  for (int j = 0; j < 6; ++j) one.head_inputs.push_back(n(rng));
  for (int j = 0; j < 2 * kActionDim; ++j) one.actions.push_back(n(rng));
  ASSERT_EQ(*bank_->RecordSteps(one), 5);
  // Keys made by the same head: refused without its fingerprint; with it, refused in this
  // episode (its steps carry head inputs, all or none) and accepted in a token episode.
  std::vector<float> token(kKeyDim);
  ASSERT_TRUE(head->Apply(one.head_inputs.data(), token.data()).ok());
  RecordRequest keyed;
  keyed.episode_id = s->episode_id;
  keyed.first_step = 5;
  keyed.keys = token;
  keyed.actions.assign(kActionDim, 0.25f);
  EXPECT_EQ(bank_->RecordSteps(keyed).status().code(), StatusCode::kFailedPrecondition);
  keyed.token_fingerprint = stored->head_fingerprint;
  EXPECT_EQ(bank_->RecordSteps(keyed).status().code(), StatusCode::kInvalidArgument);
  auto t = bank_->OpenSession("h", "pick", {.record = true, .as_of_round = std::nullopt});
  ASSERT_TRUE(t.ok());
  RecordRequest by_token = keyed;
  by_token.episode_id = t->episode_id;
  by_token.first_step = 0;
  auto kl = bank_->RecordSteps(by_token);
  ASSERT_TRUE(kl.ok()) << kl.status().ToString();
  EXPECT_EQ(*kl, 1);
  auto token_data = bank_->store().ReadEpisode(t->episode_id);
  ASSERT_TRUE(token_data.ok());
  EXPECT_EQ(token_data->keys, token);
  EXPECT_TRUE(token_data->head_inputs.empty());

  auto data = bank_->store().ReadEpisode(s->episode_id);
  ASSERT_TRUE(data.ok()) << data.status().ToString();
  ASSERT_EQ(data->info.length, 5);
  std::vector<float> inputs = r.head_inputs;
  for (int j = 0; j < 2; ++j) inputs.insert(inputs.end(), one.head_inputs.begin(), one.head_inputs.end());
  for (int j = 0; j < 5; ++j) {
    std::vector<float> want(kKeyDim);
    ASSERT_TRUE(head->Apply(inputs.data() + j * 6, want.data()).ok());
    for (int c = 0; c < kKeyDim; ++c) {
      EXPECT_NEAR(data->keys[static_cast<std::size_t>(j * kKeyDim + c)], want[static_cast<std::size_t>(c)],
                  1e-6f)
          << "step " << j << " dim " << c;
    }
  }
  // The raw inputs are kept with the keys (a bank can be re-keyed when its head changes).
  EXPECT_EQ(data->head_inputs, inputs);
  std::vector<float> raw_actions = r.actions;
  raw_actions.insert(raw_actions.end(), one.actions.begin(), one.actions.end());
  EXPECT_EQ(data->actions, raw_actions);
  // Head inputs of the wrong width.
  RecordRequest wide = one;
  wide.first_step = 5;
  wide.head_inputs.push_back(0.0f);
  EXPECT_EQ(bank_->RecordSteps(wide).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(bank_->store().GetEpisode(s->episode_id)->length, 5);
}

TEST_F(StackingTest, UnfinishedListsRecordingEpisodesWhoseSessionIsGone) {
  MakeBank("b");
  const SessionInfo open = RecordRollout("b", Linspace(0.0, 0.3, 5), 1);
  const SessionInfo closed = RecordRollout("b", Linspace(0.0, 0.3, 5), 2);
  const SessionInfo labeled = RecordRollout("b", Linspace(0.0, 0.3, 5), 3);
  ASSERT_TRUE(bank_->CloseSession(closed.session_id).ok());
  ASSERT_TRUE(bank_->CloseSession(labeled.session_id).ok());
  ASSERT_TRUE(bank_->FinishEpisode(labeled.episode_id, Outcome::kSuccess).ok());
  std::vector<std::int64_t> unfinished = {-1};
  auto all = bank_->ListEpisodes("b", {}, &unfinished);
  ASSERT_TRUE(all.ok()) << all.status().ToString();
  EXPECT_EQ(all->size(), 3u);
  EXPECT_EQ(unfinished, std::vector<std::int64_t>{closed.episode_id});
  // The recording can go on by episode id, even without the session.
  RecordRequest r;
  r.episode_id = closed.episode_id;
  r.first_step = 5;
  std::mt19937 rng(1);
  r.keys = KeyAt(0.35, rng, 0.0);
  r.actions = ActionAt(0.35);
  EXPECT_EQ(*bank_->RecordSteps(r), 6);
  // Expired sessions count as gone too.
  bank_.reset();
  TraceBankOptions options;
  options.session_ttl_ms = 150;
  bank_ = OpenBank(options);
  ASSERT_NE(bank_, nullptr);
  const SessionInfo brief = RecordRollout("b", Linspace(0.0, 0.1, 3), 4);
  ASSERT_TRUE(bank_->ListEpisodes("b", {}, &unfinished).ok());
  EXPECT_EQ(std::count(unfinished.begin(), unfinished.end(), brief.episode_id), 0);
  EXPECT_EQ(std::count(unfinished.begin(), unfinished.end(), open.episode_id), 1)
      << "the old engine's sessions are gone after a reopen";
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  ASSERT_TRUE(bank_->ListEpisodes("b", {{EpisodeState::kRecording}, {}}, &unfinished).ok());
  std::sort(unfinished.begin(), unfinished.end());
  std::vector<std::int64_t> want = {open.episode_id, closed.episode_id, brief.episode_id};
  std::sort(want.begin(), want.end());
  EXPECT_EQ(unfinished, want);
}

// ---- Stacking ---------------------------------------------------------------------------

struct RolloutSet {
  std::int64_t slow_success = 0;   // the whole path at half speed (80 steps)
  std::int64_t fast_success = 0;   // the whole path sub-sampled (25 steps)
  std::int64_t half_failure = 0;   // only the first half of the path
  std::int64_t early_failure = 0;  // stops at a quarter
  std::int64_t recording = 0;      // no terminal bit yet
  std::int64_t empty = 0;          // labeled success without any step
  std::int64_t other_task = 0;     // a task without round-0 traces
};

class StackRulesTest : public StackingTest, public ::testing::WithParamInterface<AdmissionRule> {
 protected:
  RolloutSet RecordSet(const std::string& bank) {
    RolloutSet s;
    s.slow_success = Recorded(bank, Linspace(0.0, 1.0, 80), 11, Outcome::kSuccess);
    s.half_failure = Recorded(bank, Linspace(0.0, 0.5, 25), 12, Outcome::kFailure);
    s.fast_success = Recorded(bank, Linspace(0.0, 1.0, 25), 13, Outcome::kSuccess);
    s.recording = RecordRollout(bank, Linspace(0.0, 0.6, 10), 14).episode_id;
    s.early_failure = Recorded(bank, Linspace(0.0, 0.25, 15), 15, Outcome::kFailure);
    auto empty = bank_->OpenSession(bank, "pick", {.record = true, .as_of_round = std::nullopt});
    EXPECT_TRUE(empty.ok());
    s.empty = empty->episode_id;
    EXPECT_TRUE(bank_->FinishEpisode(s.empty, Outcome::kSuccess).ok());
    s.other_task = Recorded(bank, Linspace(0.0, 1.0, 20), 16, Outcome::kSuccess, "place");
    return s;
  }
};

TEST_P(StackRulesTest, TheRuleAdmitsExactlyTheRightEpisodesAndTheDryRunWritesNothing) {
  const AdmissionRule rule = GetParam();
  MakeBank("b");
  const RolloutSet set = RecordSet("b");
  const std::int64_t l_ref = MedianLength(RoundZeroLengths());
  ASSERT_EQ(l_ref, 43);

  std::set<std::int64_t> expect_admitted;
  if (rule != AdmissionRule::kFailure) expect_admitted.insert({set.slow_success, set.fast_success});
  if (rule != AdmissionRule::kSuccess) expect_admitted.insert({set.half_failure, set.early_failure});
  const std::set<std::int64_t> labeled = {set.slow_success,  set.fast_success, set.half_failure,
                                          set.early_failure, set.empty,        set.other_task};

  const auto states_before = States(*bank_, "b");
  const BankStats stats_before = *bank_->store().Stats("b");
  auto dry = bank_->StackRound("b", {.rule = rule, .aligner = {}, .dry_run = true, .expected_round = 0});
  ASSERT_TRUE(dry.ok()) << dry.status().ToString();
  EXPECT_FALSE(dry->committed);
  EXPECT_EQ(dry->from_round, 0);
  EXPECT_EQ(dry->round, 1);
  EXPECT_EQ(dry->still_recording, 1);
  EXPECT_EQ(dry->stale_labeled, 0);
  // The dry run wrote nothing.
  EXPECT_EQ(bank_->store().ListRounds("b")->size(), 1u);
  EXPECT_EQ(States(*bank_, "b"), states_before);
  EXPECT_EQ(bank_->store().Stats("b")->traces.success, stats_before.traces.success);
  EXPECT_EQ(bank_->store().Stats("b")->anchors.success, stats_before.anchors.success);
  ExpectVerified(*bank_);

  auto real = bank_->StackRound("b", {.rule = rule, .aligner = {}, .dry_run = false, .expected_round = 0});
  ASSERT_TRUE(real.ok()) << real.status().ToString();
  EXPECT_TRUE(real->committed);
  EXPECT_EQ(real->from_round, 0);
  EXPECT_EQ(real->round, 1);
  EXPECT_EQ(real->still_recording, 1);

  // Same decisions in the dry run and the real stack, for every labeled episode of round 0.
  ASSERT_EQ(dry->episodes.size(), labeled.size());
  ASSERT_EQ(real->episodes.size(), labeled.size());
  std::set<std::int64_t> admitted, reported;
  for (std::size_t i = 0; i < real->episodes.size(); ++i) {
    const StackedEpisode& d = dry->episodes[i];
    const StackedEpisode& e = real->episodes[i];
    reported.insert(e.episode_id);
    EXPECT_EQ(d.episode_id, e.episode_id);
    EXPECT_EQ(d.admitted, e.admitted) << e.episode_id;
    EXPECT_EQ(d.reason, e.reason) << e.episode_id;
    EXPECT_EQ(d.normalized_length, e.normalized_length) << e.episode_id;
    EXPECT_EQ(d.final_progress, e.final_progress) << e.episode_id;
    EXPECT_EQ(d.trace_id, 0) << "a dry run names no trace";
    if (e.admitted) {
      admitted.insert(e.episode_id);
      EXPECT_NE(e.trace_id, 0);
      EXPECT_TRUE(e.reason.empty());
    } else {
      EXPECT_EQ(e.trace_id, 0);
      EXPECT_FALSE(e.reason.empty()) << e.episode_id;
    }
    if (i > 0) {
      EXPECT_LT(real->episodes[i - 1].episode_id, e.episode_id) << "episodes by id";
    }
  }
  EXPECT_EQ(reported, labeled);
  EXPECT_EQ(admitted, expect_admitted) << "rule " << AdmissionRuleName(rule);

  // What the store now says about every episode, and the traces they became.
  auto episodes = bank_->ListEpisodes("b");
  ASSERT_TRUE(episodes.ok());
  const std::set<std::int64_t> round1 = TraceIdsOfRound(*bank_, "b", 1);
  EXPECT_EQ(round1.size(), expect_admitted.size());
  for (const EpisodeInfo& e : *episodes) {
    const auto it = std::find_if(real->episodes.begin(), real->episodes.end(),
                                 [&](const StackedEpisode& s) { return s.episode_id == e.episode_id; });
    if (e.episode_id == set.recording) {
      EXPECT_EQ(e.state, EpisodeState::kRecording) << "still recording: left pending";
      EXPECT_FALSE(e.decided_round.has_value());
      continue;
    }
    ASSERT_NE(it, real->episodes.end()) << e.episode_id;
    EXPECT_EQ(e.decided_round, std::optional<std::int64_t>(1)) << e.episode_id;
    if (expect_admitted.count(e.episode_id) != 0) {
      EXPECT_EQ(e.state, EpisodeState::kAdmitted) << e.episode_id;
      EXPECT_EQ(e.trace_id, it->trace_id);
      EXPECT_EQ(round1.count(e.trace_id), 1u);
    } else {
      EXPECT_EQ(e.state, EpisodeState::kRejected) << e.episode_id;
      EXPECT_EQ(e.trace_id, 0);
      EXPECT_EQ(e.reason, it->reason);
    }
  }
  for (const StackedEpisode& e : real->episodes) {
    if (!e.admitted) continue;
    auto t = bank_->store().ReadTrace(e.trace_id);
    ASSERT_TRUE(t.ok()) << t.status().ToString();
    EXPECT_EQ(t->round, 1);
    EXPECT_EQ(t->data.source, Source::kRollout);
    EXPECT_EQ(t->data.outcome, e.outcome);
    EXPECT_EQ(t->data.task, "pick");
    EXPECT_EQ(t->data.length, e.normalized_length);
    EXPECT_NE(t->data.metadata_json.find("\"episode_id\":" + std::to_string(e.episode_id)), std::string::npos)
        << t->data.metadata_json;
    const std::vector<float>& p = t->data.progress;
    ASSERT_EQ(p.size(), static_cast<std::size_t>(t->data.length));
    EXPECT_EQ(p.back(), e.final_progress);
    for (float v : p) {
      EXPECT_GE(v, 0.0f);
      EXPECT_LE(v, 1.0f);
    }
    if (e.outcome == Outcome::kSuccess) {
      EXPECT_EQ(t->data.length, l_ref) << "a success comes out on the reference clock";
      EXPECT_EQ(p.front(), 0.0f);
      EXPECT_EQ(p.back(), 1.0f);
      EXPECT_TRUE(std::is_sorted(p.begin(), p.end())) << "episode " << e.episode_id;
    } else {
      const double end = e.episode_id == set.half_failure ? 0.5 : 0.25;
      EXPECT_NEAR(p.back(), end, 0.08) << "a failure keeps its endpoint";
      EXPECT_LT(*std::max_element(p.begin(), p.end()), end + 0.12) << "a failure is never stretched";
      EXPECT_LT(t->data.length, l_ref);
    }
  }
  // Rejection reasons say why.
  for (const StackedEpisode& e : real->episodes) {
    if (e.episode_id == set.empty && rule != AdmissionRule::kFailure) {
      EXPECT_NE(e.reason.find("no steps"), std::string::npos) << e.reason;
    }
    if (e.episode_id == set.other_task && rule != AdmissionRule::kFailure) {
      EXPECT_NE(e.reason.find("round-0"), std::string::npos) << e.reason;
    }
    if (!e.admitted && Admits(rule, e.outcome) == false) {
      EXPECT_NE(e.reason.find(AdmissionRuleName(rule)), std::string::npos) << e.reason;
    }
  }
  auto rounds = bank_->store().ListRounds("b");
  ASSERT_EQ(rounds->size(), 2u);
  EXPECT_EQ(rounds->at(1).traces.success + rounds->at(1).traces.failure,
            static_cast<std::int64_t>(expect_admitted.size()));
  ExpectVerified(*bank_);

  // Nothing of round 0 is left to stack; the recording one is now stale (collected under 0).
  auto next = bank_->StackRound("b", {.rule = rule, .aligner = {}, .dry_run = true, .expected_round = {}});
  ASSERT_TRUE(next.ok());
  EXPECT_EQ(next->from_round, 1);
  EXPECT_TRUE(next->episodes.empty());
  EXPECT_EQ(next->still_recording, 0);
}

// A truncated episode (its recording known incomplete) is never admitted, whatever the
// rule: a partial trace with a terminal bit must never reach Align_[0,1]. Before, the bank
// had no way to know: 39 of 44 rows stored and the episode was labeled and admitted.
TEST_P(StackRulesTest, TruncatedEpisodesAreNeverAdmitted) {
  const AdmissionRule rule = GetParam();
  MakeBank("b");
  const SessionInfo ok_s = RecordRollout("b", Linspace(0.0, 1.0, 40), 21, 0.02, "pick");
  const SessionInfo short_s = RecordRollout("b", Linspace(0.0, 1.0, 39), 22, 0.02, "pick");
  const SessionInfo fail_s = RecordRollout("b", Linspace(0.0, 0.5, 20), 23, 0.02, "pick");
  for (const SessionInfo& s : {ok_s, short_s, fail_s}) ASSERT_TRUE(bank_->CloseSession(s.session_id).ok());
  EpisodeCompleteness whole;
  whole.executed_steps = 40;
  ASSERT_FALSE(bank_->FinishEpisode(ok_s.episode_id, Outcome::kSuccess, "", false, whole)->truncated);
  EpisodeCompleteness lost_rows;
  lost_rows.executed_steps = 44;  // the robot executed 44 rows, 39 reached the bank
  auto partial = bank_->FinishEpisode(short_s.episode_id, Outcome::kSuccess, "", false, lost_rows);
  ASSERT_TRUE(partial.ok()) << partial.status().ToString();
  ASSERT_TRUE(partial->truncated);
  EpisodeCompleteness no_end;
  no_end.truncated = true;
  no_end.truncated_reason = "end_episode was not acknowledged";
  ASSERT_TRUE(bank_->FinishEpisode(fail_s.episode_id, Outcome::kFailure, "", false, no_end)->truncated);

  auto stacked = bank_->StackRound("b", {.rule = rule, .aligner = {}, .dry_run = false, .expected_round = 0});
  ASSERT_TRUE(stacked.ok()) << stacked.status().ToString();
  EXPECT_EQ(stacked->truncated, 2);
  for (const StackedEpisode& e : stacked->episodes) {
    if (e.episode_id == ok_s.episode_id) {
      EXPECT_EQ(e.admitted, rule != AdmissionRule::kFailure);
    } else {
      EXPECT_FALSE(e.admitted) << e.episode_id;
      EXPECT_EQ(e.reason.rfind("truncated: ", 0), 0u) << e.reason;
    }
  }
  for (std::int64_t id : {short_s.episode_id, fail_s.episode_id}) {
    auto e = bank_->store().GetEpisode(id);
    ASSERT_TRUE(e.ok());
    EXPECT_EQ(e->state, EpisodeState::kRejected);
    EXPECT_TRUE(e->truncated);
    EXPECT_EQ(e->trace_id, 0);
  }
  EXPECT_EQ(bank_->store().Stats("b")->truncated_episodes, 2);
  ExpectVerified(*bank_);
}

INSTANTIATE_TEST_SUITE_P(Rules, StackRulesTest,
                         ::testing::Values(AdmissionRule::kSuccess, AdmissionRule::kFailure,
                                           AdmissionRule::kJoint),
                         [](const ::testing::TestParamInfo<AdmissionRule>& rule) {
                           return std::string(AdmissionRuleName(rule.param));
                         });

TEST_F(StackingTest, StackRoundRefusalsChangeNothing) {
  MakeBank("b");
  const std::int64_t e = Recorded("b", Linspace(0.0, 1.0, 30), 1, Outcome::kSuccess);
  EXPECT_EQ(bank_->StackRound("nope", {}).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(
      bank_
          ->StackRound("b",
                       {.rule = AdmissionRule::kJoint, .aligner = {}, .dry_run = false, .expected_round = 1})
          .status()
          .code(),
      StatusCode::kFailedPrecondition);
  StackOptions bad;
  bad.aligner.vote_neighbors = 0;
  EXPECT_EQ(bank_->StackRound("b", bad).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(bank_->store().ListRounds("b")->size(), 1u);
  EXPECT_EQ(bank_->store().GetEpisode(e)->state, EpisodeState::kLabeled);
  auto ok = bank_->StackRound(
      "b", {.rule = AdmissionRule::kJoint, .aligner = {}, .dry_run = false, .expected_round = 0});
  ASSERT_TRUE(ok.ok()) << ok.status().ToString();
  EXPECT_EQ(bank_->store().GetEpisode(e)->state, EpisodeState::kAdmitted);
  // Labels are final once stacked.
  EXPECT_EQ(bank_->FinishEpisode(e, Outcome::kFailure, "", true).status().code(),
            StatusCode::kFailedPrecondition);
}

// ---- Empty banks: the first admitted round is the reference ---------------------------

// The round-0 rule as the store applies it to imported traces: p_j = j/(L−1) rounded to
// float, 0 for L = 1.
std::vector<float> RoundZeroRule(std::int64_t L) {
  std::vector<float> p;
  for (std::int64_t j = 0; j < L; ++j) {
    p.push_back(L > 1 ? static_cast<float>(static_cast<double>(j) / static_cast<double>(L - 1)) : 0.0f);
  }
  return p;
}

TEST_F(StackingTest, AnEmptyBankAdmitsItsFirstRoundOnTheRoundZeroRuleAndAlignsLaterRoundsToIt) {
  ASSERT_TRUE(bank_->CreateBank(Info("e")).ok());
  const std::int64_t slow = Recorded("e", Linspace(0.0, 1.0, 36), 41, Outcome::kSuccess);
  const std::int64_t half = Recorded("e", Linspace(0.0, 0.5, 17), 42, Outcome::kFailure);
  const std::int64_t place = Recorded("e", Linspace(0.0, 1.0, 12), 43, Outcome::kSuccess, "place");
  auto empty = bank_->OpenSession("e", "pick", {.record = true, .as_of_round = std::nullopt});
  ASSERT_TRUE(empty.ok());
  ASSERT_TRUE(bank_->FinishEpisode(empty->episode_id, Outcome::kSuccess).ok());

  // The success rule still filters; with nothing to align to, its successes enter as recorded.
  auto dry = bank_->StackRound(
      "e", {.rule = AdmissionRule::kSuccess, .aligner = {}, .dry_run = true, .expected_round = 0});
  ASSERT_TRUE(dry.ok()) << dry.status().ToString();
  std::map<std::int64_t, StackedEpisode> by_id;
  for (const StackedEpisode& e : dry->episodes) by_id[e.episode_id] = e;
  ASSERT_EQ(by_id.size(), 4u);
  EXPECT_TRUE(by_id[slow].admitted) << by_id[slow].reason;
  EXPECT_TRUE(by_id[place].admitted) << by_id[place].reason;
  EXPECT_FALSE(by_id[half].admitted);
  EXPECT_NE(by_id[half].reason.find("success"), std::string::npos) << by_id[half].reason;
  EXPECT_FALSE(by_id[empty->episode_id].admitted);
  EXPECT_NE(by_id[empty->episode_id].reason.find("no steps"), std::string::npos);

  auto first = bank_->StackRound(
      "e", {.rule = AdmissionRule::kJoint, .aligner = {}, .dry_run = false, .expected_round = 0});
  ASSERT_TRUE(first.ok()) << first.status().ToString();
  EXPECT_TRUE(first->committed);
  EXPECT_EQ(first->round, 1);
  std::set<std::int64_t> admitted;
  for (const StackedEpisode& e : first->episodes) {
    if (!e.admitted) continue;
    admitted.insert(e.episode_id);
    // Admitted as recorded: every step kept, keys and actions unchanged, p = step/(L−1).
    EXPECT_EQ(e.normalized_length, e.length) << e.episode_id;
    EXPECT_EQ(e.holds_removed, 0);
    EXPECT_EQ(e.final_progress, 1.0f);
    auto t = bank_->store().ReadTrace(e.trace_id);
    auto recorded = bank_->store().ReadEpisode(e.episode_id);
    ASSERT_TRUE(t.ok() && recorded.ok());
    EXPECT_EQ(t->round, 1);
    EXPECT_EQ(t->data.source, Source::kRollout);
    EXPECT_EQ(t->data.outcome, e.outcome);
    EXPECT_EQ(t->data.task, e.task);
    EXPECT_EQ(t->data.length, e.length);
    EXPECT_EQ(t->data.keys, recorded->keys);
    EXPECT_EQ(t->data.actions, recorded->actions);
    EXPECT_EQ(t->data.progress, RoundZeroRule(e.length)) << "episode " << e.episode_id;
  }
  EXPECT_EQ(admitted, (std::set<std::int64_t>{slow, half, place}));
  EXPECT_EQ(TraceIdsOfRound(*bank_, "e", 1).size(), 3u);
  ExpectVerified(*bank_);

  // A rollout opened now retrieves them.
  auto r1 = bank_->store().ReadTrace(first->episodes[0].trace_id);
  ASSERT_TRUE(r1.ok());
  auto c = bank_->OpenSession("e", "pick");
  ASSERT_TRUE(c.ok());
  EXPECT_EQ(c->as_of_round, 1);
  const std::vector<float> z(r1->data.keys.begin(), r1->data.keys.begin() + kKeyDim);
  EXPECT_EQ(RetrievedIds(Retrieve("e", c->session_id, z)).count(first->episodes[0].trace_id), 1u);
  ASSERT_TRUE(bank_->CloseSession(c->session_id).ok());

  // Round 2 aligns against round 1, the bank's first round with traces: a slowed success
  // comes out on round 1's clock (shorter than recorded, 0 → 1), and a task without
  // round-1 traces is rejected with the reason.
  const std::int64_t slower = Recorded("e", Linspace(0.0, 1.0, 80), 44, Outcome::kSuccess);
  const std::int64_t quarter = Recorded("e", Linspace(0.0, 0.25, 15), 45, Outcome::kFailure);
  const std::int64_t other = Recorded("e", Linspace(0.0, 1.0, 20), 46, Outcome::kSuccess, "other");
  auto second = bank_->StackRound(
      "e", {.rule = AdmissionRule::kJoint, .aligner = {}, .dry_run = false, .expected_round = 1});
  ASSERT_TRUE(second.ok()) << second.status().ToString();
  EXPECT_EQ(second->round, 2);
  by_id.clear();
  for (const StackedEpisode& e : second->episodes) by_id[e.episode_id] = e;
  ASSERT_EQ(by_id.size(), 3u);
  ASSERT_TRUE(by_id[slower].admitted) << by_id[slower].reason;
  EXPECT_LT(by_id[slower].normalized_length, 80) << "aligned, not admitted as recorded";
  auto aligned = bank_->store().ReadTrace(by_id[slower].trace_id);
  ASSERT_TRUE(aligned.ok());
  const std::vector<float>& p = aligned->data.progress;
  ASSERT_FALSE(p.empty());
  EXPECT_EQ(p.front(), 0.0f);
  EXPECT_EQ(p.back(), 1.0f);
  EXPECT_TRUE(std::is_sorted(p.begin(), p.end()));
  // (Round 1's failure carries step/(L−1) too, as an imported failure would, so the
  // failure's endpoint is not pinned down here.)
  EXPECT_TRUE(by_id[quarter].admitted) << by_id[quarter].reason;
  EXPECT_FALSE(by_id[other].admitted);
  EXPECT_NE(by_id[other].reason.find("round-1"), std::string::npos) << by_id[other].reason;
  ExpectVerified(*bank_);

  // Everything survives a reopen.
  bank_.reset();
  bank_ = OpenBank();
  ASSERT_NE(bank_, nullptr);
  EXPECT_EQ(bank_->store().ListRounds("e")->size(), 3u);
  ExpectVerified(*bank_);
}

TEST_F(StackingTest, AForkOfAnEmptyBankStacksItsOwnFirstRound) {
  ASSERT_TRUE(bank_->CreateBank(Info("e")).ok());
  ASSERT_TRUE(bank_->ForkBank("e", 0, "f").ok());
  ASSERT_TRUE(bank_->ForkBank("e", 0, "g").ok());
  EXPECT_EQ(bank_->GetBank("f")->parent, "e");
  EXPECT_EQ(bank_->GetBank("f")->fork_round, 0);
  const std::int64_t in_f = Recorded("f", Linspace(0.0, 1.0, 30), 51, Outcome::kSuccess);
  const std::int64_t in_g = Recorded("g", Linspace(0.0, 0.6, 18), 52, Outcome::kFailure);

  auto f1 = bank_->StackRound(
      "f", {.rule = AdmissionRule::kJoint, .aligner = {}, .dry_run = false, .expected_round = 0});
  ASSERT_TRUE(f1.ok()) << f1.status().ToString();
  ASSERT_EQ(f1->episodes.size(), 1u) << "a fork stacks only its own episodes";
  EXPECT_EQ(f1->episodes[0].episode_id, in_f);
  ASSERT_TRUE(f1->episodes[0].admitted) << f1->episodes[0].reason;
  EXPECT_EQ(f1->round, 1);
  auto g1 = bank_->StackRound(
      "g", {.rule = AdmissionRule::kFailure, .aligner = {}, .dry_run = false, .expected_round = 0});
  ASSERT_TRUE(g1.ok()) << g1.status().ToString();
  ASSERT_EQ(g1->episodes.size(), 1u);
  EXPECT_EQ(g1->episodes[0].episode_id, in_g);
  ASSERT_TRUE(g1->episodes[0].admitted) << g1->episodes[0].reason;
  auto g_trace = bank_->store().ReadTrace(g1->episodes[0].trace_id);
  ASSERT_TRUE(g_trace.ok());
  EXPECT_EQ(g_trace->data.progress, RoundZeroRule(18));

  // Each branch sees its own round 1 only; the parent stays empty at round 0.
  EXPECT_EQ(TraceIdsOfRound(*bank_, "f", 1), std::set<std::int64_t>{f1->episodes[0].trace_id});
  EXPECT_EQ(TraceIdsOfRound(*bank_, "g", 1), std::set<std::int64_t>{g1->episodes[0].trace_id});
  EXPECT_TRUE(bank_->store().ListTraces("e")->empty());
  EXPECT_EQ(bank_->store().ListRounds("e")->size(), 1u);
  EXPECT_EQ(bank_->store().ListRounds("f")->size(), 2u);
  auto f_trace = bank_->store().ReadTrace(f1->episodes[0].trace_id);
  ASSERT_TRUE(f_trace.ok());
  const std::vector<float> z(f_trace->data.keys.begin(), f_trace->data.keys.begin() + kKeyDim);
  EXPECT_EQ(RetrievedIds(Retrieve("f", 0, z)), std::set<std::int64_t>{f1->episodes[0].trace_id});
  EXPECT_EQ(RetrievedIds(Retrieve("g", 0, z)), std::set<std::int64_t>{g1->episodes[0].trace_id});
  EXPECT_TRUE(RetrievedIds(Retrieve("e", 0, z)).empty());

  // The fork's round 2 aligns against its own round 1.
  const std::int64_t next = Recorded("f", Linspace(0.0, 1.0, 60), 53, Outcome::kSuccess);
  auto f2 = bank_->StackRound(
      "f", {.rule = AdmissionRule::kSuccess, .aligner = {}, .dry_run = false, .expected_round = 1});
  ASSERT_TRUE(f2.ok()) << f2.status().ToString();
  ASSERT_EQ(f2->episodes.size(), 1u);
  EXPECT_EQ(f2->episodes[0].episode_id, next);
  ASSERT_TRUE(f2->episodes[0].admitted) << f2->episodes[0].reason;
  EXPECT_EQ(f2->episodes[0].normalized_length, 30) << "on the clock of the fork's round 1 (one trace of 30)";
  ExpectVerified(*bank_);
}

// ---- Which rounds a rollout sees --------------------------------------------------------

TEST_F(StackingTest, ARolloutNeverRetrievesItsOwnEpisodeOrItsOwnRound) {
  MakeBank("b");
  const std::set<std::int64_t> round0 = TraceIdsOfRound(*bank_, "b", 0);
  // A rollout whose keys are its own (noisier than round 0's): an exact match can only
  // come from its own steps.
  const SessionInfo a = RecordRollout("b", Linspace(0.0, 1.0, 30), 21, /*noise=*/0.1);
  ASSERT_EQ(a.as_of_round, 0);
  auto episode = bank_->store().ReadEpisode(a.episode_id);
  ASSERT_TRUE(episode.ok());
  for (int j : {0, 10, 15, 29}) {
    const std::vector<float> z(episode->keys.begin() + j * kKeyDim,
                               episode->keys.begin() + (j + 1) * kKeyDim);
    for (std::uint64_t session : {a.session_id, std::uint64_t{0}}) {
      const RetrieveResult r = Retrieve("b", session, z);
      for (std::int64_t id : RetrievedIds(r)) EXPECT_EQ(round0.count(id), 1u) << "trace " << id;
      EXPECT_LT(BestSimilarity(r), 0.9999f) << "step " << j << ": the pending episode was retrieved";
      EXPECT_EQ(r.round, 0);
    }
  }
  ASSERT_TRUE(bank_->FinishEpisode(a.episode_id, Outcome::kSuccess).ok());
  // A second rollout of round 0 is still open while round 1 commits.
  auto b = bank_->OpenSession("b", "pick");
  ASSERT_TRUE(b.ok());
  auto stacked = bank_->StackRound(
      "b", {.rule = AdmissionRule::kSuccess, .aligner = {}, .dry_run = false, .expected_round = 0});
  ASSERT_TRUE(stacked.ok()) << stacked.status().ToString();
  ASSERT_EQ(stacked->episodes.size(), 1u);
  ASSERT_TRUE(stacked->episodes[0].admitted) << stacked->episodes[0].reason;
  const std::int64_t trace = stacked->episodes[0].trace_id;
  auto t = bank_->store().ReadTrace(trace);
  ASSERT_TRUE(t.ok());
  ASSERT_GE(t->data.length, 2 * kStride);

  // Queries equal to anchors of the new trace: the rollouts of round 0 never see it.
  for (int anchor : {0, kStride, 2 * kStride}) {
    const std::vector<float> z(t->data.keys.begin() + anchor * kKeyDim,
                               t->data.keys.begin() + (anchor + 1) * kKeyDim);
    for (std::uint64_t session : {a.session_id, b->session_id}) {
      const RetrieveResult r = Retrieve("b", session, z);
      EXPECT_EQ(RetrievedIds(r).count(trace), 0u) << "a round-0 rollout retrieved a round-1 trace";
      for (std::int64_t id : RetrievedIds(r)) EXPECT_EQ(round0.count(id), 1u);
      EXPECT_LT(BestSimilarity(r), 0.9999f);
      EXPECT_EQ(r.round, 0);
    }
    EXPECT_EQ(RetrievedIds(Retrieve("b", 0, z, 0)).count(trace), 0u) << "stateless at round 0";
    // A rollout opened after the stack, and a stateless query of the latest round, do.
    auto c = bank_->OpenSession("b", "pick");
    ASSERT_TRUE(c.ok());
    EXPECT_EQ(c->as_of_round, 1);
    const RetrieveResult rc = Retrieve("b", c->session_id, z);
    EXPECT_EQ(RetrievedIds(rc).count(trace), 1u);
    EXPECT_EQ(rc.round, 1);
    ASSERT_FALSE(rc.windows.success.empty());
    EXPECT_EQ(rc.windows.success[0].trace_id, trace);
    EXPECT_GT(rc.windows.success[0].similarity, 0.9999f);
    EXPECT_EQ(RetrievedIds(Retrieve("b", 0, z)).count(trace), 1u);
    ASSERT_TRUE(bank_->CloseSession(c->session_id).ok());
  }
  EXPECT_EQ(bank_->GetSession(a.session_id)->as_of_round, 0);
  EXPECT_EQ(bank_->GetSession(b->session_id)->as_of_round, 0);
}

// ---- Pinning, forking, reopening ---------------------------------------------------------

TEST_F(StackingTest, PinsAndForksHoldAcrossStacksAndAReopen) {
  MakeBank("b");
  Recorded("b", Linspace(0.0, 1.0, 30), 31, Outcome::kSuccess);
  Recorded("b", Linspace(0.0, 0.5, 15), 32, Outcome::kFailure);
  ASSERT_TRUE(
      bank_
          ->StackRound("b",
                       {.rule = AdmissionRule::kJoint, .aligner = {}, .dry_run = false, .expected_round = 0})
          .ok());
  const std::set<std::int64_t> round1 = TraceIdsOfRound(*bank_, "b", 1);
  ASSERT_EQ(round1.size(), 2u);

  // Pinned to round 0: new sessions (and their episodes) see round 0 even though 1 exists.
  EXPECT_EQ(bank_->PinRound("b", 4).code(), StatusCode::kNotFound);
  EXPECT_EQ(bank_->PinRound("nope", 0).code(), StatusCode::kNotFound);
  EXPECT_FALSE(bank_->GetBank("b")->pinned_round.has_value());
  ASSERT_TRUE(bank_->PinRound("b", 0).ok());
  EXPECT_EQ(bank_->GetBank("b")->pinned_round, std::optional<std::int64_t>(0));
  EXPECT_EQ(bank_->store().GetBank("b")->pinned_round, std::optional<std::int64_t>(0));
  auto pinned = bank_->OpenSession("b", "pick", {.record = true, .as_of_round = std::nullopt});
  ASSERT_TRUE(pinned.ok());
  EXPECT_EQ(pinned->as_of_round, 0);
  EXPECT_EQ(bank_->store().GetEpisode(pinned->episode_id)->collected_round, 0);
  auto r1 = bank_->store().ReadTrace(*round1.begin());
  ASSERT_TRUE(r1.ok());
  const std::vector<float> z1(r1->data.keys.begin(), r1->data.keys.begin() + kKeyDim);
  for (std::int64_t id : RetrievedIds(Retrieve("b", pinned->session_id, z1))) EXPECT_EQ(round1.count(id), 0u);
  const RetrieveResult stateless_pinned = Retrieve("b", 0, z1);
  EXPECT_EQ(stateless_pinned.round, 0);
  for (std::int64_t id : RetrievedIds(stateless_pinned)) EXPECT_EQ(round1.count(id), 0u);
  // An explicit round still works while pinned.
  auto explicit1 = bank_->OpenSession("b", "pick", {.record = false, .as_of_round = 1});
  ASSERT_TRUE(explicit1.ok());
  EXPECT_EQ(explicit1->as_of_round, 1);
  ASSERT_TRUE(bank_->PinRound("b", std::nullopt).ok());
  auto unpinned = bank_->OpenSession("b", "pick");
  ASSERT_TRUE(unpinned.ok());
  EXPECT_EQ(unpinned->as_of_round, 1);

  // A fork at round 1; then round 2 is stacked on the parent and the fork never sees it.
  EXPECT_EQ(bank_->ForkBank("b", 5, "f").code(), StatusCode::kNotFound);
  ASSERT_TRUE(bank_->ForkBank("b", 1, "f").ok());
  auto f = bank_->GetBank("f");
  ASSERT_TRUE(f.ok());
  EXPECT_EQ(f->parent, "b");
  EXPECT_EQ(f->fork_round, 1);
  EXPECT_EQ(bank_->ForkBank("b", 1, "f").code(), StatusCode::kAlreadyExists);
  Recorded("b", Linspace(0.0, 1.0, 40), 33, Outcome::kSuccess);
  Recorded("b", Linspace(0.0, 1.0, 20), 34, Outcome::kSuccess);
  auto parent2 = bank_->StackRound(
      "b", {.rule = AdmissionRule::kSuccess, .aligner = {}, .dry_run = false, .expected_round = 1});
  ASSERT_TRUE(parent2.ok()) << parent2.status().ToString();
  const std::set<std::int64_t> round2 = TraceIdsOfRound(*bank_, "b", 2);
  ASSERT_EQ(round2.size(), 2u);
  EXPECT_EQ(bank_->store().ListRounds("f")->size(), 2u);

  // The fork stacks its own round 2 from its own rollouts.
  const SessionInfo fs1 = RecordRollout("f", Linspace(0.0, 0.5, 20), 35);
  EXPECT_EQ(fs1.as_of_round, 1);
  ASSERT_TRUE(bank_->FinishEpisode(fs1.episode_id, Outcome::kFailure).ok());
  auto fork2 = bank_->StackRound(
      "f", {.rule = AdmissionRule::kJoint, .aligner = {}, .dry_run = false, .expected_round = 1});
  ASSERT_TRUE(fork2.ok()) << fork2.status().ToString();
  ASSERT_EQ(fork2->episodes.size(), 1u) << "the parent's episodes are not the fork's";
  ASSERT_TRUE(fork2->episodes[0].admitted) << fork2->episodes[0].reason;
  const std::int64_t fork_trace = fork2->episodes[0].trace_id;
  EXPECT_EQ(TraceIdsOfRound(*bank_, "b", 2).count(fork_trace), 0u);

  // Queries equal to anchors of the parent's round-2 traces and the fork's own trace.
  std::vector<std::vector<float>> queries;
  for (std::int64_t id : round2) {
    auto t = bank_->store().ReadTrace(id);
    ASSERT_TRUE(t.ok());
    for (int s = 0; s < t->data.length; s += kStride) {
      queries.emplace_back(t->data.keys.begin() + s * kKeyDim, t->data.keys.begin() + (s + 1) * kKeyDim);
    }
  }
  auto ft = bank_->store().ReadTrace(fork_trace);
  ASSERT_TRUE(ft.ok());
  const std::vector<float> zf(ft->data.keys.begin(), ft->data.keys.begin() + kKeyDim);
  std::vector<std::set<std::int64_t>> fork_results;
  for (const std::vector<float>& z : queries) {
    const RetrieveResult r = Retrieve("f", 0, z);
    fork_results.push_back(RetrievedIds(r));
    for (std::int64_t id : RetrievedIds(r))
      EXPECT_EQ(round2.count(id), 0u) << "the fork retrieved the parent's round 2";
    EXPECT_LT(BestSimilarity(r), 0.9999f);
    auto fsess = bank_->OpenSession("f", "pick");
    ASSERT_TRUE(fsess.ok());
    for (std::int64_t id : RetrievedIds(Retrieve("f", fsess->session_id, z))) EXPECT_EQ(round2.count(id), 0u);
    ASSERT_TRUE(bank_->CloseSession(fsess->session_id).ok());
  }
  EXPECT_EQ(RetrievedIds(Retrieve("b", 0, queries[0])).count(*round2.begin()), 1u)
      << "the parent does see it";
  EXPECT_EQ(RetrievedIds(Retrieve("b", 0, zf)).count(fork_trace), 0u)
      << "the parent never sees the fork's round";
  EXPECT_EQ(RetrievedIds(Retrieve("f", 0, zf)).count(fork_trace), 1u);
  // Fork of the fork, at the fork's round 2.
  ASSERT_TRUE(bank_->ForkBank("f", 2, "ff").ok());
  EXPECT_EQ(RetrievedIds(Retrieve("ff", 0, zf)).count(fork_trace), 1u);
  for (std::int64_t id : RetrievedIds(Retrieve("ff", 0, queries[0]))) EXPECT_EQ(round2.count(id), 0u);
  ASSERT_TRUE(bank_->PinRound("b", 1).ok());
  ExpectVerified(*bank_);

  // Reopen: rounds, pins, forks, episodes and retrieval are the same.
  const auto states_b = States(*bank_, "b");
  const auto states_f = States(*bank_, "f");
  const auto rounds_b = bank_->store().ListRounds("b")->size();
  bank_.reset();
  bank_ = OpenBank();
  ASSERT_NE(bank_, nullptr);
  EXPECT_EQ(bank_->GetBank("b")->pinned_round, std::optional<std::int64_t>(1));
  EXPECT_EQ(bank_->GetBank("f")->parent, "b");
  EXPECT_EQ(bank_->GetBank("f")->fork_round, 1);
  EXPECT_EQ(bank_->GetBank("ff")->parent, "f");
  EXPECT_EQ(bank_->store().ListRounds("b")->size(), rounds_b);
  EXPECT_EQ(bank_->store().ListRounds("f")->size(), 3u);
  EXPECT_EQ(States(*bank_, "b"), states_b);
  EXPECT_EQ(States(*bank_, "f"), states_f);
  auto after = bank_->OpenSession("b", "pick");
  ASSERT_TRUE(after.ok());
  EXPECT_EQ(after->as_of_round, 1) << "the pin survives the reopen";
  for (std::size_t i = 0; i < queries.size(); ++i) {
    EXPECT_EQ(RetrievedIds(Retrieve("f", 0, queries[i])), fork_results[i]) << "query " << i;
  }
  EXPECT_EQ(RetrievedIds(Retrieve("f", 0, zf)).count(fork_trace), 1u);
  EXPECT_EQ(RetrievedIds(Retrieve("b", 0, zf)).count(fork_trace), 0u);
  std::vector<std::int64_t> unfinished;
  ASSERT_TRUE(bank_->ListEpisodes("b", {}, &unfinished).ok());
  EXPECT_EQ(unfinished, std::vector<std::int64_t>{pinned->episode_id})
      << "its session died with the old engine";
  ExpectVerified(*bank_);
}

TEST_F(StackingTest, BackupOfTheEngineOpensAsTheSameBank) {
  MakeBank("b");
  Recorded("b", Linspace(0.0, 1.0, 30), 41, Outcome::kSuccess);
  ASSERT_TRUE(bank_->StackRound("b", {}).ok());
  ASSERT_TRUE(bank_->ForkBank("b", 0, "f0").ok());
  const std::string target = (dir_ / "copy.db").string();
  auto bytes = bank_->Backup(target);
  ASSERT_TRUE(bytes.ok()) << bytes.status().ToString();
  EXPECT_EQ(bank_->Backup(target).status().code(), StatusCode::kAlreadyExists);
  auto copy = TraceBank::Open(target);
  ASSERT_TRUE(copy.ok()) << copy.status().ToString();
  EXPECT_EQ((*copy)->store().ListRounds("b")->size(), 2u);
  EXPECT_EQ((*copy)->GetBank("f0")->parent, "b");
  EXPECT_EQ(TraceIdsOfRound(**copy, "b", 1), TraceIdsOfRound(*bank_, "b", 1));
  ExpectVerified(**copy);
}


// SPEC §6 / issue: after a crash in the middle of stacking, the bank is at round r or r+1
// with every admission decision, never between. A child process stacks a round of 48
// episodes and is killed with SIGKILL after a delay; whatever the delay, the reopened
// bank is whole.
TEST_F(StackingTest, AStackKilledMidwayLeavesRoundROrRPlusOneNeverBetween) {
  MakeBank("b");
  std::vector<std::int64_t> episodes;
  for (int i = 0; i < 48; ++i) {
    episodes.push_back(Recorded("b", Linspace(0.0, i % 2 == 0 ? 1.0 : 0.5, 60 + i), 100 + static_cast<unsigned>(i),
                                i % 2 == 0 ? Outcome::kSuccess : Outcome::kFailure));
  }
  bank_.reset();
  int committed_runs = 0, untouched_runs = 0;
  for (int delay_ms : {0, 2, 5, 10, 20, 40, 80, 160}) {
    const std::string copy = (dir_ / ("crash_" + std::to_string(delay_ms) + ".db")).string();
    fs::copy_file(db_, copy, fs::copy_options::overwrite_existing);
    const pid_t pid = fork();
    ASSERT_GE(pid, 0);
    if (pid == 0) {
      auto bank = TraceBank::Open(copy);
      if (!bank.ok()) _exit(2);
      StackOptions o;
      o.rule = AdmissionRule::kJoint;
      _exit((*bank)->StackRound("b", o).ok() ? 0 : 3);
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(delay_ms));
    kill(pid, SIGKILL);
    int status = 0;
    ASSERT_EQ(waitpid(pid, &status, 0), pid);
    ASSERT_FALSE(WIFEXITED(status) && WEXITSTATUS(status) != 0) << "the child's stack failed: " << WEXITSTATUS(status);

    auto reopened = TraceBank::Open(copy);
    ASSERT_TRUE(reopened.ok()) << reopened.status().ToString();
    TraceBank& bank = **reopened;
    auto rounds = bank.store().ListRounds("b");
    ASSERT_TRUE(rounds.ok());
    const std::map<std::int64_t, EpisodeState> states = States(bank, "b");
    ASSERT_EQ(states.size(), episodes.size());
    if (rounds->size() == 1) {
      ++untouched_runs;
      for (const auto& [id, state] : states) EXPECT_EQ(state, EpisodeState::kLabeled) << "episode " << id;
      EXPECT_TRUE(TraceIdsOfRound(bank, "b", 1).empty());
    } else {
      ++committed_runs;
      ASSERT_EQ(rounds->size(), 2u) << "delay " << delay_ms;
      for (const auto& [id, state] : states) EXPECT_EQ(state, EpisodeState::kAdmitted) << "episode " << id;
      EXPECT_EQ(TraceIdsOfRound(bank, "b", 1).size(), episodes.size());
    }
    ExpectVerified(bank);
  }
  std::printf("killed stacks: %d left the bank at round 0, %d at round 1\n", untouched_runs, committed_runs);
  EXPECT_GT(untouched_runs + committed_runs, 0);
}

}  // namespace
}  // namespace traceflow::bank
