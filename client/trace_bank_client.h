// TraceBankClient: typed calls to a tracebank-server over ZeroMQ (SPEC §9,
// docs/client.md). One DEALER socket sends each request as one frame, a serialized
// traceflow.v1.RequestEnvelope; replies are matched by request id and stale ones dropped.
//
// Every call has a deadline: it is sent in the envelope and enforced here with zmq_poll
// woken by a timerfd at the exact instant, so a call returns within its deadline plus the
// time its thread takes to be scheduled again (docs/client.md, "Deadlines": within 1 ms,
// measured) whatever the server does. A server that stays connected but answers late keeps
// its socket (its late reply is dropped by request id); one judged gone (no connection, a
// disconnect during the attempt, no answer to heartbeats) has its socket closed with
// linger 0 and rebuilt, which drops anything queued for it. Idempotent calls are retried
// inside the same deadline (Lazy Pirate); calls with side effects are never retried.
// Typed calls check each reply against its request (client/reply_checks.h) before
// returning it.
//
// Thread safety: a client owns one ZeroMQ socket and is NOT thread-safe. Use one client per
// thread (each is cheap: one socket and one I/O thread), or guard a shared one with a mutex.
// No method throws; errors are Status values with gRPC's codes.
#pragma once

#include <chrono>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "common/status.h"
#include "traceflow/v1/envelope.pb.h"
#include "traceflow/v1/tracebank.pb.h"

namespace traceflow::client {

// CurveZMQ keys of a client, each a 40-character Z85 string.
struct CurveClientKeys {
  std::string server_public_key;  // the server's long-term public key
  std::string client_public_key;  // this client's public key
  std::string client_secret_key;  // this client's secret key (keep the file mode 0600)
};

// Reads one Z85 key from `path`. The file holds either the bare 40-character key
// (surrounding whitespace ignored) or a ZeroMQ certificate (zcert format) with a line
// `public-key = "..."` or `secret-key = "..."`; `field` names the line to use there
// ("public-key" or "secret-key"). INVALID_ARGUMENT if the key is not valid Z85 of 32 bytes,
// NOT_FOUND if the file cannot be read or lacks the field.
Result<std::string> ReadZ85Key(const std::string& path, std::string_view field);

// Loads a client's Curve keys. `client_public_path` may be empty: the public key is then
// derived from the secret key (zmq_curve_public). A zcert secret file holds both keys and
// may be passed as `client_secret_path` alone.
Result<CurveClientKeys> LoadCurveClientKeys(const std::string& server_public_path,
                                            const std::string& client_secret_path,
                                            const std::string& client_public_path = "");

struct ClientOptions {
  // The server's address (ZeroMQ syntax). It may list replicas, comma-separated
  // ("tcp://a:5555,tcp://b:5555"): Create moves all but the first into `endpoints`, so every
  // configuration that names one endpoint (sidecar, policy servers, bridge, Python) takes a
  // list the same way.
  std::string endpoint = "tcp://127.0.0.1:5555";
  // Further replicas of the same store (servers on one PostgreSQL database, docs/operations.md
  // "A fleet on PostgreSQL"). When the current server is judged gone (no connection, or the
  // connection was lost, in an attempt that got no reply) the client moves to the next one,
  // in the order endpoint, endpoints[0], endpoints[1], ... and round again: a retry of an
  // idempotent call goes there at once, any other call fails UNAVAILABLE and the next call
  // goes there. A session lives on one server: on another one it is NOT_FOUND and is
  // reopened (the sidecar resumes its episode, OpenSessionRequest.resume_episode_id).
  std::vector<std::string> endpoints;
  std::chrono::milliseconds deadline{1000};          // default budget of a call, all attempts included
  int retries = 2;                                   // extra attempts after a timeout (idempotent calls only)
  std::optional<CurveClientKeys> curve;              // none: no encryption (loopback default of the server)
  std::chrono::milliseconds reconnect_interval{10};  // libzmq's reconnect interval while the server is down
  // ZMTP heartbeat: a PING this often; a connection silent for 4 intervals is dropped (the
  // server is judged gone, and the next timed-out call rebuilds its socket). 0: none.
  std::chrono::milliseconds heartbeat_interval{250};
};

// Per-call overrides of ClientOptions.
struct CallOptions {
  std::optional<std::chrono::milliseconds> deadline;  // budget of this call, all attempts included
  std::optional<int> retries;                         // ignored by calls that are never retried
};

// What happened during the last call, for diagnostics and tests.
struct CallInfo {
  std::string method;                    // full method name
  std::uint64_t request_id = 0;          // id of the last attempt
  int attempts = 0;                      // requests sent (1 + retries used)
  int stale_replies = 0;                 // replies dropped because their id belonged to an older request
  int sockets_rebuilt = 0;               // sockets closed after a timeout during this call
  std::chrono::microseconds elapsed{0};  // wall time of the whole call
  std::uint64_t server_time_us = 0;      // the server's own time for the answered attempt
  bool reply_rejected = false;           // a typed call's reply came but did not fit its request
                                         // (client/reply_checks.h): the call returned INTERNAL
};

class TraceBankClient {
 public:
  // The endpoint calls go to now (endpoint, or one of endpoints after a failover).
  const std::string& current_endpoint() const;
  // How many times the client moved to another endpoint.
  int failovers() const;

  // Validates the options (non-empty endpoint, deadline > 0, retries >= 0, Curve keys of
  // 40 Z85 characters) and connects (in the background: an absent server is not an error
  // here). INVALID_ARGUMENT for a malformed endpoint or option.
  static Result<TraceBankClient> Create(ClientOptions options);

