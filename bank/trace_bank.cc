#include "bank/trace_bank.h"

#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <condition_variable>
#include <map>
#include <mutex>
#include <random>
#include <shared_mutex>
#include <thread>
#include <unordered_map>
#include <utility>

#include <nlohmann/json.hpp>
#include <spdlog/spdlog.h>

#include "bank/trace_cache.h"
#include "common/finite.h"

namespace traceflow::bank {
namespace {

using Clock = std::chrono::steady_clock;

constexpr std::int32_t kMaxK = 1024;        // per outcome and query
constexpr std::int32_t kMaxHorizon = 4096;  // actions per window
constexpr double kUnitNormTolerance = 1e-3;

// One bank's in-memory state. The gate is appended to under an exclusive lock and searched
// under shared locks.
struct BankState {
  BankState(BankInfo bank_info, bool screening) : info(std::move(bank_info)), gate(info.key_dim) {
    gate.SetScreening(screening);
  }
  const BankInfo info;  // as loaded; pinned_round lives in `pinned_round` below
  mutable std::shared_mutex mu;
  SimilarityGate gate;
  std::int64_t latest_round = 0;
  std::optional<std::int64_t> pinned_round;   // guarded by mu
  std::shared_ptr<const RetrievalHead> head;  // null: tokens only
  std::mutex stack_mu;                        // one StackRound of this bank at a time

  // The round a new session or a stateless request without a round sees.
  std::int64_t ServingRound() const {
    std::shared_lock lock(mu);
    return pinned_round.value_or(latest_round);
  }
};

struct Session {
  std::mutex mu;  // one request of a session at a time
  SessionInfo info;
  ProgressTracker tracker;
  std::optional<HeadInputHistory> history;  // T-input heads fed one state per query
  Clock::time_point last_used;
};

// TraceProvider over the cache that pins what it hands out for the duration of one call.
class PinningProvider : public TraceProvider {
 public:
  explicit PinningProvider(TraceCache* cache) : cache_(cache) {}
  const TraceSteps* Find(std::int64_t trace_id) const override {
    auto it = pinned_.find(trace_id);
    if (it != pinned_.end()) return &it->second->steps;
    auto trace = cache_->Get(trace_id);
    if (!trace.ok()) {
      last_error_ = trace.status();
      return nullptr;
    }
    return &pinned_.emplace(trace_id, *trace).first->second->steps;
  }
  // The last load error, for a clearer message than "trace unknown".
  const Status& last_error() const { return last_error_; }

 private:
  TraceCache* cache_;
  mutable std::unordered_map<std::int64_t, std::shared_ptr<const CachedTrace>> pinned_;
  mutable Status last_error_;
};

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

const char* TaskScopeName(TaskScope scope) {
  switch (scope) {
    case TaskScope::kSameTask: return "same_task";
    case TaskScope::kTasks: return "tasks";
    case TaskScope::kWholeBank: return "whole_bank";
  }
  return "unknown";
}

struct TraceBank::Impl {
  TraceBankOptions options;
  std::unique_ptr<TraceStore> store;
  std::unique_ptr<TraceCache> cache;
  std::unique_ptr<GateCombiner> combiner;  // null: searches run one by one

  mutable std::shared_mutex banks_mu;
  std::map<std::string, std::shared_ptr<BankState>> banks;

  mutable std::mutex sessions_mu;
  std::unordered_map<std::uint64_t, std::shared_ptr<Session>> sessions;
  std::mt19937_64 session_ids{std::random_device{}()};
  Clock::time_point last_sweep = Clock::now();

  mutable std::mutex tasks_mu;
  std::unordered_map<std::string, std::int64_t> task_ids;  // names seen; ids never change

  std::shared_ptr<BankState> FindBank(const std::string& name) const {
    std::shared_lock lock(banks_mu);
    auto it = banks.find(name);
    return it == banks.end() ? nullptr : it->second;
  }

  Result<std::shared_ptr<BankState>> RequireBank(const std::string& name) const {
    auto bank = FindBank(name);
    if (bank == nullptr) return Status::NotFound("no bank named '" + name + "'");
    return bank;
  }

