#include "bank/trace_bank_impl.h"

#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>

#include <spdlog/spdlog.h>

#include "bank/postgres_db.h"
#include "common/finite.h"

namespace traceflow::bank {
namespace {

constexpr double kUnitNormTolerance = 1e-3;

Status CheckToken(const BankInfo& bank, const std::vector<float>& token) {
  if (token.size() != static_cast<std::size_t>(bank.key_dim)) {
    return Status::InvalidArgument("token has " + std::to_string(token.size()) + " floats, bank '" + bank.name +
                                   "' has key_dim " + std::to_string(bank.key_dim));
  }
  TF_RETURN_IF_ERROR(CheckFinite(token.data(), token.size(), "token"));
  double sq = 0.0;
  for (float x : token) sq += static_cast<double>(x) * x;
  const double norm = std::sqrt(sq);
  if (std::fabs(norm - 1.0) > kUnitNormTolerance) {
    return Status::InvalidArgument("token is not a unit vector (norm " + std::to_string(norm) +
                                   "); tokens come L2-normalized from the retrieval head");
  }
  return Status::Ok();
}

}  // namespace

Result<std::optional<std::int64_t>> TraceBank::Impl::LookupTask(const std::string& name) {
  {
    std::lock_guard lock(tasks_mu);
    auto it = task_ids.find(name);
    if (it != task_ids.end()) return std::optional<std::int64_t>(it->second);
  }
  auto id = store->TaskId(name);
  if (!id.ok()) {
    if (id.status().code() == StatusCode::kNotFound) return std::optional<std::int64_t>();
    return id.status();
  }
  std::lock_guard lock(tasks_mu);
  task_ids.emplace(name, *id);
  return std::optional<std::int64_t>(*id);
}

std::shared_ptr<const RetrievalHead> TraceBank::Impl::LoadHead(const BankInfo& info) {
  if (info.head_fingerprint.empty()) return nullptr;
  auto record = store->GetHead(info.head_fingerprint);
  if (!record.ok()) {
    spdlog::warn("bank '{}': head {} is not registered: {}", info.name, info.head_fingerprint,
                 record.status().ToString());
    return nullptr;
  }
  auto head = RetrievalHead::Load(record->path);
  if (!head.ok()) {
    spdlog::warn("bank '{}': head file '{}' cannot be loaded ({}); the bank takes tokens only", info.name,
                 record->path, head.status().ToString());
    return nullptr;
  }
  if (head->fingerprint() != info.head_fingerprint) {
    spdlog::warn("bank '{}': head file '{}' has changed (SHA-256 {} instead of {}); the bank takes tokens only",
                 info.name, record->path, head->fingerprint(), info.head_fingerprint);
    return nullptr;
  }
  return std::make_shared<const RetrievalHead>(std::move(head).value());
}

Result<std::shared_ptr<BankState>> TraceBank::Impl::LoadBank(const BankInfo& info) {
  auto state = std::make_shared<BankState>(info, options.gate_screening, options.gate_screen_format);
  // The rounds first: a round another process commits meanwhile brings anchors the gate
  // may already hold (searches filter by round), never a round without its anchors.
  TF_ASSIGN_OR_RETURN(std::vector<RoundInfo> rounds, store->ListRounds(info.name));
  TF_ASSIGN_OR_RETURN(BankStats stats, store->Stats(info.name));
  state->gate.Reserve(Outcome::kSuccess, stats.anchors.success);
  state->gate.Reserve(Outcome::kFailure, stats.anchors.failure);
  TF_RETURN_IF_ERROR(store->ForEachAnchor(info.name, kLatestRound,
                                          [&](Outcome outcome, const float* key, const AnchorRef& ref) {
                                            state->traces_in_gate.insert(ref.trace_id);
                                            return state->gate.Append(outcome, key, info.key_dim, ref);
                                          }));
  state->latest_round = rounds.empty() ? 0 : rounds.back().round;
  state->pinned_round = info.pinned_round;
  state->head = LoadHead(info);
  return state;
}

std::vector<std::int64_t> TraceBank::Impl::AllTraceIds() const {
  std::vector<std::int64_t> ids;
  std::shared_lock lock(banks_mu);
  for (const auto& [name, state] : banks) {
    std::shared_lock bank_lock(state->mu);
    for (Outcome o : {Outcome::kSuccess, Outcome::kFailure}) {
      for (std::int64_t r = 0; r < state->gate.size(o); ++r) {
        const std::int64_t id = state->gate.anchor(o, r).trace_id;
        if (ids.empty() || ids.back() != id) ids.push_back(id);
      }
    }
  }
  std::sort(ids.begin(), ids.end());
  ids.erase(std::unique(ids.begin(), ids.end()), ids.end());
  return ids;
}

void TraceBank::Impl::WarmLoop() {
  // Queries come first: this thread yields the CPU to them (nice +10, this thread only).
  setpriority(PRIO_PROCESS, static_cast<id_t>(::syscall(SYS_gettid)), 10);
  while (true) {
    {
      std::unique_lock lock(warm_mu);
      warm_cv.wait(lock, [this] { return warm_pending || warm_stop; });
      if (warm_stop) return;
      warm_pending = false;
    }
    std::size_t loaded = 0;
    for (const std::int64_t id : AllTraceIds()) {
      {
        std::lock_guard lock(warm_mu);
        if (warm_stop) return;
      }
      auto fits = cache->Prefetch(id);
      if (!fits.ok()) {
        spdlog::warn("trace cache warming stopped at trace {}: {}", id, fits.status().ToString());
        break;
      }
      if (!*fits) break;  // full: the rest is loaded on demand
      ++loaded;
    }
    spdlog::info("trace cache warm: {} traces, {} MiB", loaded, cache->bytes() >> 20);
  }
}

Status TraceBank::Impl::AppendToGate(BankState& bank, const std::vector<std::int64_t>& trace_ids) {
  std::unique_lock lock(bank.mu);
  std::vector<std::int64_t> fresh;
  for (const std::int64_t id : trace_ids) {
    if (bank.traces_in_gate.count(id) == 0) fresh.push_back(id);
  }
  if (fresh.empty()) return Status::Ok();
  TF_RETURN_IF_ERROR(
      store->ForEachAnchorOfTraces(fresh, [&](Outcome outcome, const float* key, const AnchorRef& ref) {
        return bank.gate.Append(outcome, key, bank.info.key_dim, ref);
      }));
  bank.traces_in_gate.insert(fresh.begin(), fresh.end());
  return Status::Ok();
}

Status TraceBank::Impl::SyncFromStore() {
  std::lock_guard sync(sync_mu);
  TF_ASSIGN_OR_RETURN(std::vector<TraceStore::BankVersion> versions, store->BankVersions());
  for (const TraceStore::BankVersion& v : versions) {
    std::shared_ptr<BankState> state = FindBank(v.name);
    if (state == nullptr) {
      // A bank another server created (or forked): load it whole.
      TF_ASSIGN_OR_RETURN(BankInfo info, store->GetBank(v.name));
      TF_ASSIGN_OR_RETURN(auto loaded, LoadBank(info));
      if (const std::shared_ptr<BankState> parent = FindBank(info.parent); parent != nullptr && !loaded->head) {
        loaded->head = parent->head;
      }
      loaded->synced_version = v;
      std::unique_lock lock(banks_mu);
      if (banks.emplace(v.name, loaded).second) {
        spdlog::info("bank '{}' appeared in the store: {} anchors, round {}", v.name,
                     loaded->gate.size(Outcome::kSuccess) + loaded->gate.size(Outcome::kFailure), loaded->latest_round);
      }
      continue;
    }
    const auto& seen = state->synced_version;
    if (seen && seen->last_round == v.last_round && seen->pinned_round == v.pinned_round &&
        seen->own_traces == v.own_traces && seen->max_trace_id == v.max_trace_id) {
      continue;
    }
    if (v.head_fingerprint != state->info.head_fingerprint) {
      spdlog::warn("bank '{}': its head changed in the store; restart this server to load it", v.name);
    }
    // New traces first, then the round that shows them: a session opened meanwhile never
    // sees a round whose anchors are not in the gate yet.
    TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> traces, store->ListTraces(v.name, v.last_round));
    std::vector<std::int64_t> ids;
    ids.reserve(traces.size());
    for (const TraceSummary& t : traces) ids.push_back(t.trace_id);
    TF_RETURN_IF_ERROR(AppendAnchors(*state, ids));
    {
      std::unique_lock lock(state->mu);
      if (v.last_round > state->latest_round) {
        spdlog::info("bank '{}': round {} committed by another server", v.name, v.last_round);
      }
      state->latest_round = std::max(state->latest_round, v.last_round);
      state->pinned_round = v.pinned_round;
    }
    state->synced_version = v;
  }
  return Status::Ok();
}

