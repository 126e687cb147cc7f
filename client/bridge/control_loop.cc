#include "client/bridge/control_loop.h"

#include <algorithm>
#include <array>
#include <charconv>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <mutex>
#include <thread>

namespace traceflow::bridge {
namespace {

using Clock = std::chrono::steady_clock;

double Ms(Clock::duration d) { return std::chrono::duration<double, std::milli>(d).count(); }

// p-quantile (nearest rank) of `v`; 0 for an empty vector. Sorts v.
double Quantile(std::vector<double>& v, double p) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  const auto i = static_cast<std::size_t>(std::ceil(p * static_cast<double>(v.size()))) - (p > 0.0 ? 1 : 0);
  return v[std::min(i, v.size() - 1)];
}

// The watchdog: damps the arm when a tick overruns or an emergency stop is requested,
// without waiting for the loop thread (which may be the one that is stuck).
class Watchdog {
 public:
  Watchdog(RobotArm* arm, const std::atomic<bool>* estop, Clock::duration limit, Clock::duration poll)
      : arm_(arm), estop_(estop), limit_(limit), poll_(poll), thread_([this] { Run(); }) {}
  ~Watchdog() {
    {
      std::lock_guard<std::mutex> lock(mu_);
      stop_ = true;
    }
    cv_.notify_all();
    thread_.join();
  }
  // The loop calls this at the start of every tick.
  void Beat() { heartbeat_ns_.store(Clock::now().time_since_epoch().count(), std::memory_order_release); }
  bool fired() const { return fired_.load(std::memory_order_acquire); }
  bool damped() const { return damped_.load(std::memory_order_acquire); }

 private:
  void Run() {
    std::unique_lock<std::mutex> lock(mu_);
    while (!stop_) {
      cv_.wait_for(lock, poll_);
      if (stop_) break;
      const auto beat = heartbeat_ns_.load(std::memory_order_acquire);
      const bool overrun = beat != 0 && Clock::now().time_since_epoch().count() - beat > limit_.count();
      const bool estop = estop_->load(std::memory_order_relaxed);
      if ((overrun || estop) && !damped_.load(std::memory_order_acquire)) {
        (void)arm_->Damp();  // best effort: the loop damps again when it resumes
        damped_.store(true, std::memory_order_release);
        if (overrun && !estop) fired_.store(true, std::memory_order_release);
      }
    }
  }

  RobotArm* arm_;
  const std::atomic<bool>* estop_;
  Clock::duration limit_;
  Clock::duration poll_;
  std::atomic<Clock::rep> heartbeat_ns_{0};
  std::atomic<bool> fired_{false};
  std::atomic<bool> damped_{false};
  std::mutex mu_;
  std::condition_variable cv_;
  bool stop_ = false;
  std::thread thread_;  // last: starts after the members it reads
};

}  // namespace

Status ControlLoopConfig::Validate() const {
  if (!(rate_hz > 0.0 && rate_hz <= 1000.0)) return Status::InvalidArgument("control loop: rate_hz must be in (0, 1000]");
  if (n_exec < 1) return Status::InvalidArgument("control loop: n_exec must be >= 1");
  if (max_ticks < 1) return Status::InvalidArgument("control loop: max_ticks must be >= 1");
  if (!(watchdog_periods >= 1.5)) return Status::InvalidArgument("control loop: watchdog_periods must be >= 1.5");
  if (lead_ticks < -1 || lead_ticks > n_exec - 1) {
    return Status::InvalidArgument("control loop: lead_ticks must be -1 (auto) or in [0, n_exec - 1]");
  }
  if (!(lead_margin_ms >= 0.0)) return Status::InvalidArgument("control loop: lead_margin_ms must be >= 0");
  if (stale_state_ticks < 1) return Status::InvalidArgument("control loop: stale_state_ticks must be >= 1");
  if (!(end_episode_timeout_s >= 0.0)) return Status::InvalidArgument("control loop: end_episode_timeout_s must be >= 0");
  if (!guidance.empty() && guidance != "on" && guidance != "off") {
    return Status::InvalidArgument("control loop: guidance must be \"on\", \"off\" or empty");
  }
  return Status::Ok();
}

