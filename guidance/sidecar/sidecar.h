// Sidecar: the experience path inside the policy process (SPEC §10, docs/sidecar.md). It
// owns a TraceBank client and one retrieval session per episode. Once per policy query it
// retrieves success and failure windows (one call, deadline 20 ms by default), maps them
// into the policy's normalized action coordinates with the policy's own action map (the
// config's action transforms, relative to the query's state, then its Normalizer), pads
// them to the model's d, builds a GuidanceField and runs the EulerSampler around the
// policy's velocity function.
//
// Degradation: if the bank is slow, down, answers with an error or with a reply that does
// not fit what was sent, the query runs unguided (the base policy alone), the miss is
// counted by reason, and the retrieval part returns within its deadline plus 1 ms
// (docs/sidecar.md, "Timing"): the control loop is never blocked by the bank. Only a failure of the sampler itself (NaN noise, a failing velocity
// function) makes Query return an error.
//
// Thread safety: a Sidecar serves one policy thread (it owns one socket and scratch
// buffers); run one Sidecar per thread.
#pragma once

#include <array>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "client/trace_bank_client.h"
#include "common/status.h"
#include "guidance/euler_sampler.h"
#include "guidance/guidance_config.h"
#include "guidance/guidance_field.h"
#include "guidance/normalizer.h"
#include "guidance/sidecar/sidecar_config.h"

