// Tests of the PostgreSQL store against a real server this binary starts (initdb in a
// temporary folder, common/process/temporary_postgres.h): the same operations on SQLite and on
// PostgreSQL give the same answers (store reads, Retrieve windows bitwise, stacks), copies
// between the two engines are exact both ways, two stores on one database behave as two
// writers of one SQLite file, a restarted database loses and duplicates nothing, a
// replica loads what another one committed, and bad input is refused clearly.
#include <chrono>
#include <cstring>
#include <filesystem>
#include <map>
#include <memory>
#include <mutex>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "bank/postgres_db.h"
#include "bank/trace_bank.h"
#include "bank/trace_store.h"
#include "common/process/temporary_postgres.h"
#include "tests/support/random_traces.h"
#include "tests/support/temp_dir.h"

namespace traceflow::bank {
namespace {

using testing::TempDir;
using process::TemporaryPostgres;
using testing_support::UnitVector;

constexpr int kKeyDim = 16;
constexpr int kActionDim = 4;

TemporaryPostgres* g_server = nullptr;

class PostgresEnvironment : public ::testing::Environment {
 public:
  void SetUp() override {
    std::string error;
    server_ = TemporaryPostgres::Start(error);
    ASSERT_NE(server_, nullptr) << error;
    g_server = server_.get();
  }
  void TearDown() override {
    g_server = nullptr;
    server_.reset();
  }

 private:
  std::unique_ptr<TemporaryPostgres> server_;
};

const auto* const kEnvironment = ::testing::AddGlobalTestEnvironment(new PostgresEnvironment);

BankInfo Info(const std::string& name = "bank") {
  BankInfo b;
  b.name = name;
  b.key_dim = kKeyDim;
  b.action_dim = kActionDim;
  b.anchor_stride = 3;
  b.head_input_dim = 5;
  return b;
}

TraceData Trace(std::mt19937& rng, const std::string& task, Outcome outcome, int length, bool progress) {
  TraceData t = testing_support::RandomTrace(rng, task, outcome, length, kKeyDim, kActionDim);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  for (int s = 0; s < length; ++s) {
    t.gripper.push_back(u(rng));
    for (int c = 0; c < 5; ++c) t.head_inputs.push_back(u(rng));
    if (progress) t.progress.push_back(static_cast<float>(s) / static_cast<float>(std::max(1, length - 1)));
  }
  t.metadata_json = R"({"note":"üñí \"quoted\"","n":)" + std::to_string(length) + "}";
  return t;
}

std::unique_ptr<TraceStore> OpenStore(const std::string& location, TraceStoreOptions options = {}) {
  auto store = TraceStore::Open(location, options);
  EXPECT_TRUE(store.ok()) << store.status().ToString();
  return store.ok() ? std::move(*store) : nullptr;
}