const char* StopReasonName(StopReason reason) {
  switch (reason) {
    case StopReason::kTaskDone: return "task_done";
    case StopReason::kMaxTicks: return "max_ticks";
    case StopReason::kEmergencyStop: return "emergency_stop";
    case StopReason::kWatchdog: return "watchdog";
    case StopReason::kStaleState: return "stale_state";
    case StopReason::kArmError: return "arm_error";
  }
  return "unknown";
}

std::string EpisodeReport::Summary() const {
  char buf[512];
  const double held_pct = ticks > 0 ? 100.0 * held_ticks / ticks : 0.0;
  std::snprintf(buf, sizeof(buf),
                "stop %s, ticks %d, rows %d, held %d (%.1f %%), clipped %d, rejected %d, chunks %d, failed %d, "
                "reconnects %d, lead %d, late chunks %d, guided %d, tick error p50/p99/max %.2f/%.2f/%.2f ms, chunk latency p50/p99/max %.1f/%.1f/%.1f ms",
                StopReasonName(stop), ticks, rows_sent, held_ticks, held_pct, clipped_rows, rejected_rows, chunks,
                failed_requests, reconnects, max_lead_ticks, late_chunks, guided_chunks, tick_error_p50_ms, tick_error_p99_ms, tick_error_max_ms,
                chunk_latency_p50_ms, chunk_latency_p99_ms, chunk_latency_max_ms);
  return buf;
}

std::vector<EpisodeLabel> LabelsForEpisode(const EpisodeReport& report, bool success) {
  std::vector<EpisodeLabel> labels;
  const std::size_t n = report.episode_ids.size();
  for (std::size_t i = 0; i < n; ++i) {
    EpisodeLabel l;
    l.episode_id = report.episode_ids[i];
    l.success = success;
    l.executed_steps = i < report.rows_per_server_episode.size() ? report.rows_per_server_episode[i] : 0;
    if (n > 1) {
      l.truncated = true;
      l.truncated_reason = "server episode " + std::to_string(i + 1) + " of " + std::to_string(n) +
                           " of one rollout (split by a reconnect)";
    } else if (!report.end_acknowledged) {
      l.truncated = true;
      l.truncated_reason = "its end_episode was not acknowledged (the last chunk's rows may not have reached the bank)";
    }
    labels.push_back(std::move(l));
  }
  return labels;
}

ControlLoop::ControlLoop(const ControlLoopConfig& config, const SafetyLimits& limits, RobotArm* arm,
                         PolicyConnection* policy, EpisodeTask* task)
    : config_(config), limits_(limits), arm_(arm), policy_(policy), task_(task) {}

