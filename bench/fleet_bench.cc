// fleet_bench: TraceFlow on PostgreSQL beside SQLite, and a fleet of server replicas under
// load with one of them killed. It starts its own PostgreSQL (initdb in a temporary folder,
// common/process/temporary_postgres.h) and its own tracebank-server processes (loopback), and
// prints, in one run:
//   1. Retrieve on an engine over SQLite and over PostgreSQL (the same bank, copied), the
//      queries interleaved so that both see the same machine: p50/p99 µs and the ratio;
//   2. write latencies on both: RecordSteps-sized appends and one-trace round commits;
//   3. failover: R replicas on one database, N robots at H Hz (Retrieve in a session,
//      then RecordSteps of the actions it executed), each robot's client listing the
//      replicas from its own one on; replica 0 SIGKILLed mid-run. Per robot: the gap
//      (longest time between two answered queries), the misses and whether they all fell
//      inside that gap, and afterwards every acknowledged step counted in PostgreSQL;
//   4. saturation with 1, 2 and 3 replicas: the highest total query rate 32 sessions
//      spread over them sustain with at most 1 % of 20 ms deadlines missed;
//   5. round propagation over 60 rounds stacked through one replica and seen by a session on
//      the other (p50/p99), and Retrieve through a server on each engine, interleaved;
//   6. the database stopped for 2 s and restarted under load: Retrieves answered from
//      memory meanwhile, writes resent, every acknowledged step in PostgreSQL once.
// Exit 0 when nothing acknowledged was lost or duplicated and every miss fell in a gap.
// Bounded: fixed durations, every call has a deadline, children die with this process.
#include <signal.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <memory>
#include <mutex>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include <spdlog/spdlog.h>

#include "bank/trace_bank.h"
#include "bank/trace_store.h"
#include "client/trace_bank_client.h"
#include "common/process/child_process.h"
#include "proto/tensor_codec.h"
#include "common/process/temporary_postgres.h"
#include "traceflow/v1/tracebank.pb.h"

namespace {

using namespace traceflow;
using Clock = std::chrono::steady_clock;
using std::chrono::milliseconds;

constexpr int kKeyDim = 64;
constexpr int kActionDim = 7;

struct Flags {
  int replicas = 3;
  int robots = 16;
  double hz = 10.0;
  double seconds = 12.0;
  int queries = 4000;  // part 1: Retrieve calls per engine
  bool quick = false;
  bool no_saturation = false;
};

double Percentile(std::vector<double> v, double p) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  const std::size_t i = std::min(v.size() - 1, static_cast<std::size_t>(p * static_cast<double>(v.size() - 1) + 0.5));
  return v[i];
}

std::vector<float> UnitVector(std::mt19937& rng, int dim) {
  std::normal_distribution<float> n(0.0f, 1.0f);
  std::vector<float> v(static_cast<std::size_t>(dim));
  double sq = 0.0;
  for (float& x : v) {
    x = n(rng);
    sq += static_cast<double>(x) * x;
  }
  for (float& x : v) x = static_cast<float>(x / std::sqrt(sq));
  return v;
}

bank::TraceData Trace(std::mt19937& rng, int length) {
  bank::TraceData t;
  t.task = "pack";
  t.outcome = rng() % 3 == 0 ? bank::Outcome::kFailure : bank::Outcome::kSuccess;
  t.length = length;
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  for (int s = 0; s < length; ++s) {
    const auto k = UnitVector(rng, kKeyDim);
    t.keys.insert(t.keys.end(), k.begin(), k.end());
    for (int c = 0; c < kActionDim; ++c) t.actions.push_back(u(rng));
  }
  return t;
}

// A session's Retrieve as a robot's sidecar sends it (SPEC defaults: K+ 16, K- 8, H 10).
v1::RetrieveRequest Query(std::uint64_t session, const std::vector<float>& token) {
  v1::RetrieveRequest q;
  q.set_bank("fleet");
  q.set_session_id(session);
  proto::EncodeTensor(token, {kKeyDim}, q.mutable_token());
  q.set_n_exec(5);
  q.set_k_pos(16);
  q.set_k_neg(8);
  q.set_horizon(10);
  q.set_scope(v1::SCOPE_SAME_TASK);
  return q;
}

// The 5 actions a robot executed after its `acked` acknowledged steps (each row holds its
// step index, so the database's copy can be checked for order), keyed by the query's token.
v1::RecordStepsRequest NextSteps(std::int64_t episode, std::int64_t acked, const std::vector<float>& token) {
  v1::RecordStepsRequest rec;
  rec.set_episode_id(episode);
  rec.set_first_step(acked);
  std::vector<float> actions;
  for (int s = 0; s < 5; ++s) {
    for (int d = 0; d < kActionDim; ++d) actions.push_back(static_cast<float>(acked + s));
  }
  proto::EncodeTensor(actions, {5, kActionDim}, rec.mutable_actions());
  proto::EncodeTensor(token, {1, kKeyDim}, rec.mutable_keys());
  return rec;
}