  TraceBankClient(TraceBankClient&&) noexcept;
  TraceBankClient& operator=(TraceBankClient&&) noexcept;
  ~TraceBankClient();

  // Liveness. Idempotent: retried.
  Result<v1::HealthReply> Health(const CallOptions& call = {});
  // Banks and counts. Idempotent: retried.
  Result<v1::GetInfoReply> GetInfo(const v1::GetInfoRequest& request, const CallOptions& call = {});
  // Request counters and latency percentiles. Idempotent: retried.
  Result<v1::GetStatsReply> GetStats(const CallOptions& call = {});
  // Creates a bank (admin). Not retried: a lost reply may hide a created bank.
  Result<v1::CreateBankReply> CreateBank(const v1::CreateBankRequest& request, const CallOptions& call = {});
  // Imports traces (admin). Not retried: a retry could import the traces twice.
  Result<v1::ImportTracesReply> ImportTraces(const v1::ImportTracesRequest& request,
                                             const CallOptions& call = {});
  // Opens a session. Not retried: a retry would open a second session.
  Result<v1::OpenSessionReply> OpenSession(const v1::OpenSessionRequest& request,
                                           const CallOptions& call = {});
  // Closes a session. Retried; NOT_FOUND on a retry counts as success (the lost attempt
  // most likely closed it; an unknown session ends in the same state).
  Status CloseSession(std::uint64_t session_id, const CallOptions& call = {});
  // One query. Retried only when stateless (session_id == 0): a session's Retrieve
  // advances its cursors by n_exec, so repeating it is not idempotent.
  Result<v1::RetrieveReply> Retrieve(const v1::RetrieveRequest& request, const CallOptions& call = {});

  // Appends steps to a pending episode. Retried: the server ignores a repeated first_step.
  Result<v1::RecordStepsReply> RecordSteps(const v1::RecordStepsRequest& request, const CallOptions& call = {});
  // Labels an episode. Retried: labeling twice with the same bit is a no-op.
  Result<v1::FinishEpisodeReply> FinishEpisode(const v1::FinishEpisodeRequest& request,
                                               const CallOptions& call = {});
  // Lists episodes. Idempotent: retried.
  Result<v1::ListEpisodesReply> ListEpisodes(const v1::ListEpisodesRequest& request, const CallOptions& call = {});
  // One episode, with its steps when asked. Idempotent: retried.
  Result<v1::GetEpisodeReply> GetEpisode(const v1::GetEpisodeRequest& request, const CallOptions& call = {});
  // Stacks a round (admin). Retried only as a dry run; pass expected_round to make a real
  // stack safe to repeat by hand.
  Result<v1::StackRoundReply> StackRound(const v1::StackRoundRequest& request, const CallOptions& call = {});
  // Pins or unpins a round (admin). Idempotent: retried.
  Result<v1::PinRoundReply> PinRound(const v1::PinRoundRequest& request, const CallOptions& call = {});
  // Forks a bank (admin). Not retried: a lost reply may hide a created fork.
  Result<v1::ForkBankReply> ForkBank(const v1::ForkBankRequest& request, const CallOptions& call = {});
  // Reads whole traces. Idempotent: retried.
  Result<v1::ExportTracesReply> ExportTraces(const v1::ExportTracesRequest& request, const CallOptions& call = {});
  // Online backup to a file on the server (admin). Not retried (the file then exists).
  Result<v1::BackupReply> Backup(const v1::BackupRequest& request, const CallOptions& call = {});
  // Integrity and invariants (admin). Idempotent: retried.
  Result<v1::VerifyReply> Verify(const CallOptions& call = {});

  // Sends `payload` as method `method` ("traceflow.v1.TraceBank/Health") and returns the
  // reply payload. `idempotent` enables retries. Errors: the server's status (code and
  // message) when it answered with one; DEADLINE_EXCEEDED when connected but no reply
  // came in time; UNAVAILABLE when no connection to the server stood during the call;
  // UNAUTHENTICATED when the Curve handshake was rejected; INTERNAL on an unparseable reply
  // (and, from the typed calls, on a reply that does not fit its request).
  // Messages name the method, the endpoint and the deadline.
  Result<std::string> Call(std::string_view method, const std::string& payload, bool idempotent,
                           const CallOptions& call = {});

  // Whether a connection to the server stands now (a ZMTP handshake completed, no
  // disconnect since). Never waits on the network: it reads the socket's pending connection
  // events. A socket that a failed call left to be rebuilt is rebuilt here (libzmq then
  // connects in the background, every reconnect_interval), so that a later ConnectionUp sees
  // a server that came back. For callers that skip calls while the server is down (the
  // sidecar's circuit breaker, docs/sidecar.md). False after a rejected Curve handshake.
  bool ConnectionUp();

  // Diagnostics of the last call (valid after any call, failed or not).
  const CallInfo& last_call() const;
  const ClientOptions& options() const;

 private:
  struct Impl;
  explicit TraceBankClient(std::unique_ptr<Impl> impl);
  // Serializes `request`, calls `method`, parses the reply and checks it against the request.
  template <typename Reply, typename Request>
  Result<Reply> TypedCall(std::string_view method, const Request& request, bool idempotent, const CallOptions& call);
  std::unique_ptr<Impl> impl_;
};

// "traceflow.v1.TraceBank/<method>".
std::string FullMethodName(std::string_view method);

}  // namespace traceflow::client
