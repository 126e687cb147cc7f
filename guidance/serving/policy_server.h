// PolicyServer: the WebSocket side of the policy server (SPEC §11, docs/policy-server.md),
// openpi's serving protocol on websocketpp + standalone asio. On connect it sends the
// PolicyService's metadata as the first (binary) frame; each binary frame is one request
// and gets one binary reply; a request that fails gets a text frame with the error and the
// connection is closed (openpi's behaviour). `GET /healthz` answers 200 "OK".
//
// Threading: one thread runs the event loop (Run) and handles every request in it, so
// requests of all connections are served one at a time (policy inference is serialized and
// each connection's Sidecar is only touched by that thread). Stop() may be called from any
// thread (e.g. a signal handler thread) and makes Run return.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>

#include "common/status.h"
#include "guidance/serving/policy_service.h"

namespace traceflow::serving {

struct PolicyServerOptions {
  std::string host = "127.0.0.1";  // the address to bind (0.0.0.0: every interface)
  int port = 8000;                 // openpi's default; 0 = a free port (see port())
  std::size_t max_message_bytes = 64u << 20;  // larger frames close the connection
  std::function<void(const std::string&)> log;  // diagnostics (refused requests); may be empty
};

class PolicyServer {
 public:
  // Binds the listening socket (so port() is known before Run). UNAVAILABLE when the
  // address cannot be bound, INVALID_ARGUMENT for a bad host or port.
  static Result<std::unique_ptr<PolicyServer>> Create(const PolicyServerOptions& options,
                                                      std::unique_ptr<PolicyService> service);
  ~PolicyServer();
  PolicyServer(const PolicyServer&) = delete;
  PolicyServer& operator=(const PolicyServer&) = delete;

  // The bound port.
  int port() const;
  // Serves until Stop(); returns OK after a Stop, INTERNAL if the event loop failed.
  Status Run();
  // Closes the listening socket and every connection and makes Run return. Thread-safe.
  void Stop();

  // Requests served, and requests that failed (answered with a text frame), so far.
  std::uint64_t requests() const;
  std::uint64_t failed_requests() const;

 private:
  struct Impl;
  explicit PolicyServer(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace traceflow::serving