bank::BankInfo Info() {
  bank::BankInfo b;
  b.name = "fleet";
  b.key_dim = kKeyDim;
  b.action_dim = kActionDim;
  b.anchor_stride = 5;
  return b;
}

int Fail(const std::string& what) {
  std::fprintf(stderr, "fleet_bench: %s\n", what.c_str());
  return 1;
}

// ---- 1 and 2: the engines side by side --------------------------------------------------

int EnginesSideBySide(process::TemporaryPostgres& pg, const std::string& dir, const Flags& f) {
  const std::string file = dir + "/engine.db";
  const std::string url = pg.FreshStoreUrl();
  std::mt19937 rng(1);
  {
    auto sqlite = bank::TraceStore::Open(file);
    if (!sqlite.ok()) return Fail(sqlite.status().ToString());
    if (auto s = (*sqlite)->CreateBank(Info()); !s.ok()) return Fail(s.ToString());
    std::vector<bank::TraceData> traces;
    for (int i = 0; i < (f.quick ? 40 : 200); ++i) traces.push_back(Trace(rng, 100));
    if (auto s = (*sqlite)->ImportTraces("fleet", traces); !s.ok()) return Fail(s.status().ToString());
    auto store = bank::TraceStore::Open(url);
    if (!store.ok()) return Fail(store.status().ToString());
    if (auto s = (*sqlite)->CopyTo(**store); !s.ok()) return Fail(s.status().ToString());
  }
  bank::TraceBankOptions o;
  o.warm_trace_cache = true;
  auto a = bank::TraceBank::Open(file, o);
  auto b = bank::TraceBank::Open(url, o);
  if (!a.ok() || !b.ok()) return Fail("opening the engines");
  std::this_thread::sleep_for(milliseconds(500));  // let both warm their trace caches
  std::vector<double> lat[2];
  constexpr int kSessions = 16;
  std::vector<std::uint64_t> sessions[2];
  bank::TraceBank* engines[2] = {a->get(), b->get()};
  for (int e = 0; e < 2; ++e) {
    for (int s = 0; s < kSessions; ++s) sessions[e].push_back(engines[e]->OpenSession("fleet", "pack")->session_id);
  }
  for (int q = 0; q < f.queries; ++q) {
    bank::RetrieveRequest r;
    r.bank = "fleet";
    r.token = UnitVector(rng, kKeyDim);
    r.n_exec = 5;
    r.horizon = 10;
    for (int k = 0; k < 2; ++k) {
      const int e = (q + k) % 2;  // alternate which engine goes first
      r.session_id = sessions[e][static_cast<std::size_t>(q % kSessions)];
      const auto t0 = Clock::now();
      auto res = engines[e]->Retrieve(r);
      lat[e].push_back(std::chrono::duration<double, std::micro>(Clock::now() - t0).count());
      if (!res.ok()) return Fail(res.status().ToString());
    }
  }
  std::printf("1. Retrieve, %d queries each (16 sessions, K+16/K-8, H 10, %d-D keys), interleaved:\n", f.queries,
              kKeyDim);
  std::printf("   %-10s p50 %7.1f us  p99 %7.1f us\n", "SQLite", Percentile(lat[0], 0.5), Percentile(lat[0], 0.99));
  std::printf("   %-10s p50 %7.1f us  p99 %7.1f us\n", "PostgreSQL", Percentile(lat[1], 0.5), Percentile(lat[1], 0.99));
  std::printf("   ratio PostgreSQL / SQLite: p50 %.3f, p99 %.3f\n", Percentile(lat[1], 0.5) / Percentile(lat[0], 0.5),
              Percentile(lat[1], 0.99) / Percentile(lat[0], 0.99));

  // 2. Writes: appends of 5 steps (a RecordSteps) and one-trace round commits.
  std::vector<double> append[2], commit[2];
  std::int64_t episode[2];
  for (int e = 0; e < 2; ++e) {
    auto s = engines[e]->OpenSession("fleet", "pack", bank::SessionOptions{true, {}, 0});
    if (!s.ok()) return Fail(s.status().ToString());
    episode[e] = s->episode_id;
  }
  const int appends = f.quick ? 100 : 400;
  for (int i = 0; i < appends; ++i) {
    bank::RecordRequest rec;
    rec.first_step = 5 * i;
    rec.keys = UnitVector(rng, kKeyDim);
    rec.actions.assign(5 * kActionDim, 0.5f);
    for (int k = 0; k < 2; ++k) {
      const int e = (i + k) % 2;
      rec.episode_id = episode[e];
      const auto t0 = Clock::now();
      auto n = engines[e]->RecordSteps(rec);
      append[e].push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
      if (!n.ok()) return Fail(n.status().ToString());
    }
  }
  for (int i = 0; i < (f.quick ? 10 : 30); ++i) {
    bank::TraceData t = Trace(rng, 60);
    t.progress.resize(60);
    for (int s = 0; s < 60; ++s) t.progress[static_cast<std::size_t>(s)] = static_cast<float>(s) / 59.0f;
    for (int k = 0; k < 2; ++k) {
      const int e = (i + k) % 2;
      const auto t0 = Clock::now();
      auto r = engines[e]->CommitRound("fleet", {t});
      commit[e].push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
      if (!r.ok()) return Fail(r.status().ToString());
    }
  }
  std::printf("2. Writes (durable when they return: SQLite synchronous=full, PostgreSQL synchronous_commit=on, "
              "both fsync on the same disk):\n");
  const char* names[2] = {"SQLite", "PostgreSQL"};
  for (int e = 0; e < 2; ++e) {
    std::printf("   %-10s RecordSteps (5 steps) p50 %6.2f ms p99 %6.2f ms; CommitRound (60 steps) p50 %6.2f ms p99 %6.2f ms\n",
                names[e], Percentile(append[e], 0.5), Percentile(append[e], 0.99), Percentile(commit[e], 0.5),
                Percentile(commit[e], 0.99));
  }
  return 0;
}

