// TraceStore: the durable store of the TraceBank engine (SPEC §3): banks, tasks, rounds,
// traces with their per-step keys/actions/progress, and retrieval-head records. It lives in
// an SQLite file (the embedded default) or in a PostgreSQL database (a fleet of server
// replicas on one bank: docs/operations.md, "A fleet on PostgreSQL"); both hold the same
// tables and give the same answers, and every method below means the same on both.
//
// PostgreSQL (Open with a postgresql:// URL): writers of every process take one advisory
// lock, as SQLite's BEGIN IMMEDIATE, so the promises below hold across replicas; read
// transactions are REPEATABLE READ snapshots; a connection that broke is re-established
// at the next call (the call that found it broken is UNAVAILABLE, nothing is half-written);
// Checkpoint does nothing; Backup writes an SQLite file of the whole database.
//
// Thread safety: every method may be called from several threads at once; one TraceStore
// owns one SQLite connection and serializes calls on an internal mutex, except ReadTrace,
// which runs on one of `read_connections` extra connections when there are any: the
// database is in WAL mode, so those reads run in parallel with each other and with a
// writer, and never wait for it. Several processes may open the same file; writers take
// the lock with BEGIN IMMEDIATE and wait up to `busy_timeout_ms`.
//
// Input floats: every key, action, progress, gripper and head-input value is checked before
// anything is written; a NaN or infinite value is INVALID_ARGUMENT, never stored.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "bank/types.h"
#include "common/status.h"