namespace traceflow::sidecar {

// Why a query ran unguided. The first two are not misses: nothing was wrong with the bank.
enum class UnguidedReason : int {
  kNone = 0,      // guided
  kDisabled,      // k_pos = k_neg = 0: no retrieval asked for
  kNoWindows,     // the bank answered with no window at all
  kDeadline,      // no reply within the deadline (the server is connected but slow)
  kUnavailable,   // no connection to the bank (down, unreachable, handshake failing)
  kBankError,     // the bank answered with an error status
  kSessionLost,   // the bank no longer knows the session (expired, server restarted): reopened next query
  kBadReply,      // the reply did not fit the request or the chunk (docs/sidecar.md, "Reply checks")
  kInvalidInput,  // the caller's input failed the key check (docs/sidecar.md, "Key checks")
};
inline constexpr int kUnguidedReasonCount = 9;

// "none", "disabled", "no_windows", "deadline", "unavailable", "bank_error", "session_lost",
// "bad_reply", "invalid_input".
std::string_view UnguidedReasonName(UnguidedReason reason);
// True for the reasons that count as a miss of the bank: deadline, unavailable, bank_error,
// session_lost, bad_reply. (Disabled, no_windows and invalid_input are not the bank's fault.)
bool IsMiss(UnguidedReason reason);

// What the robot side knows at one query.
struct QueryInput {
  const float* token = nullptr;  // a unit retrieval key made by the bank's head, or
  std::size_t token_size = 0;
  const float* head_input = nullptr;  // the head's raw input (the bank applies the head)
  std::size_t head_input_size = 0;
  int n_exec = 0;  // actions executed since the previous query (>= 0)
  // What the robot really executed of the previous chunk (n_exec × d_robot, robot units),
  // e.g. after safety clipping; nullptr = the previous chunk's first n_exec rows.
  const float* executed_actions = nullptr;
  // The robot's current state, in its own convention as the policy's observation carries it
  // (guidance/action_transform.h). Required when the config's action_transforms have a delta
  // step: this query's windows are mapped with it, and its chunk's rows are recorded back to
  // absolute robot units with it. Checked finite wherever given; unused by a chain without a
  // delta step.
  const float* state = nullptr;
  std::size_t state_size = 0;
};

// Diagnostics of one query.
struct QueryDiagnostics {
  bool guided = false;
  UnguidedReason reason = UnguidedReason::kNone;
  Status retrieval_status;                         // OK, or why retrieval failed
  std::chrono::microseconds retrieval_latency{0};  // wall time of the bank calls of this query
  std::chrono::microseconds total_latency{0};      // wall time of the whole query (sampler included)
  std::uint64_t server_compute_us = 0;             // the engine's own time, as reported
  int success_count = 0;                           // windows used, per outcome
  int failure_count = 0;
  std::optional<float> progress_estimate;   // p_session from the bank
  std::vector<float> success_progress;      // stored progress at each success window's start
  std::int64_t round = -1;                  // newest round the bank saw, -1 if no reply
  int n_exec_sent = 0;                      // n_exec in the request (misses accumulate)
  std::vector<float> token;                 // the query token the bank used (for recording)
  std::vector<guidance::StepRecord> steps;  // one record per Euler step
};

// The retrieval half of a query, for runtimes that keep their own Euler loop (Python
// frameworks, docs/python.md): the windows in the policy's normalized coordinates, padded to
// d, with their prior log-weights (SPEC §2: success log softmax(temperature · a), failure
// uniform log(1/K−)). Empty (count 0) when the query is unguided.
struct RetrievalResult {
  QueryDiagnostics diagnostics;             // as Query fills it, except steps and total_latency
  std::vector<float> success_windows;       // success_count × H × d
  std::vector<float> success_similarities;  // success_count cosine similarities a_i
  std::vector<float> success_log_weights;   // success_count
  std::vector<float> failure_windows;       // failure_count × H × d
  std::vector<float> failure_log_weights;   // failure_count
};

// The largest key (token or head input) a query may carry, in floats: a bank's key_dim is at
// most this (server/service.cc). Larger keys are refused before any conversion or I/O.
inline constexpr std::size_t kMaxKeyFloats = std::size_t{1} << 20;
// How far a token's L2 norm may be from 1 (the bank's own tolerance, bank/trace_bank_impl.cc).
inline constexpr double kTokenNormTolerance = 1e-3;

// Counters since the sidecar was created.
struct SidecarCounters {
  std::uint64_t queries = 0;
  std::uint64_t guided = 0;
  std::array<std::uint64_t, kUnguidedReasonCount> unguided{};  // by UnguidedReason (index 0 unused)
  std::uint64_t sessions_opened = 0;
  std::uint64_t sessions_moved = 0;  // sessions reopened on another replica after the client's failover
  std::chrono::microseconds max_retrieval_latency{0};
  std::uint64_t steps_recorded = 0;        // steps the bank has confirmed
  std::uint64_t record_failures = 0;       // RecordSteps calls that failed (steps kept for the next),
                                           // and final flushes the open circuit breaker skipped
  std::uint64_t episodes_abandoned = 0;    // recordings given up (buffer full, input kind changed)
  std::uint64_t bad_replies = 0;           // replies of any call that did not fit what was sent
                                           // (docs/sidecar.md, "Reply checks"): bank errors
  std::uint64_t breaker_trips = 0;         // times the circuit breaker opened (SidecarConfig::breaker)
  std::uint64_t breaker_skips = 0;         // queries that skipped the bank while it was open
                                           // (counted `unavailable` too)

  // Queries that ran unguided because of the bank (IsMiss reasons).
  std::uint64_t misses() const;
  std::uint64_t count(UnguidedReason reason) const { return unguided[static_cast<int>(reason)]; }
};

class Sidecar {
 public:
  // Validates `config`, builds the normalizer over d_robot columns and the sampler, and
  // creates the client (connecting in the background: an absent bank is not an error).
  static Result<Sidecar> Create(SidecarConfig config);