// ---- 3: failover under load ----------------------------------------------------------------

struct Robot {
  std::int64_t episode = 0;
  std::int64_t acked = 0;          // steps the bank acknowledged
  int queries = 0, answered = 0, misses = 0, resumes = 0;
  double gap_ms = 0.0;             // longest time between two answered queries
  Clock::time_point gap_from{}, gap_to{};
  std::vector<Clock::time_point> miss_at;
  std::string error;
};

// Starts `n` replicas on `url`; their endpoints in `endpoints`.
Status StartReplicas(const std::string& url, const std::string& dir, int n,
                     std::vector<std::unique_ptr<process::ChildProcess>>& servers, std::vector<std::string>& endpoints) {
  static int serial = 0;
  for (int i = 0; i < n; ++i) {
    const std::string sub = dir + "/replica" + std::to_string(serial++);
    std::filesystem::create_directories(sub);
    auto child = std::make_unique<process::ChildProcess>();
    process::SpawnOptions so;
    so.argv = {TRACEFLOW_SERVER_BINARY, "--store", url, "--bind", "tcp://127.0.0.1:*", "--endpoint-file",
               sub + "/endpoint", "--threads", "4", "--store-sync-ms", "1000", "--log-level", "warn"};
    so.log_path = sub + "/server.log";
    TF_RETURN_IF_ERROR(child->Start(so));
    auto ep = process::WaitForLine(*child, sub + "/endpoint", std::chrono::seconds(30));
    if (!ep.ok()) return ep.status().WithContext("replica " + std::to_string(i));
    endpoints.push_back(*ep);
    servers.push_back(std::move(child));
  }
  return Status::Ok();
}

// Creates the bank through `endpoint` and imports `traces` traces of `length` steps.
Status CreateFleetBank(const std::string& endpoint, int traces, int length) {
  auto admin_options = client::ClientOptions{};
  admin_options.endpoint = endpoint;
  admin_options.deadline = milliseconds(60000);
  TF_ASSIGN_OR_RETURN(client::TraceBankClient admin, client::TraceBankClient::Create(admin_options));
  v1::CreateBankRequest c;
  c.set_name("fleet");
  c.set_key_dim(kKeyDim);
  c.set_action_dim(kActionDim);
  TF_RETURN_IF_ERROR(admin.CreateBank(c).status());
  std::mt19937 rng(2);
  for (int at = 0; at < traces; at += 50) {
    v1::ImportTracesRequest imp;
    imp.set_bank("fleet");
    for (int i = at; i < std::min(traces, at + 50); ++i) {
      const bank::TraceData t = Trace(rng, length);
      v1::Trace* p = imp.add_traces();
      p->set_task(t.task);
      p->set_success(t.outcome == bank::Outcome::kSuccess);
      proto::EncodeTensor(t.keys, {t.length, kKeyDim}, p->mutable_keys());
      proto::EncodeTensor(t.actions, {t.length, kActionDim}, p->mutable_actions());
    }
    TF_RETURN_IF_ERROR(admin.ImportTraces(imp).status());
  }
  return Status::Ok();
}