// The same sequence of writes through the store's API: banks, a head, round 0, two rounds,
// episodes in every state, a pin and a fork. Deterministic for a seed.
void BuildStore(TraceStore& store, unsigned seed) {
  std::mt19937 rng(seed);
  ASSERT_TRUE(store.RegisterHead({std::string(64, 'a'), R"({"arch":"mlp"})", "/heads/a.safetensors"}).ok());
  ASSERT_TRUE(store.CreateBank(Info()).ok());
  BankInfo headed = Info("headed");
  headed.head_fingerprint = std::string(64, 'a');
  ASSERT_TRUE(store.CreateBank(headed).ok());
  std::vector<TraceData> round0;
  for (int i = 0; i < 12; ++i) {
    round0.push_back(Trace(rng, i % 3 == 0 ? "pack" : "stack", i % 4 == 0 ? Outcome::kFailure : Outcome::kSuccess,
                           5 + i, false));
  }
  auto ids = store.ImportTraces("bank", round0);
  ASSERT_TRUE(ids.ok()) << ids.status().ToString();
  for (int r = 1; r <= 2; ++r) {
    std::vector<TraceData> round;
    for (int i = 0; i < 3; ++i) round.push_back(Trace(rng, "pack", Outcome::kSuccess, 7 + i, true));
    ASSERT_TRUE(store.CommitRound("bank", round).ok());
  }
  // Episodes: labeled, truncated, still recording, admitted and rejected by a stack.
  std::vector<std::int64_t> episodes;
  for (int e = 0; e < 4; ++e) {
    auto id = store.CreateEpisode("bank", "pack", 2, 1000u + static_cast<unsigned>(e));
    ASSERT_TRUE(id.ok()) << id.status().ToString();
    episodes.push_back(*id);
    EpisodeSteps steps;
    steps.count = 6;
    for (int s = 0; s < 6; ++s) {
      const auto key = UnitVector(rng, kKeyDim);
      steps.keys.insert(steps.keys.end(), key.begin(), key.end());
      for (int c = 0; c < kActionDim; ++c) steps.actions.push_back(0.25f * static_cast<float>(s + c + e));
      steps.gripper.push_back(0.5f);
    }
    ASSERT_TRUE(store.AppendEpisodeSteps(*id, steps).ok());
  }
  ASSERT_TRUE(store.FinishEpisode(episodes[0], Outcome::kSuccess, R"({"by":"test"})", false).ok());
  ASSERT_TRUE(store.FinishEpisode(episodes[1], Outcome::kFailure, "", false).ok());
  EpisodeCompleteness truncated;
  truncated.executed_steps = 9;
  ASSERT_TRUE(store.FinishEpisode(episodes[2], Outcome::kSuccess, "", false, truncated).ok());
  auto empty = store.CreateEpisode("bank", "pack", 2, 77);
  ASSERT_TRUE(empty.ok());
  auto discarded = store.DiscardEmptyEpisode(*empty);
  ASSERT_TRUE(discarded.ok() && *discarded);
  // A stack: episode 0 admitted as a trace, 1 and 2 rejected.
  std::vector<TraceData> admitted{Trace(rng, "pack", Outcome::kSuccess, 6, true)};
  std::vector<EpisodeDecision> decisions{{episodes[0], 0, ""}, {episodes[1], -1, "failure"}, {episodes[2], -1, "truncated"}};
  auto stacked = store.CommitStackedRound("bank", 2, admitted, decisions);
  ASSERT_TRUE(stacked.ok()) << stacked.status().ToString();
  ASSERT_TRUE(store.PinRound("bank", 2).ok());
  ASSERT_TRUE(store.ForkBank("bank", 1, "bank-fork").ok());
  std::vector<TraceData> fork_round{Trace(rng, "stack", Outcome::kFailure, 4, true)};
  ASSERT_TRUE(store.CommitRound("bank-fork", fork_round).ok());
}

template <typename T>
std::vector<T> Or(Result<std::vector<T>> r) {
  EXPECT_TRUE(r.ok()) << r.status().ToString();
  return r.ok() ? std::move(*r) : std::vector<T>{};
}

