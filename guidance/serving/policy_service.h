// PolicyService: the request handling of the policy server (SPEC §11, docs/policy-server.md),
// without sockets. It owns a ServedPolicy and, per client connection, the episode state and
// the Sidecars (SPEC §10) that retrieve, guide and record. The WebSocket transport
// (policy_server.h) feeds it one decoded request at a time.
//
// A request is the observation map plus optional traceflow/* keys; the reply is openpi's
// (`actions` H × d_robot in robot units, `policy_timing`, `server_timing`) plus a
// `traceflow` map. A failing request returns an error (the transport sends it as a text
// frame and closes the connection, openpi's behaviour).
//
// Thread safety: none. The service and every Connection are used from one thread (the
// server's one serving thread); policy inference is thereby serialized. Each connection
// owns its own Sidecars (a Sidecar is not thread-safe and holds one episode's session).
#pragma once

#include <chrono>
#include <cstdint>
#include <memory>
#include <optional>
#include <random>
#include <string>
#include <string_view>
#include <vector>

#include "common/status.h"
#include "guidance/serving/served_policy.h"
#include "guidance/sidecar/sidecar.h"
#include "proto/openpi/openpi_wire.h"

namespace traceflow::serving {

// The request keys of SPEC §11.
inline constexpr std::string_view kEpisodeKey = "traceflow/episode";
inline constexpr std::string_view kTaskKey = "traceflow/task";
inline constexpr std::string_view kNExecKey = "traceflow/n_exec";
inline constexpr std::string_view kExecutedActionsKey = "traceflow/executed_actions";
inline constexpr std::string_view kGuidanceKey = "traceflow/guidance";
inline constexpr std::string_view kControlKey = "traceflow/control";

struct PolicyServiceOptions {
  // The sidecar of every connection: bank endpoint and name, deadlines, guidance, scope.
  // Its chunk shape, normalizer, gripper column and task are taken from the policy (a shape
  // given here must equal the policy's; a normalizer here must stay identity). Guidance
  // "off" episodes run a copy with k_pos = k_neg = 0 (still recorded).
  sidecar::SidecarConfig sidecar;
  int replan_interval = 0;     // n_exec when the client does not send it; 0 = the policy's
  std::uint64_t seed = 0;      // seed of the flow noise the server draws
  std::size_t max_connections = 8;
  openpi::DecodeLimits limits;  // on every request frame
};

class PolicyService {
 public:
  // Validates the options against the policy (shape, normalizer) and builds the metadata.
  static Result<std::unique_ptr<PolicyService>> Create(PolicyServiceOptions options,
                                                       std::unique_ptr<ServedPolicy> policy);
  ~PolicyService();
  PolicyService(const PolicyService&) = delete;
  PolicyService& operator=(const PolicyService&) = delete;

  // One client connection's state: its current episode and its sidecars. Opaque to callers.
  class Connection {
   public:
    Connection() = default;
    Connection(const Connection&) = delete;
    Connection& operator=(const Connection&) = delete;

   private:
    friend class PolicyService;
    std::optional<sidecar::Sidecar> guided;    // created at the first guided episode
    std::optional<sidecar::Sidecar> unguided;  // created at the first "off" episode
    sidecar::Sidecar* active = nullptr;        // the current episode's sidecar
    bool episode_open = false;
    bool episode_guided = true;
    std::string episode_key;
    std::string task;
    std::uint64_t episode_index = 0;
    std::int64_t queries = 0;  // queries of the current episode
    std::optional<std::chrono::steady_clock::time_point> last_request;
  };

  // A new connection (no episode yet). RESOURCE_EXHAUSTED beyond max_connections.
  Result<std::unique_ptr<Connection>> Open();
  // Ends the connection's open episode (records what is buffered, closes the session; the
  // last chunk's rows need an end_episode to be recorded) and forgets the connection.
  void Close(std::unique_ptr<Connection> connection);

  // The metadata map sent first on every connection, and its encoding.
  const openpi::Value& metadata() const { return metadata_; }
  const std::string& encoded_metadata() const { return encoded_metadata_; }

  // Handles one request map; returns the reply map. INVALID_ARGUMENT for a malformed
  // request (unknown traceflow/* key, wrong types, n_exec out of [0, H], executed actions
  // not n_exec × d_robot or non-finite, the policy's own observation errors);
  // FAILED_PRECONDITION for protocol misuse (n_exec > 0 at an episode's first query,
  // guidance switched within an episode). Retrieval failures are never errors: the chunk is
  // then the base policy's and `traceflow.reason` says why. Validate, then act: the whole
  // request (the policy's Prepare of the observation included) is checked before it ends
  // the open episode or begins a new one, so a refused request changes no episode.
  Result<openpi::Value> Handle(Connection& connection, openpi::Value request);
  // Decodes one binary frame, handles it and encodes the reply.
  Result<std::string> HandleFrame(Connection& connection, std::string_view frame);

  const PolicyInfo& policy_info() const { return policy_->info(); }
  int replan_interval() const { return replan_interval_; }
  std::size_t open_connections() const { return open_connections_; }
  // Episodes begun since the service was created.
  std::uint64_t episodes_begun() const { return episodes_begun_; }

 private:
  PolicyService(PolicyServiceOptions options, std::unique_ptr<ServedPolicy> policy);

  Result<openpi::Value> HandleControl(Connection& c, const openpi::Value& control_fields);
  Status BeginEpisode(Connection& c, std::string key, std::string task, bool guided);
  // `budget`: see Sidecar::EndEpisode (the query deadline when a query ends the episode).
  Status EndEpisode(Connection& c, int n_exec, const float* executed, openpi::Value* reply_fields,
                    std::optional<std::chrono::milliseconds> budget = std::nullopt);
  Result<sidecar::Sidecar*> SidecarFor(Connection& c, bool guided);

  PolicyServiceOptions options_;
  std::unique_ptr<ServedPolicy> policy_;
  int replan_interval_ = 1;
  openpi::Value metadata_;
  std::string encoded_metadata_;
  std::mt19937_64 rng_;
  std::size_t open_connections_ = 0;
  std::uint64_t episodes_begun_ = 0;
  // Per-query buffers, reused.
  std::vector<float> noise_, chunk_, robot_;
};

}  // namespace traceflow::serving