int Failover(process::TemporaryPostgres& pg, const std::string& dir, const Flags& f) {
  const std::string url = pg.FreshStoreUrl();
  std::vector<std::unique_ptr<process::ChildProcess>> servers;
  std::vector<std::string> endpoints;
  if (auto s = StartReplicas(url, dir, f.replicas, servers, endpoints); !s.ok()) return Fail(s.ToString());
  if (auto s = CreateFleetBank(endpoints[1 % endpoints.size()], 60, 80); !s.ok()) return Fail(s.ToString());
  std::this_thread::sleep_for(milliseconds(1500));  // every replica has synced the bank

  std::vector<Robot> robots(static_cast<std::size_t>(f.robots));
  const auto start = Clock::now();
  const auto stop_at = start + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(f.seconds));
  const auto kill_at = start + (stop_at - start) / 2;
  const auto period = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / f.hz));
  std::atomic<bool> go{true};
  std::vector<std::thread> threads;
  for (int i = 0; i < f.robots; ++i) {
    threads.emplace_back([&, i] {
      Robot& me = robots[static_cast<std::size_t>(i)];
      client::ClientOptions o;
      const std::size_t first = static_cast<std::size_t>(i) % endpoints.size();
      o.endpoint = endpoints[first];
      for (std::size_t k = 1; k < endpoints.size(); ++k) o.endpoints.push_back(endpoints[(first + k) % endpoints.size()]);
      o.heartbeat_interval = milliseconds(100);
      auto c = client::TraceBankClient::Create(o);
      if (!c.ok()) {
        me.error = c.status().ToString();
        return;
      }
      std::mt19937 rng(100 + static_cast<unsigned>(i));
      std::uint64_t session = 0;
      auto open = [&]() {
        v1::OpenSessionRequest req;
        req.set_bank("fleet");
        req.set_task("pack");
        if (me.episode == 0) {
          req.set_record(true);
        } else {
          req.set_resume_episode_id(me.episode);
        }
        auto r = c->OpenSession(req, client::CallOptions{milliseconds(200), 1});
        if (!r.ok()) return false;
        session = r->session_id();
        if (me.episode == 0) {
          me.episode = r->episode_id();
        } else {
          ++me.resumes;
        }
        return true;
      };
      Clock::time_point last_ok = Clock::now();
      auto next = Clock::now();
      while (go && Clock::now() < stop_at) {
        std::this_thread::sleep_until(next);
        next += period;
        ++me.queries;
        bool ok = session != 0 || open();
        if (ok) {
          const auto token = UnitVector(rng, kKeyDim);
          v1::RetrieveRequest q = Query(session, token);
          q.set_n_exec(me.acked == 0 ? 0 : 5);
          auto r = c->Retrieve(q, client::CallOptions{milliseconds(100), 0});
          if (!r.ok() && r.status().code() == StatusCode::kNotFound) {
            session = 0;  // another replica: reopen (resume) and ask again
            ok = open();
            if (ok) {
              q.set_session_id(session);
              r = c->Retrieve(q, client::CallOptions{milliseconds(100), 0});
            }
          }
          ok = ok && r.ok();
          if (ok) {
            auto w = c->RecordSteps(NextSteps(me.episode, me.acked, token), client::CallOptions{milliseconds(200), 1});
            if (w.ok()) me.acked = w->length();
          }
        }
        const auto now = Clock::now();
        if (ok) {
          ++me.answered;
          const double gap = std::chrono::duration<double, std::milli>(now - last_ok).count();
          if (gap > me.gap_ms) {
            me.gap_ms = gap;
            me.gap_from = last_ok;
            me.gap_to = now;
          }
          last_ok = now;
        } else {
          ++me.misses;
          me.miss_at.push_back(now);
        }
      }
      // Label the episode with what the robot executed (every acknowledged step).
      v1::FinishEpisodeRequest fin;
      fin.set_episode_id(me.episode);
      fin.set_success(true);
      fin.set_executed_steps(me.acked);
      for (int attempt = 0; attempt < 5; ++attempt) {
        if (c->FinishEpisode(fin, client::CallOptions{milliseconds(1000), 0}).ok()) break;
      }
    });
  }
  std::this_thread::sleep_until(kill_at);
  servers[0]->Kill();
  const auto killed = Clock::now();
  for (auto& t : threads) t.join();
  for (const Robot& r : robots) {
    if (!r.error.empty()) return Fail("robot: " + r.error);
  }

  // Against the database: every acknowledged step there, once, in order.
  auto store = bank::TraceStore::Open(url);
  if (!store.ok()) return Fail(store.status().ToString());
  std::int64_t acked_total = 0, stored_total = 0, lost = 0, wrong = 0, outside = 0;
  std::vector<double> gaps_moved, gaps_stayed;
  for (std::size_t i = 0; i < robots.size(); ++i) {
    const Robot& r = robots[i];
    acked_total += r.acked;
    auto data = (*store)->ReadEpisode(r.episode);
    if (!data.ok()) return Fail(data.status().ToString());
    const std::int64_t n = data->info.length;
    stored_total += n;
    if (n < r.acked) lost += r.acked - n;
    for (std::int64_t s = 0; s < n; ++s) {
      if (data->actions[static_cast<std::size_t>(s * kActionDim)] != static_cast<float>(s)) ++wrong;
    }
    for (const auto& m : r.miss_at) {
      if (m < r.gap_from || m > r.gap_to) ++outside;
    }
    (i % endpoints.size() == 0 ? gaps_moved : gaps_stayed).push_back(r.gap_ms);
  }
  int resumed = 0, misses = 0, queries = 0;
  for (const Robot& r : robots) {
    resumed += r.resumes;
    misses += r.misses;
    queries += r.queries;
  }
  std::printf("3. Failover: %d replicas on one PostgreSQL, %d robots at %.0f Hz for %.0f s; replica 0 SIGKILLed at %.1f s\n",
              f.replicas, f.robots, f.hz, f.seconds, std::chrono::duration<double>(killed - start).count());
  std::printf("   robots on the killed replica (%zu): gap p50 %.0f ms, p99 %.0f ms, max %.0f ms; %d resumed their episode\n",
              gaps_moved.size(), Percentile(gaps_moved, 0.5), Percentile(gaps_moved, 0.99),
              gaps_moved.empty() ? 0.0 : *std::max_element(gaps_moved.begin(), gaps_moved.end()), resumed);
  std::printf("   robots on the others (%zu): longest gap p50 %.0f ms, max %.0f ms\n", gaps_stayed.size(),
              Percentile(gaps_stayed, 0.5),
              gaps_stayed.empty() ? 0.0 : *std::max_element(gaps_stayed.begin(), gaps_stayed.end()));
  std::printf("   queries %d, missed %d (outside each robot's gap: %lld)\n", queries, misses,
              static_cast<long long>(outside));
  std::printf("   steps acknowledged %lld, in PostgreSQL %lld (stored but never acknowledged: %lld): acknowledged but "
              "lost %lld, out of order or duplicated %lld\n",
              static_cast<long long>(acked_total), static_cast<long long>(stored_total),
              static_cast<long long>(stored_total - acked_total), static_cast<long long>(lost),
              static_cast<long long>(wrong));
  // A call whose reply was lost may have committed (stored, never acknowledged): allowed.
  const bool pass = lost == 0 && wrong == 0 && outside == 0;
  std::printf("   %s\n", pass ? "PASS: nothing acknowledged lost or duplicated; every miss in the failover gap"
                              : "FAIL");
  for (auto& s : servers) s->Kill();
  return pass ? 0 : 1;
}