// Everything the store's API reads, as text, for comparing two stores (timestamps left out:
// two stores built at different times differ there only).
std::string Describe(const TraceStore& store, bool with_times) {
  std::string out;
  auto add = [&](const std::string& s) { out += s + "\n"; };
  for (const BankInfo& b : Or(store.ListBanks())) {
    add("bank " + b.name + " " + std::to_string(b.key_dim) + " " + std::to_string(b.action_dim) + " " +
        std::to_string(b.anchor_stride) + " " + b.head_fingerprint + " " + std::to_string(b.head_input_dim) + " pin " +
        (b.pinned_round ? std::to_string(*b.pinned_round) : "-") + " parent " + b.parent + " " +
        std::to_string(b.fork_round));
    for (const RoundInfo& r : Or(store.ListRounds(b.name))) {
      add(" round " + std::to_string(r.round) + " " + std::to_string(r.traces.success) + "/" +
          std::to_string(r.traces.failure) + (with_times ? " t" + std::to_string(r.created_unix_s) : ""));
    }
    auto stats = store.Stats(b.name);
    EXPECT_TRUE(stats.ok()) << stats.status().ToString();
    if (stats.ok()) {
      add(" stats " + std::to_string(stats->traces.success) + " " + std::to_string(stats->traces.failure) + " " +
          std::to_string(stats->steps.success) + " " + std::to_string(stats->anchors.failure) + " " +
          std::to_string(stats->truncated_episodes));
    }
    for (const TraceSummary& t : Or(store.ListTraces(b.name))) {
      auto full = store.ReadTrace(t.trace_id);
      EXPECT_TRUE(full.ok()) << full.status().ToString();
      if (!full.ok()) continue;
      const TraceData& d = full->data;
      std::string bytes;
      for (const auto* v : {&d.keys, &d.actions, &d.progress, &d.gripper, &d.head_inputs}) {
        bytes.append(reinterpret_cast<const char*>(v->data()), v->size() * sizeof(float));
      }
      add(" trace " + std::to_string(t.trace_id) + " task " + d.task + " r" + std::to_string(t.round) + " o" +
          std::to_string(static_cast<int>(d.outcome)) + " L" + std::to_string(d.length) + " " + d.metadata_json +
          " bytes " + std::to_string(std::hash<std::string>{}(bytes)));
    }
    int anchors = 0;
    EXPECT_TRUE(store
                    .ForEachAnchor(b.name, kLatestRound,
                                   [&](Outcome o, const float* key, const AnchorRef& ref) {
                                     out += " a" + std::to_string(ref.trace_id) + ":" + std::to_string(ref.step) + ":" +
                                            std::to_string(static_cast<int>(o)) + ":" + std::to_string(key[0]) + ":" +
                                            std::to_string(ref.progress);
                                     ++anchors;
                                     return Status::Ok();
                                   })
                    .ok());
    add(" anchors " + std::to_string(anchors));
    for (const EpisodeInfo& e : Or(store.ListEpisodes(b.name))) {
      auto data = store.ReadEpisode(e.episode_id);
      EXPECT_TRUE(data.ok()) << data.status().ToString();
      add(" episode " + std::to_string(e.episode_id) + " " + e.task + " " + EpisodeStateName(e.state) + " o" +
          (e.outcome ? std::to_string(static_cast<int>(*e.outcome)) : "-") + " L" + std::to_string(e.length) + " " +
          e.metadata_json + " trace " + std::to_string(e.trace_id) + " " + e.reason + " trunc " +
          std::to_string(e.truncated) + " " + e.truncated_reason + " session " + std::to_string(e.session_id) +
          (data.ok() ? " keys " + std::to_string(data->keys.size()) + " g" + std::to_string(data->gripper.size()) : ""));
    }
    // Pages, totals and counts as the inspector asks for them (one SQL text, both engines).
    for (std::int64_t offset : {0, 1, 3}) {
      EpisodeFilter f;
      f.offset = offset;
      f.limit = 2;
      if (offset == 3) f.states = {EpisodeState::kLabeled, EpisodeState::kRejected};
      auto page = store.ListEpisodesPage(b.name, f, true);
      EXPECT_TRUE(page.ok()) << page.status().ToString();
      if (!page.ok()) continue;
      add(" page@" + std::to_string(offset) + " total " + std::to_string(page->total));
      for (const EpisodeInfo& e : page->episodes) add(" " + std::to_string(e.episode_id));
      for (const EpisodeCount& c : page->counts) {
        add(" c" + std::to_string(c.collected_round) + ":" + EpisodeStateName(c.state) + ":" +
            (c.outcome ? std::to_string(static_cast<int>(*c.outcome)) : "-") + ":" + std::to_string(c.truncated) + "=" +
            std::to_string(c.count));
      }
    }
  }
  auto head = store.GetHead(std::string(64, 'a'));
  if (head.ok()) add("head " + head->metadata_json + " " + head->path);
  return out;
}