  // Starts an episode: closes a session still open, then opens one for `task` (empty: the
  // config's task) within session_deadline. On failure the error is returned and the
  // sidecar stays usable: the next query tries to open the session inside its own budget.
  // With `open_session` false nothing waits on the bank longer than `deadline`: an episode
  // still open is ended within it (EndEpisode's budget), steps an earlier EndEpisode could
  // not flush are dropped, and the episode's first query opens the session inside its own
  // deadline (and runs unguided if it cannot), so a runtime that begins episodes inside a
  // query keeps that query's budget (docs/sidecar.md, "Timing").
  Status BeginEpisode(std::string_view task = {}, bool open_session = true);
  // Ends the episode: records the last chunk's executed steps (`final_n_exec` rows of it, or
  // `executed_actions`), flushes what is still buffered and closes the session, each within
  // session_deadline. The session is forgotten whatever the answer (it would expire on the
  // server after its idle TTL anyway); the episode stays pending on the bank until labeled.
  // Returns the first error (a flush that failed means steps are missing from the episode).
  // Unusable input (final_n_exec < 0, NaN/Inf in executed_actions) is INVALID_ARGUMENT and
  // changes nothing, as for Retrieve: the episode stays open.
  // `budget` (when set, and shorter than session_deadline) bounds the whole call instead: a
  // runtime that ends an episode inside a query (a request that begins the next one) passes
  // the query deadline, so the query keeps it; steps that could not be flushed in time are
  // reported in the error and the episode is incomplete (its label marks it truncated).
  Status EndEpisode(int final_n_exec = 0, const float* executed_actions = nullptr,
                    std::optional<std::chrono::milliseconds> budget = std::nullopt);

  // Labels the last episode with its terminal bit (FinishEpisode, within session_deadline).
  // Any other process may do the same by episode id. FAILED_PRECONDITION if none was
  // recorded or its recording was abandoned (the episode is incomplete: never stack it).
  Status LabelEpisode(bool success, std::string_view metadata_json = {});

  // The pending episode being (or last) recorded; 0 when none.
  std::int64_t episode_id() const { return episode_id_; }
  // Steps of the current episode confirmed by the bank, and buffered ones not yet sent.
  std::int64_t recorded_steps() const { return recorded_steps_; }
  std::size_t buffered_steps() const { return buffered_steps_; }

  // One policy query: retrieve, normalize, guide, sample. Writes the chunk A_0 (H×d, the
  // policy's normalized coordinates, as the sampler produces it) to `chunk` and fills
  // `diagnostics` if non-null. `noise` is A_1 (H×d). Retrieval failures never make this
  // fail: the chunk is then the base policy's. A key that fails the key check (CheckInput)
  // is not sent either: the query runs unguided (invalid_input, not a miss) and its chunk's
  // rows are recorded under the episode's last good key (docs/sidecar.md, "Key checks").
  // Errors: INVALID_ARGUMENT for NaN/Inf noise or velocity, or the velocity function's own error;
  // INVALID_ARGUMENT for a state the action map needs and did not get (missing, short, NaN/Inf),
  // before anything is counted, sent or recorded (the policy's own chunk needs it as well).
  Status Query(const QueryInput& input, const guidance::VelocityFn& velocity, const float* noise,
               float* chunk, QueryDiagnostics* diagnostics = nullptr);

  // The query split in two, for a caller that integrates the chunk itself. Retrieve does
  // everything Query does before sampling, through the same code (n_exec reported, the
  // previous chunk's executed rows recorded, retrieval and recording within the deadline,
  // counters); an unguided query is OK with its reason in the diagnostics. Unusable input
  // (CheckInput) is INVALID_ARGUMENT and changes nothing: nothing counted, sent or recorded.
  Status Retrieve(const QueryInput& input, RetrievalResult* out);
  // The check every query's input passes before anything is sent or recorded (docs/sidecar.md,
  // "Key checks"): n_exec >= 0; exactly one of a token and a head input; its size (at most
  // kMaxKeyFloats; once a session has told the bank's sizes, the bank's key_dim for a token,
  // its head's full input or, in a session, one state of a T-input head); finite; not all
  // zero; a token of unit norm (|‖z‖ − 1| <= kTokenNormTolerance) naming the bank's head
  // fingerprint; a head input only to a bank whose head is loaded; executed_actions finite;
  // the state (ActionTransform::CheckState): present when the action map has a delta step,
  // finite. INVALID_ARGUMENT naming the field. Reads no socket.
  Status CheckInput(const QueryInput& input) const;
  // The size part of the key check alone, for a binding that refuses an oversized array
  // before it converts it.
  Status CheckKeySize(bool token, std::size_t size) const;
  // Hands back the chunk (H×d, normalized) the caller produced for the last Retrieve: its
  // first n_exec rows are the steps the next query records, as Query does with its own
  // chunk. A Retrieve left without one makes the next query's executed steps unknown (the
  // recording is then abandoned, as after a failed sample). INVALID_ARGUMENT for NaN/Inf
  // (nothing kept); FAILED_PRECONDITION when no Retrieve awaits a chunk (none since the
  // last chunk or episode boundary, or its input was unusable).
  Status CommitChunk(const float* chunk);

