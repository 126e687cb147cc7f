// TraceBank: the engine behind the tracebank-server, the admin CLI and the tests. It owns
// the SQLite TraceStore, one in-memory SimilarityGate per bank (the anchors of every
// committed round), the retrieval heads, a cache of recently used traces, and the
// retrieval sessions with their forward-only progress cursors (SPEC §3–5, §8).
//
// Thread safety: every method may be called from several threads at once. Retrievals of
// one bank run in parallel with each other; an import or a committed round into a bank
// waits for that bank's running retrievals and blocks new ones while its anchors are
// appended. Requests naming the same session are serialized.
// Input floats (tokens, head inputs, trace arrays) are checked: NaN or Inf is
// INVALID_ARGUMENT and nothing is stored or retrieved.
#pragma once

#include <chrono>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "bank/admission_rule.h"
#include "bank/progress_aligner.h"
#include "bank/progress_tracker.h"
#include "bank/retrieval_head.h"
#include "bank/similarity_gate.h"
#include "bank/trace_store.h"
#include "bank/types.h"
#include "common/status.h"

namespace traceflow::bank {

struct TraceBankOptions {
  TraceStoreOptions store;                          // durability, busy timeout, read-only
  TrackerConfig tracker;                            // cursor radius, failure progress band
  std::int64_t session_ttl_ms = 10 * 60 * 1000;    // idle sessions expire (SPEC §5: 10 min)
  std::size_t trace_cache_bytes = 512u << 20;       // per-step trace data kept in memory
  std::size_t max_sessions = 10000;                 // open sessions at once; then RESOURCE_EXHAUSTED
  bool gate_screening = true;                       // screen copy in the gate: same results, fewer bytes read
  // The screen copy's format: kAuto = int8 where the CPU has AVX512_VNNI (a quarter of the
  // float keys' bytes), else bf16 (half); same results either way (SimilarityGate).
  ScreenFormat gate_screen_format = ScreenFormat::kAuto;
  // Combining (GateCombiner): concurrent Retrieves of a bank share one batched pass over
  // the keys. search_slots = batched passes that may run at once (the cores given to
  // retrieval; 0 = no combining), search_batch = most searches per pass (1..16).
  int search_slots = 0;
  int search_batch = 4;
  // A background thread (low priority) fills the trace cache while it has room, at open
  // and after every import or stacked round; it never evicts a trace in use.
  bool warm_trace_cache = true;
  // Replicas (several servers on one PostgreSQL store, or on one SQLite file): every
  // interval a thread re-reads the store's bank versions and loads banks, traces, rounds and
  // pins another process committed (SyncFromStore); on PostgreSQL a NOTIFY from the writer
  // wakes it at once. 0 = never (one server owns the store).
  int store_sync_interval_ms = 0;
};

// Which anchors a query may retrieve (SPEC §4).
enum class TaskScope {
  kSameTask,   // the session's task (needs a session)
  kTasks,      // the tasks named in the request
  kWholeBank,  // every task of the bank
};

// One retrieval request. Exactly one of `token` / `head_input` is set.
struct RetrieveRequest {
  std::string bank;                // the bank; must match the session's when a session is named
  std::uint64_t session_id = 0;    // 0: stateless (no cursors; windows start at anchors)
  std::vector<float> token;        // key_dim floats of unit norm (within 1e-3), or empty
  std::string token_fingerprint;   // the head that made the token; must equal the bank's
  std::vector<float> head_input;   // the head's full input, or (T heads, sessions) one state
  std::int32_t n_exec = 0;         // actions executed since the session's previous query
  std::int32_t k_pos = 16;         // K+
  std::int32_t k_neg = 8;          // K−
  std::int32_t horizon = 10;       // H: actions per returned window
  TaskScope scope = TaskScope::kSameTask;
  std::vector<std::string> tasks;  // for kTasks
  std::int64_t as_of_round = kLatestRound;  // stateless only; a session keeps its own round
  // Past this instant the retrieval is abandoned with DEADLINE_EXCEEDED and the session is
  // left exactly as it was (its cursors did not see this n_exec, so the caller reports it
  // again with the next query, as the sidecar does). nullopt: no deadline.
  std::optional<std::chrono::steady_clock::time_point> deadline;
};

struct RetrieveResult {
  SessionRetrieval windows;      // success / failure windows (robot units) and p_session
  std::vector<float> token;      // the query token z_q that was used
  std::int64_t round = 0;        // the newest round that was visible
  std::int32_t action_dim = 0;   // floats per action in every window
  std::int32_t horizon = 0;      // actions per window
  std::int64_t compute_us = 0;   // engine time of this request, microseconds
  std::int64_t session_wait_us = 0;  // of it: waiting for the session's previous query
};

// An open retrieval session: one rollout of one task.
struct SessionInfo {
  std::uint64_t session_id = 0;
  std::string bank;
  std::string task;
  std::int64_t as_of_round = 0;  // the rounds this rollout sees: those committed before it began
  std::int64_t queries = 0;
  std::size_t tracked_traces = 0;
  std::int64_t episode_id = 0;   // the pending episode it records into; 0 = not recording
};

// How a session is opened.
struct SessionOptions {
  bool record = false;  // start a pending episode (collected under as_of_round) for RecordSteps
  // The round the rollout sees: default the bank's pinned round, else its latest.
  std::optional<std::int64_t> as_of_round;
  // Continue this pending episode (same bank and task, still recording): the session sees
  // its collected round and records into it. 0 = none.
  std::int64_t resume_episode_id = 0;
};

// Steps of a rollout to record (SPEC §6). Row counts: n = actions / action_dim. Keys come
// from `keys` (n rows, or 1 row shared by all n steps: one query's token over the actions
// it executed) or, when empty, from `head_inputs` through the bank's head (n rows or 1).
struct RecordRequest {
  std::int64_t episode_id = 0;
  std::int64_t first_step = 0;     // the episode's length before this call (retries repeat it)
  std::vector<float> actions;      // n x action_dim, executed, robot units
  std::vector<float> keys;         // n or 1 rows of key_dim unit floats, or empty
  std::string token_fingerprint;   // the head that made `keys`; must equal the bank's
  std::vector<float> head_inputs;  // n or 1 rows of head_input_dim floats, or empty
  std::vector<float> gripper;      // empty, or n values
};

// What a stack did, or would do (dry run), with each candidate episode.
struct StackedEpisode {
  std::int64_t episode_id = 0;
  std::string task;
  Outcome outcome = Outcome::kSuccess;
  bool admitted = false;
  std::string reason;                  // why not admitted
  std::int64_t length = 0;             // recorded steps
  std::int64_t normalized_length = 0;  // steps after Align_[0,1] (admitted only)
  std::int64_t holds_removed = 0;
  float final_progress = 0.0f;         // progress at the last normalized step
  std::int64_t trace_id = 0;           // the new trace (committed stacks only)
};

struct StackOptions {
  AdmissionRule rule = AdmissionRule::kJoint;
  AlignerConfig aligner;       // Align_[0,1] parameters (SPEC §7 defaults)
  bool dry_run = false;        // report what would be admitted; write nothing
  // Refuse unless the bank's latest round is this one (guards against two operators).
  std::optional<std::int64_t> expected_round;
};

struct StackReport {
  std::int64_t from_round = 0;  // r: the episodes collected under it were considered
  std::int64_t round = 0;       // r+1: committed, or what a dry run would commit
  bool committed = false;
  std::vector<StackedEpisode> episodes;  // every labeled episode of round r, by id
  std::int64_t still_recording = 0;      // episodes of round r without a terminal bit (left pending)
  std::int64_t stale_labeled = 0;        // labeled episodes of older rounds (never stacked)
  std::int64_t truncated = 0;            // labeled episodes of round r that are truncated (rejected)
};

// The result of Verify: every problem found; empty = the bank file is sound.
struct VerifyReport {
  std::vector<std::string> problems;
  std::int64_t banks = 0, traces = 0, episodes = 0;
};

class TraceBank {
 public:
  // Opens (or creates) the database at `path` and loads the anchors of every bank into
  // memory. A bank whose head file is missing or changed still opens: it then takes tokens
  // only (raw head inputs get FAILED_PRECONDITION).
  static Result<std::unique_ptr<TraceBank>> Open(const std::string& path,
                                                 const TraceBankOptions& options = {});
  ~TraceBank();
  TraceBank(const TraceBank&) = delete;
  TraceBank& operator=(const TraceBank&) = delete;