TEST(PostgresStoreTest, TheSameWritesGiveTheSameStoreAsSqlite) {
  ASSERT_NE(g_server, nullptr);
  TempDir dir;
  auto sqlite = OpenStore((dir.path() / "bank.db").string());
  auto pg = OpenStore(g_server->FreshStoreUrl());
  ASSERT_TRUE(sqlite && pg);
  EXPECT_TRUE(pg->IsPostgres());
  EXPECT_FALSE(sqlite->IsPostgres());
  BuildStore(*sqlite, 7);
  BuildStore(*pg, 7);
  const std::string a = Describe(*sqlite, false), b = Describe(*pg, false);
  EXPECT_GT(a.size(), 2000u);
  EXPECT_EQ(a, b);
  EXPECT_TRUE(pg->IntegrityCheck().ok()) << pg->IntegrityCheck().ToString();
  auto version = pg->SchemaVersion();
  ASSERT_TRUE(version.ok()) << version.status().ToString();
  EXPECT_EQ(*version, TraceStore::LatestSchemaVersion());
  // The same errors too.
  EXPECT_EQ(pg->CreateBank(Info()).code(), StatusCode::kAlreadyExists);
  EXPECT_EQ(pg->CommitStackedRound("bank", 1, {}, {}).status().code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(pg->GetEpisode(999999).status().code(), StatusCode::kNotFound);
  std::mt19937 rng(1);
  TraceData bad = Trace(rng, "pack", Outcome::kSuccess, 4, false);
  bad.actions[3] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ(pg->ImportTraces("headed", {bad}).status().code(), StatusCode::kInvalidArgument);
}

TEST(PostgresStoreTest, CopiesAreExactBothWaysAndBackupWritesSqlite) {
  ASSERT_NE(g_server, nullptr);
  TempDir dir;
  auto sqlite = OpenStore((dir.path() / "a.db").string());
  ASSERT_TRUE(sqlite);
  BuildStore(*sqlite, 11);
  auto pg = OpenStore(g_server->FreshStoreUrl());
  ASSERT_TRUE(pg);
  auto rows = sqlite->CopyTo(*pg);
  ASSERT_TRUE(rows.ok()) << rows.status().ToString();
  EXPECT_GT(*rows, 100);
  auto back = OpenStore((dir.path() / "b.db").string());
  ASSERT_TRUE(back);
  ASSERT_TRUE(pg->CopyTo(*back).ok());
  auto d1 = sqlite->ContentDigest(), d2 = pg->ContentDigest(), d3 = back->ContentDigest();
  ASSERT_TRUE(d1.ok() && d2.ok() && d3.ok()) << d2.status().ToString();
  EXPECT_EQ(*d1, *d2);
  EXPECT_EQ(*d1, *d3);
  EXPECT_EQ(Describe(*sqlite, true), Describe(*pg, true));
  // The copy's ids go on after the copied ones.
  std::mt19937 rng(3);
  auto next = pg->CommitRound("bank-fork", {Trace(rng, "pack", Outcome::kSuccess, 5, true)});
  ASSERT_TRUE(next.ok()) << next.status().ToString();
  auto ep = pg->CreateEpisode("bank", "pack", 3, 5);
  ASSERT_TRUE(ep.ok()) << ep.status().ToString();
  EXPECT_TRUE(pg->IntegrityCheck().ok());
  EXPECT_NE(*pg->ContentDigest(), *d1);  // a digest sees a change
  // Into a store that holds anything: refused, nothing written.
  EXPECT_EQ(sqlite->CopyTo(*pg).status().code(), StatusCode::kFailedPrecondition);
  // Backup of a PostgreSQL store: an SQLite file equal to it, opened like any bank file.
  const std::string backup = (dir.path() / "backup.db").string();
  auto bytes = pg->Backup(backup);
  ASSERT_TRUE(bytes.ok()) << bytes.status().ToString();
  EXPECT_GT(*bytes, 4096);
  auto restored = OpenStore(backup);
  ASSERT_TRUE(restored);
  EXPECT_EQ(*restored->ContentDigest(), *pg->ContentDigest());
  EXPECT_TRUE(restored->IntegrityCheck().ok());
  EXPECT_EQ(pg->Backup(backup).status().code(), StatusCode::kAlreadyExists);
}

// Windows, ids and progress of 50 sessions × 20 queries, compared bit for bit.
TEST(PostgresStoreTest, RetrieveAnswersAndStacksAreIdenticalOnBothEngines) {
  ASSERT_NE(g_server, nullptr);
  TempDir dir;
  const std::string file = (dir.path() / "bank.db").string();
  const std::string url = g_server->FreshStoreUrl();
  {
    auto sqlite = OpenStore(file);
    ASSERT_TRUE(sqlite);
    std::mt19937 rng(5);
    ASSERT_TRUE(sqlite->CreateBank(Info()).ok());
    std::vector<TraceData> traces;
    for (int i = 0; i < 60; ++i) {
      traces.push_back(Trace(rng, i % 2 ? "pack" : "stack", i % 3 == 0 ? Outcome::kFailure : Outcome::kSuccess,
                             20 + i % 7, false));
    }
    ASSERT_TRUE(sqlite->ImportTraces("bank", traces).ok());
    auto pg = OpenStore(url);
    ASSERT_TRUE(pg);
    ASSERT_TRUE(sqlite->CopyTo(*pg).ok());
  }
  TraceBankOptions options;
  options.warm_trace_cache = false;
  auto a = TraceBank::Open(file, options);
  auto b = TraceBank::Open(url, options);
  ASSERT_TRUE(a.ok() && b.ok()) << b.status().ToString();
  std::mt19937 rng(9);
  int windows = 0;
  for (int s = 0; s < 50; ++s) {
    const std::string task = s % 2 ? "pack" : "stack";
    SessionOptions so;
    so.record = s < 10;
    auto sa = (*a)->OpenSession("bank", task, so);
    auto sb = (*b)->OpenSession("bank", task, so);
    ASSERT_TRUE(sa.ok() && sb.ok()) << sb.status().ToString();
    EXPECT_EQ(sa->episode_id, sb->episode_id);
    for (int q = 0; q < 20; ++q) {
      RetrieveRequest r;
      r.bank = "bank";
      r.token = UnitVector(rng, kKeyDim);
      r.n_exec = q == 0 ? 0 : 3;
      r.horizon = 6;
      r.session_id = sa->session_id;
      auto ra = (*a)->Retrieve(r);
      r.session_id = sb->session_id;
      auto rb = (*b)->Retrieve(r);
      ASSERT_TRUE(ra.ok() && rb.ok()) << rb.status().ToString();
      EXPECT_EQ(ra->round, rb->round);
      ASSERT_EQ(ra->windows.progress.has_value(), rb->windows.progress.has_value());
      if (ra->windows.progress) {
        EXPECT_EQ(std::memcmp(&*ra->windows.progress, &*rb->windows.progress, 4), 0);
      }
      for (const auto& [wa, wb] : {std::pair{&ra->windows.success, &rb->windows.success},
                                   std::pair{&ra->windows.failure, &rb->windows.failure}}) {
        ASSERT_EQ(wa->size(), wb->size());
        for (std::size_t i = 0; i < wa->size(); ++i) {
          const RetrievedWindow &x = (*wa)[i], &y = (*wb)[i];
          EXPECT_EQ(x.trace_id, y.trace_id);
          EXPECT_EQ(x.anchor_step, y.anchor_step);
          EXPECT_EQ(x.start_step, y.start_step);
          EXPECT_EQ(std::memcmp(&x.similarity, &y.similarity, 4), 0);
          EXPECT_EQ(std::memcmp(&x.progress, &y.progress, 4), 0);
          ASSERT_EQ(x.window.size(), y.window.size());
          EXPECT_EQ(std::memcmp(x.window.data(), y.window.data(), x.window.size() * 4), 0);
          ++windows;
        }
      }
    }
    if (so.record) {
      RecordRequest rec;
      rec.episode_id = sa->episode_id;
      rec.keys = UnitVector(rng, kKeyDim);
      rec.actions.assign(static_cast<std::size_t>(kActionDim) * 12, 0.1f * static_cast<float>(s));
      for (auto* bank : {a->get(), b->get()}) {
        auto n = bank->RecordSteps(rec);
        ASSERT_TRUE(n.ok()) << n.status().ToString();
        EXPECT_EQ(*n, 12);
      }
    }
  }
  EXPECT_GT(windows, 5000);
  // Label the recorded episodes alike on both and stack: the same decisions and trace ids.
  for (std::int64_t e = 1; e <= 10; ++e) {
    for (auto* bank : {a->get(), b->get()}) {
      ASSERT_TRUE(bank->FinishEpisode(e, e % 3 ? Outcome::kSuccess : Outcome::kFailure).ok());
    }
  }
  StackOptions stack;
  auto xa = (*a)->StackRound("bank", stack);
  auto xb = (*b)->StackRound("bank", stack);
  ASSERT_TRUE(xa.ok() && xb.ok()) << xb.status().ToString();
  EXPECT_EQ(xa->round, xb->round);
  ASSERT_EQ(xa->episodes.size(), xb->episodes.size());
  EXPECT_EQ(xa->episodes.size(), 10u);
  for (std::size_t i = 0; i < xa->episodes.size(); ++i) {
    EXPECT_EQ(xa->episodes[i].episode_id, xb->episodes[i].episode_id);
    EXPECT_EQ(xa->episodes[i].admitted, xb->episodes[i].admitted);
    EXPECT_EQ(xa->episodes[i].reason, xb->episodes[i].reason);
    EXPECT_EQ(xa->episodes[i].trace_id, xb->episodes[i].trace_id);
    EXPECT_EQ(xa->episodes[i].normalized_length, xb->episodes[i].normalized_length);
  }
}

TEST(PostgresStoreTest, TwoStoresOnOneDatabaseAreTwoWritersOfOneBank) {
  ASSERT_NE(g_server, nullptr);
  const std::string url = g_server->FreshStoreUrl();
  auto a = OpenStore(url);
  auto b = OpenStore(url);  // the second Open finds the schema and migrates nothing
  ASSERT_TRUE(a && b);
  auto listener = postgres::ChangeListener::Open(url);
  ASSERT_TRUE(listener.ok()) << listener.status().ToString();
  ASSERT_TRUE(a->CreateBank(Info()).ok());
  auto woke = (*listener)->Wait(std::chrono::milliseconds(2000));
  ASSERT_TRUE(woke.ok());
  EXPECT_TRUE(*woke);
  EXPECT_TRUE(b->GetBank("bank").ok());
  EXPECT_EQ(b->CreateBank(Info()).code(), StatusCode::kAlreadyExists);
  // Two stacks of the same round at once: one commits, the other is refused.
  std::mt19937 rng(2);
  const std::vector<TraceData> ra{Trace(rng, "pack", Outcome::kSuccess, 5, true)};
  const std::vector<TraceData> rb{Trace(rng, "pack", Outcome::kSuccess, 6, true)};
  for (int attempt = 0; attempt < 5; ++attempt) {
    Result<CommittedRound> x = Status::Internal("unset"), y = Status::Internal("unset");
    std::thread t1([&] { x = a->CommitStackedRound("bank", attempt, ra, {}); });
    std::thread t2([&] { y = b->CommitStackedRound("bank", attempt, rb, {}); });
    t1.join();
    t2.join();
    EXPECT_NE(x.ok(), y.ok()) << x.status().ToString() << " / " << y.status().ToString();
    const Status& lost = x.ok() ? y.status() : x.status();
    EXPECT_EQ(lost.code(), StatusCode::kFailedPrecondition) << lost.ToString();
  }
  auto rounds = a->ListRounds("bank");
  ASSERT_TRUE(rounds.ok());
  EXPECT_EQ(rounds->size(), 6u);
  // Nothing announced by reads; a pin is announced.
  while (*(*listener)->Wait(std::chrono::milliseconds(50))) {
  }
  ASSERT_TRUE(b->ListTraces("bank").ok());
  EXPECT_FALSE(*(*listener)->Wait(std::chrono::milliseconds(300)));
  ASSERT_TRUE(b->PinRound("bank", 3).ok());
  EXPECT_TRUE(*(*listener)->Wait(std::chrono::milliseconds(2000)));

  // Two writers appending the same steps to one episode at once (a robot's retry that
  // reached two replicas): the episode's row lock orders them; each step is stored once.
  auto episode = a->CreateEpisode("bank", "pack", 3, 9);
  ASSERT_TRUE(episode.ok());
  std::vector<EpisodeSteps> chunks;
  for (int c = 0; c < 20; ++c) {
    EpisodeSteps st;
    st.first_step = 3 * c;
    st.count = 3;
    for (int i = 0; i < 3; ++i) {
      const auto key = UnitVector(rng, kKeyDim);
      st.keys.insert(st.keys.end(), key.begin(), key.end());
      for (int d = 0; d < kActionDim; ++d) st.actions.push_back(static_cast<float>(3 * c + i));
    }
    chunks.push_back(std::move(st));
  }
  std::vector<Status> errors;
  std::mutex errors_mu;
  auto writer = [&](TraceStore* store) {
    for (const EpisodeSteps& st : chunks) {
      for (;;) {
        auto n = store->AppendEpisodeSteps(*episode, st);
        if (n.ok()) break;
        // The other writer may be one chunk ahead or behind: a gap is retried, nothing else.
        if (n.status().code() == StatusCode::kFailedPrecondition) continue;
        std::lock_guard lock(errors_mu);
        errors.push_back(n.status());
        return;
      }
    }
  };
  std::thread w1(writer, a.get()), w2(writer, b.get());
  w1.join();
  w2.join();
  for (const Status& e : errors) ADD_FAILURE() << e.ToString();
  auto data = a->ReadEpisode(*episode);
  ASSERT_TRUE(data.ok()) << data.status().ToString();
  ASSERT_EQ(data->info.length, 60);
  for (int s = 0; s < 60; ++s) EXPECT_EQ(data->actions[static_cast<std::size_t>(s * kActionDim)], static_cast<float>(s));
}

TEST(PostgresStoreTest, ARestartedDatabaseLosesAndDuplicatesNothing) {
  ASSERT_NE(g_server, nullptr);
  const std::string url = g_server->FreshStoreUrl();
  auto store = OpenStore(url);
  ASSERT_TRUE(store);
  ASSERT_TRUE(store->CreateBank(Info()).ok());
  auto id = store->CreateEpisode("bank", "pack", 0, 1);
  ASSERT_TRUE(id.ok());
  std::mt19937 rng(4);
  auto steps = [&](std::int64_t first, int n) {
    EpisodeSteps s;
    s.first_step = first;
    s.count = n;
    for (int i = 0; i < n; ++i) {
      const auto key = UnitVector(rng, kKeyDim);
      s.keys.insert(s.keys.end(), key.begin(), key.end());
      for (int c = 0; c < kActionDim; ++c) s.actions.push_back(static_cast<float>(first + i));
    }
    return s;
  };
  ASSERT_TRUE(store->AppendEpisodeSteps(*id, steps(0, 5)).ok());
  ASSERT_TRUE(g_server->Stop());
  const EpisodeSteps pending = steps(5, 5);
  auto down = store->AppendEpisodeSteps(*id, pending);
  EXPECT_EQ(down.status().code(), StatusCode::kUnavailable) << down.status().ToString();
  EXPECT_EQ(store->GetBank("bank").status().code(), StatusCode::kUnavailable);
  ASSERT_TRUE(g_server->Restart()) << g_server->Log();
  // The client retries what was not acknowledged, twice (a retry of a retry): stored once.
  auto up = store->AppendEpisodeSteps(*id, pending);
  ASSERT_TRUE(up.ok()) << up.status().ToString();
  EXPECT_EQ(*up, 10);
  auto again = store->AppendEpisodeSteps(*id, pending);
  ASSERT_TRUE(again.ok());
  EXPECT_EQ(*again, 10);
  auto data = store->ReadEpisode(*id);
  ASSERT_TRUE(data.ok());
  ASSERT_EQ(data->actions.size(), 10u * kActionDim);
  for (int s = 0; s < 10; ++s) EXPECT_EQ(data->actions[static_cast<std::size_t>(s) * kActionDim], static_cast<float>(s));
}

TEST(PostgresStoreTest, AReplicaLoadsWhatAnotherCommitted) {
  ASSERT_NE(g_server, nullptr);
  const std::string url = g_server->FreshStoreUrl();
  TraceBankOptions options;
  options.warm_trace_cache = false;
  auto a = TraceBank::Open(url, options);
  ASSERT_TRUE(a.ok()) << a.status().ToString();
  options.store_sync_interval_ms = 1000;  // the listener wakes it well before
  auto b = TraceBank::Open(url, options);
  ASSERT_TRUE(b.ok()) << b.status().ToString();
  ASSERT_TRUE((*a)->CreateBank(Info()).ok());
  std::mt19937 rng(6);
  std::vector<TraceData> round0;
  for (int i = 0; i < 8; ++i) round0.push_back(Trace(rng, "pack", Outcome::kSuccess, 9, false));
  ASSERT_TRUE((*a)->ImportTraces("bank", round0).ok());
  auto until = [](const std::function<bool()>& done) {
    const auto start = std::chrono::steady_clock::now();
    while (!done() && std::chrono::steady_clock::now() - start < std::chrono::seconds(5)) {
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  };
  until([&] { return (*b)->GetBank("bank").ok(); });
  ASSERT_TRUE((*b)->GetBank("bank").ok());
  RetrieveRequest r;
  r.bank = "bank";
  r.token = round0[3].keys;
  r.token.resize(kKeyDim);
  r.scope = TaskScope::kWholeBank;
  r.horizon = 4;
  auto before = (*b)->Retrieve(r);
  ASSERT_TRUE(before.ok()) << before.status().ToString();
  EXPECT_FALSE(before->windows.success.empty());
  // Rounds committed through A reach B within the bound, by NOTIFY.
  std::vector<double> delays;
  for (int k = 1; k <= 5; ++k) {
    TraceData t = Trace(rng, "pack", Outcome::kSuccess, 6, true);
    ASSERT_TRUE((*a)->CommitRound("bank", {t}).ok());
    delays.push_back(until([&] {
      auto s = (*b)->OpenSession("bank", "pack");
      return s.ok() && s->as_of_round == k;
    }));
    auto s = (*b)->OpenSession("bank", "pack");
    ASSERT_TRUE(s.ok());
    EXPECT_EQ(s->as_of_round, k);
  }
  for (double d : delays) EXPECT_LT(d, 1.0);
  // A pin through A, and a fork, too.
  ASSERT_TRUE((*a)->PinRound("bank", 2).ok());
  ASSERT_TRUE((*a)->ForkBank("bank", 1, "fork").ok());
  until([&] { return (*b)->GetBank("fork").ok(); });
  auto pinned = (*b)->GetBank("bank");
  ASSERT_TRUE(pinned.ok());
  EXPECT_EQ(pinned->pinned_round.value_or(-1), 2);
  EXPECT_TRUE((*b)->GetBank("fork").ok());
  // B's own sync and A's commits never load a trace twice: the same windows as A.
  ASSERT_TRUE((*b)->SyncFromStore().ok());
  r.as_of_round = 5;
  auto ra = (*a)->Retrieve(r);
  auto rb = (*b)->Retrieve(r);
  ASSERT_TRUE(ra.ok() && rb.ok());
  ASSERT_EQ(ra->windows.success.size(), rb->windows.success.size());
  for (std::size_t i = 0; i < ra->windows.success.size(); ++i) {
    EXPECT_EQ(ra->windows.success[i].trace_id, rb->windows.success[i].trace_id);
  }
  auto sa = (*a)->store().Stats("bank");
  ASSERT_TRUE(sa.ok());
}

TEST(PostgresStoreTest, BadLocationsAndReadOnlyStoresAreRefusedClearly) {
  ASSERT_NE(g_server, nullptr);
  // Nothing listens on port 1: UNAVAILABLE, and the password never shows.
  auto none = TraceStore::Open("postgresql://traceflow:s3cret@127.0.0.1:1/postgres");
  ASSERT_FALSE(none.ok());
  EXPECT_EQ(none.status().code(), StatusCode::kUnavailable);
  EXPECT_EQ(none.status().message().find("s3cret"), std::string::npos) << none.status().ToString();
  EXPECT_NE(none.status().message().find("***"), std::string::npos) << none.status().ToString();
  EXPECT_EQ(postgres::Redact("postgresql://u:pw@h:5/d"), "postgresql://u:***@h:5/d");
  EXPECT_EQ(postgres::Redact("postgresql://u@h/d"), "postgresql://u@h/d");
  // An unknown database or role: FAILED_PRECONDITION.
  auto nodb = TraceStore::Open("postgresql://traceflow@127.0.0.1:" + std::to_string(g_server->port()) + "/nodb");
  EXPECT_EQ(nodb.status().code(), StatusCode::kFailedPrecondition) << nodb.status().ToString();
  // Read-only on an empty schema: NOT_FOUND; on a store: reads work, writes are refused.
  const std::string url = g_server->FreshStoreUrl();
  TraceStoreOptions ro;
  ro.read_only = true;
  EXPECT_EQ(TraceStore::Open(url, ro).status().code(), StatusCode::kNotFound);
  TraceStoreOptions no_create;
  no_create.create_if_missing = false;
  EXPECT_EQ(TraceStore::Open(url, no_create).status().code(), StatusCode::kNotFound);
  auto rw = OpenStore(url);
  ASSERT_TRUE(rw);
  ASSERT_TRUE(rw->CreateBank(Info()).ok());
  auto reader = OpenStore(url, ro);
  ASSERT_TRUE(reader);
  EXPECT_TRUE(reader->GetBank("bank").ok());
  EXPECT_EQ(reader->CreateBank(Info("other")).code(), StatusCode::kFailedPrecondition);
  // A schema that holds a table named like ours, without a version: refused, untouched.
  const std::string foreign = g_server->FreshStoreUrl();
  std::string error;
  const std::string schema = foreign.substr(foreign.rfind("%3D") + 3);
  ASSERT_TRUE(g_server->Psql("CREATE TABLE " + schema + ".banks (x INTEGER)", error)) << error;
  EXPECT_EQ(TraceStore::Open(foreign).status().code(), StatusCode::kFailedPrecondition);
  // A newer schema version: refused.
  ASSERT_TRUE(g_server->Psql("UPDATE " + url.substr(url.rfind("%3D") + 3) + ".traceflow_schema SET version = 99", error))
      << error;
  auto newer = TraceStore::Open(url);
  EXPECT_EQ(newer.status().code(), StatusCode::kFailedPrecondition) << newer.status().ToString();
}

}  // namespace
}  // namespace traceflow::bank
