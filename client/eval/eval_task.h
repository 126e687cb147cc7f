// EvalTask: what the evaluator needs from a benchmark task (docs/evaluation.md), so that the
// same arms, bank, server and statistics run the packing mock (client/eval/mock_task.h) and
// the MuJoCo packing scene (client/eval/mujoco/mujoco_task.h).
//
// A task knows its chunk shape, how robot actions map to the flow's coordinates (norm
// stats), the retrieval head and its input size, its round-0 demonstrations (as traces to
// import), and how to run ONE paired episode given (run seed, episode index) and a chunk
// source (the Base sampler or the Sidecar, chosen by the evaluator). Only the task's own
// scoring knows the correct order.
//
// Thread safety: an EvalTask is immutable after creation and may be shared by threads;
// NewRunner() may be called concurrently; each EpisodeRunner is used by one thread.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "common/status.h"
#include "guidance/euler_sampler.h"
#include "guidance/normalizer.h"

namespace traceflow::eval {

// What a chunk source gets at one query of an episode.
struct ChunkRequest {
  const float* head_input = nullptr;  // the retrieval head's input (the VLM state)
  std::size_t head_input_size = 0;
  int n_exec = 0;  // rows of the previous chunk executed (0 at the first query)
  const guidance::VelocityFn* velocity = nullptr;  // the frozen policy's velocity (normalized)
  const float* noise = nullptr;                    // H*d floats of N(0,1), paired across arms
  // Optional (diagnostics): where a NORMALIZED H*d chunk would take the robot from the
  // current true state, as a task-defined target index (MuJoCo: the object, or the box, the
  // chunk heads for); -1 when none. Empty when the task has no such notion.
  std::function<int(const float* chunk)> target;
};

// Writes H*d NORMALIZED floats (the flow's coordinates) into `chunk`.
using ChunkFn = std::function<Status(const ChunkRequest&, float* chunk)>;

// The task's score of one episode (the paper's Table III metrics).
struct TaskOutcome {
  bool success = false;          // TSR
  bool wrong_order = false;      // WS
  int placed = 0;                // stages done, any order (CSR numerator; 0..stages())
  int steps = 0;                 // control steps used
  std::vector<int> entry_order;  // objects in the order they were placed
  int executed_last = 0;         // rows of the last chunk executed (Sidecar::EndEpisode)
};

// One round-0 trace, ready for ImportTraces.
struct TaskDemo {
  int length = 0;
  std::vector<float> actions;      // length x action_dim, robot units
  std::vector<float> gripper;      // length
  std::vector<float> head_inputs;  // length x head_input_dim
  bool success = false;
  std::string metadata_json;  // e.g. {"source":"scripted_expert","demo":3}
};

// Runs paired episodes; one per thread.
class EpisodeRunner {
 public:
  virtual ~EpisodeRunner() = default;
  // Episode `e` of run `run_seed`: its layout and every noise derive from (run_seed, e), so
  // two arms with the same key see the same scene. Errors from the task or from `chunk`.
  virtual Result<TaskOutcome> Run(std::uint64_t run_seed, std::uint64_t e, const ChunkFn& chunk) = 0;
};

class EvalTask {
 public:
  virtual ~EvalTask() = default;
  // Title of the table ("Ordered packing (mock)").
  virtual std::string title() const = 0;
  // The bank's task id of the episodes and the demos (the session's scope).
  virtual std::string bank_task() const = 0;
  // H, d, d_robot of the policy's chunks.
  virtual guidance::ChunkShape shape() const = 0;
  // The robot action column holding the gripper command.
  virtual int gripper_column() const = 0;
  // Stages per episode: the CSR denominator is stages() * n.
  virtual int stages() const = 0;
  // Floats of the head's input per step.
  virtual int head_input_dim() const = 0;
  // Robot units <-> the flow's coordinates (what the sidecar maps windows with).
  virtual guidance::NormalizationKind normalization() const = 0;
  virtual guidance::NormStats norm_stats() const = 0;
  // Writes (or copies) the bank's retrieval head to `path`; its fingerprint keys the bank.
  virtual Status WriteHead(const std::string& path) const = 0;
  // Demonstration i of round 0 (deterministic in i and the task's options).
  virtual Result<TaskDemo> Demonstration(int i) const = 0;
  // A runner for one worker thread.
  virtual Result<std::unique_ptr<EpisodeRunner>> NewRunner() const = 0;
  // A line for the log and the report describing the task's setup (weights, head, bank).
  virtual std::string Describe() const = 0;
  // A short label of what differs from the task's default setup (head, bank), for the plot
  // titles; "" when nothing does.
  virtual std::string SetupLabel() const { return ""; }
};

}  // namespace traceflow::eval
