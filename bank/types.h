// Plain value types of the TraceBank data model (SPEC §3), shared by the store, the
// Similarity Gate, the progress tracker and the TraceBank facade.
//
// All arrays are row-major float32. Values only: no handles, no I/O, safe to copy.
#pragma once

#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "common/status.h"

namespace traceflow::bank {

// Limits on free text (docs/protocol.md §3): task names and a trace's or episode's metadata.
inline constexpr std::size_t kMaxTaskNameBytes = 256;
inline constexpr std::size_t kMaxMetadataBytes = 64 * 1024;

// OK for a task name of 1 to kMaxTaskNameBytes bytes without control characters;
// INVALID_ARGUMENT naming the problem otherwise.
Status ValidateTaskName(std::string_view task);
// OK when `metadata_json` is at most kMaxMetadataBytes bytes (the JSON check is the store's).
Status ValidateMetadataSize(std::string_view metadata_json);

// Terminal bit y of a trace.
enum class Outcome : std::uint8_t { kFailure = 0, kSuccess = 1 };

// Where a trace came from: the training set (round 0) or a deployed rollout.
enum class Source : std::uint8_t { kTrain = 0, kRollout = 1 };

// A bank: a named collection with a fixed key dimension and action dimension.
struct BankInfo {
  std::string name;
  int key_dim = 0;             // dimension of every retrieval key z (unit vectors)
  int action_dim = 0;          // d_robot: floats per executed action
  int anchor_stride = 5;       // D: every D-th step is an anchor ("D5")
  std::string head_fingerprint;  // SHA-256 hex of the retrieval-head file; "" = none
  int head_input_dim = 0;      // raw head input floats per step; 0 = not stored
  // Read-only state, set by PinRound / ForkBank and ignored by CreateBank:
  std::optional<std::int64_t> pinned_round;  // new sessions see this round, not the latest
  std::string parent;          // the bank this one was forked from; "" = none
  std::int64_t fork_round = -1;  // rounds <= fork_round are the parent's (shared traces)
};

// One whole trace (episode, rollout) as imported: L steps in time order.
struct TraceData {
  std::string task;            // task name; tasks are created on first use
  Outcome outcome = Outcome::kSuccess;
  Source source = Source::kTrain;
  std::string metadata_json = "{}";  // free metadata, must be a JSON object
  std::int64_t length = 0;     // L >= 1
  std::vector<float> keys;     // L x key_dim, every row unit norm (within 1e-3)
  std::vector<float> actions;  // L x action_dim, executed actions in robot units
  std::vector<float> progress; // L values in [0,1]; empty = step/(L-1) (round 0 rule)
  std::vector<float> gripper;  // empty, or L gripper values
  std::vector<float> head_inputs;  // empty, or L x head_input_dim raw head inputs
};

// A stored trace as read back: its identity plus the imported data.
struct StoredTrace {
  std::int64_t trace_id = 0;
  std::int64_t task_id = 0;
  std::int64_t round = 0;      // the round it was admitted in (0 = training)
  TraceData data;
};

// One anchor of the in-memory index: a row of a key matrix plus where it came from.
struct AnchorRef {
  std::int64_t trace_id = 0;
  std::int32_t step = 0;
  float progress = 0.0f;
  std::int64_t task_id = 0;
  std::int64_t round = 0;
};

}  // namespace traceflow::bank
