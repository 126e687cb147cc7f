// TraceBank: sessions (open, close, expiry) and Retrieve (SPEC §4-5, §8).
#include "bank/trace_bank_impl.h"

#include <algorithm>

namespace traceflow::bank {
namespace {

constexpr std::int32_t kMaxK = 1024;        // per outcome and query
constexpr std::int32_t kMaxHorizon = 4096;  // actions per window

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

}  // namespace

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
  std::int64_t episode_id = 0;
  {
    std::lock_guard lock(impl_->sessions_mu);
    auto it = impl_->sessions.find(session_id);
    if (it == impl_->sessions.end()) {
      return Status::NotFound("no session " + std::to_string(session_id) + " (closed or expired)");
    }
    episode_id = it->second->info.episode_id;
    impl_->sessions.erase(it);
    // Another session recording into the same episode (a resume) keeps it.
    for (const auto& [id, other] : impl_->sessions) {
      if (other->info.episode_id == episode_id) episode_id = 0;
    }
  }
  // A recording session closed before any step was recorded leaves no episode behind: a
  // rollout that executed nothing is not an episode (a connection whose first request
  // failed). The session is closed either way; a failed delete leaves a 0-step pending
  // episode, which no rule ever admits.
  if (episode_id != 0) (void)impl_->store->DiscardEmptyEpisode(episode_id);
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
  std::int64_t session_wait_us = 0;
  if (request.session_id != 0) {
    TF_ASSIGN_OR_RETURN(session, impl_->FindSession(request.session_id));
    const auto wait_start = Clock::now();
    session_lock = std::unique_lock(session->mu);  // waits while the session's previous query runs
    session_wait_us = std::chrono::duration_cast<std::chrono::microseconds>(Clock::now() - wait_start).count();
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
  result.session_wait_us = session_wait_us;
  result.compute_us =
      std::chrono::duration_cast<std::chrono::microseconds>(Clock::now() - start).count();
  return result;
}

}  // namespace traceflow::bank
