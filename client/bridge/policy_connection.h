// PolicyConnection: how the control loop gets action chunks (docs/bridge.md). The loop
// submits a request and later takes the reply; neither call waits on the network, so a
// slow or dead policy server makes a late chunk, never a blocked loop. The WebSocket
// implementation (websocket_policy_connection.h) speaks SPEC §11 on its own thread;
// tests plug in an in-process fake.
//
// Thread safety: Submit, TryTakeReply, connected and generation may be called from the
// control loop while the connection's own thread runs; implementations hand requests and
// replies over under a mutex held only for a swap.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "client/bridge/observation.h"
#include "common/status.h"

namespace traceflow::bridge {

struct ChunkRequest {
  std::uint64_t seq = 0;           // chosen by the loop; the reply carries it back
  bool end_episode = false;        // a control message (traceflow/control "end_episode")
  std::string episode;             // traceflow/episode
  std::string task;                // traceflow/task ("" = not sent)
  std::string guidance;            // traceflow/guidance: "on", "off" or "" (not sent)
  int n_exec = 0;                  // traceflow/n_exec: rows executed since the previous request
  int row_dim = 0;                 // columns of executed
  std::vector<float> executed;     // n_exec × row_dim, as sent (after SafetyStage); capacity reused
  Observation observation;         // unused for a control message
};

struct ChunkReply {
  std::uint64_t seq = 0;
  Status status;                   // not OK: the request failed (the server's error text)
  int horizon = 0;                 // rows of actions
  int row_dim = 0;                 // columns of actions
  std::vector<float> actions;      // horizon × row_dim, robot units
  std::int64_t episode_id = -1;    // traceflow.episode_id (-1 when absent)
  bool guided = false;
  std::string reason;
  double retrieval_ms = 0.0;
  int success_windows = 0;         // traceflow.success_windows / failure_windows (0 when absent)
  int failure_windows = 0;
  double latency_ms = 0.0;         // Submit to reply ready, measured by the connection
};

class PolicyConnection {
 public:
  virtual ~PolicyConnection() = default;
  // Queues `request` (copied; an unsent earlier request is replaced). FAILED_PRECONDITION
  // when not connected. Never waits on the network.
  virtual Status Submit(const ChunkRequest& request) = 0;
  // Moves the oldest finished reply into *reply (buffers are swapped, not reallocated).
  // False when none is ready.
  virtual bool TryTakeReply(ChunkReply* reply) = 0;
  // True while a server connection is open (metadata received).
  virtual bool connected() const = 0;
  // Counts connections opened so far: a change means a new server session (the server's
  // episodes belong to their connection, so the loop starts a new one).
  virtual std::uint64_t generation() const = 0;
};

}  // namespace traceflow::bridge
