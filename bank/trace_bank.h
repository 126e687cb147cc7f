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
};

struct RetrieveResult {
  SessionRetrieval windows;      // success / failure windows (robot units) and p_session
  std::vector<float> token;      // the query token z_q that was used
  std::int64_t round = 0;        // the newest round that was visible
  std::int32_t action_dim = 0;   // floats per action in every window
  std::int32_t horizon = 0;      // actions per window
  std::int64_t compute_us = 0;   // engine time of this request, microseconds
};

// An open retrieval session: one rollout of one task.
struct SessionInfo {
  std::uint64_t session_id = 0;
  std::string bank;
  std::string task;
  std::int64_t as_of_round = 0;  // the rounds this rollout sees: those committed before it began
  std::int64_t queries = 0;
  std::size_t tracked_traces = 0;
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

  // Opens a session for one rollout of `task` in `bank`; it sees the rounds committed now.
  Result<SessionInfo> OpenSession(const std::string& bank, const std::string& task);
  // Closes a session (its cursors are dropped); NOT_FOUND if unknown or expired.
  Status CloseSession(std::uint64_t session_id);
  // The session's state; NOT_FOUND if unknown or expired.
  Result<SessionInfo> GetSession(std::uint64_t session_id) const;
  // Sessions open now (expired ones are swept first).
  std::size_t SessionCount();

  // One query: resolves the token, advances the session's cursors, runs the Similarity
  // Gate and returns the windows (SPEC §4–5). INVALID_ARGUMENT on a bad token or input;
  // NOT_FOUND for an unknown bank or session; FAILED_PRECONDITION on a fingerprint
  // mismatch, a raw input without a loaded head, or a session of another bank.
  Result<RetrieveResult> Retrieve(const RetrieveRequest& request);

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