Result<EpisodeReport> ControlLoop::RunEpisode(const std::string& episode) {
  if (Status s = config_.Validate(); !s.ok()) return s;
  if (Status s = limits_.Validate(); !s.ok()) return s;
  if (arm_ == nullptr || policy_ == nullptr || task_ == nullptr) {
    return Status::InvalidArgument("control loop: arm, policy and task are required");
  }
  if (arm_->dof() != limits_.dof) return Status::InvalidArgument("control loop: safety limits' dof differs from the arm's");
  if (episode.empty()) return Status::InvalidArgument("control loop: the episode key is empty");

  const int row_dim = limits_.dof + 1;
  const auto period = std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(1.0 / config_.rate_hz));
  EpisodeReport report;

  // Everything the ticks touch is sized here.
  const std::size_t max_rows = static_cast<std::size_t>(config_.max_ticks);
  report.executed.reserve(max_rows * static_cast<std::size_t>(row_dim));
  report.episode_ids.reserve(64);
  report.rows_per_server_episode.reserve(64);
  std::vector<double> tick_errors;
  tick_errors.reserve(max_rows);
  std::vector<double> latencies;
  latencies.reserve(max_rows);
  ChunkRequest request;
  request.row_dim = row_dim;
  request.task = config_.task;
  request.guidance = config_.guidance;
  request.executed.reserve(max_rows * static_cast<std::size_t>(row_dim));
  request.episode.reserve(episode.size() + 16);
  ChunkReply reply;
  reply.actions.reserve(4096);
  std::vector<float> chunk;  // the chunk being executed
  chunk.reserve(4096);
  std::vector<float> next_chunk;  // the next one, arrived while the current one still runs
  next_chunk.reserve(4096);
  std::string server_key = episode;
  server_key.reserve(episode.size() + 16);

  ArmState state;
  if (Status s = arm_->ReadState(&state); !s.ok()) return s.WithContext("control loop: reading the arm");
  SafetyStage safety(limits_);
  {
    JointCommand start;
    start.position = state.position;
    start.gripper = state.gripper;
    safety.Reset(start);
  }
  if (Status s = task_->Fill(state, &request.observation); !s.ok()) return s.WithContext("control loop: observation");

  std::uint64_t generation = policy_->generation();
  std::uint64_t seq = 0;
  std::uint64_t outstanding = 0;  // seq of the request in flight; 0 = none
  Clock::time_point requested_at{};
  bool first_request = true;
  int chunk_rows = 0;
  int next_row = 0;
  int end_row = 0;  // the current chunk's rows [start, end_row) are executed
  bool chunk_live = false;
  int next_rows = 0;
  bool next_ready = false;
  bool waiting_logged = false;  // this gap between chunks is counted in late_chunks
  int rows_since_request = 0;
  // Rows sent after the observation of the request in flight but before it went out: the
  // request goes at the end of a tick, its observation was read before that tick's row.
  int rows_before_submit = 0;
  bool sent_this_tick = false;
  // The chunk latencies of the last requests, for the automatic lead.
  std::array<double, 8> recent_latency{};
  std::size_t latency_count = 0;
  const double period_ms = Ms(period);
  auto lead = [&]() -> int {
    if (config_.lead_ticks >= 0) return config_.lead_ticks;
    double worst = 0.0;
    for (std::size_t i = 0; i < std::min(latency_count, recent_latency.size()); ++i) {
      worst = std::max(worst, recent_latency[i]);
    }
    const int ticks = static_cast<int>(std::ceil((worst + config_.lead_margin_ms) / period_ms));
    const int most = config_.n_exec - 1;
    return most < 1 ? 0 : std::clamp(ticks, 1, most);
  };
  double last_timestamp = state.timestamp_s;
  int same_timestamp = 0;
  bool stopped = false;

  auto submit = [&](bool end_episode) -> bool {
    request.seq = ++seq;
    request.end_episode = end_episode;
    request.episode = server_key;
    if (first_request) {
      request.n_exec = 0;
      request.executed.clear();
    } else {
      request.n_exec = rows_since_request;
    }
    if (!policy_->Submit(request).ok()) return false;
    outstanding = request.seq;
    requested_at = Clock::now();
    rows_before_submit = sent_this_tick ? 1 : 0;
    if (!end_episode && chunk_live) report.max_lead_ticks = std::max(report.max_lead_ticks, end_row - next_row);
    first_request = false;
    rows_since_request = 0;
    request.executed.clear();
    return true;
  };
  auto take_replies = [&](bool during_episode) {
    while (policy_->TryTakeReply(&reply)) {
      if (reply.seq != outstanding) continue;  // from a request the loop gave up on
      outstanding = 0;
      latencies.push_back(reply.latency_ms);
      recent_latency[latency_count++ % recent_latency.size()] = reply.latency_ms;
      if (reply.episode_id >= 0 && (report.episode_ids.empty() || report.episode_ids.back() != reply.episode_id)) {
        if (report.episode_ids.size() < report.episode_ids.capacity()) {
          report.episode_ids.push_back(reply.episode_id);
          report.rows_per_server_episode.push_back(0);
        }
      }
      if (!during_episode) continue;
      const bool shape_ok = reply.row_dim == row_dim && reply.horizon >= 1 &&
                            reply.actions.size() == static_cast<std::size_t>(reply.horizon) * row_dim;
      if (!reply.status.ok() || !shape_ok) {
        ++report.failed_requests;  // the current chunk's rows still run; then a new request
        continue;
      }
      ++report.chunks;
      report.guided_chunks += reply.guided ? 1 : 0;
      report.max_success_windows = std::max(report.max_success_windows, reply.success_windows);
      report.max_failure_windows = std::max(report.max_failure_windows, reply.failure_windows);
      next_chunk.swap(reply.actions);
      next_rows = reply.horizon;
      next_ready = true;
    }
  };
  // At the boundary: the chunk that arrived takes over. Rows sent since its observation was
  // read (the row of the request's own tick, and those since the request) came from the
  // previous chunk, so it starts at the matching row of its plan and runs n_exec rows (fewer
  // when its horizon ends first).
  auto switch_chunk = [&]() {
    chunk.swap(next_chunk);
    chunk_rows = next_rows;
    next_ready = false;
    next_row = std::min(rows_before_submit + rows_since_request, chunk_rows - 1);
    end_row = std::min(next_row + config_.n_exec, chunk_rows);
    chunk_live = true;
    waiting_logged = false;
  };

  (void)submit(false);
  {
    Watchdog watchdog(arm_, &estop_,
                      std::chrono::duration_cast<Clock::duration>(period * config_.watchdog_periods), period / 4);
    const Clock::time_point t0 = Clock::now();
    for (int tick = 0; tick < config_.max_ticks; ++tick) {
      const Clock::time_point deadline = t0 + period * tick;
      std::this_thread::sleep_until(deadline);
      const Clock::time_point now = Clock::now();
      watchdog.Beat();
      tick_errors.push_back(Ms(now - deadline));
      report.ticks = tick + 1;

      if (estop_.load(std::memory_order_relaxed)) {
        (void)arm_->Damp();
        report.stop = StopReason::kEmergencyStop;
        stopped = true;
        break;
      }
      if (watchdog.fired() || Ms(now - deadline) > Ms(period) * config_.watchdog_periods) {
        (void)arm_->Damp();
        report.stop = StopReason::kWatchdog;
        report.detail = "a tick overran its deadline";
        stopped = true;
        break;
      }
      if (Status s = arm_->ReadState(&state); !s.ok()) {
        (void)arm_->Damp();
        report.stop = StopReason::kArmError;
        report.detail = s.ToString();
        stopped = true;
        break;
      }
      if (state.timestamp_s == last_timestamp) {
        if (++same_timestamp >= config_.stale_state_ticks) {
          (void)arm_->Damp();
          report.stop = StopReason::kStaleState;
          report.detail = "the arm's state stopped updating";
          stopped = true;
          break;
        }
      } else {
        same_timestamp = 0;
        last_timestamp = state.timestamp_s;
      }

      // A new connection is a new server episode.
      const std::uint64_t g = policy_->generation();
      if (g != generation) {
        generation = g;
        ++report.reconnects;
        char suffix[16];
        const auto end = std::to_chars(suffix, suffix + sizeof(suffix), report.reconnects).ptr;
        server_key = episode;  // within the reserved capacity
        server_key += '~';
        server_key.append(suffix, end);
        first_request = true;
        outstanding = 0;
        chunk_live = false;
        next_ready = false;
      }
      take_replies(true);
      if (!policy_->connected()) chunk_live = next_ready = false;  // the server is gone: hold now
      if (!chunk_live && next_ready) switch_chunk();
      if (!chunk_live && outstanding != 0 && !waiting_logged && report.chunks > 0) {
        ++report.late_chunks;  // the previous chunk ran out before this one arrived
        waiting_logged = true;
      }

      bool sent = false;
      while (chunk_live && next_row < end_row && !sent) {
        JointCommand command;
        const std::size_t row_start = static_cast<std::size_t>(next_row) * row_dim;
        const std::size_t out = report.executed.size();
        report.executed.resize(out + row_dim);  // within the reserved capacity
        Result<SafetyVerdict> verdict = safety.Apply(chunk.data() + row_start, row_dim, &command, &report.executed[out]);
        ++next_row;
        if (!verdict.ok()) {
          report.executed.resize(out);
          ++report.rejected_rows;
          break;  // this tick holds
        }
        if (Status s = arm_->SendCommand(command); !s.ok()) {
          report.executed.resize(out);
          (void)arm_->Damp();
          report.stop = StopReason::kArmError;
          report.detail = s.ToString();
          stopped = true;
          break;
        }
        if (verdict->clipped) ++report.clipped_rows;
        request.executed.insert(request.executed.end(), report.executed.begin() + static_cast<std::ptrdiff_t>(out),
                                report.executed.end());
        ++report.rows_sent;
        if (!report.rows_per_server_episode.empty()) ++report.rows_per_server_episode.back();
        ++rows_since_request;
        sent = true;
      }
      if (stopped) break;
      sent_this_tick = sent;
      if (chunk_live && next_row >= end_row) chunk_live = false;
      if (!sent) {
        (void)arm_->Hold();
        ++report.held_ticks;
      }
      if (Status s = task_->AfterTick(state, sent); !s.ok()) {
        report.stop = StopReason::kArmError;
        report.detail = s.ToString();
        stopped = true;
        break;
      }
      if (task_->done()) {
        report.stop = StopReason::kTaskDone;
        stopped = true;
        break;
      }
      // Ask for the next chunk while `lead` rows of the current one remain (or now, when
      // it is used up), unless one is in flight or already here.
      const bool due = !chunk_live || end_row - next_row <= lead();
      if (due && outstanding == 0 && !next_ready && policy_->connected()) {
        if (task_->Fill(state, &request.observation).ok()) (void)submit(false);
      }
    }
    if (!stopped) report.stop = StopReason::kMaxTicks;
    if (watchdog.damped() && report.stop != StopReason::kWatchdog && report.stop != StopReason::kEmergencyStop) {
      report.stop = watchdog.fired() ? StopReason::kWatchdog : StopReason::kEmergencyStop;
    }
  }
  const bool damped = report.stop == StopReason::kEmergencyStop || report.stop == StopReason::kWatchdog ||
                      report.stop == StopReason::kStaleState || report.stop == StopReason::kArmError;
  if (!damped) (void)arm_->Hold();

  // End the server episode: wait for the chunk in flight, then send end_episode.
  const Clock::time_point give_up =
      Clock::now() + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(config_.end_episode_timeout_s));
  while (outstanding != 0 && Clock::now() < give_up && policy_->connected()) {
    take_replies(false);
    if (outstanding != 0) std::this_thread::sleep_for(std::chrono::milliseconds(1));
  }
  if (outstanding == 0 && policy_->connected() && policy_->generation() == generation && !first_request) {
    if (submit(true)) {
      const std::uint64_t end_seq = outstanding;
      while (outstanding != 0 && Clock::now() < give_up && policy_->connected()) {
        take_replies(false);
        if (outstanding != 0) std::this_thread::sleep_for(std::chrono::milliseconds(1));
      }
      report.end_acknowledged = outstanding == 0 && reply.seq == end_seq && reply.status.ok();
    }
  }

  report.tick_error_max_ms = tick_errors.empty() ? 0.0 : *std::max_element(tick_errors.begin(), tick_errors.end());
  report.tick_error_p99_ms = Quantile(tick_errors, 0.99);
  report.tick_error_p50_ms = Quantile(tick_errors, 0.50);
  report.chunk_latency_max_ms = latencies.empty() ? 0.0 : *std::max_element(latencies.begin(), latencies.end());
  report.chunk_latency_p99_ms = Quantile(latencies, 0.99);
  report.chunk_latency_p50_ms = Quantile(latencies, 0.50);
  return report;
}

}  // namespace traceflow::bridge