Status TraceBank::Impl::KeyWithHead(const BankState& bank, std::vector<TraceData>& traces) {
  for (std::size_t i = 0; i < traces.size(); ++i) {
    TraceData& t = traces[i];
    if (!t.keys.empty() || t.head_inputs.empty()) continue;
    if (bank.head == nullptr) {
      return Status::FailedPrecondition("trace " + std::to_string(i) + " (task '" + t.task +
                                        "') has head inputs but no keys, and bank '" + bank.info.name +
                                        "' has no retrieval head loaded");
    }
    const auto in = static_cast<std::size_t>(bank.head->input_dim());
    if (t.length <= 0 || t.head_inputs.size() != static_cast<std::size_t>(t.length) * in) {
      return Status::InvalidArgument("trace " + std::to_string(i) + " (task '" + t.task + "'): head_inputs hold " +
                                     std::to_string(t.head_inputs.size()) + " floats, expected length × " +
                                     std::to_string(in));
    }
    t.keys.resize(static_cast<std::size_t>(t.length) * static_cast<std::size_t>(bank.head->output_dim()));
    TF_RETURN_IF_ERROR(bank.head->ApplyBatch(t.head_inputs.data(), static_cast<std::size_t>(t.length), t.keys.data())
                           .WithContext("trace " + std::to_string(i) + " (task '" + t.task + "')"));
  }
  return Status::Ok();
}