namespace traceflow::bank {

// SQLite's PRAGMA synchronous, for commits in WAL mode.
enum class Synchronous {
  kOff,     // no fsync: a power loss may corrupt the file (a process crash cannot)
  kNormal,  // fsync at checkpoints only: a power loss may lose the last commits, never corrupts
  kFull,    // fsync the WAL at every commit: a committed trace or round survives power loss
};

struct TraceStoreOptions {
  bool create_if_missing = true;  // create the file (and the schema) when absent
  bool read_only = false;         // open read-only; the file must exist at the latest schema
  int busy_timeout_ms = 5000;     // ms to wait for another writer's lock before UNAVAILABLE
  Synchronous synchronous = Synchronous::kFull;  // durability of commits; see the enum
  // Extra connections that serve ReadTrace, in [0, kMaxReadConnections]. WAL lets them read
  // in parallel with each other and with the writer, so that loading traces into the cache
  // does not queue behind one connection. 0: ReadTrace shares the store's one connection.
  int read_connections = 0;
};

inline constexpr int kMaxReadConnections = 64;

// Traces visible at every committed round: pass as `as_of_round`.
inline constexpr std::int64_t kLatestRound = std::numeric_limits<std::int64_t>::max();

// A count split by the outcome bit.
struct OutcomeCounts {
  std::int64_t success = 0;
  std::int64_t failure = 0;
};

// One committed round of a bank and the traces admitted in it (not cumulative).
struct RoundInfo {
  std::int64_t round = 0;
  std::int64_t created_unix_s = 0;  // commit time, seconds since the Unix epoch (UTC)
  OutcomeCounts traces;
};

// Size of a bank as seen at one round (cumulative over rounds <= as_of).
struct BankStats {
  OutcomeCounts traces;
  OutcomeCounts steps;
  OutcomeCounts anchors;  // every anchor_stride-th step: ceil(L / D) per trace
  std::int64_t truncated_episodes = 0;  // the bank's own recorded episodes known to be incomplete
};

// One row of the cheap trace listing: identity and size, no per-step data.
struct TraceSummary {
  std::int64_t trace_id = 0;
  std::int64_t task_id = 0;
  Outcome outcome = Outcome::kSuccess;
  Source source = Source::kTrain;
  std::int64_t round = 0;
  std::int64_t length = 0;
};

// Life cycle of a recorded rollout (SPEC §6). Only kAdmitted episodes ever become traces.
enum class EpisodeState : std::uint8_t {
  kRecording = 0,  // steps are streaming in; no terminal bit yet
  kLabeled = 1,    // the terminal bit is set; waiting for the next stack
  kAdmitted = 2,   // stacked into a round as a trace (trace_id)
  kRejected = 3,   // stacked under a rule that did not admit it; kept, never retrievable
};

// Returns "recording", "labeled", "admitted" or "rejected".
const char* EpisodeStateName(EpisodeState state);

// One recorded rollout, without its per-step data.
struct EpisodeInfo {
  std::int64_t episode_id = 0;
  std::string bank;
  std::string task;
  std::int64_t collected_round = 0;  // the round its session saw: it may enter round collected+1
  std::uint64_t session_id = 0;      // the session that recorded it (informational)
  EpisodeState state = EpisodeState::kRecording;
  std::optional<Outcome> outcome;    // set once labeled
  std::int64_t length = 0;           // steps recorded so far
  std::string metadata_json = "{}";
  std::optional<std::int64_t> decided_round;  // the round whose stack admitted or rejected it
  std::int64_t trace_id = 0;         // the admitted trace; 0 = none
  std::string reason;                // why it was rejected (rule, empty episode, ...)
  std::int64_t created_unix_s = 0;
  std::int64_t updated_unix_s = 0;   // last step or label: an old kRecording one is unfinished
  std::int64_t bank_row_id = 0;      // the store's internal id of the bank
  // Truncated: the recording is known to be incomplete (steps the robot executed never
  // reached the bank, or its end was never acknowledged). It keeps its label, is listed as
  // truncated, and no admission rule ever admits it (a stack rejects it with the reason).
  bool truncated = false;
  std::optional<std::int64_t> executed_steps;  // as the labeling client reported it
  std::string truncated_reason;
};

// What the labeling client knows about the episode's completeness (FinishEpisode).
struct EpisodeCompleteness {
  // Steps the robot executed in this episode; when set and different from the stored
  // length, the episode is truncated.
  std::optional<std::int64_t> executed_steps;
  bool truncated = false;        // the client knows the recording is incomplete
  std::string truncated_reason;  // why (shown by ListEpisodes); a default is written if empty
};

// An episode's steps (robot units), as recorded.
struct EpisodeData {
  EpisodeInfo info;
  std::vector<float> keys;         // length x key_dim
  std::vector<float> actions;      // length x action_dim
  std::vector<float> gripper;      // empty, or length values
  std::vector<float> head_inputs;  // empty, or length x head_input_dim
};

// Steps to append to an episode: n rows, arrays as in TraceData.
struct EpisodeSteps {
  std::int64_t first_step = 0;     // index of the first row; at most the episode's length (rows
                                   // already stored are skipped, never compared)
  std::int64_t count = 0;          // n >= 1
  std::vector<float> keys;         // n x key_dim unit vectors
  std::vector<float> actions;      // n x action_dim
  std::vector<float> gripper;      // empty, or n values (all-or-none over the episode)
  std::vector<float> head_inputs;  // empty, or n x head_input_dim
};

// Which episodes ListEpisodes returns.
struct EpisodeFilter {
  std::vector<EpisodeState> states;           // empty = every state
  std::optional<std::int64_t> collected_round;  // only those collected under this round
  // Paging in episode id order: skip `offset` matches, return at most `limit` (none = all).
  std::int64_t offset = 0;
  std::optional<std::int64_t> limit = std::nullopt;
};

// How many matching episodes share one (collected round, state, label, truncated).
struct EpisodeCount {
  std::int64_t collected_round = 0;
  EpisodeState state = EpisodeState::kRecording;
  std::optional<Outcome> outcome;  // none: no terminal bit yet
  bool truncated = false;
  std::int64_t count = 0;
};

// One page of ListEpisodesPage: the page, how many match in all, and (when asked) the
// matches grouped, ordered by (collected round, state, outcome with none first, truncated).
struct EpisodePage {
  std::vector<EpisodeInfo> episodes;
  std::int64_t total = 0;
  std::vector<EpisodeCount> counts;
};

// The decision of a stack about one episode.
struct EpisodeDecision {
  std::int64_t episode_id = 0;
  int trace_index = -1;  // index into the round's traces when admitted; -1 = rejected
  std::string reason;    // for rejections
};

// A committed round: its number and the new traces' ids in input order.
struct CommittedRound {
  std::int64_t round = 0;
  std::vector<std::int64_t> trace_ids;
};

// A registered retrieval head (SPEC §8).
struct HeadRecord {
  std::string fingerprint;           // SHA-256 of the weights file, 64 lowercase hex digits
  std::string metadata_json = "{}";  // architecture and training notes; a JSON object
  std::string path;                  // where the weights file lives; informational
};

// SQLite calls that failed in this process since it started, in every store (each one
// became the error Status of a store call; the server exports it as
// tracebank_store_errors_total). Thread-safe.
std::uint64_t StoreFailures();

class TraceStore {
 public:
  // Opens (or creates) the store at `path` and brings its schema up to date, one migration
  // per transaction. FAILED_PRECONDITION if the file's schema is newer than this code's;
  // NOT_FOUND if the file is absent and create_if_missing is false or read_only is true.
  // A `path` starting postgresql:// or postgres:// is a libpq URL: the database must exist
  // (the schema is created in it); UNAVAILABLE if it cannot be reached. Options there:
  // busy_timeout_ms is the wait for the write lock, synchronous kFull is
  // synchronous_commit = on (NORMAL and OFF: off), read_connections extra connections.
  static Result<std::unique_ptr<TraceStore>> Open(const std::string& path,
                                                  const TraceStoreOptions& options = {});