  // The id of a task, or nullopt when no trace has used it yet.
  Result<std::optional<std::int64_t>> LookupTask(const std::string& name) {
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

  // Loads a bank's head from its registered path; null (and a warning) when unavailable.
  std::shared_ptr<const RetrievalHead> LoadHead(const BankInfo& info) {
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

  // Builds a bank's in-memory state from the store.
  Result<std::shared_ptr<BankState>> LoadBank(const BankInfo& info) {
    auto state = std::make_shared<BankState>(info, options.gate_screening);
    TF_ASSIGN_OR_RETURN(BankStats stats, store->Stats(info.name));
    state->gate.Reserve(Outcome::kSuccess, stats.anchors.success);
    state->gate.Reserve(Outcome::kFailure, stats.anchors.failure);
    TF_RETURN_IF_ERROR(store->ForEachAnchor(info.name, kLatestRound,
                                            [&](Outcome outcome, const float* key, const AnchorRef& ref) {
                                              return state->gate.Append(outcome, key, info.key_dim, ref);
                                            }));
    TF_ASSIGN_OR_RETURN(std::vector<RoundInfo> rounds, store->ListRounds(info.name));
    state->latest_round = rounds.empty() ? 0 : rounds.back().round;
    state->pinned_round = info.pinned_round;
    state->head = LoadHead(info);
    return state;
  }

  // ---- cache warming (options.warm_trace_cache): a low-priority thread loads traces
  // while the cache has room, after Open and after anchors are appended, so that the first
  // queries that meet a trace do not wait for its read.
  std::mutex warm_mu;
  std::condition_variable warm_cv;
  bool warm_pending = false;  // guarded by warm_mu
  bool warm_stop = false;     // guarded by warm_mu
  std::thread warmer;         // joined in ~Impl, before the cache and store go

  ~Impl() {
    if (!warmer.joinable()) return;
    {
      std::lock_guard lock(warm_mu);
      warm_stop = true;
    }
    warm_cv.notify_one();
    warmer.join();
  }

  void RequestWarm() {
    if (!warmer.joinable()) return;
    {
      std::lock_guard lock(warm_mu);
      warm_pending = true;
    }
    warm_cv.notify_one();
  }

  std::vector<std::int64_t> AllTraceIds() const {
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

  void WarmLoop() {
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

  // Appends the anchors of freshly written traces to the bank's gate, then wakes the warmer.
  Status AppendAnchors(BankState& bank, const std::vector<std::int64_t>& trace_ids) {
    const Status s = AppendToGate(bank, trace_ids);
    RequestWarm();
    return s;
  }

  Status AppendToGate(BankState& bank, const std::vector<std::int64_t>& trace_ids) {
    std::unique_lock lock(bank.mu);
    return store->ForEachAnchorOfTraces(trace_ids, [&](Outcome outcome, const float* key, const AnchorRef& ref) {
      return bank.gate.Append(outcome, key, bank.info.key_dim, ref);
    });
  }

  // Keys traces that came with head inputs only.
  Status KeyWithHead(const BankState& bank, std::vector<TraceData>& traces) {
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

  // Drops sessions idle for longer than the TTL; call with sessions_mu held.
  void SweepLocked(Clock::time_point now) {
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

  Result<std::shared_ptr<Session>> FindSession(std::uint64_t id) {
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

  // Resolves the query token of a request (SPEC §8); may push one state into the
  // session's T-input history.
  Result<std::vector<float>> ResolveToken(const BankState& bank, const RetrieveRequest& r, Session* session) {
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
};

TraceBank::TraceBank(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
TraceBank::~TraceBank() = default;

Result<std::unique_ptr<TraceBank>> TraceBank::Open(const std::string& path, const TraceBankOptions& options) {
  if (options.session_ttl_ms <= 0) return Status::InvalidArgument("session_ttl_ms must be > 0");
  if (options.tracker.radius < 0 || !(options.tracker.progress_band >= 0.0f)) {
    return Status::InvalidArgument("tracker radius and progress_band must be >= 0");
  }
  auto impl = std::make_unique<Impl>();
  impl->options = options;
  TF_ASSIGN_OR_RETURN(impl->store, TraceStore::Open(path, options.store));
  impl->cache = std::make_unique<TraceCache>(impl->store.get(), options.trace_cache_bytes);
  if (options.search_slots < 0 || options.search_batch < 1 ||
      options.search_batch > SimilarityGate::kBatchGroup) {
    return Status::InvalidArgument("search_slots must be >= 0 and search_batch in [1, " +
                                   std::to_string(SimilarityGate::kBatchGroup) + "]");
  }
  if (options.search_slots > 0 && options.search_batch > 1) {
    impl->combiner = std::make_unique<GateCombiner>(options.search_slots, options.search_batch);
  }
  TF_ASSIGN_OR_RETURN(std::vector<BankInfo> banks, impl->store->ListBanks());
  for (const BankInfo& info : banks) {
    TF_ASSIGN_OR_RETURN(auto state, impl->LoadBank(info));
    spdlog::info("bank '{}': {} success and {} failure anchors of {} dims, round {}", info.name,
                 state->gate.size(Outcome::kSuccess), state->gate.size(Outcome::kFailure), info.key_dim,
                 state->latest_round);
    impl->banks.emplace(info.name, std::move(state));
  }
  if (options.warm_trace_cache) {
    Impl* raw = impl.get();
    impl->warmer = std::thread([raw] { raw->WarmLoop(); });
    impl->RequestWarm();
  }
  return std::unique_ptr<TraceBank>(new TraceBank(std::move(impl)));
}

Status TraceBank::CreateBank(BankInfo info, const std::string& head_path) {
  std::shared_ptr<const RetrievalHead> head;
  if (!head_path.empty()) {
    TF_ASSIGN_OR_RETURN(RetrievalHead loaded, RetrievalHead::Load(head_path));
    head = std::make_shared<const RetrievalHead>(std::move(loaded));
    if (info.key_dim == 0) info.key_dim = head->output_dim();
    if (info.head_input_dim == 0) info.head_input_dim = head->input_dim();
    if (info.key_dim != head->output_dim() || info.head_input_dim != head->input_dim()) {
      return Status::InvalidArgument("bank '" + info.name + "': key_dim " + std::to_string(info.key_dim) +
                                     " / head_input_dim " + std::to_string(info.head_input_dim) +
                                     " disagree with the head's output " + std::to_string(head->output_dim()) +
                                     " / input " + std::to_string(head->input_dim()));
    }
    if (!info.head_fingerprint.empty() && info.head_fingerprint != head->fingerprint()) {
      return Status::InvalidArgument("bank '" + info.name + "': the given fingerprint is not the head file's");
    }
    info.head_fingerprint = head->fingerprint();
    TF_RETURN_IF_ERROR(impl_->store->RegisterHead({head->fingerprint(), "{}", head_path}));
  }
  std::unique_lock lock(impl_->banks_mu);
  TF_RETURN_IF_ERROR(impl_->store->CreateBank(info));
  TF_ASSIGN_OR_RETURN(BankInfo stored, impl_->store->GetBank(info.name));
  auto state = std::make_shared<BankState>(stored, impl_->options.gate_screening);
  state->head = head;
  impl_->banks[stored.name] = std::move(state);
  return Status::Ok();
}

namespace {
BankInfo CurrentInfo(const BankState& state) {
  BankInfo info = state.info;
  std::shared_lock lock(state.mu);
  info.pinned_round = state.pinned_round;
  return info;
}
}  // namespace

Result<BankInfo> TraceBank::GetBank(const std::string& bank) const {
  TF_ASSIGN_OR_RETURN(auto state, impl_->RequireBank(bank));
  return CurrentInfo(*state);
}

Result<std::vector<BankInfo>> TraceBank::ListBanks() const {
  std::shared_lock lock(impl_->banks_mu);
  std::vector<BankInfo> out;
  for (const auto& [name, state] : impl_->banks) out.push_back(CurrentInfo(*state));
  return out;
}

Result<std::vector<std::int64_t>> TraceBank::ImportTraces(const std::string& bank, std::vector<TraceData> traces) {
  TF_ASSIGN_OR_RETURN(auto state, impl_->RequireBank(bank));
  TF_RETURN_IF_ERROR(impl_->KeyWithHead(*state, traces));
  TF_ASSIGN_OR_RETURN(std::vector<std::int64_t> ids, impl_->store->ImportTraces(bank, traces));
  TF_RETURN_IF_ERROR(impl_->AppendAnchors(*state, ids));
  return ids;
}

Result<std::int64_t> TraceBank::CommitRound(const std::string& bank, const std::vector<TraceData>& traces) {
  TF_ASSIGN_OR_RETURN(auto state, impl_->RequireBank(bank));
  TF_ASSIGN_OR_RETURN(std::int64_t round, impl_->store->CommitRound(bank, traces));
  TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> summaries, impl_->store->ListTraces(bank, round));
  std::vector<std::int64_t> ids;
  for (const TraceSummary& s : summaries) {
    if (s.round == round) ids.push_back(s.trace_id);
  }
  TF_RETURN_IF_ERROR(impl_->AppendAnchors(*state, ids));
  std::unique_lock lock(state->mu);
  state->latest_round = std::max(state->latest_round, round);
  return round;
}

Result<SessionInfo> TraceBank::OpenSession(const std::string& bank, const std::string& task,
                                           const SessionOptions& options) {
  TF_ASSIGN_OR_RETURN(auto state, impl_->RequireBank(bank));
  TF_RETURN_IF_ERROR(ValidateTaskName(task).WithContext("a session"));
  auto session = std::make_shared<Session>();
  session->tracker = ProgressTracker(impl_->options.tracker);
  session->info.bank = bank;
  session->info.task = task;
  session->info.as_of_round = state->ServingRound();
  if (options.as_of_round.has_value()) {
    std::shared_lock lock(state->mu);
    if (*options.as_of_round < 0) return Status::InvalidArgument("as_of_round must be >= 0");
    if (*options.as_of_round > state->latest_round) {
      return Status::NotFound("bank '" + bank + "' has no round " + std::to_string(*options.as_of_round));
    }
    session->info.as_of_round = *options.as_of_round;
  }
  if (options.resume_episode_id != 0) {
    TF_ASSIGN_OR_RETURN(EpisodeInfo e, impl_->store->GetEpisode(options.resume_episode_id));
    if (e.bank != bank || e.task != task || e.state != EpisodeState::kRecording) {
      return Status::FailedPrecondition("episode " + std::to_string(e.episode_id) + " (bank '" + e.bank +
                                        "', task '" + e.task + "', " + EpisodeStateName(e.state) +
                                        ") cannot be resumed by a session of bank '" + bank + "', task '" + task + "'");
    }
    session->info.as_of_round = e.collected_round;  // the rollout keeps the rounds it began with
    session->info.episode_id = e.episode_id;
  }
  std::uint64_t id = 0;
  {
    std::lock_guard lock(impl_->sessions_mu);
    while (id == 0 || impl_->sessions.count(id) != 0) id = impl_->session_ids();
  }
  if (options.record && options.resume_episode_id == 0) {
    // Durable before the session exists: the episode outlives a crash of either side.
    TF_ASSIGN_OR_RETURN(session->info.episode_id,
                        impl_->store->CreateEpisode(bank, task, session->info.as_of_round, id));
  }
  std::lock_guard lock(impl_->sessions_mu);
  const auto now = Clock::now();
  impl_->SweepLocked(now);
  if (impl_->sessions.size() >= impl_->options.max_sessions) {
    return Status::ResourceExhausted("too many open sessions (" + std::to_string(impl_->sessions.size()) +
                                     "); close finished ones or wait for idle ones to expire");
  }
  if (impl_->sessions.count(id) != 0) return Status::Internal("session id collision; retry");
  session->info.session_id = id;
  session->last_used = now;
  impl_->sessions.emplace(id, session);
  return session->info;
}

Status TraceBank::CloseSession(std::uint64_t session_id) {
  std::lock_guard lock(impl_->sessions_mu);
  if (impl_->sessions.erase(session_id) == 0) {
    return Status::NotFound("no session " + std::to_string(session_id) + " (closed or expired)");
  }
  return Status::Ok();
}

Result<SessionInfo> TraceBank::GetSession(std::uint64_t session_id) const {
  std::shared_ptr<Session> session;
  {
    std::lock_guard lock(impl_->sessions_mu);
    auto it = impl_->sessions.find(session_id);
    if (it == impl_->sessions.end() ||
        Clock::now() - it->second->last_used > std::chrono::milliseconds(impl_->options.session_ttl_ms)) {
      return Status::NotFound("no session " + std::to_string(session_id) + " (closed or expired)");
    }
    session = it->second;
  }
  std::lock_guard lock(session->mu);
  SessionInfo info = session->info;
  info.queries = session->tracker.queries();
  info.tracked_traces = session->tracker.cursors().size();
  return info;
}

std::optional<CombinerStats> TraceBank::SearchCombinerStats() const {
  if (!impl_->combiner) return std::nullopt;
  return impl_->combiner->stats();
}

std::size_t TraceBank::SessionCount() {
  std::lock_guard lock(impl_->sessions_mu);
  impl_->last_sweep = Clock::time_point{};  // force a sweep
  impl_->SweepLocked(Clock::now());
  return impl_->sessions.size();
}

Result<RetrieveResult> TraceBank::Retrieve(const RetrieveRequest& request) {
  const auto start = Clock::now();
  if (request.k_pos < 0 || request.k_neg < 0 || request.k_pos > kMaxK || request.k_neg > kMaxK) {
    return Status::InvalidArgument("k_pos and k_neg must be in [0, " + std::to_string(kMaxK) + "]");
  }
  if (request.horizon < 1 || request.horizon > kMaxHorizon) {
    return Status::InvalidArgument("horizon must be in [1, " + std::to_string(kMaxHorizon) + "]");
  }
  if (request.n_exec < 0) return Status::InvalidArgument("n_exec must be >= 0");

  std::shared_ptr<Session> session;
  std::unique_lock<std::mutex> session_lock;
  if (request.session_id != 0) {
    TF_ASSIGN_OR_RETURN(session, impl_->FindSession(request.session_id));
    session_lock = std::unique_lock(session->mu);  // waits while the session's previous query runs
    if (request.deadline && Clock::now() > *request.deadline) {
      return Status::DeadlineExceeded("the deadline passed while the session's previous query was still running");
    }
    if (!request.bank.empty() && request.bank != session->info.bank) {
      return Status::FailedPrecondition("session " + std::to_string(request.session_id) + " belongs to bank '" +
                                        session->info.bank + "', not '" + request.bank + "'");
    }
  }
  const std::string& bank_name = session ? session->info.bank : request.bank;
  TF_ASSIGN_OR_RETURN(auto bank, impl_->RequireBank(bank_name));
  if (!session && request.as_of_round != kLatestRound) {
    if (request.as_of_round < 0) return Status::InvalidArgument("as_of_round must be >= 0");
    std::shared_lock lock(bank->mu);
    if (request.as_of_round > bank->latest_round) {
      return Status::NotFound("bank '" + bank_name + "' has no round " + std::to_string(request.as_of_round));
    }
  }
  TF_ASSIGN_OR_RETURN(std::vector<float> token, impl_->ResolveToken(*bank, request, session.get()));

  // Scope: task ids of the candidates. A named task without traces yet has no candidates.
  std::vector<std::int64_t> task_ids;
  bool no_candidates = false;
  switch (request.scope) {
    case TaskScope::kSameTask: {
      if (!session) return Status::InvalidArgument("scope same_task needs a session (or name the tasks)");
      TF_ASSIGN_OR_RETURN(auto id, impl_->LookupTask(session->info.task));
      if (id) task_ids.push_back(*id);
      no_candidates = !id.has_value();
      break;
    }
    case TaskScope::kTasks: {
      if (request.tasks.empty()) return Status::InvalidArgument("scope tasks needs at least one task name");
      for (const std::string& name : request.tasks) TF_RETURN_IF_ERROR(ValidateTaskName(name).WithContext("tasks"));
      for (const std::string& name : request.tasks) {
        TF_ASSIGN_OR_RETURN(auto id, impl_->LookupTask(name));
        if (id) task_ids.push_back(*id);
      }
      no_candidates = task_ids.empty();
      break;
    }
    case TaskScope::kWholeBank: break;
  }

  RetrieveResult result;
  result.action_dim = bank->info.action_dim;
  result.horizon = request.horizon;
  RetrievalParams params;
  params.k_pos = no_candidates ? 0 : request.k_pos;
  params.k_neg = no_candidates ? 0 : request.k_neg;
  params.horizon = request.horizon;
  params.filter.task_ids = task_ids;
  params.combiner = impl_->combiner.get();
  params.deadline = request.deadline;
  params.filter.as_of_round = session ? session->info.as_of_round
                              : request.as_of_round == kLatestRound ? bank->ServingRound()
                                                                    : request.as_of_round;

  PinningProvider provider(impl_->cache.get());
  // RetrieveForSession moves the session's cursors only when the query finishes in time: a
  // late answer is dropped by the server, and its caller reports this n_exec again.
  ProgressTracker stateless(impl_->options.tracker);
  ProgressTracker* tracker = session ? &session->tracker : &stateless;
  {
    std::shared_lock lock(bank->mu);
    result.round = std::min(params.filter.as_of_round, bank->latest_round);
    auto retrieved = RetrieveForSession(bank->gate, provider, tracker, token.data(),
                                        static_cast<std::int32_t>(token.size()), request.n_exec, params);
    if (!retrieved.ok()) {
      if (!provider.last_error().ok()) return provider.last_error().WithContext("loading a retrieved trace");
      return retrieved.status();
    }
    result.windows = std::move(retrieved).value();
  }
  result.token = std::move(token);
  result.compute_us =
      std::chrono::duration_cast<std::chrono::microseconds>(Clock::now() - start).count();
  return result;
}

// ---- Recording and stacking ----------------------------------------------------------

Result<std::int64_t> TraceBank::RecordSteps(const RecordRequest& r) {
  TF_ASSIGN_OR_RETURN(EpisodeInfo episode, impl_->store->GetEpisode(r.episode_id));
  TF_ASSIGN_OR_RETURN(auto bank, impl_->RequireBank(episode.bank));
  const BankInfo& info = bank->info;
  const std::string label = "episode " + std::to_string(r.episode_id);
  const auto ad = static_cast<std::size_t>(info.action_dim);
  if (r.actions.empty() || r.actions.size() % ad != 0) {
    return Status::InvalidArgument(label + ": actions hold " + std::to_string(r.actions.size()) +
                                   " floats, not a positive multiple of action_dim " + std::to_string(ad));
  }
  const std::size_t n = r.actions.size() / ad;
  // n rows, or one row repeated over the n steps.
  auto expand = [&](const std::vector<float>& rows, std::size_t width, const char* what) -> Result<std::vector<float>> {
    if (rows.size() == n * width) return rows;
    if (rows.size() == width) {
      std::vector<float> out(n * width);
      for (std::size_t i = 0; i < n; ++i) std::copy(rows.begin(), rows.end(), out.begin() + static_cast<std::ptrdiff_t>(i * width));
      return out;
    }
    return Status::InvalidArgument(label + ": " + what + " hold " + std::to_string(rows.size()) + " floats; expected " +
                                   std::to_string(n) + " or 1 rows of " + std::to_string(width));
  };
  EpisodeSteps steps;
  steps.first_step = r.first_step;
  steps.count = static_cast<std::int64_t>(n);
  steps.actions = r.actions;
  steps.gripper = r.gripper;
  if (!r.gripper.empty() && r.gripper.size() != n) {
    return Status::InvalidArgument(label + ": " + std::to_string(r.gripper.size()) + " gripper values for " +
                                   std::to_string(n) + " steps");
  }
  const auto kd = static_cast<std::size_t>(info.key_dim);
  if (!r.keys.empty() && !r.head_inputs.empty()) {
    return Status::InvalidArgument(label + ": send keys or head inputs, not both");
  }
  if (!r.keys.empty()) {
    TF_RETURN_IF_ERROR(CheckFingerprint(info.head_fingerprint, r.token_fingerprint));
    TF_ASSIGN_OR_RETURN(steps.keys, expand(r.keys, kd, "keys"));
  } else if (!r.head_inputs.empty()) {
    TF_RETURN_IF_ERROR(CheckRawInputHead(info.head_fingerprint, bank->head.get()));
    const auto hd = static_cast<std::size_t>(bank->head->input_dim());
    TF_ASSIGN_OR_RETURN(std::vector<float> inputs, expand(r.head_inputs, hd, "head inputs"));
    TF_RETURN_IF_ERROR(CheckFinite(inputs.data(), inputs.size(), "head inputs"));
    steps.keys.resize(n * kd);
    TF_RETURN_IF_ERROR(bank->head->ApplyBatch(inputs.data(), n, steps.keys.data()).WithContext(label));
    if (info.head_input_dim == bank->head->input_dim()) steps.head_inputs = std::move(inputs);
  } else {
    return Status::InvalidArgument(label + ": steps need keys (a token) or head inputs");
  }
  return impl_->store->AppendEpisodeSteps(r.episode_id, steps);
}

Result<EpisodeInfo> TraceBank::FinishEpisode(std::int64_t episode_id, Outcome outcome,
                                             const std::string& metadata_json, bool relabel) {
  return impl_->store->FinishEpisode(episode_id, outcome, metadata_json, relabel);
}

Result<std::vector<EpisodeInfo>> TraceBank::ListEpisodes(const std::string& bank, const EpisodeFilter& filter,
                                                         std::vector<std::int64_t>* unfinished) {
  TF_ASSIGN_OR_RETURN(std::vector<EpisodeInfo> episodes, impl_->store->ListEpisodes(bank, filter));
  if (unfinished != nullptr) {
    unfinished->clear();
    std::unordered_map<std::int64_t, bool> open;  // episode ids of live sessions
    {
      std::lock_guard lock(impl_->sessions_mu);
      impl_->last_sweep = Clock::time_point{};
      impl_->SweepLocked(Clock::now());
      for (const auto& [id, session] : impl_->sessions) {
        if (session->info.episode_id != 0) open[session->info.episode_id] = true;
      }
    }
    for (const EpisodeInfo& e : episodes) {
      if (e.state == EpisodeState::kRecording && !open.count(e.episode_id)) unfinished->push_back(e.episode_id);
    }
  }
  return episodes;
}

namespace {

// Metadata of an admitted trace: the episode's own, plus where it came from.
std::string AdmittedMetadata(const EpisodeInfo& e) {
  auto j = nlohmann::json::parse(e.metadata_json, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded() || !j.is_object()) j = nlohmann::json::object();
  j["episode_id"] = e.episode_id;
  j["collected_round"] = e.collected_round;
  return j.dump();
}

}  // namespace

Result<StackReport> TraceBank::StackRound(const std::string& bank_name, const StackOptions& options) {
  TF_ASSIGN_OR_RETURN(auto bank, impl_->RequireBank(bank_name));
  TF_ASSIGN_OR_RETURN(ProgressAligner aligner, ProgressAligner::Create(options.aligner));
  std::lock_guard stack_lock(bank->stack_mu);
  const BankInfo& info = bank->info;
  StackReport report;
  {
    std::shared_lock lock(bank->mu);
    report.from_round = bank->latest_round;
  }
  if (options.expected_round.has_value() && *options.expected_round != report.from_round) {
    return Status::FailedPrecondition("bank '" + bank_name + "' is at round " + std::to_string(report.from_round) +
                                      ", not the expected " + std::to_string(*options.expected_round));
  }
  report.round = report.from_round + 1;
  TF_ASSIGN_OR_RETURN(std::vector<EpisodeInfo> episodes,
                      impl_->store->ListEpisodes(bank_name, {{EpisodeState::kRecording, EpisodeState::kLabeled}, {}}));

  // Round-0 references, built once per task on first use.
  std::map<std::string, Result<AlignmentReference>> references;
  auto reference_of = [&](const std::string& task) -> const Result<AlignmentReference>& {
    auto it = references.find(task);
    if (it != references.end()) return it->second;
    auto build = [&]() -> Result<AlignmentReference> {
      TF_ASSIGN_OR_RETURN(auto id, impl_->LookupTask(task));
      if (!id) return Status::FailedPrecondition("task '" + task + "' has no round-0 traces to align against");
      TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> round0, impl_->store->ListTraces(bank_name, 0));
      std::vector<StoredTrace> stored;
      for (const TraceSummary& t : round0) {
        if (t.task_id != *id) continue;
        TF_ASSIGN_OR_RETURN(StoredTrace trace, impl_->store->ReadTrace(t.trace_id));
        stored.push_back(std::move(trace));
      }
      if (stored.empty()) return Status::FailedPrecondition("task '" + task + "' has no round-0 traces to align against");
      std::vector<ReferenceTrace> refs;
      for (const StoredTrace& t : stored) {
        refs.push_back({t.data.length, t.data.keys.data(), t.data.progress.data(),
                        t.data.gripper.empty() ? nullptr : t.data.gripper.data()});
      }
      return BuildAlignmentReference(info.key_dim, info.anchor_stride, refs, options.aligner.gripper_threshold);
    };
    return references.emplace(task, build()).first->second;
  };

  std::vector<TraceData> traces;
  std::vector<EpisodeDecision> decisions;
  for (const EpisodeInfo& e : episodes) {
    if (e.collected_round != report.from_round) {
      if (e.state == EpisodeState::kLabeled) ++report.stale_labeled;
      continue;
    }
    if (e.state == EpisodeState::kRecording) {
      ++report.still_recording;
      continue;
    }
    StackedEpisode out;
    out.episode_id = e.episode_id;
    out.task = e.task;
    out.outcome = e.outcome.value_or(Outcome::kFailure);
    out.length = e.length;
    EpisodeDecision decision;
    decision.episode_id = e.episode_id;
    auto reject = [&](std::string why) {
      out.reason = std::move(why);
      decision.reason = out.reason;
    };
    if (!Admits(options.rule, out.outcome)) {
      reject(std::string("rule '") + AdmissionRuleName(options.rule) + "' does not admit " +
             (out.outcome == Outcome::kSuccess ? "successes" : "failures"));
    } else if (e.length == 0) {
      reject("no steps were recorded");
    } else if (const auto& ref = reference_of(e.task); !ref.ok()) {
      reject(ref.status().message());
    } else {
      TF_ASSIGN_OR_RETURN(EpisodeData data, impl_->store->ReadEpisode(e.episode_id));
      EpisodeArrays arrays;
      arrays.length = data.info.length;
      arrays.key_dim = info.key_dim;
      arrays.action_dim = info.action_dim;
      arrays.head_input_dim = data.head_inputs.empty() ? 0 : info.head_input_dim;
      arrays.keys = data.keys.data();
      arrays.actions = data.actions.data();
      arrays.gripper = data.gripper.empty() ? nullptr : data.gripper.data();
      arrays.head_inputs = data.head_inputs.empty() ? nullptr : data.head_inputs.data();
      auto aligned = aligner.Align(*ref, out.outcome, arrays);
      if (!aligned.ok()) {
        reject("alignment failed: " + aligned.status().message());
      } else {
        TraceData t;
        t.task = e.task;
        t.outcome = out.outcome;
        t.source = Source::kRollout;
        t.metadata_json = AdmittedMetadata(e);
        t.length = aligned->length;
        t.keys = std::move(aligned->keys);
        t.actions = std::move(aligned->actions);
        t.progress = std::move(aligned->progress);
        t.gripper = std::move(aligned->gripper);
        t.head_inputs = std::move(aligned->head_inputs);
        out.admitted = true;
        out.normalized_length = t.length;
        out.holds_removed = aligned->holds_removed;
        out.final_progress = t.progress.empty() ? 0.0f : t.progress.back();
        decision.trace_index = static_cast<int>(traces.size());
        traces.push_back(std::move(t));
      }
    }
    decisions.push_back(decision);
    report.episodes.push_back(std::move(out));
  }
  if (options.dry_run) return report;

  TF_ASSIGN_OR_RETURN(CommittedRound committed,
                      impl_->store->CommitStackedRound(bank_name, report.from_round, traces, decisions));
  TF_RETURN_IF_ERROR(impl_->AppendAnchors(*bank, committed.trace_ids));
  {
    std::unique_lock lock(bank->mu);
    bank->latest_round = std::max(bank->latest_round, committed.round);
  }
  report.round = committed.round;
  report.committed = true;
  for (StackedEpisode& e : report.episodes) {
    for (std::size_t i = 0; i < decisions.size(); ++i) {
      if (decisions[i].episode_id == e.episode_id && decisions[i].trace_index >= 0) {
        e.trace_id = committed.trace_ids[static_cast<std::size_t>(decisions[i].trace_index)];
      }
    }
  }
  spdlog::info("bank '{}': stacked round {} ({} rule): {} of {} labeled episodes admitted", bank_name,
               committed.round, AdmissionRuleName(options.rule), committed.trace_ids.size(), report.episodes.size());
  return report;
}

Status TraceBank::PinRound(const std::string& bank_name, std::optional<std::int64_t> round) {
  TF_ASSIGN_OR_RETURN(auto bank, impl_->RequireBank(bank_name));
  TF_RETURN_IF_ERROR(impl_->store->PinRound(bank_name, round));
  std::unique_lock lock(bank->mu);
  bank->pinned_round = round;
  return Status::Ok();
}

Status TraceBank::ForkBank(const std::string& bank_name, std::int64_t round, const std::string& new_name) {
  TF_ASSIGN_OR_RETURN(auto parent, impl_->RequireBank(bank_name));
  std::unique_lock lock(impl_->banks_mu);
  TF_RETURN_IF_ERROR(impl_->store->ForkBank(bank_name, round, new_name));
  TF_ASSIGN_OR_RETURN(BankInfo info, impl_->store->GetBank(new_name));
  TF_ASSIGN_OR_RETURN(auto state, impl_->LoadBank(info));
  state->head = parent->head;
  impl_->banks[new_name] = std::move(state);
  return Status::Ok();
}

Result<VerifyReport> TraceBank::Verify() {
  VerifyReport report;
  auto problem = [&](std::string what) {
    if (report.problems.size() < 200) report.problems.push_back(std::move(what));
  };
  if (Status s = impl_->store->IntegrityCheck(); !s.ok()) problem(s.ToString());
  TF_ASSIGN_OR_RETURN(std::vector<BankInfo> banks, impl_->store->ListBanks());
  std::unordered_map<std::int64_t, bool> checked;  // forks share traces: check each once
  for (const BankInfo& info : banks) {
    ++report.banks;
    const std::string b = "bank '" + info.name + "': ";
    TF_ASSIGN_OR_RETURN(std::vector<RoundInfo> rounds, impl_->store->ListRounds(info.name));
    for (std::size_t i = 0; i < rounds.size(); ++i) {
      if (rounds[i].round != static_cast<std::int64_t>(i)) {
        problem(b + "rounds are not contiguous from 0 (found " + std::to_string(rounds[i].round) + " at position " +
                std::to_string(i) + ")");
        break;
      }
    }
    const std::int64_t latest = rounds.empty() ? -1 : rounds.back().round;
    if (info.pinned_round && (*info.pinned_round < 0 || *info.pinned_round > latest)) {
      problem(b + "pinned to round " + std::to_string(*info.pinned_round) + ", which is not committed");
    }
    if (!info.parent.empty()) {
      auto parent = impl_->store->ListRounds(info.parent);
      if (!parent.ok() || parent->empty() || parent->back().round < info.fork_round) {
        problem(b + "forked at round " + std::to_string(info.fork_round) + " of '" + info.parent +
                "', which does not have it");
      }
    }
    // In-memory anchors against the store.
    TF_ASSIGN_OR_RETURN(BankStats stats, impl_->store->Stats(info.name));
    if (auto state = impl_->FindBank(info.name)) {
      std::shared_lock lock(state->mu);
      if (static_cast<std::int64_t>(state->gate.size(Outcome::kSuccess)) != stats.anchors.success ||
          static_cast<std::int64_t>(state->gate.size(Outcome::kFailure)) != stats.anchors.failure) {
        problem(b + "in-memory anchors (" + std::to_string(state->gate.size(Outcome::kSuccess)) + " / " +
                std::to_string(state->gate.size(Outcome::kFailure)) + ") differ from the store's (" +
                std::to_string(stats.anchors.success) + " / " + std::to_string(stats.anchors.failure) + ")");
      }
      if (state->latest_round != latest) {
        problem(b + "served latest round " + std::to_string(state->latest_round) + " is not the stored " +
                std::to_string(latest));
      }
    } else {
      problem(b + "is in the store but not loaded");
    }
    // Every trace this bank owns or sees: progress in range, admitted successes monotone 0 -> 1.
    TF_ASSIGN_OR_RETURN(std::vector<TraceSummary> traces, impl_->store->ListTraces(info.name));
    for (const TraceSummary& t : traces) {
      if (!checked.emplace(t.trace_id, true).second) continue;
      ++report.traces;
      auto trace = impl_->store->ReadTrace(t.trace_id);
      const std::string tl = b + "trace " + std::to_string(t.trace_id) + ": ";
      if (!trace.ok()) {
        problem(tl + trace.status().ToString());
        continue;
      }
      const std::vector<float>& p = trace->data.progress;
      bool in_range = true, monotone = true;
      for (std::size_t j = 0; j < p.size(); ++j) {
        in_range = in_range && p[j] >= 0.0f && p[j] <= 1.0f;
        monotone = monotone && (j == 0 || p[j] >= p[j - 1]);
      }
      if (!in_range) problem(tl + "progress outside [0,1]");
      if (t.round > 0 && t.outcome == Outcome::kSuccess &&
          (!monotone || p.empty() || p.front() != 0.0f || (p.size() > 1 && p.back() != 1.0f))) {
        problem(tl + "an admitted success whose progress is not monotone from 0 to 1");
      }
    }
    // Episodes against the traces they became.
    TF_ASSIGN_OR_RETURN(std::vector<EpisodeInfo> episodes, impl_->store->ListEpisodes(info.name));
    for (const EpisodeInfo& e : episodes) {
      ++report.episodes;
      const std::string el = b + "episode " + std::to_string(e.episode_id) + ": ";
      const bool decided = e.state == EpisodeState::kAdmitted || e.state == EpisodeState::kRejected;
      if (e.state == EpisodeState::kRecording && e.outcome.has_value()) problem(el + "recording but labeled");
      if (e.state != EpisodeState::kRecording && !e.outcome.has_value()) problem(el + "has no terminal bit");
      if (decided != e.decided_round.has_value()) problem(el + "decision round inconsistent with its state");
      if (e.decided_round && *e.decided_round != e.collected_round + 1) {
        problem(el + "collected under round " + std::to_string(e.collected_round) + " but decided in round " +
                std::to_string(*e.decided_round));
      }
      if (e.state == EpisodeState::kAdmitted) {
        auto trace = std::find_if(traces.begin(), traces.end(),
                                  [&](const TraceSummary& t) { return t.trace_id == e.trace_id; });
        if (trace == traces.end() || trace->round != e.decided_round.value_or(-1) ||
            trace->outcome != e.outcome.value_or(Outcome::kFailure)) {
          problem(el + "admitted, but its trace " + std::to_string(e.trace_id) +
                  " is missing or has another round or outcome");
        }
      }
    }
  }
  return report;
}

Result<std::int64_t> TraceBank::Backup(const std::string& path) { return impl_->store->Backup(path); }

std::shared_ptr<const RetrievalHead> TraceBank::Head(const std::string& bank) const {
  auto state = impl_->FindBank(bank);
  return state ? state->head : nullptr;
}

const TraceStore& TraceBank::store() const { return *impl_->store; }

Status TraceBank::Checkpoint() { return impl_->store->Checkpoint(); }

}  // namespace traceflow::bank