std::unordered_set<std::int64_t> TraceBank::Impl::RecordingEpisodes() {
  std::unordered_set<std::int64_t> open;
  std::lock_guard lock(sessions_mu);
  last_sweep = Clock::time_point{};
  SweepLocked(Clock::now());
  for (const auto& [id, session] : sessions) {
    if (session->info.episode_id != 0) open.insert(session->info.episode_id);
  }
  return open;
}

void TraceBank::Impl::SweepLocked(Clock::time_point now) {
  if (now - last_sweep < std::chrono::seconds(1)) return;
  last_sweep = now;
  const auto ttl = std::chrono::milliseconds(options.session_ttl_ms);
  for (auto it = sessions.begin(); it != sessions.end();) {
    if (now - it->second->last_used > ttl) {
      spdlog::debug("session {:016x} expired", it->first);
      it = sessions.erase(it);
    } else {
      ++it;
    }
  }
}

Result<std::shared_ptr<Session>> TraceBank::Impl::FindSession(std::uint64_t id) {
  std::lock_guard lock(sessions_mu);
  const auto now = Clock::now();
  auto it = sessions.find(id);
  if (it != sessions.end() && now - it->second->last_used > std::chrono::milliseconds(options.session_ttl_ms)) {
    sessions.erase(it);
    it = sessions.end();
  }
  if (it == sessions.end()) return Status::NotFound("no session " + std::to_string(id) + " (closed or expired)");
  it->second->last_used = now;
  return it->second;
}