  // Creates a bank. With `head_path`, the retrieval head there is loaded and registered,
  // its SHA-256 becomes the bank's fingerprint, and key_dim / head_input_dim must agree with
  // its output / input sizes (0 takes them from the head). ALREADY_EXISTS on a taken name.
  Status CreateBank(BankInfo info, const std::string& head_path = "");

  // The bank's description; NOT_FOUND if none.
  Result<BankInfo> GetBank(const std::string& bank) const;
  // Every bank, ordered by name.
  Result<std::vector<BankInfo>> ListBanks() const;

  // Imports training traces into round 0 (see TraceStore::ImportTraces: all validated
  // first, then one transaction per trace) and makes their anchors retrievable. A trace
  // with no keys but head inputs is keyed by the bank's head. Returns the trace ids.
  Result<std::vector<std::int64_t>> ImportTraces(const std::string& bank, std::vector<TraceData> traces);

  // Commits round r+1 holding `traces` (already progress-normalized) in one transaction
  // and makes it retrievable. Returns the new round.
  Result<std::int64_t> CommitRound(const std::string& bank, const std::vector<TraceData>& traces);

  // Opens a session for one rollout of `task` in `bank`; it sees the rounds committed now
  // (up to the pinned round, if the bank is pinned) or options.as_of_round. With
  // options.record, a pending episode is created for it (durable before this returns).
  Result<SessionInfo> OpenSession(const std::string& bank, const std::string& task,
                                  const SessionOptions& options = {});
  // Closes a session (its cursors are dropped); NOT_FOUND if unknown or expired.
  Status CloseSession(std::uint64_t session_id);
  // The session's state; NOT_FOUND if unknown or expired.
  Result<SessionInfo> GetSession(std::uint64_t session_id) const;
  // Sessions open now (expired ones are swept first).
  std::size_t SessionCount();
  // The search combiner's counters; nullopt when combining is off.
  std::optional<CombinerStats> SearchCombinerStats() const;