  // True for a store in PostgreSQL.
  bool IsPostgres() const;
  // The file path, or the URL without its password.
  const std::string& Location() const;

  // The schema version this code writes (PRAGMA user_version after Open).
  static int LatestSchemaVersion();

  ~TraceStore();
  TraceStore(const TraceStore&) = delete;
  TraceStore& operator=(const TraceStore&) = delete;

  // The file's schema version (== LatestSchemaVersion() once opened).
  Result<int> SchemaVersion() const;

  // ---- Banks -------------------------------------------------------------------------

  // Creates a bank and its round 0. ALREADY_EXISTS on a taken name; INVALID_ARGUMENT on a
  // bad name (1-128 chars of [A-Za-z0-9_.-], starting with a letter or digit), key_dim or
  // action_dim <= 0, anchor_stride < 1, head_input_dim < 0; NOT_FOUND if head_fingerprint
  // is set but not registered.
  Status CreateBank(const BankInfo& info);

  // The bank named `name`; NOT_FOUND if none.
  Result<BankInfo> GetBank(const std::string& name) const;

  // Every bank, ordered by name.
  Result<std::vector<BankInfo>> ListBanks() const;

  // Committed rounds of a bank in increasing order, with per-outcome trace counts.
  Result<std::vector<RoundInfo>> ListRounds(const std::string& bank) const;

  // Trace, step and anchor counts per outcome over rounds <= as_of_round.
  Result<BankStats> Stats(const std::string& bank, std::int64_t as_of_round = kLatestRound) const;

  // ---- Retrieval heads ---------------------------------------------------------------

  // Records a head. OK if the same record exists already; ALREADY_EXISTS if the fingerprint
  // is registered with another path or metadata; INVALID_ARGUMENT on a malformed
  // fingerprint or metadata that is not a JSON object.
  Status RegisterHead(const HeadRecord& head);

  // The head with this fingerprint; NOT_FOUND if none.
  Result<HeadRecord> GetHead(const std::string& fingerprint) const;

  // Binds a bank to a registered head. NOT_FOUND for an unknown bank or head;
  // FAILED_PRECONDITION if the bank holds traces under another head (re-keying is not
  // supported yet: keys of two heads must never mix).
  Status SetBankHead(const std::string& bank, const std::string& fingerprint);

  // ---- Writing traces ----------------------------------------------------------------

  // Imports training traces into round 0; returns their trace ids in input order.
  // Every trace of the batch is validated first (see ValidateTrace); if one is bad, nothing
  // is written. Then each trace commits in its own transaction, so a crash leaves every
  // trace fully present or absent and other writers can interleave between traces. Empty
  // progress becomes step/(L-1) (L = 1 gives 0). If a commit fails mid-batch, the error
  // says how many traces of the batch were committed (a prefix, in input order).
  // FAILED_PRECONDITION once round 1 exists (round 0 is the base of every snapshot), into a
  // fork (its round 0 is the parent's) and into a bank that has forks (they share round 0).
  Result<std::vector<std::int64_t>> ImportTraces(const std::string& bank,
                                                 const std::vector<TraceData>& traces);

  // Commits round r+1 (r = the bank's last round) holding `traces`, in one transaction:
  // after a crash the round is entirely present or absent. Returns the new round. Traces
  // are validated as for ImportTraces, and must carry their progress (already normalized).
  // An empty list commits an empty round.
  Result<std::int64_t> CommitRound(const std::string& bank, const std::vector<TraceData>& traces);

  // As CommitRound, and in the same transaction marks every decided episode admitted (with
  // its new trace id) or rejected: after a crash the bank is at round r or r+1 with every
  // decision, never between. FAILED_PRECONDITION if the bank's last round is not
  // `expected_last_round` (another stack won), or a decided episode is not labeled,
  // belongs to another bank, or was not collected under expected_last_round.
  Result<CommittedRound> CommitStackedRound(const std::string& bank, std::int64_t expected_last_round,
                                            const std::vector<TraceData>& traces,
                                            const std::vector<EpisodeDecision>& decisions);