// ---- 5: round propagation, and Retrieve through a server on each engine ----------------------

// One recorded, labeled episode stacked into a round through `c`. Returns the new round.
Result<std::int64_t> StackOneRound(client::TraceBankClient& c, std::mt19937& rng) {
  v1::OpenSessionRequest open;
  open.set_bank("fleet");
  open.set_task("pack");
  open.set_record(true);
  TF_ASSIGN_OR_RETURN(v1::OpenSessionReply s, c.OpenSession(open));
  v1::RecordStepsRequest rec;
  rec.set_episode_id(s.episode_id());
  std::vector<float> actions(static_cast<std::size_t>(kActionDim) * 20, 0.25f);
  proto::EncodeTensor(actions, {20, kActionDim}, rec.mutable_actions());
  proto::EncodeTensor(UnitVector(rng, kKeyDim), {1, kKeyDim}, rec.mutable_keys());
  TF_RETURN_IF_ERROR(c.RecordSteps(rec).status());
  v1::FinishEpisodeRequest fin;
  fin.set_episode_id(s.episode_id());
  fin.set_success(true);
  TF_RETURN_IF_ERROR(c.FinishEpisode(fin).status());
  v1::StackRoundRequest stack;
  stack.set_bank("fleet");
  stack.set_rule(v1::ADMISSION_RULE_JOINT);
  TF_ASSIGN_OR_RETURN(v1::StackRoundReply r, c.StackRound(stack));
  return r.round();
}

