#include "guidance/sidecar/sidecar.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <utility>

#include <unistd.h>

#include "common/client_id.h"
#include "common/finite.h"
#include "guidance/sidecar/sidecar_reply_checks.h"
#include "proto/tensor_codec.h"

namespace traceflow::sidecar {
namespace {

// "<hostname>/<pid>", kept to the report's characters (anything else becomes '_').
std::string DefaultClientId() {
  char host[256] = {};
  if (::gethostname(host, sizeof(host) - 1) != 0 || host[0] == '\0') std::snprintf(host, sizeof(host), "host");
  std::string id = std::string(host).substr(0, 100) + "/" + std::to_string(::getpid());
  for (char& ch : id) {
    if (!IsClientIdChar(ch)) ch = '_';
  }
  return id;
}

using Clock = std::chrono::steady_clock;
using std::chrono::milliseconds;

v1::Scope ToWire(RetrievalScope scope) {
  switch (scope) {
    case RetrievalScope::kSameTask:
      return v1::SCOPE_SAME_TASK;
    case RetrievalScope::kTasks:
      return v1::SCOPE_TASKS;
    case RetrievalScope::kWholeBank:
      return v1::SCOPE_WHOLE_BANK;
  }
  return v1::SCOPE_SAME_TASK;
}

// The unguided reason of a failed bank call.
UnguidedReason Classify(const Status& s) {
  switch (s.code()) {
    case StatusCode::kDeadlineExceeded:
      return UnguidedReason::kDeadline;
    case StatusCode::kUnavailable:
    case StatusCode::kUnauthenticated:
      return UnguidedReason::kUnavailable;
    default:
      return UnguidedReason::kBankError;
  }
}

// What is left of the budget, in whole milliseconds (rounded down: never past `end`).
milliseconds Remaining(Clock::time_point end) {
  return std::chrono::duration_cast<milliseconds>(end - Clock::now());
}

}  // namespace

std::string_view UnguidedReasonName(UnguidedReason reason) {
  switch (reason) {
    case UnguidedReason::kNone:
      return "none";
    case UnguidedReason::kDisabled:
      return "disabled";
    case UnguidedReason::kNoWindows:
      return "no_windows";
    case UnguidedReason::kDeadline:
      return "deadline";
    case UnguidedReason::kUnavailable:
      return "unavailable";
    case UnguidedReason::kBankError:
      return "bank_error";
    case UnguidedReason::kSessionLost:
      return "session_lost";
    case UnguidedReason::kBadReply:
      return "bad_reply";
    case UnguidedReason::kInvalidInput:
      return "invalid_input";
  }
  return "none";
}

bool IsMiss(UnguidedReason reason) {
  switch (reason) {
    case UnguidedReason::kDeadline:
    case UnguidedReason::kUnavailable:
    case UnguidedReason::kBankError:
    case UnguidedReason::kSessionLost:
    case UnguidedReason::kBadReply:
      return true;
    default:
      return false;
  }
}

std::uint64_t SidecarCounters::misses() const {
  std::uint64_t n = 0;
  for (int r = 0; r < kUnguidedReasonCount; ++r) {
    if (IsMiss(static_cast<UnguidedReason>(r))) n += unguided[r];
  }
  return n;
}

// ---- Sidecar ------------------------------------------------------------------------------

Sidecar::Sidecar(SidecarConfig config, client::TraceBankClient client, guidance::Normalizer normalizer,
                 guidance::ActionTransform transform, guidance::EulerSampler sampler)
    : config_(std::move(config)),
      client_(std::move(client)),
      normalizer_(std::move(normalizer)),
      transform_(std::move(transform)),
      sampler_(std::move(sampler)),
      episode_task_(config_.task),
      breaker_interval_(config_.breaker_probe_interval),
      client_id_(config_.client_id.empty() ? DefaultClientId() : config_.client_id) {}

bool Sidecar::ReportDue() {
  if (config_.report_interval.count() == 0) return false;
  const auto now = Clock::now();
  if (now < next_report_) return false;
  next_report_ = now + config_.report_interval;
  return true;
}

void Sidecar::FillReport(v1::ClientReport* report) const {
  report->set_client_id(client_id_);
  report->set_breaker(breaker_half_open_ ? v1::ClientReport::BREAKER_STATE_HALF_OPEN
                      : breaker_open_    ? v1::ClientReport::BREAKER_STATE_OPEN
                                         : v1::ClientReport::BREAKER_STATE_CLOSED);
  report->set_breaker_trips(counters_.breaker_trips);
  report->set_breaker_skips(counters_.breaker_skips);
  report->set_queries(counters_.queries);
  report->set_guided(counters_.guided);
}

bool Sidecar::BankSkipped(bool force) {
  if (!breaker_open_) return false;
  const auto now = Clock::now();
  if (!force && now < next_probe_) return true;
  if (client_.ConnectionUp()) {  // reads connection events; never waits on the network
    breaker_open_ = false;
    breaker_half_open_ = true;  // the next bank call decides
    return false;
  }
  next_probe_ = now + breaker_interval_;
  return true;
}

void Sidecar::NoteBankCall(const Status& result, bool counts_deadline) {
  if (!config_.breaker) return;
  const StatusCode code = result.code();
  const bool down = code == StatusCode::kUnavailable || code == StatusCode::kUnauthenticated;
  const bool late = code == StatusCode::kDeadlineExceeded;
  if (late && counts_deadline) {
    ++deadline_streak_;
  } else if (!late) {
    deadline_streak_ = 0;
  }
  const bool trip = down || (late && (breaker_half_open_ || (counts_deadline && config_.breaker_deadline_misses > 0 &&
                                                             deadline_streak_ >= config_.breaker_deadline_misses)));
  if (trip) {
    breaker_interval_ = breaker_half_open_ ? std::min(2 * breaker_interval_, config_.breaker_max_probe_interval)
                                           : config_.breaker_probe_interval;
    breaker_open_ = true;
    breaker_half_open_ = false;
    deadline_streak_ = 0;
    next_probe_ = Clock::now() + breaker_interval_;
    ++counters_.breaker_trips;
  } else if (!late) {
    breaker_half_open_ = false;  // the bank answered
    breaker_interval_ = config_.breaker_probe_interval;
  }
}

Status Sidecar::SkippedStatus() const {
  return Status::Unavailable("bank at " + config_.client.endpoint +
                             " skipped: the circuit breaker is open (a call found no connection or kept missing "
                             "its deadline); the connection is probed every " +
                             std::to_string(breaker_interval_.count()) + " ms");
}

Result<Sidecar> Sidecar::Create(SidecarConfig config) {
  TF_RETURN_IF_ERROR(config.Validate());
  TF_ASSIGN_OR_RETURN(
      guidance::Normalizer normalizer,
      guidance::Normalizer::FromStats(config.normalization, config.norm_stats, config.shape.robot_dim));
  TF_ASSIGN_OR_RETURN(guidance::ActionTransform transform,
                      guidance::ActionTransform::Create(config.action_transforms, config.shape.robot_dim));
  TF_ASSIGN_OR_RETURN(guidance::EulerSampler sampler,
                      guidance::EulerSampler::Create(config.guidance, config.shape));
  TF_ASSIGN_OR_RETURN(client::TraceBankClient client, client::TraceBankClient::Create(config.client));
  return Sidecar(std::move(config), std::move(client), std::move(normalizer), std::move(transform),
                 std::move(sampler));
}

Status Sidecar::CheckKeySize(bool token, std::size_t size) const {
  const char* what = token ? "query token" : "query head input";
  if (size > kMaxKeyFloats) {
    return Status::InvalidArgument(std::string(what) + " has " + std::to_string(size) + " floats, more than the " +
                                   std::to_string(kMaxKeyFloats) + " a key may have");
  }
  if (!bank_known_) return Status::Ok();  // no session has told the bank's sizes yet: the bank judges
  if (token) {
    if (bank_key_dim_ > 0 && size != bank_key_dim_) {
      return Status::InvalidArgument("query token has " + std::to_string(size) + " floats; bank '" + config_.bank +
                                     "' has key_dim " + std::to_string(bank_key_dim_));
    }
    return Status::Ok();
  }
  if (bank_head_input_dim_ == 0) {
    return Status::InvalidArgument("query head input: bank '" + config_.bank +
                                   "' has no loaded retrieval head; send a token made by its head instead");
  }
  if (size == bank_head_input_dim_ || bank_key_dim_ == 0) return Status::Ok();  // (0: an older server: the bank judges)
  if (bank_head_state_dim_ > 0 && size == bank_head_state_dim_ && config_.use_session) return Status::Ok();
  return Status::InvalidArgument(
      "query head input has " + std::to_string(size) + " floats; the head of bank '" + config_.bank + "' takes " +
      std::to_string(bank_head_input_dim_) +
      (bank_head_state_dim_ > 0 ? " (or, within a session, one state of " + std::to_string(bank_head_state_dim_) + ")"
                                : std::string()));
}

Status Sidecar::CheckKey(const QueryInput& input) const {
  const bool has_token = input.token != nullptr && input.token_size > 0;
  const bool has_head = input.head_input != nullptr && input.head_input_size > 0;
  if (has_token == has_head) return Status::InvalidArgument("query needs exactly one of a token and a head input");
  const float* key = has_token ? input.token : input.head_input;
  const std::size_t n = has_token ? input.token_size : input.head_input_size;
  const char* what = has_token ? "query token" : "query head input";
  TF_RETURN_IF_ERROR(CheckKeySize(has_token, n));
  TF_RETURN_IF_ERROR(CheckFinite(key, n, what));
  double sq = 0.0;
  for (std::size_t i = 0; i < n; ++i) sq += static_cast<double>(key[i]) * key[i];
  if (sq == 0.0) return Status::InvalidArgument(std::string(what) + " is all zeros");
  if (has_token) {
    const double norm = std::sqrt(sq);
    if (std::fabs(norm - 1.0) > kTokenNormTolerance) {
      return Status::InvalidArgument("query token is not a unit vector (norm " + std::to_string(norm) +
                                     ", tolerance " + std::to_string(kTokenNormTolerance) +
                                     "); tokens come L2-normalized from the retrieval head");
    }
    if (bank_known_ && config_.token_fingerprint != bank_fingerprint_) {
      return Status::InvalidArgument(
          "query token names retrieval head '" + config_.token_fingerprint + "' but bank '" + config_.bank +
          "' keys with head '" + bank_fingerprint_ +
          "'; set token_fingerprint to the bank's head, or send the head input (the bank applies its head)");
    }
  }
  return Status::Ok();
}

Status Sidecar::CheckInput(const QueryInput& input) const {
  if (input.n_exec < 0) return Status::InvalidArgument("n_exec must be >= 0, got " + std::to_string(input.n_exec));
  TF_RETURN_IF_ERROR(CheckKey(input));
  if (input.executed_actions != nullptr) {
    TF_RETURN_IF_ERROR(CheckFinite(input.executed_actions,
                                   static_cast<std::size_t>(input.n_exec) *
                                       static_cast<std::size_t>(config_.shape.robot_dim),
                                   "executed actions"));
  }
  if (!transform_.is_identity() || input.state_size > 0) {
    TF_RETURN_IF_ERROR(transform_.CheckState(input.state, input.state_size));
  }
  return Status::Ok();
}

Status Sidecar::OpenSession(milliseconds deadline) {
  v1::OpenSessionRequest req;
  req.set_bank(config_.bank);
  if (ReportDue()) FillReport(req.mutable_report());
  req.set_task(episode_task_);
  if (Recording() && episode_id_ != 0 && !recording_abandoned_) {
    // A session reopened mid-episode (expired, server restarted) resumes the episode and
    // keeps the rounds the rollout began with (SPEC §6).
    req.set_resume_episode_id(episode_id_);
  } else if (episode_round_ >= 0) {
    req.set_as_of_round(episode_round_);
  } else {
    req.set_record(Recording() && !recording_abandoned_);
    if (config_.as_of_round.has_value()) req.set_as_of_round(*config_.as_of_round);
  }
  auto reply = client_.OpenSession(req, client::CallOptions{deadline, 0});
  if (!reply.ok()) {
    if (client_.last_call().reply_rejected) ++counters_.bad_replies;
    if (req.resume_episode_id() != 0 && reply.status().code() == StatusCode::kFailedPrecondition) {
      AbandonRecording();  // the episode was labeled or stacked meanwhile
    }
    return reply.status();
  }
  if (Status fits = CheckResumedRound(req, *reply, episode_round_); !fits.ok()) {
    ++counters_.bad_replies;
    return fits;
  }
  session_id_ = reply->session_id();
  session_failovers_ = client_.failovers();
  session_round_ = reply->as_of_round();
  bank_fingerprint_ = reply->head_fingerprint();
  bank_head_input_dim_ = reply->head_input_dim();
  bank_key_dim_ = reply->key_dim();
  bank_head_state_dim_ = reply->head_state_dim();
  bank_known_ = true;  // kept across episodes: a bank's sizes outlive its sessions
  if (episode_round_ < 0) episode_round_ = reply->as_of_round();
  if (req.record()) episode_id_ = reply->episode_id();
  ++counters_.sessions_opened;
  return Status::Ok();
}

void Sidecar::ResetRecording() {
  episode_id_ = 0;
  episode_round_ = -1;
  recorded_steps_ = 0;
  recording_abandoned_ = false;
  last_chunk_.clear();
  last_key_.clear();
  last_query_unusable_ = false;
  awaiting_chunk_ = false;
  last_key_deferred_ = false;
  good_key_.clear();
  good_key_fingerprint_.clear();
  buffered_steps_ = 0;
  segments_.clear();
}

void Sidecar::AbandonRecording() {
  if (!recording_abandoned_) ++counters_.episodes_abandoned;
  recording_abandoned_ = true;  // the episode stays unfinished on the bank
  buffered_steps_ = 0;
  segments_.clear();
  last_chunk_.clear();
}

void Sidecar::BufferExecuted(int n, const float* executed_actions) {
  if (!Recording() || recording_abandoned_ || n <= 0) return;
  if (last_chunk_.empty()) {
    // Steps were executed that no usable query produced (bad input, failed sampler): the
    // episode would have a hole, so it is not recorded further. (Before the episode's first
    // query there is no chunk, and nothing of ours was executed.)
    if (last_query_unusable_) AbandonRecording();
    return;
  }
  const auto h = static_cast<std::size_t>(config_.shape.horizon);
  const auto d = static_cast<std::size_t>(config_.shape.dim);
  const auto dr = static_cast<std::size_t>(config_.shape.robot_dim);
  // Without the robot's own record, at most the chunk's H rows were executed.
  const std::size_t rows =
      executed_actions != nullptr ? static_cast<std::size_t>(n) : std::min(h, static_cast<std::size_t>(n));
  if (buffered_steps_ + rows > config_.max_buffered_steps ||
      (executed_actions != nullptr && !CheckFinite(executed_actions, rows * dr, "executed actions").ok())) {
    AbandonRecording();
    return;
  }
  // One call's keys share one width: a key of another size (a bank whose token size
  // changed, a caller's head input that did) starts a new segment, which the bank judges.
  // Rows waiting for a good key are a segment of their own (their keys are replaced alone).
  if (segments_.empty() || last_key_deferred_ || segments_.back().deferred ||
      segments_.back().is_token != last_key_is_token_ || segments_.back().fingerprint != last_key_fingerprint_ ||
      (segments_.back().steps > 0 && segments_.back().keys.size() != segments_.back().steps * last_key_.size())) {
    segments_.push_back(RecordSegment{last_key_is_token_, last_key_fingerprint_, 0, {}, {}, {}, last_key_deferred_});
  }
  RecordSegment& seg = segments_.back();
  const std::size_t at = seg.actions.size();
  seg.actions.resize(at + rows * dr);
  if (executed_actions != nullptr) {
    std::copy(executed_actions, executed_actions + rows * dr, seg.actions.begin() + static_cast<std::ptrdiff_t>(at));
  } else if (!guidance::MapToRobot(transform_, normalizer_, last_chunk_.data(), rows, seg.actions.data() + at,
                                   last_state_.data(), last_state_.size(), d, dr)
                  .ok()) {
    // The chunk's own query state maps it back to absolute robot units (openpi's AbsoluteActions).
    AbandonRecording();
    return;
  }
  for (std::size_t i = 0; i < rows; ++i) {
    seg.keys.insert(seg.keys.end(), last_key_.begin(), last_key_.end());
    if (config_.gripper_column >= 0) {
      seg.gripper.push_back(seg.actions[at + i * dr + static_cast<std::size_t>(config_.gripper_column)]);
    }
  }
  seg.steps += rows;
  buffered_steps_ += rows;
}

Status Sidecar::FlushRecording(Clock::time_point end) {
  while (!segments_.empty() && episode_id_ != 0 && !recording_abandoned_) {
    if (segments_.front().deferred) return Status::Ok();  // waits for a good key (KeepChunkKey, EndEpisode)
    const auto left = std::chrono::duration_cast<milliseconds>(end - Clock::now());
    if (left.count() < 1) return Status::DeadlineExceeded("no time left to record steps");
    if (breaker_open_) return SkippedStatus();  // the steps stay buffered
    if (!KeysFit(segments_.front())) {
      // Keys buffered before any session told the bank's sizes, that the bank would refuse:
      // their rows go under the episode's good key (docs/sidecar.md, "Key checks").
      RecordSegment& bad = segments_.front();
      const RecordSegment good{good_key_is_token_, good_key_fingerprint_, 1, {}, good_key_, {}, false};
      if (good_key_.empty() || !KeysFit(good)) {
        AbandonRecording();
        return Status::FailedPrecondition("buffered steps carry keys bank '" + config_.bank +
                                          "' refuses, and the episode has no good key to record them under");
      }
      bad.is_token = good.is_token;
      bad.fingerprint = good.fingerprint;
      bad.keys.clear();
      for (std::size_t i = 0; i < bad.steps; ++i) bad.keys.insert(bad.keys.end(), good_key_.begin(), good_key_.end());
    }
    const RecordSegment& seg = segments_.front();
    v1::RecordStepsRequest req;
    req.set_episode_id(episode_id_);
    req.set_first_step(recorded_steps_);
    const auto n = static_cast<std::int64_t>(seg.steps);
    const auto dr = static_cast<std::int64_t>(config_.shape.robot_dim);
    proto::EncodeTensor(seg.actions.data(), seg.actions.size(), {n, dr}, req.mutable_actions());
    const auto width = static_cast<std::int64_t>(seg.keys.size()) / n;
    if (seg.is_token) {
      proto::EncodeTensor(seg.keys.data(), seg.keys.size(), {n, width}, req.mutable_keys());
      req.set_token_fingerprint(seg.fingerprint);
    } else {
      proto::EncodeTensor(seg.keys.data(), seg.keys.size(), {n, width}, req.mutable_head_inputs());
    }
    if (!seg.gripper.empty()) proto::EncodeTensor(seg.gripper.data(), seg.gripper.size(), {n}, req.mutable_gripper());
    auto reply = client_.RecordSteps(req, client::CallOptions{left, std::nullopt});
    NoteBankCall(reply.status(), /*counts_deadline=*/false);
    bool rejected = client_.last_call().reply_rejected;
    if (reply.ok()) {
      if (Status fits = CheckRecordedLength(recorded_steps_, n, reply->length()); !fits.ok()) {
        reply = fits;
        rejected = true;
      }
    }
    if (!reply.ok()) {
      ++counters_.record_failures;
      if (rejected) {
        ++counters_.bad_replies;
        return reply.status();  // a bank error: these steps stay buffered for the next flush
      }
      const StatusCode code = reply.status().code();
      if (code == StatusCode::kInvalidArgument || code == StatusCode::kFailedPrecondition ||
          code == StatusCode::kNotFound) {
        AbandonRecording();  // the bank refuses these steps for good: a retry fails the same way
      }
      return reply.status();
    }
    counters_.steps_recorded += static_cast<std::uint64_t>(n);
    recorded_steps_ = reply->length();
    buffered_steps_ -= seg.steps;
    segments_.erase(segments_.begin());
  }
  return Status::Ok();
}

bool Sidecar::KeysFit(const RecordSegment& seg) const {
  if (!bank_known_ || seg.steps == 0) return true;  // the bank judges
  const std::size_t width = seg.keys.size() / seg.steps;
  if (seg.is_token) return (bank_key_dim_ == 0 || width == bank_key_dim_) && seg.fingerprint == bank_fingerprint_;
  return bank_head_input_dim_ > 0 && (bank_key_dim_ == 0 || width == bank_head_input_dim_);
}

Status Sidecar::BeginEpisode(std::string_view task, bool open_session) {
  if (open_session) {
    // The old session expires on its own; steps an earlier EndEpisode could not flush get
    // one more try here, within session_deadline.
    if (session_id_ != 0 || buffered_steps_ != 0) (void)EndEpisode();
  } else if (session_id_ != 0) {
    // Nothing may wait past a query's budget: an episode still open ends within `deadline`.
    // Steps a finished EndEpisode could not flush are dropped (that call reported them).
    (void)EndEpisode(0, nullptr, config_.deadline);
  }
  ResetRecording();
  episode_task_ = task.empty() ? config_.task : std::string(task);
  pending_n_exec_ = 0;
  if (!config_.use_session || !open_session) return Status::Ok();
  if (BankSkipped(/*force=*/true)) return SkippedStatus();  // the first query after the breaker closes opens it
  const Status opened = OpenSession(config_.session_deadline);
  NoteBankCall(opened, /*counts_deadline=*/false);
  return opened;
}

Status Sidecar::EndEpisode(int final_n_exec, const float* executed_actions,
                           std::optional<std::chrono::milliseconds> budget) {
  // Checked as Retrieve checks them, before anything changes.
  if (final_n_exec < 0) return Status::InvalidArgument("final_n_exec must be >= 0, got " + std::to_string(final_n_exec));
  if (executed_actions != nullptr) {
    TF_RETURN_IF_ERROR(CheckFinite(executed_actions,
                                   static_cast<std::size_t>(final_n_exec) *
                                       static_cast<std::size_t>(config_.shape.robot_dim),
                                   "executed actions"));
  }
  pending_n_exec_ = 0;
  // One end time for the whole call: session_deadline, or the caller's shorter budget.
  const std::chrono::milliseconds wait =
      budget && *budget < config_.session_deadline ? std::max(*budget, std::chrono::milliseconds(1))
                                                   : config_.session_deadline;
  const Clock::time_point end_by = Clock::now() + wait;
  const auto remaining = [end_by] {
    return std::max(std::chrono::milliseconds(1),
                    std::chrono::duration_cast<std::chrono::milliseconds>(end_by - Clock::now()));
  };
  Status first = Status::Ok();
  BufferExecuted(final_n_exec, executed_actions);
  // Rows still waiting for a good key: no query of the episode had one. Those whose key only
  // the bank refused go under it (the bank judges); those whose key the check refused cannot
  // be keyed, and the episode would have a hole.
  for (RecordSegment& seg : segments_) {
    if (!seg.deferred) continue;
    if (seg.keys.empty()) {
      AbandonRecording();
      break;
    }
    seg.deferred = false;
  }
  last_chunk_.clear();
  last_key_.clear();
  awaiting_chunk_ = false;
  const bool has_steps = Recording() && buffered_steps_ != 0;
  if ((has_steps || session_id_ != 0) && BankSkipped(/*force=*/true)) {
    // The breaker is open and the connection is still down: nothing waits on the bank. The
    // session is forgotten (it expires on the server); the buffered steps are not recorded.
    if (has_steps && !recording_abandoned_) {
      ++counters_.record_failures;  // the final flush failed (at once, not after its deadline)
      first = Status::Unavailable(std::to_string(buffered_steps_) + " steps of episode " +
                                  std::to_string(episode_id_) + " were not recorded: " + SkippedStatus().message());
    }
    session_id_ = 0;
    session_round_ = -1;
  } else if (has_steps) {
    // A bank that was down all episode long gets its episode now, if it came back.
    if (session_id_ == 0 && !recording_abandoned_) {
      first = OpenSession(remaining());
      NoteBankCall(first, /*counts_deadline=*/false);
    }
    if (first.ok()) first = FlushRecording(end_by);
  }
  if (first.ok() && Recording() && recording_abandoned_) {
    first = Status::FailedPrecondition("the recording of episode " + std::to_string(episode_id_) +
                                       " was abandoned (see the sidecar's counters); it is incomplete");
  }
  if (session_id_ != 0 && client_.failovers() != session_failovers_) {
    // The session lives on a replica the client has left (gone): it expires there.
    session_id_ = 0;
    session_round_ = -1;
  }
  if (session_id_ != 0) {
    const std::uint64_t id = session_id_;
    session_id_ = 0;
    session_round_ = -1;
    Status closed = client_.CloseSession(id, client::CallOptions{remaining(), std::nullopt});
    NoteBankCall(closed, /*counts_deadline=*/false);
    if (first.ok()) first = closed;
  }
  return first;
}

Status Sidecar::LabelEpisode(bool success, std::string_view metadata_json) {
  if (episode_id_ == 0) return Status::FailedPrecondition("no episode was recorded to label");
  if (recording_abandoned_) {
    return Status::FailedPrecondition("the recording of episode " + std::to_string(episode_id_) +
                                      " was abandoned; an incomplete episode is not labeled");
  }
  v1::FinishEpisodeRequest req;
  req.set_episode_id(episode_id_);
  req.set_success(success);
  req.set_metadata_json(std::string(metadata_json));
  const Status labeled = client_.FinishEpisode(req, client::CallOptions{config_.session_deadline, std::nullopt}).status();
  if (!labeled.ok() && client_.last_call().reply_rejected) ++counters_.bad_replies;
  return labeled;
}

Status Sidecar::DecodeWindows(const v1::WindowSet& set, bool success, std::vector<float>* out,
                              std::vector<float>* similarities, int* count) {
  *count = 0;
  out->clear();
  const v1::Tensor& t = set.windows();
  if (t.shape_size() == 0 && t.data().empty()) return Status::Ok();  // an absent tensor: no windows
  const auto h = static_cast<std::int64_t>(config_.shape.horizon);
  const auto dr = static_cast<std::int64_t>(config_.shape.robot_dim);
  const char* what = success ? "success windows" : "failure windows";
  TF_ASSIGN_OR_RETURN(proto::DecodedTensor decoded, proto::DecodeTensorShaped(t, what, {-1, h, dr}));
  const std::int64_t k = decoded.shape[0];
  const int k_max = success ? config_.guidance.k_pos : config_.guidance.k_neg;
  if (k > k_max) {
    return Status::InvalidArgument(std::string(what) + ": " + std::to_string(k) + " windows, more than the " +
                                   std::to_string(k_max) + " asked for");
  }
  if (success) {
    if (set.similarity_size() != k) {
      return Status::InvalidArgument("success windows: " + std::to_string(k) + " windows but " +
                                     std::to_string(set.similarity_size()) + " similarities");
    }
    similarities->assign(set.similarity().begin(), set.similarity().end());
    TF_RETURN_IF_ERROR(CheckFinite(similarities->data(), similarities->size(), "success similarities"));
  }
  const auto d = static_cast<std::size_t>(config_.shape.dim);
  out->assign(static_cast<std::size_t>(k) * config_.shape.size(), 0.0f);  // padded columns stay 0
  // Absolute robot units → the policy's model space, relative to this query's state.
  TF_RETURN_IF_ERROR(guidance::MapToModel(transform_, normalizer_, decoded.values.data(), static_cast<std::size_t>(k * h),
                                          out->data(), query_state_.data(), query_state_.size(),
                                          static_cast<std::size_t>(dr), d)
                         .WithContext(what));
  *count = static_cast<int>(k);
  return Status::Ok();
}

UnguidedReason Sidecar::Retrieve(const QueryInput& input, Clock::time_point end, QueryDiagnostics* diag) {
  // The caller's input passed CheckKey (RetrieveForQuery).
  const bool has_token = input.token != nullptr && input.token_size > 0;
  if (BankSkipped()) {  // the breaker is open: unguided at once, n_exec accumulates as for a miss
    ++counters_.breaker_skips;
    diag->retrieval_status = SkippedStatus();
    return UnguidedReason::kUnavailable;
  }
  const auto t0 = Clock::now();
  auto account = [&]() {
    diag->retrieval_latency = std::chrono::duration_cast<std::chrono::microseconds>(Clock::now() - t0);
    counters_.max_retrieval_latency = std::max(counters_.max_retrieval_latency, diag->retrieval_latency);
  };

  if (config_.use_session && session_id_ != 0 && client_.failovers() != session_failovers_) {
    // The client moved to another replica since the session opened there: the session is
    // on the old one. Reopen it here (resuming the episode) rather than lose a query to
    // NOT_FOUND.
    session_id_ = 0;
    session_round_ = -1;
    ++counters_.sessions_moved;
  }
  if (config_.use_session && session_id_ == 0) {
    const milliseconds left = Remaining(end);
    if (left.count() < 1) {
      diag->retrieval_status = Status::DeadlineExceeded("no time left to open a session");
      return UnguidedReason::kDeadline;
    }
    const std::uint64_t bad_before = counters_.bad_replies;
    const Status opened = OpenSession(left);
    NoteBankCall(opened, /*counts_deadline=*/true);
    if (!opened.ok()) {
      account();
      diag->retrieval_status = opened;
      return counters_.bad_replies != bad_before ? UnguidedReason::kBadReply : Classify(opened);
    }
    // The session told the bank's sizes: a key the check could not judge before is judged now.
    if (Status fits = CheckKey(input); !fits.ok()) {
      account();
      diag->retrieval_status = fits;
      return UnguidedReason::kInvalidInput;
    }
  }

  v1::RetrieveRequest& req = request_;
  req.Clear();
  req.set_bank(config_.bank);
  req.set_session_id(config_.use_session ? session_id_ : 0);
  if (has_token) {
    proto::EncodeTensor(input.token, input.token_size, {static_cast<std::int64_t>(input.token_size)},
                        req.mutable_token());
    req.set_token_fingerprint(config_.token_fingerprint);
  } else {
    proto::EncodeTensor(input.head_input, input.head_input_size,
                        {static_cast<std::int64_t>(input.head_input_size)}, req.mutable_head_input());
  }
  req.set_n_exec(static_cast<std::uint32_t>(pending_n_exec_));
  req.set_k_pos(static_cast<std::uint32_t>(config_.guidance.k_pos));
  req.set_k_neg(static_cast<std::uint32_t>(config_.guidance.k_neg));
  req.set_horizon(static_cast<std::uint32_t>(config_.shape.horizon));
  req.set_scope(ToWire(config_.scope));
  for (const auto& task : config_.tasks) req.add_tasks(task);
  if (ReportDue()) FillReport(req.mutable_report());
  diag->n_exec_sent = pending_n_exec_;

  const milliseconds left = Remaining(end);
  if (left.count() < 1) {
    account();
    diag->retrieval_status = Status::DeadlineExceeded("no time left to retrieve");
    return UnguidedReason::kDeadline;
  }
  auto reply = client_.Retrieve(req, client::CallOptions{left, 0});
  account();
  NoteBankCall(reply.status(), /*counts_deadline=*/true);
  bool rejected = client_.last_call().reply_rejected;
  if (reply.ok() && config_.use_session) {
    if (Status fits = CheckSessionRound(*reply, session_round_); !fits.ok()) {
      reply = fits;
      rejected = true;
    }
  }
  if (rejected) {
    // A reply came and did not fit: the bank's cursors have moved; nothing of it is used.
    pending_n_exec_ = 0;
    ++counters_.bad_replies;
    diag->retrieval_status = reply.status();
    return UnguidedReason::kBadReply;
  }
  if (!reply.ok()) {
    diag->retrieval_status = reply.status();
    const StatusCode code = reply.status().code();
    // A refusal of the request itself, for a reason the key check could not see: this key
    // is not recorded (KeepChunkKey).
    key_refused_ = code == StatusCode::kInvalidArgument || code == StatusCode::kFailedPrecondition;
    if (code == StatusCode::kNotFound && config_.use_session) {
      session_id_ = 0;  // reopened at the next query; its n_exec still accumulates
      session_round_ = -1;
      return UnguidedReason::kSessionLost;
    }
    return Classify(reply.status());
  }
  pending_n_exec_ = 0;  // the bank has advanced its cursors by what we reported
  diag->server_compute_us = reply->compute_us();
  diag->round = reply->round();
  if (reply->has_progress_estimate()) diag->progress_estimate = reply->progress_estimate();
  if (auto token = proto::DecodeTensor(reply->token(), "reply token"); token.ok()) {
    diag->token = std::move(token->values);
  }
  Status s =
      DecodeWindows(reply->success(), true, &success_windows_, &success_similarities_, &diag->success_count);
  if (s.ok()) s = DecodeWindows(reply->failure(), false, &failure_windows_, nullptr, &diag->failure_count);
  if (!s.ok()) {
    success_windows_.clear();
    failure_windows_.clear();
    diag->success_count = diag->failure_count = 0;
    diag->retrieval_status = s.WithContext("Retrieve reply");
    ++counters_.bad_replies;
    return UnguidedReason::kBadReply;
  }
  if (reply->success().progress_size() == diag->success_count) {
    diag->success_progress.assign(reply->success().progress().begin(), reply->success().progress().end());
  }
  if (diag->success_count == 0 && diag->failure_count == 0) return UnguidedReason::kNoWindows;
  return UnguidedReason::kNone;
}

UnguidedReason Sidecar::RetrieveForQuery(const QueryInput& input, Clock::time_point end, QueryDiagnostics* diagnostics,
                                         std::optional<guidance::GuidanceField>* field) {
  QueryDiagnostics& diag = *diagnostics;
  diag.guided = false;
  diag.reason = UnguidedReason::kNone;
  diag.retrieval_status = Status::Ok();
  diag.retrieval_latency = diag.total_latency = std::chrono::microseconds(0);
  diag.server_compute_us = 0;
  diag.success_count = diag.failure_count = 0;
  diag.progress_estimate.reset();
  diag.success_progress.clear();
  diag.round = -1;
  diag.n_exec_sent = 0;
  diag.token.clear();
  diag.steps.clear();
  success_windows_.clear();
  failure_windows_.clear();
  if (input.state != nullptr && input.state_size > 0) {
    query_state_.assign(input.state, input.state + input.state_size);
  } else {
    query_state_.clear();
  }
  ++counters_.queries;

  UnguidedReason reason;
  bool key_ok = false;  // this query's key may key its chunk's rows
  key_refused_ = false;
  if (input.n_exec < 0) {
    diag.retrieval_status =
        Status::InvalidArgument("n_exec must be >= 0, got " + std::to_string(input.n_exec));
    reason = UnguidedReason::kInvalidInput;
  } else {
    // The previous chunk's executed rows are keyed by the previous query: recorded whatever
    // this query's key is.
    pending_n_exec_ = static_cast<int>(std::min<std::int64_t>(std::int64_t{pending_n_exec_} + input.n_exec,
                                                              std::numeric_limits<std::int32_t>::max()));
    BufferExecuted(input.n_exec, input.executed_actions);
    if (Status key = CheckKey(input); !key.ok()) {
      diag.retrieval_status = key;  // nothing of this key is sent; the query runs unguided
      reason = UnguidedReason::kInvalidInput;
    } else if (config_.guidance.k_pos == 0 && config_.guidance.k_neg == 0) {
      reason = UnguidedReason::kDisabled;
      // No retrieval, but the recording needs its session (BeginEpisode may have left it to
      // the first query): opened inside this query's budget, as Retrieve would.
      if (Recording() && session_id_ == 0 && !recording_abandoned_ && Remaining(end).count() >= 1 && !BankSkipped()) {
        NoteBankCall(OpenSession(Remaining(end)), /*counts_deadline=*/true);
      }
    } else {
      reason = Retrieve(input, end, &diag);
    }
    key_ok = reason != UnguidedReason::kInvalidInput && !key_refused_;
  }

  field->reset();
  if (reason == UnguidedReason::kNone) {
    auto built = guidance::GuidanceField::Create(
        config_.guidance, config_.shape,
        {success_windows_.data(), success_similarities_.data(), static_cast<std::size_t>(diag.success_count)},
        {failure_windows_.data(), nullptr, static_cast<std::size_t>(diag.failure_count)});
    if (built.ok()) {
      field->emplace(std::move(built).value());
      (*field)->set_record_effective_windows(config_.record_effective_windows);
    } else {
      diag.retrieval_status = built.status();
      reason = UnguidedReason::kBadReply;
    }
  }
  diag.reason = reason;
  diag.guided = reason == UnguidedReason::kNone;
  if (diag.guided) {
    ++counters_.guided;
  } else {
    ++counters_.unguided[static_cast<int>(reason)];
  }

  // This query's key keys the first n_exec rows of the chunk it produces (CommitChunk), the
  // next query's steps; rows that waited for a good key take it now.
  awaiting_chunk_ = input.n_exec >= 0;
  KeepChunkKey(input, key_ok, diag);

  // Recording rides on what is left of this query's budget; what does not fit stays
  // buffered for the next query (RecordSteps is idempotent per first step).
  if (Recording() && input.n_exec >= 0) (void)FlushRecording(end);
  return reason;
}

void Sidecar::KeepChunkKey(const QueryInput& input, bool key_ok, const QueryDiagnostics& diag) {
  if (!Recording()) return;
  last_chunk_.clear();
  last_key_.clear();
  last_key_deferred_ = false;
  last_query_unusable_ = true;  // until the chunk comes
  if (!awaiting_chunk_) return;
  // The query's own key: the caller's token; or a head input as it is when it is the head's
  // full input, whether the bank answered or not, so that every step of an episode is keyed
  // the same way (the bank stores head inputs on every step of an episode or on none, and
  // keys them with its head); or, for one state of a T-input head (which the bank cannot key
  // again alone), the token the bank made from it, else the raw state.
  auto own_key = [&] {
    const bool has_token = input.token != nullptr && input.token_size > 0;
    const bool has_head = input.head_input != nullptr && input.head_input_size > 0;
    if (has_token == has_head) return;  // no key of its own (the check refused it)
    const bool full_head_input = has_head && bank_head_input_dim_ > 0 && input.head_input_size == bank_head_input_dim_;
    if (has_token) {
      last_key_is_token_ = true;
      last_key_fingerprint_ = config_.token_fingerprint;
      last_key_.assign(input.token, input.token + input.token_size);
    } else if (!full_head_input && !diag.token.empty() && !bank_fingerprint_.empty()) {
      last_key_is_token_ = true;
      last_key_fingerprint_ = bank_fingerprint_;
      last_key_ = diag.token;
    } else {
      last_key_is_token_ = false;
      last_key_fingerprint_.clear();
      last_key_.assign(input.head_input, input.head_input + input.head_input_size);
    }
  };
  if (key_ok) {
    own_key();
    good_key_ = last_key_;
    good_key_is_token_ = last_key_is_token_;
    good_key_fingerprint_ = last_key_fingerprint_;
    for (RecordSegment& seg : segments_) {
      if (!seg.deferred) continue;
      seg.deferred = false;
      seg.is_token = good_key_is_token_;
      seg.fingerprint = good_key_fingerprint_;
      seg.keys.clear();
      for (std::size_t i = 0; i < seg.steps; ++i) seg.keys.insert(seg.keys.end(), good_key_.begin(), good_key_.end());
    }
  } else if (!good_key_.empty()) {
    // Refused (by the check or by the bank): the rows are recorded under the episode's last
    // good key, that of the chunk before (docs/sidecar.md, "Key checks").
    last_key_ = good_key_;
    last_key_is_token_ = good_key_is_token_;
    last_key_fingerprint_ = good_key_fingerprint_;
  } else {
    // No good key yet in this episode: the rows wait for the next one. A key the bank refused
    // is kept as their key of last resort (EndEpisode); one the check refused is not.
    last_key_deferred_ = true;
    if (key_refused_) own_key();
  }
}

Status Sidecar::CommitChunk(const float* chunk) {
  if (!awaiting_chunk_) {
    return Status::FailedPrecondition("CommitChunk: no retrieval awaits a chunk (call Retrieve first, once per chunk)");
  }
  TF_RETURN_IF_ERROR(CheckFinite(chunk, config_.shape.size(), "committed chunk"));
  awaiting_chunk_ = false;
  if (Recording()) {
    last_chunk_.assign(chunk, chunk + config_.shape.size());
    last_state_ = query_state_;  // its rows are recorded relative to the state they were sampled at
    last_query_unusable_ = false;
  }
  return Status::Ok();
}

Status Sidecar::Query(const QueryInput& input, const guidance::VelocityFn& velocity, const float* noise,
                      float* chunk, QueryDiagnostics* diagnostics) {
  if (!transform_.is_identity() || input.state_size > 0) {
    TF_RETURN_IF_ERROR(transform_.CheckState(input.state, input.state_size));
  }
  const auto t0 = Clock::now();
  QueryDiagnostics local;
  QueryDiagnostics& diag = diagnostics != nullptr ? *diagnostics : local;
  std::optional<guidance::GuidanceField> field;
  (void)RetrieveForQuery(input, t0 + config_.deadline, &diag, &field);
  const Status sampled = sampler_.Sample(velocity, noise, field ? &*field : nullptr, chunk, &diag.steps);
  if (sampled.ok() && awaiting_chunk_) (void)CommitChunk(chunk);
  awaiting_chunk_ = false;  // a failed sample leaves no chunk to record from
  diag.total_latency = std::chrono::duration_cast<std::chrono::microseconds>(Clock::now() - t0);
  return sampled;
}

Status Sidecar::Retrieve(const QueryInput& input, RetrievalResult* out) {
  // Unusable input is refused before anything changes (Query instead runs it unguided).
  TF_RETURN_IF_ERROR(CheckInput(input));
  const auto t0 = Clock::now();
  std::optional<guidance::GuidanceField> field;
  QueryDiagnostics& diag = out->diagnostics;
  (void)RetrieveForQuery(input, t0 + config_.deadline, &diag, &field);
  out->success_windows.clear();
  out->success_similarities.clear();
  out->success_log_weights.clear();
  out->failure_windows.clear();
  out->failure_log_weights.clear();
  if (!diag.guided) diag.success_count = diag.failure_count = 0;  // no windows come with it
  if (diag.guided) {
    const std::size_t kp = static_cast<std::size_t>(diag.success_count);
    const std::size_t kn = static_cast<std::size_t>(diag.failure_count);
    out->success_windows.assign(success_windows_.begin(), success_windows_.end());
    out->success_similarities.assign(success_similarities_.begin(),
                                     success_similarities_.begin() + static_cast<std::ptrdiff_t>(kp));
    if (kp > 0) {
      // log softmax(temperature · a), shifted by the maximum for stability.
      const float temp = config_.guidance.temperature;
      float top = -std::numeric_limits<float>::infinity();
      for (float a : out->success_similarities) top = std::max(top, temp * a);
      double sum = 0.0;
      for (float a : out->success_similarities) sum += std::exp(static_cast<double>(temp * a - top));
      const float log_z = top + static_cast<float>(std::log(sum));
      for (float a : out->success_similarities) out->success_log_weights.push_back(temp * a - log_z);
    }
    out->failure_windows.assign(failure_windows_.begin(), failure_windows_.end());
    if (kn > 0) out->failure_log_weights.assign(kn, -static_cast<float>(std::log(static_cast<double>(kn))));
  }
  diag.total_latency = std::chrono::duration_cast<std::chrono::microseconds>(Clock::now() - t0);
  return Status::Ok();
}

}  // namespace traceflow::sidecar