  const SidecarCounters& counters() const { return counters_; }
  // The open session's id, 0 when none.
  std::uint64_t session_id() const { return session_id_; }
  // The windows of the last query, normalized and padded (count × H × d); empty when the
  // last query did not get windows.
  const std::vector<float>& last_success_windows() const { return success_windows_; }
  const std::vector<float>& last_failure_windows() const { return failure_windows_; }
  const SidecarConfig& config() const { return config_; }
  const guidance::Normalizer& normalizer() const { return normalizer_; }
  // The action transforms before the normalizer (the identity without config.action_transforms).
  const guidance::ActionTransform& action_transform() const { return transform_; }

 private:
  Sidecar(SidecarConfig config, client::TraceBankClient client, guidance::Normalizer normalizer,
          guidance::ActionTransform transform, guidance::EulerSampler sampler);

  // Opens a session within `deadline`.
  Status OpenSession(std::chrono::milliseconds deadline);
  // Retrieves and fills the window buffers; returns the reason when it cannot guide.
  UnguidedReason Retrieve(const QueryInput& input, std::chrono::steady_clock::time_point end,
                          QueryDiagnostics* diag);
  // The part of a query before sampling, shared by Query and the public Retrieve: resets and
  // fills `diag`, retrieves, builds the field into `field` when guided, counts, flushes the
  // recording within `end` and keeps this query's key for the chunk CommitChunk takes.
  UnguidedReason RetrieveForQuery(const QueryInput& input, std::chrono::steady_clock::time_point end,
                                  QueryDiagnostics* diag, std::optional<guidance::GuidanceField>* field);
  // Circuit breaker. BankSkipped: true while the breaker is open and no probe has found the
  // connection up (rate-limited; `force` probes now). NoteBankCall: after each bank call;
  // `counts_deadline`: whether a DEADLINE_EXCEEDED counts toward breaker_deadline_misses.
  bool BankSkipped(bool force = false);
  void NoteBankCall(const Status& result, bool counts_deadline);
  Status SkippedStatus() const;
  // Whether this request carries a report (SidecarConfig::report_interval); when it does,
  // the next is scheduled. FillReport writes the breaker's state and the counters.
  bool ReportDue();
  void FillReport(traceflow::v1::ClientReport* report) const;
  // Decodes one outcome's windows into `out` (count × H × d, normalized, padded).
  Status DecodeWindows(const traceflow::v1::WindowSet& set, bool success, std::vector<float>* out,
                       std::vector<float>* similarities, int* count);

  SidecarConfig config_;
  client::TraceBankClient client_;
  guidance::Normalizer normalizer_;
  guidance::ActionTransform transform_;
  guidance::EulerSampler sampler_;
  std::vector<float> query_state_;  // this query's state (QueryInput::state), for its windows and chunk
  std::string episode_task_;
  std::uint64_t session_id_ = 0;
  int session_failovers_ = 0;  // the client's failovers() when the session was opened
  int pending_n_exec_ = 0;  // executed actions not yet reported to the bank (misses accumulate)
  bool breaker_open_ = false;
  bool breaker_half_open_ = false;  // the probe found the connection up; the next call decides
  int deadline_streak_ = 0;         // consecutive query deadline misses
  std::chrono::milliseconds breaker_interval_{0};
  std::chrono::steady_clock::time_point next_probe_{};
  std::string client_id_;                              // the reports' client_id
  std::chrono::steady_clock::time_point next_report_{};  // the first request reports
  SidecarCounters counters_;
  // Per-query buffers, reused.
  std::vector<float> success_windows_;
  std::vector<float> success_similarities_;
  std::vector<float> failure_windows_;
  traceflow::v1::RetrieveRequest request_;

