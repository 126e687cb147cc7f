// Two tracebank-server processes on one PostgreSQL store (a fleet's replicas, started by
// this test with its own database): a round stacked through one is retrieved through the
// other within a second; a robot whose replica is SIGKILLed mid-episode resumes the same
// episode on the other and loses no acknowledged step; every write is in the database.
#include <chrono>
#include <memory>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "bank/trace_store.h"
#include "client/trace_bank_client.h"
#include "proto/tensor_codec.h"
#include "tests/server/server_process.h"
#include "tests/server/server_test_util.h"
#include "common/process/temporary_postgres.h"
#include "tests/support/temp_dir.h"

namespace traceflow::server {
namespace {

using namespace std::chrono_literals;
using client::ClientOptions;
using client::TraceBankClient;
using ::traceflow::testing::TempDir;
using namespace testing;  // ServerProcess and the request builders

TraceBankClient Connect(const std::string& endpoint) {
  ClientOptions o;
  o.endpoint = endpoint;
  o.deadline = 5s;
  auto c = TraceBankClient::Create(o);
  EXPECT_TRUE(c.ok()) << c.status().ToString();
  return std::move(*c);
}

TEST(ReplicaTest, RoundsReachEveryReplicaAndAnEpisodeMovesWhenOneDies) {
  std::string error;
  auto pg = process::TemporaryPostgres::Start(error);
  ASSERT_NE(pg, nullptr) << error;
  const std::string url = pg->FreshStoreUrl();
  TempDir dir_a, dir_b;
  ServerProcess a(dir_a.path().string()), b(dir_b.path().string());
  a.set_store(url);
  b.set_store(url);
  ASSERT_TRUE(a.Start({"--store-sync-ms", "1000", "--threads", "4"})) << process::FileTail(a.log());
  ASSERT_TRUE(b.Start({"--store-sync-ms", "1000", "--threads", "4"})) << process::FileTail(b.log());
  TraceBankClient ca = Connect(a.endpoint()), cb = Connect(b.endpoint());

  ASSERT_TRUE(ca.CreateBank(CreateBankRequest()).ok());
  const std::vector<bank::TraceData> traces = MixedTraces(3, 12);
  ASSERT_TRUE(ca.ImportTraces(ImportRequest(traces)).ok());

  // Round propagation: record and label one episode through A, stack it through A, and
  // wait until a session opened on B sees the new round.
  std::mt19937 rng(8);
  std::vector<double> delays;
  for (int k = 1; k <= 5; ++k) {
    v1::OpenSessionRequest open;
    open.set_bank("b");
    open.set_task(traces[0].task);
    open.set_record(true);
    auto s = ca.OpenSession(open);
    ASSERT_TRUE(s.ok()) << s.status().ToString();
    v1::RecordStepsRequest rec;
    rec.set_episode_id(s->episode_id());
    std::vector<float> actions(static_cast<std::size_t>(kActionDim) * 8, 0.5f);
    proto::EncodeTensor(actions, {8, kActionDim}, rec.mutable_actions());
    const std::vector<float> key(traces[0].keys.begin(), traces[0].keys.begin() + kKeyDim);
    proto::EncodeTensor(key, {1, kKeyDim}, rec.mutable_keys());
    ASSERT_TRUE(ca.RecordSteps(rec).ok());
    v1::FinishEpisodeRequest fin;
    fin.set_episode_id(s->episode_id());
    fin.set_success(true);
    ASSERT_TRUE(ca.FinishEpisode(fin).ok());
    v1::StackRoundRequest stack;
    stack.set_bank("b");
    stack.set_rule(v1::ADMISSION_RULE_JOINT);
    auto stacked = ca.StackRound(stack);
    ASSERT_TRUE(stacked.ok()) << stacked.status().ToString();
    ASSERT_EQ(stacked->round(), k);
    const auto start = std::chrono::steady_clock::now();
    std::int64_t seen = -1;
    while (std::chrono::steady_clock::now() - start < 5s) {
      v1::OpenSessionRequest peek;
      peek.set_bank("b");
      peek.set_task(traces[0].task);
      auto p = cb.OpenSession(peek);
      ASSERT_TRUE(p.ok()) << p.status().ToString();
      seen = p->as_of_round();
      if (seen == k) break;
      std::this_thread::sleep_for(2ms);
    }
    EXPECT_EQ(seen, k);
    delays.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count());
  }
  for (double d : delays) EXPECT_LT(d, 1.0);
  std::printf("round propagation A -> B: %.1f %.1f %.1f %.1f %.1f ms\n", 1e3 * delays[0], 1e3 * delays[1],
              1e3 * delays[2], 1e3 * delays[3], 1e3 * delays[4]);