  // One query: resolves the token, advances the session's cursors, runs the Similarity
  // Gate and returns the windows (SPEC §4–5). INVALID_ARGUMENT on a bad token or input;
  // NOT_FOUND for an unknown bank or session; FAILED_PRECONDITION on a fingerprint
  // mismatch, a raw input without a loaded head, or a session of another bank.
  Result<RetrieveResult> Retrieve(const RetrieveRequest& request);

  // ---- Recording and stacking (SPEC §6-7) ---------------------------------------------

  // Appends steps to a pending episode (durable when this returns) and returns its length.
  // Idempotent for a repeated first_step. Errors as TraceStore::AppendEpisodeSteps, plus
  // FAILED_PRECONDITION for raw head inputs without a loaded head or a fingerprint mismatch.
  Result<std::int64_t> RecordSteps(const RecordRequest& request);

  // Sets an episode's terminal bit (see TraceStore::FinishEpisode). Any process may label
  // an episode by its id; the episode stays pending until the next stack.
  Result<EpisodeInfo> FinishEpisode(std::int64_t episode_id, Outcome outcome, const std::string& metadata_json = "",
                                    bool relabel = false, const EpisodeCompleteness& completeness = {});

  // The bank's episodes (see TraceStore::ListEpisodes). `unfinished` lists those still
  // recording whose session is no longer open (expired, closed, client gone).
  Result<std::vector<EpisodeInfo>> ListEpisodes(const std::string& bank, const EpisodeFilter& filter = {},
                                                std::vector<std::int64_t>* unfinished = nullptr);
  // One page of them with the number of matches and their counts (TraceStore::
  // ListEpisodesPage); `unfinished` as above, for the page's episodes.
  Result<EpisodePage> ListEpisodesPage(const std::string& bank, const EpisodeFilter& filter, bool with_counts,
                                       std::vector<std::int64_t>* unfinished = nullptr);
  // One episode, with its steps when `steps` (TraceStore::ReadEpisode; otherwise only the
  // record). `unfinished` is set as above. NOT_FOUND if absent.
  Result<EpisodeData> GetEpisode(std::int64_t episode_id, bool steps, bool* unfinished = nullptr);

  // Stacks round r+1 from the labeled episodes collected under round r (the latest): the
  // rule admits, Align_[0,1] normalizes the admitted ones against the task's traces of the
  // reference round (round 0; in a bank that started empty, its first round with traces),
  // and the round with every admission decision commits in one transaction. While the bank
  // holds no trace at all, admitted episodes enter as recorded with progress step/(L−1).
  // Episodes of a task without reference traces, or empty ones, are rejected with a
  // reason. One stack per bank at a time; retrievals continue meanwhile and see the new
  // round's traces only in sessions opened afterwards.
  Result<StackReport> StackRound(const std::string& bank, const StackOptions& options);

  // Loads what other processes committed to the store since this engine last looked: new
  // banks and forks, new traces and rounds, pins. Sessions opened afterwards see them (an
  // open session keeps its round). A head changed in the store needs a restart (logged).
  Status SyncFromStore();

  // Pins the bank to a committed round (nullopt: unpins). Sessions opened afterwards and
  // stateless retrievals without a round see the pinned round.
  Status PinRound(const std::string& bank, std::optional<std::int64_t> round);

  // Forks `bank` at `round` into `new_name` (shares the traces, stacks its own rounds).
  Status ForkBank(const std::string& bank, std::int64_t round, const std::string& new_name);

  // Checks the store's integrity and every invariant of every bank: contiguous rounds,
  // progress within [0,1] and monotone 0→1 for admitted successes, in-memory anchors equal
  // to the stored ones, episode states consistent with their traces, pins and forks valid.
  Result<VerifyReport> Verify();

  // Writes an online backup of the database to `path` (see TraceStore::Backup).
  Result<std::int64_t> Backup(const std::string& path);

  // The retrieval head of a bank, or nullptr when it has none loaded.
  std::shared_ptr<const RetrievalHead> Head(const std::string& bank) const;

  // The underlying store, for read-only listings (rounds, stats, traces).
  const TraceStore& store() const;
  // Checkpoints the WAL into the database file (e.g. at shutdown).
  Status Checkpoint();

 private:
  struct Impl;
  explicit TraceBank(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

// Returns "same_task", "tasks" or "whole_bank".
const char* TaskScopeName(TaskScope scope);

}  // namespace traceflow::bank