Result<std::vector<float>> TraceBank::Impl::ResolveToken(const BankState& bank, const RetrieveRequest& r, Session* session) {
  const bool has_token = !r.token.empty(), has_input = !r.head_input.empty();
  if (has_token == has_input) {
    return Status::InvalidArgument("a retrieval carries exactly one of a token or a head input");
  }
  if (has_token) {
    TF_RETURN_IF_ERROR(CheckFingerprint(bank.info.head_fingerprint, r.token_fingerprint));
    TF_RETURN_IF_ERROR(CheckToken(bank.info, r.token));
    return r.token;
  }
  TF_RETURN_IF_ERROR(CheckRawInputHead(bank.info.head_fingerprint, bank.head.get()));
  TF_RETURN_IF_ERROR(CheckFinite(r.head_input.data(), r.head_input.size(), "head input"));
  const RetrievalHead& head = *bank.head;
  std::vector<float> input;
  if (r.head_input.size() == static_cast<std::size_t>(head.input_dim())) {
    input = r.head_input;
  } else if (head.arch().input == HeadInputKind::kT && session != nullptr &&
             r.head_input.size() == static_cast<std::size_t>(head.arch().state_dim)) {
    if (!session->history) {
      TF_ASSIGN_OR_RETURN(HeadInputHistory h, HeadInputHistory::ForHead(head.arch()));
      session->history = std::move(h);
    }
    TF_RETURN_IF_ERROR(session->history->Push(r.head_input.data()));
    input.resize(session->history->input_dim());
    TF_RETURN_IF_ERROR(session->history->BuildInput(input.data()));
  } else {
    return Status::InvalidArgument(
        "head input has " + std::to_string(r.head_input.size()) + " floats; the head takes " +
        std::to_string(head.input_dim()) +
        (head.arch().input == HeadInputKind::kT
             ? " (or, within a session, one state of " + std::to_string(head.arch().state_dim) + ")"
             : std::string()));
  }
  std::vector<float> token(static_cast<std::size_t>(head.output_dim()));
  TF_RETURN_IF_ERROR(head.Apply(input.data(), token.data()));
  return token;
}

void TraceBank::Impl::WatchLoop() {
  const auto interval = std::chrono::milliseconds(options.store_sync_interval_ms);
  const auto tick = std::min(interval, std::chrono::milliseconds(200));  // how soon a stop is seen
  const bool postgres = !store->PostgresUrl().empty();
  std::unique_ptr<postgres::ChangeListener> listener;
  Clock::time_point last_sync = Clock::now(), last_error{};
  for (;;) {
    // PostgreSQL: wake on another server's NOTIFY, and poll at the interval regardless (a
    // notification sent while the listener was reconnecting is late by one interval at most).
    bool notified = false;
    if (postgres && listener == nullptr) {
      auto opened = postgres::ChangeListener::Open(store->PostgresUrl());
      if (opened.ok()) listener = std::move(*opened);
    }
    if (listener != nullptr) {
      auto woke = listener->Wait(tick);
      if (woke.ok()) {
        notified = *woke;
      } else {
        listener.reset();
      }
    } else {
      std::unique_lock lock(watch_mu);
      watch_cv.wait_for(lock, tick, [&] { return watch_stop; });
    }
    {
      std::lock_guard lock(watch_mu);
      if (watch_stop) return;
    }
    if (!notified && Clock::now() - last_sync < interval) continue;
    last_sync = Clock::now();
    const Status s = SyncFromStore();
    if (!s.ok() && Clock::now() - last_error > std::chrono::seconds(10)) {
      last_error = Clock::now();
      spdlog::warn("syncing the banks from the store: {} (retrying every {} ms)", s.ToString(), interval.count());
    }
  }
}

}  // namespace traceflow::bank
