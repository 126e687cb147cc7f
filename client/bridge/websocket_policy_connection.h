// WebSocketPolicyConnection: the PolicyConnection to a policy server speaking SPEC §11
// (openpi's protocol: WebSocket, msgpack with msgpack_numpy arrays, metadata frame first).
// Its own thread connects, reads the metadata, and sends one request at a time, handing
// replies back to the control loop. When the server is unreachable or the connection
// drops, it reconnects with exponential backoff; a reply slower than request_timeout_s
// closes the connection (the loop has long been holding) and reconnects. A failed request
// (a text frame, a reply that does not decode) backs off the same way before the next
// request or reconnect: the backoff resets only on a good reply, not on a handshake, so a
// server that accepts connections and refuses every request is not hammered once a tick.
//
// Thread safety: as PolicyConnection. Start once; the destructor stops and joins.
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <deque>
#include <memory>
#include <mutex>
#include <string>
#include <thread>

#include "client/bridge/policy_connection.h"
#include "common/status.h"

namespace traceflow::bridge {

struct WebSocketPolicyOptions {
  std::string uri = "ws://127.0.0.1:8000";  // the policy server
  double connect_timeout_s = 1.0;           // per attempt
  double backoff_initial_s = 0.05;          // first wait after a failed attempt; doubles
  double backoff_max_s = 1.0;               // cap of the wait between attempts
  double request_timeout_s = 2.0;           // a reply later than this: reconnect

  Status Validate() const;
};

// What the metadata frame said (SPEC §11; -1 where absent).
struct PolicyMetadata {
  int action_horizon = -1;
  int action_dim = -1;
  std::string bank;
  bool traceflow = false;  // the server is a TraceFlow policy server (metadata has "traceflow")
};

class WebSocketPolicyConnection : public PolicyConnection {
 public:
  explicit WebSocketPolicyConnection(WebSocketPolicyOptions options);
  ~WebSocketPolicyConnection() override;

  // Starts the connection thread. INVALID_ARGUMENT on bad options.
  Status Start();
  // Waits until connected (metadata received), at most timeout_s. False on timeout.
  bool WaitConnected(double timeout_s);

  Status Submit(const ChunkRequest& request) override;
  bool TryTakeReply(ChunkReply* reply) override;
  bool connected() const override { return connected_.load(std::memory_order_acquire); }
  std::uint64_t generation() const override { return generation_.load(std::memory_order_acquire); }

  // The latest metadata (valid once connected).
  PolicyMetadata metadata() const;
  // The last connection error ("" if none), for logs.
  std::string last_error() const;
  // Connection attempts that failed so far.
  std::uint64_t failed_attempts() const { return failed_attempts_.load(); }
  // Requests that failed so far: refused by the server (text frame) or answered with a
  // reply that does not decode.
  std::uint64_t failed_requests() const { return failed_requests_.load(); }

 private:
  void Run();

  WebSocketPolicyOptions options_;
  mutable std::mutex mu_;
  std::condition_variable cv_;
  bool stop_ = false;
  bool has_request_ = false;
  ChunkRequest request_;                    // the one waiting to be sent
  std::uint64_t request_generation_ = 0;    // the connection it was submitted on
  std::deque<ChunkReply> replies_;
  std::deque<ChunkReply> spare_;            // reply buffers handed back by TryTakeReply
  PolicyMetadata metadata_;
  std::string last_error_;
  std::atomic<bool> connected_{false};
  std::atomic<std::uint64_t> generation_{0};
  std::atomic<std::uint64_t> failed_attempts_{0};
  std::atomic<std::uint64_t> failed_requests_{0};
  std::thread thread_;
};

}  // namespace traceflow::bridge