  // Recording (SPEC §10). The previous query's chunk and key; its first n_exec rows are the
  // steps reported at the next query.
  bool Recording() const { return config_.record && config_.use_session; }
  // Appends n executed steps of the previous chunk to the buffer.
  void BufferExecuted(int n, const float* executed_actions);
  // The key check without n_exec and executed_actions.
  Status CheckKey(const QueryInput& input) const;
  // Picks the key the chunk of this query is recorded under (docs/sidecar.md, "Key checks"):
  // its own, the episode's last good key when the sidecar or the bank refused it, or none
  // yet (the rows wait for the next good key).
  void KeepChunkKey(const QueryInput& input, bool key_ok, const QueryDiagnostics& diag);
  // Sends the buffered steps if an episode exists and time remains before `end`.
  Status FlushRecording(std::chrono::steady_clock::time_point end);
  void ResetRecording();
  void AbandonRecording();
  // Steps keyed the same way (tokens with one fingerprint, or raw head inputs), in order.
  struct RecordSegment {
    bool is_token = true;
    std::string fingerprint;    // tokens only
    std::size_t steps = 0;
    std::vector<float> actions;  // steps × d_robot, robot units
    std::vector<float> keys;     // steps × (token or head-input size)
    std::vector<float> gripper;  // steps values when gripper_column >= 0, else empty
    // The key of these rows was refused and the episode had no good key yet: they wait for
    // the next good key (keys then replaced). `keys` holds their own key when the bank refused
    // it (recorded as is if none comes), and is empty when the sidecar did.
    bool deferred = false;
  };
  // Whether the bank would take these keys, by the sizes and head OpenSession told (true
  // while none is known: the bank judges).
  bool KeysFit(const RecordSegment& seg) const;
  std::int64_t episode_id_ = 0;
  std::int64_t episode_round_ = -1;     // the round the episode's first session saw
  std::int64_t session_round_ = -1;     // the round the open session sees; -1 when none
  std::string bank_fingerprint_;        // the bank's head, from OpenSession
  std::uint32_t bank_head_input_dim_ = 0;  // its full input's floats (0: no head loaded), from OpenSession
  std::uint32_t bank_key_dim_ = 0;         // its token size (0: a server that does not say)
  std::uint32_t bank_head_state_dim_ = 0;  // one state of its T-input head (0: none or S input)
  bool bank_known_ = false;                // an OpenSession has answered: the key check is complete
  bool key_refused_ = false;               // the bank refused this query's key (INVALID_ARGUMENT, FAILED_PRECONDITION)
  std::int64_t recorded_steps_ = 0;
  bool recording_abandoned_ = false;
  std::vector<float> last_chunk_;       // H × d, normalized; empty: the next steps cannot be keyed
  std::vector<float> last_state_;       // the state of the query that produced last_chunk_
  std::vector<float> last_key_;         // the previous query's token or head input
  bool last_query_unusable_ = false;    // the previous query left no chunk to record from
  bool awaiting_chunk_ = false;         // a usable query's key is kept; CommitChunk takes its chunk
  bool last_key_is_token_ = true;
  std::string last_key_fingerprint_;
  bool last_key_deferred_ = false;      // last_key_ is not a good key: the rows wait (RecordSegment::deferred)
  // The episode's last key that passed the check and that the bank did not refuse.
  std::vector<float> good_key_;
  bool good_key_is_token_ = true;
  std::string good_key_fingerprint_;
  std::size_t buffered_steps_ = 0;
  std::vector<RecordSegment> segments_;
};

}  // namespace traceflow::sidecar