  // OK when `trace` may be stored in `bank`: length >= 1; keys L x key_dim, finite, each of
  // unit L2 norm within 1e-3 (never normalized on write); actions L x action_dim, finite;
  // progress empty or L finite values in [0,1]; gripper empty or L finite values; head
  // inputs empty or L x head_input_dim finite values; task a non-empty name; metadata a
  // JSON object. INVALID_ARGUMENT otherwise, naming `index`, the task and the step.
  static Status ValidateTrace(const BankInfo& bank, const TraceData& trace, std::size_t index);

  // ---- Pinning and forking ------------------------------------------------------------

  // Pins the bank to a committed round (new sessions and stateless retrievals without a
  // round see it), or unpins it with nullopt. NOT_FOUND for an unknown bank or round.
  Status PinRound(const std::string& bank, std::optional<std::int64_t> round);

  // Creates bank `new_name` that shares the traces of `bank`'s rounds <= round (no copy)
  // and stacks its own rounds from round+1 on. The parent's later rounds stay invisible to
  // it. Same errors as CreateBank for the name; NOT_FOUND for an unknown bank or round.
  Status ForkBank(const std::string& bank, std::int64_t round, const std::string& new_name);

  // ---- Episodes (recorded rollouts) ---------------------------------------------------

  // Starts a pending episode of `task` collected under `collected_round` (a committed round
  // of the bank). Returns its id. Pending episodes are never retrievable.
  Result<std::int64_t> CreateEpisode(const std::string& bank, const std::string& task,
                                     std::int64_t collected_round, std::uint64_t session_id);

  // Deletes a pending episode that has no step (a session opened for a rollout that never
  // executed a row: a connection whose first request failed). Returns whether it was deleted;
  // an episode with steps, labeled or stacked is left alone (false). NOT_FOUND if absent.
  Result<bool> DiscardEmptyEpisode(std::int64_t episode_id);

  // Appends steps in one transaction and returns the episode's new length. Idempotent: a
  // range that is already stored (a retried call) writes nothing, and a range that overlaps
  // the stored end (a retry extended by newer steps) appends only its new rows.
  // FAILED_PRECONDITION if the episode is no longer recording or on a gap; INVALID_ARGUMENT on bad
  // shapes, non-unit keys, NaN/Inf, or gripper/head inputs present on some steps only.
  Result<std::int64_t> AppendEpisodeSteps(std::int64_t episode_id, const EpisodeSteps& steps);

  // Sets the terminal bit (and replaces the metadata when metadata_json is not empty).
  // Idempotent for the same bit. FAILED_PRECONDITION for an episode already stacked, or
  // labeled with the other bit unless `relabel`. `completeness` marks the episode truncated
  // when the client says so or reports executed_steps other than the stored length;
  // truncation is sticky (a later label never clears it). INVALID_ARGUMENT for a negative
  // executed_steps.
  Result<EpisodeInfo> FinishEpisode(std::int64_t episode_id, Outcome outcome, const std::string& metadata_json,
                                    bool relabel, const EpisodeCompleteness& completeness = {});

  // One episode's record; NOT_FOUND if absent.
  Result<EpisodeInfo> GetEpisode(std::int64_t episode_id) const;
  // An episode with its steps; DATA_LOSS if its stored steps are not whole.
  Result<EpisodeData> ReadEpisode(std::int64_t episode_id) const;
  // The bank's episodes matching `filter`, by id.
  Result<std::vector<EpisodeInfo>> ListEpisodes(const std::string& bank, const EpisodeFilter& filter = {}) const;
  // The same page with the number of matches and, when `with_counts`, their counts, from one
  // snapshot. INVALID_ARGUMENT for a negative offset or limit.
  Result<EpisodePage> ListEpisodesPage(const std::string& bank, const EpisodeFilter& filter, bool with_counts) const;

  // ---- Reading -----------------------------------------------------------------------

