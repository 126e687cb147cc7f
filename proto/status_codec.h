// Mapping between traceflow::Status and the wire's traceflow.v1.StatusCode. The numbers
// are gRPC's on both sides, so the mapping is the identity on known codes; an unknown
// number from a newer peer maps to UNKNOWN.
#pragma once

#include "common/status.h"
#include "traceflow/v1/envelope.pb.h"

namespace traceflow::proto {

inline v1::StatusCode ToWire(StatusCode code) {
  const int n = static_cast<int>(code);
  return v1::StatusCode_IsValid(n) ? static_cast<v1::StatusCode>(n) : v1::UNKNOWN;
}

inline StatusCode FromWire(int code) {
  return v1::StatusCode_IsValid(code) ? static_cast<StatusCode>(code) : StatusCode::kUnknown;
}

}  // namespace traceflow::proto
