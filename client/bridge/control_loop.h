// ControlLoop: the bridge's fixed-rate robot loop (SPEC §11, docs/bridge.md). Each tick
// (50 Hz by default) it reads the arm, takes a chunk if one arrived, sends the next row of
// the current chunk through the SafetyStage (or holds), and asks for the next chunk while
// `lead` rows of the current one remain, so that it arrives while they execute; the new
// chunk takes over at the boundary, at the row that matches the rows sent since it was
// requested. Chunks come from a PolicyConnection, which
// never blocks: a late chunk, a dead server or a failed request make the arm hold, and the
// loop keeps its rate. A watchdog thread damps the arm when a tick overruns, and an
// emergency stop (EmergencyStop(), async-signal-safe) damps it within one tick.
//
// Nothing inside the tick loop allocates or waits on the network: buffers are sized
// before the first tick, requests and replies are swapped through the connection.
//
// Rows reported to the policy server (traceflow/executed_actions) are exactly the rows the
// SafetyStage sent to the arm since the previous request, in order; EpisodeReport.executed
// holds all of them. The server's episodes belong to its connection: after a reconnect
// the loop starts a new server episode (key "<episode>~<k>", n_exec 0).
//
// Thread safety: RunEpisode runs on one thread at a time; EmergencyStop may be called from
// any thread or a signal handler.
#pragma once

#include <atomic>
#include <cstdint>
#include <string>
#include <vector>

#include "client/bridge/observation.h"
#include "client/bridge/policy_connection.h"
#include "client/bridge/robot_arm.h"
#include "client/bridge/safety_stage.h"
#include "common/status.h"

namespace traceflow::bridge {

struct ControlLoopConfig {
  double rate_hz = 50.0;             // control rate (ARX: 50 Hz)
  int n_exec = 5;                    // rows of each chunk executed before the next chunk takes over
  int max_ticks = 1500;              // the episode's limit in ticks (30 s at 50 Hz)
  double watchdog_periods = 3.0;     // a tick unfinished this many periods after it began → damping
  int stale_state_ticks = 10;        // the arm's timestamp unchanged this many ticks → damping
  double end_episode_timeout_s = 2;  // wait for the end_episode reply after the last tick
  std::string task;                  // traceflow/task ("" = the server's default: the prompt)
  std::string guidance;              // traceflow/guidance: "on", "off" or "" (server's choice)
  // Request the next chunk when this many of the current chunk's rows remain to be sent
  // (docs/bridge.md, "Requesting ahead"). -1 (default): from the measured chunk latency,
  // ceil((the largest of the last 8 latencies + lead_margin_ms) / period), at least 1; 0:
  // after the last row (the chunk then has one tick to arrive). At most n_exec − 1.
  int lead_ticks = -1;
  double lead_margin_ms = 10.0;

  // OK when the rate is in (0, 1000] Hz, n_exec ≥ 1, max_ticks ≥ 1, watchdog_periods ≥ 1.5,
  // lead_ticks in [-1, n_exec − 1], lead_margin_ms ≥ 0.
  Status Validate() const;
};

enum class StopReason { kTaskDone, kMaxTicks, kEmergencyStop, kWatchdog, kStaleState, kArmError };
// "task_done", "max_ticks", "emergency_stop", "watchdog", "stale_state", "arm_error".
const char* StopReasonName(StopReason reason);

// Per-episode timing and what was sent.
struct EpisodeReport {
  StopReason stop = StopReason::kMaxTicks;
  std::string detail;                    // why, for the non-normal stops
  int ticks = 0;                         // ticks run
  int rows_sent = 0;                     // commands sent to the arm
  int held_ticks = 0;                    // ticks that held (no row to send)
  int clipped_rows = 0;                  // rows the SafetyStage changed
  int rejected_rows = 0;                 // rows refused (non-finite): held instead
  int chunks = 0;                        // chunks received
  int failed_requests = 0;               // replies with an error, malformed chunks
  int reconnects = 0;                    // new server connections during the episode
  int max_lead_ticks = 0;                // the largest lead a request went out with
  int late_chunks = 0;                   // switches where the next chunk had not arrived (holds followed)
  double tick_error_p50_ms = 0, tick_error_p99_ms = 0, tick_error_max_ms = 0;  // tick start − its deadline
  double chunk_latency_p50_ms = 0, chunk_latency_p99_ms = 0, chunk_latency_max_ms = 0;
  int guided_chunks = 0;                 // chunks the server guided (traceflow.guided)
  int max_success_windows = 0;           // most success / failure windows behind one chunk
  int max_failure_windows = 0;
  bool end_acknowledged = false;         // the server answered end_episode
  std::vector<std::int64_t> episode_ids; // server episode ids seen, in order (one per server episode)
  std::vector<float> executed;           // rows_sent × row_dim: every row the arm received, in order
  // Rows sent while each server episode was open (same order as episode_ids): a reconnect
  // starts a new one, and the bank holds each separately.
  std::vector<int> rows_per_server_episode;

  // A one-line summary ("ticks 240, held 12 (5.0 %), jitter p50/p99/max 0.1/0.9/2.3 ms, ...").
  std::string Summary() const;
};

// One FinishEpisode the bridge sends for an episode it labeled (docs/bridge.md, "Episode
// integrity"): the server episode, the label, the rows the arm executed while it was open
// (the bank compares them with what it stored: a mismatch marks it truncated), and
// whether the bridge itself knows the recording is incomplete.
struct EpisodeLabel {
  std::int64_t episode_id = 0;
  bool success = false;
  std::int64_t executed_steps = 0;
  bool truncated = false;
  std::string truncated_reason;
};

// The FinishEpisode calls for `report` labeled `success`: one per server episode. A server
// episode is whole only when it is the episode's only one and its end_episode was
// acknowledged; otherwise (split by a reconnect, or its end reached no server) it is sent
// truncated with the reason, so that it is listed as such and never stacked.
std::vector<EpisodeLabel> LabelsForEpisode(const EpisodeReport& report, bool success);

class ControlLoop {
 public:
  // The pointers must outlive the loop. `limits` must match arm->dof().
  ControlLoop(const ControlLoopConfig& config, const SafetyLimits& limits, RobotArm* arm, PolicyConnection* policy,
              EpisodeTask* task);

  // Runs one episode keyed `episode` (traceflow/episode), until the task is done, the
  // tick limit, an emergency stop, the watchdog or a stale arm state. Then holds (or stays
  // damped) and ends the server episode. INVALID_ARGUMENT on a bad config; an episode that
  // stopped on a fault still returns its report (see report.stop).
  Result<EpisodeReport> RunEpisode(const std::string& episode);

  // Requests an emergency stop: the arm damps within one tick and the episode ends.
  // Latches until ClearEmergencyStop. Async-signal-safe.
  void EmergencyStop() { estop_.store(true, std::memory_order_relaxed); }
  void ClearEmergencyStop() { estop_.store(false, std::memory_order_relaxed); }
  bool emergency_stopped() const { return estop_.load(std::memory_order_relaxed); }

 private:
  ControlLoopConfig config_;
  SafetyLimits limits_;
  RobotArm* arm_;
  PolicyConnection* policy_;
  EpisodeTask* task_;
  std::atomic<bool> estop_{false};
};

}  // namespace traceflow::bridge
