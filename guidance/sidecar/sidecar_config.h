// SidecarConfig: what a Sidecar is set up with (SPEC §10, docs/sidecar.md), and the parser of
// its JSON config file, shared by the C++ sidecar, the policy server and the Python package.
//
// Plain values; safe to copy and share between threads.
#pragma once

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "client/trace_bank_client.h"
#include "common/status.h"
#include "guidance/action_transform.h"
#include "guidance/guidance_config.h"
#include "guidance/normalizer.h"

namespace traceflow::sidecar {

// Which anchors a query may retrieve (SPEC §4).
enum class RetrievalScope { kSameTask, kTasks, kWholeBank };

struct SidecarConfig {
  client::ClientOptions client;                     // endpoint, Curve keys; its deadline is unused here
  std::string bank;                                 // the bank to retrieve from (required)
  std::string task;                                 // the task of the episodes (the session's scope)
  std::chrono::milliseconds deadline{20};           // budget of one query's retrieval (SPEC §10)
  std::chrono::milliseconds session_deadline{200};  // OpenSession/CloseSession at episode boundaries
  bool use_session = true;                          // false: stateless queries (windows start at anchors)
  // Record every query's executed steps into the session's pending episode (SPEC §6, §10).
  // Needs use_session; steps travel inside the query's own deadline (or at EndEpisode).
  bool record = true;
  std::size_t max_buffered_steps = 10000;  // steps kept while the bank is unreachable; then
                                           // the episode's recording is abandoned (counted)
  // Circuit breaker (docs/sidecar.md, "When the bank is down"). When a bank call finds no
  // connection (UNAVAILABLE), or `breaker_deadline_misses` queries in a row miss their
  // deadline, the breaker opens: queries skip the bank and run unguided at once (reason
  // `unavailable`, a miss) instead of waiting out their deadline. While it is open, a probe
  // reads the client's connection state (TraceBankClient::ConnectionUp, which never waits)
  // at most every `breaker_probe_interval`; when the connection is up again the next query
  // goes to the bank (half-open) and closes the breaker if the bank answers. A half-open
  // query that misses again reopens it with the interval doubled, up to
  // `breaker_max_probe_interval`. breaker = false: every query waits on the bank, as before.
  bool breaker = true;
  std::chrono::milliseconds breaker_probe_interval{50};
  std::chrono::milliseconds breaker_max_probe_interval{2000};
  int breaker_deadline_misses = 0;  // 0 (default): deadline misses never open it (a slow bank
                                    // still answers; each query waits its deadline)
  // Reports to the server (docs/sidecar.md, "Reports on the server's /metrics"): at most
  // every `report_interval` an OpenSession or Retrieve carries this sidecar's breaker state
  // and counters (proto ClientReport), which the server shows per `client_id` on /metrics.
  // client_id: 1-128 characters of [A-Za-z0-9_.:@/-]; empty (default) = "<hostname>/<pid>".
  // report_interval 0 = never report.
  std::string client_id;
  std::chrono::milliseconds report_interval{1000};
  // The robot action column that holds the gripper command (e.g. 6 of a 7-dof arm), or -1.
  // When set, every recorded step carries that column as its gripper value, so that
  // stacking can use gripper landmarks (SPEC §7 step 5).
  int gripper_column = -1;
  // The round every episode's session sees (e.g. to evaluate round k); default: the bank's
  // pinned round, else its latest.
  std::optional<std::int64_t> as_of_round;
  RetrievalScope scope = RetrievalScope::kSameTask;
  std::vector<std::string> tasks;     // for kTasks
  std::string token_fingerprint;      // the head that made the tokens passed to Query
  guidance::ChunkShape shape;         // H, d, d_robot of the policy's chunks (required)
  guidance::GuidanceConfig guidance;  // paper defaults; k_pos = k_neg = 0 disables retrieval
  guidance::NormalizationKind normalization = guidance::NormalizationKind::kIdentity;
  guidance::NormStats norm_stats;  // for z-score / quantile (openpi's norm_stats.json entry)
  // openpi's data transforms before the normalizer (guidance/action_transform.h): sign flips,
  // ALOHA gripper maps, delta to the current state. Empty (default): the normalizer alone.
  // With a delta step every query needs the robot's state (QueryInput::state).
  guidance::ActionTransformConfig action_transforms;
  // Diagnostics: also record each active Euler step's effective number of windows
  // (guidance::StepRecord::eff_pos / eff_neg): one more pass over the windows per step.
  bool record_effective_windows = false;

  // OK when the fields are usable together (bank named, shape and guidance valid, deadlines
  // > 0, scope same_task needs use_session, scope tasks needs tasks, the normalizer and the
  // action transforms build over d_robot columns). INVALID_ARGUMENT otherwise.
  Status Validate() const;
};

// Parses a sidecar config file's JSON (format in docs/sidecar.md). Relative paths in it
// (the norm stats and Curve key files) are resolved against `base_dir`. Unknown keys are
// INVALID_ARGUMENT (a typo must not silently fall back to a default).
Result<SidecarConfig> ParseSidecarConfig(std::string_view json_text, const std::string& base_dir = ".");
// Reads and parses the config file at `path` (relative paths resolve against its folder).
Result<SidecarConfig> LoadSidecarConfig(const std::string& path);

}  // namespace traceflow::sidecar
