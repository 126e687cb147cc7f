// AdminBackend: where tracebank-admin sends its calls. Either a running tracebank-server
// (over ZeroMQ, with the client's deadlines and Curve keys) or a database file opened
// directly in this process, through the same Service the server runs — so both paths
// decode, validate and answer every request identically.
//
// Direct mode is for when no server runs on the file: a server keeps its anchors in
// memory and would not see rounds written behind its back until restarted.
//
// Thread safety: one backend serves one thread.
#pragma once

#include <chrono>
#include <memory>
#include <string>
#include <string_view>

#include "client/trace_bank_client.h"
#include "common/status.h"

namespace traceflow::admin {

class AdminBackend {
 public:
  virtual ~AdminBackend() = default;
  // Calls `method` (short name, e.g. "StackRound") with a serialized request; returns the
  // serialized reply, or the server's status.
  virtual Result<std::string> Call(std::string_view method, const std::string& payload, bool idempotent) = 0;
  // "server tcp://127.0.0.1:5555" or "database /path/bank.db", for messages.
  virtual std::string Describe() const = 0;
};

// A backend over a running server.
Result<std::unique_ptr<AdminBackend>> ConnectServer(client::ClientOptions options);

// A backend over the database file at `path` (created if `create` and missing).
Result<std::unique_ptr<AdminBackend>> OpenDatabase(const std::string& path, bool create);

// Serializes `request`, calls `method` and parses the reply.
template <typename Reply, typename Request>
Result<Reply> Invoke(AdminBackend& backend, std::string_view method, const Request& request, bool idempotent) {
  std::string payload;
  if (!request.SerializeToString(&payload)) {
    return Status::InvalidArgument(std::string(method) + ": the request cannot be serialized");
  }
  auto bytes = backend.Call(method, payload, idempotent);
  if (!bytes.ok()) return bytes.status().WithContext(std::string(method) + " on " + backend.Describe());
  Reply reply;
  if (!reply.ParseFromString(*bytes)) {
    return Status::Internal(std::string(method) + ": unparseable reply from " + backend.Describe());
  }
  return reply;
}

}  // namespace traceflow::admin