  // Calls fn once per anchor (steps 0, D, 2D, ... of each trace) of the traces with
  // round <= as_of_round, in increasing (trace_id, step) order, from one consistent
  // snapshot. `key` points at key_dim floats, aligned, valid only during the call. Stops at
  // the first non-OK Status of fn and returns it. fn must not call back into this
  // TraceStore (its mutex is held). NOT_FOUND if the bank or the round (other than
  // kLatestRound) does not exist; DATA_LOSS if a trace's anchors are not whole.
  Status ForEachAnchor(const std::string& bank, std::int64_t as_of_round,
                       const std::function<Status(Outcome, const float* key, const AnchorRef&)>& fn)
      const;

  // As ForEachAnchor, for the listed traces in the given order (e.g. those just imported),
  // from one snapshot. NOT_FOUND for an unknown id, before fn is called at all.
  Status ForEachAnchorOfTraces(
      const std::vector<std::int64_t>& trace_ids,
      const std::function<Status(Outcome, const float* key, const AnchorRef&)>& fn) const;

  // One trace with every step's key, action, progress, gripper and head input; NOT_FOUND
  // if absent; DATA_LOSS if its stored steps are not whole. With read_connections > 0 it
  // waits only for a free read connection, never for the store's mutex.
  Result<StoredTrace> ReadTrace(std::int64_t trace_id) const;
  // The same trace without its steps: task, round, outcome, source, length and metadata,
  // every array empty (ExportTraces' metadata_only). NOT_FOUND if absent.
  Result<StoredTrace> ReadTraceHeader(std::int64_t trace_id) const;

  // Traces with round <= as_of_round, ordered by trace id; no per-step data is read.
  Result<std::vector<TraceSummary>> ListTraces(const std::string& bank,
                                               std::int64_t as_of_round = kLatestRound) const;

  // The id of task `name`; NOT_FOUND if no trace ever used it. Task ids are global to the
  // file (shared by every bank), so forks and banks of one robot agree on them.
  Result<std::int64_t> TaskId(const std::string& name) const;

  // The name of task `task_id`; NOT_FOUND if none.
  Result<std::string> TaskName(std::int64_t task_id) const;

  // ---- Maintenance -------------------------------------------------------------------

  // OK when PRAGMA integrity_check says "ok", no foreign key is dangling, and every trace
  // holds exactly steps 0..L-1 with blobs of the bank's sizes; DATA_LOSS naming the first
  // problems otherwise.
  Status IntegrityCheck() const;

  // Writes a consistent copy of the whole database to `path` with SQLite's online backup
  // (readers and writers of this store wait only for the copy's steps). The copy is
  // written next to `path` and renamed over it once complete. ALREADY_EXISTS if `path`
  // exists; UNAVAILABLE on I/O errors. Returns the bytes written.
  Result<std::int64_t> Backup(const std::string& path) const;

  // Copies the WAL into the database file and truncates the WAL to zero bytes.
  // UNAVAILABLE if a reader kept the checkpoint from completing. Nothing on PostgreSQL.
  Status Checkpoint();

  // ---- Moving between stores and replicas ------------------------------------------------

  // Copies every row of this store (heads, banks, rounds, tasks, traces and steps,
  // episodes and their steps) into `dest`, ids and timestamps kept, from one snapshot of
  // this store and in one transaction of dest (all or nothing). dest must be empty
  // (FAILED_PRECONDITION otherwise). Works between any two engines. Returns rows copied.
  Result<std::int64_t> CopyTo(TraceStore& dest) const;

  // A digest of everything the store holds (SHA-256 over every row of every table in key
  // order, values normalized across engines: integers, floats as stored, text, blob
  // bytes). Two stores with equal digests hold the same banks, traces and episodes.
  Result<std::string> ContentDigest() const;

  // What a server replica checks to see that another one changed a bank.
  struct BankVersion {
    std::string name;
    std::int64_t last_round = 0;
    std::optional<std::int64_t> pinned_round;
    std::int64_t own_traces = 0;     // traces stored in this bank itself (not its lineage)
    std::int64_t max_trace_id = 0;   // 0 when none
    std::string head_fingerprint;
  };
  // One row per bank, ordered by name, from one snapshot.
  Result<std::vector<BankVersion>> BankVersions() const;

  // PostgreSQL: the URL as given (for a replica's change listener); empty for SQLite.
  const std::string& PostgresUrl() const;

 private:
  struct Impl;
  explicit TraceStore(std::unique_ptr<Impl> impl);
  static Result<std::unique_ptr<TraceStore>> OpenPostgres(const std::string& url, const TraceStoreOptions& options);
  std::unique_ptr<Impl> impl_;
};

// Returns "off", "normal" or "full".
const char* SynchronousName(Synchronous s);

}  // namespace traceflow::bank
