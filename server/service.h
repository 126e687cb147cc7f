// Service: the TraceBank methods of traceflow.v1 (proto/traceflow/v1/tracebank.proto) on top
// of bank::TraceBank, without any transport. It parses an envelope, checks the protocol
// version, the deadline and the caller's role, decodes the payload into engine types, calls
// the engine and encodes the reply (docs/protocol.md). The socket loop (server.h) only moves
// bytes; everything a reply says is decided here, so it is unit-testable without sockets.
//
// Thread safety: Handle / HandleBytes / Refuse may be called from several threads at once
// (the engine is thread-safe and the stats lock internally).
#pragma once

#include <chrono>
#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "bank/trace_bank.h"
#include "server/auth.h"
#include "server/stats.h"
#include "traceflow/v1/envelope.pb.h"

namespace traceflow::server {

// "traceflow.v1.TraceBank/": every method name starts with it.
inline constexpr std::string_view kMethodPrefix = "traceflow.v1.TraceBank/";
// The protocol version this server speaks (RequestEnvelope.protocol_version; 0 reads as 1).
inline constexpr std::uint32_t kProtocolVersion = 1;

struct ServiceOptions {
  std::uint32_t default_deadline_ms = 30000;  // for requests whose deadline_ms is 0
  std::size_t max_request_bytes = 64u << 20;  // a larger envelope gets RESOURCE_EXHAUSTED
};

// Who sent a request and when it arrived.
struct CallContext {
  Role role = Role::kAdmin;
  std::chrono::steady_clock::time_point received = std::chrono::steady_clock::now();
  std::string peer;  // for logs: address and, with Curve, the key's User-Id
};

class Service {
 public:
  using Clock = std::chrono::steady_clock;

  // `bank` must outlive the Service.
  Service(bank::TraceBank* bank, ServiceOptions options = {});

  // Answers one parsed request. Never returns a late payload: a deadline that has passed
  // before the handler starts or when it finishes gives DEADLINE_EXCEEDED.
  traceflow::v1::ReplyEnvelope Handle(const traceflow::v1::RequestEnvelope& request, const CallContext& context);
  // As above, received now.
  traceflow::v1::ReplyEnvelope Handle(const traceflow::v1::RequestEnvelope& request, Role role);
  // Parses the serialized RequestEnvelope `data` and answers it; INVALID_ARGUMENT (and one
  // malformed request counted) when it does not parse; RESOURCE_EXHAUSTED above the size limit.
  // `method`, when given, receives the full name of a known method (for the caller's own
  // stage timings: stats().RecordStage) and is left alone otherwise.
  traceflow::v1::ReplyEnvelope HandleBytes(const void* data, std::size_t size, const CallContext& context,
                                           std::string* method = nullptr);
  // A reply with `status` (not OK) for a request that is not run (too large, bad framing,
  // server overloaded); the request id and method are read from `data` where it is a
  // readable envelope (without parsing the payload), and the reply is counted in the stats.
  traceflow::v1::ReplyEnvelope Refuse(const void* data, std::size_t size, const Status& status,
                                      const CallContext& context);

  ServerStats& stats() { return stats_; }
  const ServiceOptions& options() const { return options_; }

  // Full names of every method, in the order of the .proto's service block.
  static const std::vector<std::string>& MethodNames();
  // The role a method needs, or nullopt for an unknown method.
  static std::optional<Role> RequiredRole(std::string_view method);

 private:
  bank::TraceBank* bank_;
  ServiceOptions options_;
  ServerStats stats_;
};

// The request id (field 2) and method (field 1) of a serialized RequestEnvelope, read by
// walking its top-level fields without copying the payload; zero / empty where unreadable.
struct EnvelopeHeader {
  std::uint64_t request_id = 0;
  std::string method;
};
EnvelopeHeader PeekEnvelopeHeader(const void* data, std::size_t size);

}  // namespace traceflow::server