int Propagation(process::TemporaryPostgres& pg, const std::string& dir, const Flags& f) {
  const std::string url = pg.FreshStoreUrl();
  std::vector<std::unique_ptr<process::ChildProcess>> servers;
  std::vector<std::string> endpoints;
  if (auto s = StartReplicas(url, dir, 2, servers, endpoints); !s.ok()) return Fail(s.ToString());
  if (auto s = CreateFleetBank(endpoints[0], 40, 60); !s.ok()) return Fail(s.ToString());
  client::ClientOptions oa, ob;
  oa.endpoint = endpoints[0];
  ob.endpoint = endpoints[1];
  oa.deadline = ob.deadline = milliseconds(10000);
  auto a = client::TraceBankClient::Create(oa);
  auto b = client::TraceBankClient::Create(ob);
  if (!a.ok() || !b.ok()) return Fail("clients");
  std::mt19937 rng(5);
  std::vector<double> ms;
  const int commits = f.quick ? 20 : 60;
  for (int k = 0; k < commits; ++k) {
    auto round = StackOneRound(*a, rng);
    if (!round.ok()) return Fail(round.status().ToString());
    const auto t0 = Clock::now();
    for (;;) {
      v1::OpenSessionRequest peek;
      peek.set_bank("fleet");
      peek.set_task("pack");
      auto p = b->OpenSession(peek);
      if (!p.ok()) return Fail(p.status().ToString());
      if (p->as_of_round() >= *round) break;
      if (Clock::now() - t0 > std::chrono::seconds(5)) return Fail("round " + std::to_string(*round) + " never reached B");
      std::this_thread::sleep_for(std::chrono::microseconds(200));
    }
    ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
  }
  std::printf("5. Round propagation: %d rounds stacked through replica A; a session opened on B sees each one "
              "p50 %.2f ms, p99 %.2f ms, max %.2f ms after A's reply\n",
              commits, Percentile(ms, 0.5), Percentile(ms, 0.99), *std::max_element(ms.begin(), ms.end()));
  for (auto& s : servers) s->Kill();

  // Retrieve through a server on each engine (the same bank: the SQLite file is a copy of
  // the PostgreSQL store), interleaved.
  const std::string file = dir + "/server-copy.db";
  {
    auto from = bank::TraceStore::Open(url);
    auto to = bank::TraceStore::Open(file);
    if (!from.ok() || !to.ok()) return Fail("opening the copy");
    if (auto c = (*from)->CopyTo(**to); !c.ok()) return Fail(c.status().ToString());
  }
  servers.clear();
  endpoints.clear();
  for (const std::string& store : {file, url}) {
    const std::string sub = dir + "/engine-server-" + std::to_string(endpoints.size());
    std::filesystem::create_directories(sub);
    auto child = std::make_unique<process::ChildProcess>();
    process::SpawnOptions so;
    so.argv = {TRACEFLOW_SERVER_BINARY, "--store", store, "--bind", "tcp://127.0.0.1:*", "--endpoint-file",
               sub + "/endpoint", "--threads", "4", "--log-level", "warn"};
    so.log_path = sub + "/server.log";
    if (auto st = child->Start(so); !st.ok()) return Fail(st.ToString());
    auto ep = process::WaitForLine(*child, sub + "/endpoint", std::chrono::seconds(30));
    if (!ep.ok()) return Fail(ep.status().ToString());
    endpoints.push_back(*ep);
    servers.push_back(std::move(child));
  }
  std::this_thread::sleep_for(milliseconds(1000));  // trace caches warm
  std::vector<client::TraceBankClient> clients;
  std::vector<std::uint64_t> sessions;
  for (const std::string& e : endpoints) {
    client::ClientOptions o;
    o.endpoint = e;
    auto c = client::TraceBankClient::Create(o);
    if (!c.ok()) return Fail(c.status().ToString());
    v1::OpenSessionRequest open;
    open.set_bank("fleet");
    open.set_task("pack");
    auto s = c->OpenSession(open);
    if (!s.ok()) return Fail(s.status().ToString());
    sessions.push_back(s->session_id());
    clients.push_back(std::move(*c));
  }
  std::vector<double> rt[2];
  const int queries = f.quick ? 300 : 2000;
  for (int q = 0; q < queries; ++q) {
    v1::RetrieveRequest r = Query(0, UnitVector(rng, kKeyDim));
    for (int k = 0; k < 2; ++k) {
      const int e = (q + k) % 2;
      r.set_session_id(sessions[static_cast<std::size_t>(e)]);
      const auto t0 = Clock::now();
      auto reply = clients[static_cast<std::size_t>(e)].Retrieve(r);
      rt[e].push_back(std::chrono::duration<double, std::micro>(Clock::now() - t0).count());
      if (!reply.ok()) return Fail(reply.status().ToString());
    }
  }
  std::printf("   Retrieve through a server, %d interleaved round trips each: SQLite p50 %.0f us p99 %.0f us; "
              "PostgreSQL p50 %.0f us p99 %.0f us (ratio p50 %.3f, p99 %.3f)\n",
              queries, Percentile(rt[0], 0.5), Percentile(rt[0], 0.99), Percentile(rt[1], 0.5), Percentile(rt[1], 0.99),
              Percentile(rt[1], 0.5) / Percentile(rt[0], 0.5), Percentile(rt[1], 0.99) / Percentile(rt[0], 0.99));
  for (auto& s : servers) s->Kill();
  return 0;
}

// ---- 6: the database restarted under load ----------------------------------------------------