  // Failover: an episode recorded through A; A is SIGKILLed; the robot reopens the episode
  // on B (resume) and goes on from the length B reports.
  v1::OpenSessionRequest open;
  open.set_bank("b");
  open.set_task(traces[0].task);
  open.set_record(true);
  auto s = ca.OpenSession(open);
  ASSERT_TRUE(s.ok());
  const std::int64_t episode = s->episode_id();
  std::int64_t acked = 0;
  auto record = [&](TraceBankClient& c, std::int64_t first, int n) {
    v1::RecordStepsRequest rec;
    rec.set_episode_id(episode);
    rec.set_first_step(first);
    std::vector<float> actions;
    for (int i = 0; i < n; ++i) {
      for (int d = 0; d < kActionDim; ++d) actions.push_back(static_cast<float>(first + i));
    }
    proto::EncodeTensor(actions, {n, kActionDim}, rec.mutable_actions());
    const std::vector<float> key(traces[1].keys.begin(), traces[1].keys.begin() + kKeyDim);
    proto::EncodeTensor(key, {1, kKeyDim}, rec.mutable_keys());
    return c.RecordSteps(rec);
  };
  for (int chunk = 0; chunk < 4; ++chunk) {
    auto r = record(ca, acked, 5);
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    acked = r->length();
  }
  a.Kill();
  v1::OpenSessionRequest resume;
  resume.set_bank("b");
  resume.set_task(traces[0].task);
  resume.set_record(true);
  resume.set_resume_episode_id(episode);
  auto moved = cb.OpenSession(resume);
  ASSERT_TRUE(moved.ok()) << moved.status().ToString();
  EXPECT_EQ(moved->episode_id(), episode);
  // B says how many steps it holds: every acknowledged one.
  v1::ListEpisodesRequest list;
  list.set_bank("b");
  auto listed = cb.ListEpisodes(list);
  ASSERT_TRUE(listed.ok());
  std::int64_t stored = -1;
  for (const v1::Episode& e : listed->episodes()) {
    if (e.episode_id() == episode) stored = e.length();
  }
  EXPECT_EQ(stored, acked);
  auto more = record(cb, stored, 5);
  ASSERT_TRUE(more.ok()) << more.status().ToString();
  EXPECT_EQ(more->length(), acked + 5);
  v1::FinishEpisodeRequest fin;
  fin.set_episode_id(episode);
  fin.set_success(true);
  fin.set_executed_steps(acked + 5);
  ASSERT_TRUE(cb.FinishEpisode(fin).ok());
  ASSERT_EQ(b.Stop(), 0) << process::FileTail(b.log());

  // In the database: the episode whole, its actions in order, nothing twice.
  auto store = bank::TraceStore::Open(url);
  ASSERT_TRUE(store.ok()) << store.status().ToString();
  auto data = (*store)->ReadEpisode(episode);
  ASSERT_TRUE(data.ok()) << data.status().ToString();
  EXPECT_FALSE(data->info.truncated);
  ASSERT_EQ(data->actions.size(), static_cast<std::size_t>((acked + 5) * kActionDim));
  for (std::int64_t i = 0; i < acked + 5; ++i) {
    EXPECT_EQ(data->actions[static_cast<std::size_t>(i * kActionDim)], static_cast<float>(i));
  }
  auto rounds = (*store)->ListRounds("b");
  ASSERT_TRUE(rounds.ok());
  EXPECT_EQ(rounds->size(), 6u);
  EXPECT_TRUE((*store)->IntegrityCheck().ok());
}

}  // namespace
}  // namespace traceflow::server