int DatabaseRestart(process::TemporaryPostgres& pg, const std::string& dir, const Flags& f) {
  const std::string url = pg.FreshStoreUrl();
  std::vector<std::unique_ptr<process::ChildProcess>> servers;
  std::vector<std::string> endpoints;
  if (auto s = StartReplicas(url, dir, 2, servers, endpoints); !s.ok()) return Fail(s.ToString());
  if (auto s = CreateFleetBank(endpoints[0], 40, 60); !s.ok()) return Fail(s.ToString());
  std::this_thread::sleep_for(milliseconds(1500));
  const int robots = f.quick ? 4 : 8;
  const double seconds = f.quick ? 6.0 : 9.0;
  struct Counts {
    std::int64_t episode = 0, acked = 0;
    int retrieved_down = 0, queries_down = 0, writes_failed = 0;
  };
  std::vector<Counts> counts(static_cast<std::size_t>(robots));
  std::atomic<bool> down{false};
  const auto start = Clock::now();
  const auto stop_at = start + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(seconds));
  std::vector<std::thread> threads;
  for (int i = 0; i < robots; ++i) {
    threads.emplace_back([&, i] {
      Counts& me = counts[static_cast<std::size_t>(i)];
      client::ClientOptions o;
      o.endpoint = endpoints[static_cast<std::size_t>(i) % endpoints.size()];
      auto c = client::TraceBankClient::Create(o);
      if (!c.ok()) return;
      v1::OpenSessionRequest open;
      open.set_bank("fleet");
      open.set_task("pack");
      open.set_record(true);
      auto s = c->OpenSession(open, client::CallOptions{milliseconds(2000), 1});
      if (!s.ok()) return;
      me.episode = s->episode_id();
      std::mt19937 rng(300 + static_cast<unsigned>(i));
      auto next = Clock::now();
      while (Clock::now() < stop_at) {
        std::this_thread::sleep_until(next);
        next += milliseconds(100);
        const bool outage = down.load();
        const auto token = UnitVector(rng, kKeyDim);
        const v1::RetrieveRequest q = Query(s->session_id(), token);
        const bool answered = c->Retrieve(q, client::CallOptions{milliseconds(100), 0}).ok();
        if (outage) {
          ++me.queries_down;
          me.retrieved_down += answered;
        }
        // The steps executed since the last acknowledged one: resent until acknowledged.
        auto w = c->RecordSteps(NextSteps(me.episode, me.acked, token), client::CallOptions{milliseconds(300), 0});
        if (w.ok()) {
          me.acked = w->length();
        } else {
          ++me.writes_failed;
        }
      }
    });
  }
  std::this_thread::sleep_until(start + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(seconds / 3)));
  down = true;
  const bool stopped = pg.Stop();
  std::this_thread::sleep_for(milliseconds(2000));
  const bool restarted = pg.Restart();
  down = false;
  for (auto& t : threads) t.join();
  if (!stopped || !restarted) return Fail("could not stop and restart PostgreSQL: " + pg.Log());
  auto store = bank::TraceStore::Open(url);
  if (!store.ok()) return Fail(store.status().ToString());
  std::int64_t acked = 0, stored = 0, wrong = 0, lost = 0;
  int q_down = 0, r_down = 0, failed = 0;
  for (const Counts& c : counts) {
    acked += c.acked;
    if (auto d = (*store)->GetEpisode(c.episode); d.ok() && d->length < c.acked) lost += c.acked - d->length;
    q_down += c.queries_down;
    r_down += c.retrieved_down;
    failed += c.writes_failed;
    auto data = (*store)->ReadEpisode(c.episode);
    if (!data.ok()) return Fail(data.status().ToString());
    stored += data->info.length;
    for (std::int64_t s = 0; s < data->info.length; ++s) {
      if (data->actions[static_cast<std::size_t>(s * kActionDim)] != static_cast<float>(s)) ++wrong;
    }
  }
  // A call whose reply was lost may have committed: those steps are stored, not acknowledged
  // (the robot's next call would have found them there). None acknowledged may be missing.
  const bool pass = lost == 0 && wrong == 0;
  std::printf("6. The database stopped (immediate) for 2 s under %d robots on 2 replicas: %d of %d Retrieves during "
              "the outage answered from memory; %d writes failed and were resent; steps acknowledged %lld, in "
              "PostgreSQL %lld (stored but never acknowledged: %lld), acknowledged but missing %lld, out of order or "
              "duplicated %lld: %s\n",
              robots, r_down, q_down, failed, static_cast<long long>(acked), static_cast<long long>(stored),
              static_cast<long long>(stored - acked), static_cast<long long>(lost), static_cast<long long>(wrong),
              pass ? "PASS" : "FAIL");
  for (auto& s : servers) s->Kill();
  return pass ? 0 : 1;
}

// ---- 4: saturation with 1, 2, 3 replicas -----------------------------------------------------

// The highest total query rate that 32 sessions spread over the replicas sustain with at
// most 1 % of 20 ms deadlines missed, stepping the rate up by 2× until 5 % miss.
int Saturation(process::TemporaryPostgres& pg, const std::string& dir, const Flags& f) {
  std::printf("4. Saturation: 32 sessions spread over the replicas, 20 ms deadline, %s per step; the bank: "
              "%d traces x 100 steps (%d anchors at %d-D)\n",
              f.quick ? "1 s" : "2 s", f.quick ? 100 : 400, (f.quick ? 100 : 400) * 20, kKeyDim);
  for (int r = 1; r <= f.replicas; ++r) {
    const std::string url = pg.FreshStoreUrl();
    std::vector<std::unique_ptr<process::ChildProcess>> servers;
    std::vector<std::string> endpoints;
    if (auto s = StartReplicas(url, dir, r, servers, endpoints); !s.ok()) return Fail(s.ToString());
    if (auto s = CreateFleetBank(endpoints[0], f.quick ? 100 : 400, 100); !s.ok()) return Fail(s.ToString());
    std::this_thread::sleep_for(milliseconds(1500));
    double best = 0.0;
    std::string line;
    for (double rate = 100.0; rate <= 12800.0; rate *= 2.0) {
      constexpr int kSessions = 32;
      std::atomic<int> sent{0}, missed{0};
      const auto step = std::chrono::duration<double>(f.quick ? 1.0 : 2.0);
      const auto period = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(kSessions / rate));
      std::vector<std::thread> threads;
      const auto t0 = Clock::now() + milliseconds(100);
      const auto t1 = t0 + std::chrono::duration_cast<Clock::duration>(step);
      for (int i = 0; i < kSessions; ++i) {
        threads.emplace_back([&, i] {
          client::ClientOptions o;
          o.endpoint = endpoints[static_cast<std::size_t>(i) % endpoints.size()];
          auto c = client::TraceBankClient::Create(o);
          if (!c.ok()) return;
          v1::OpenSessionRequest open;
          open.set_bank("fleet");
          open.set_task("pack");
          auto session = c->OpenSession(open, client::CallOptions{milliseconds(2000), 1});
          if (!session.ok()) return;
          std::mt19937 rng(static_cast<unsigned>(i));
          auto next = t0 + period * i / kSessions;
          while (next < t1) {
            std::this_thread::sleep_until(next);
            next += period;
            const v1::RetrieveRequest q = Query(session->session_id(), UnitVector(rng, kKeyDim));
            ++sent;
            if (!c->Retrieve(q, client::CallOptions{milliseconds(20), 0}).ok()) ++missed;
          }
        });
      }
      for (auto& t : threads) t.join();
      // The clients fall behind their schedule once the machine is saturated: what counts
      // is the rate they reached, not the one asked for.
      const double elapsed = std::chrono::duration<double>(Clock::now() - t0).count();
      const double achieved = sent / elapsed;
      const double miss = sent > 0 ? static_cast<double>(missed) / sent : 1.0;
      char buf[96];
      std::snprintf(buf, sizeof buf, " %.0f->%.0f/s:%.1f%%", rate, achieved, 100.0 * miss);
      line += buf;
      const bool kept_up = achieved >= 0.95 * rate;
      if (miss <= 0.01 && kept_up) best = std::max(best, achieved);
      if (miss > 0.05 || !kept_up) break;
    }
    std::printf("   %d replica%s: sustained %.0f queries/s (asked->reached/s:missed, per step:%s)\n", r, r == 1 ? " " : "s", best,
                line.c_str());
    for (auto& s : servers) s->Kill();
  }
  std::printf("   (one 2-core machine runs the replicas, PostgreSQL and the 32 clients: the cores bound it, not "
              "the replica count)\n");
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  Flags f;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "fleet_bench: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--replicas") f.replicas = std::stoi(value());
    else if (a == "--robots") f.robots = std::stoi(value());
    else if (a == "--hz") f.hz = std::stod(value());
    else if (a == "--seconds") f.seconds = std::stod(value());
    else if (a == "--queries") f.queries = std::stoi(value());
    else if (a == "--no-saturation") f.no_saturation = true;
    else if (a == "--quick") {
      f.quick = true;
      f.robots = 6;
      f.seconds = 6;
      f.queries = 600;
    } else if (a == "-h" || a == "--help") {
      std::printf("fleet_bench [--replicas 3] [--robots 16] [--hz 10] [--seconds 12] [--queries 4000] [--no-saturation] [--quick]\n"
                  "PostgreSQL beside SQLite (Retrieve, writes) and failover of a fleet of replicas under load.\n"
                  "Starts its own PostgreSQL (postgresql-15) and tracebank-server processes on loopback.\n");
      return 0;
    } else {
      std::fprintf(stderr, "fleet_bench: unknown argument %s (see --help)\n", a.c_str());
      return 2;
    }
  }
  spdlog::set_level(spdlog::level::warn);  // the engines' load lines are not the bench's output
  if (f.replicas < 2 || f.robots < 1 || f.hz <= 0 || f.seconds < 2) return Fail("need >= 2 replicas, >= 1 robot, Hz > 0, >= 2 s");
  std::string error;
  auto pg = process::TemporaryPostgres::Start(error, /*fsync=*/true);
  if (pg == nullptr) return Fail(error);
  std::string dir = (std::filesystem::temp_directory_path() / "traceflow-fleet-XXXXXX").string();
  if (::mkdtemp(dir.data()) == nullptr) return Fail("cannot make a temp folder");
  int rc = EnginesSideBySide(*pg, dir, f);
  if (rc == 0) rc = Failover(*pg, dir, f);
  if (rc == 0 && !f.no_saturation) rc = Saturation(*pg, dir, f);
  if (rc == 0) rc = Propagation(*pg, dir, f);
  if (rc == 0) rc = DatabaseRestart(*pg, dir, f);
  std::error_code ec;
  std::filesystem::remove_all(dir, ec);
  return rc;
}
