// The name a sidecar gives itself in its reports to the server (proto ClientReport,
// docs/operations.md "Sidecars on /metrics"): 1-128 characters of [A-Za-z0-9_.:@/-].
// One rule for the sidecar that sends it and the server that keeps it.
#pragma once

#include <algorithm>
#include <string_view>

namespace traceflow {

inline constexpr std::size_t kMaxClientIdLength = 128;

// Whether `c` may appear in a client id.
inline bool IsClientIdChar(char c) {
  return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') ||
         std::string_view("_.:@/-").find(c) != std::string_view::npos;
}

// Whether `id` is a client id a report may carry.
inline bool ValidClientId(std::string_view id) {
  return !id.empty() && id.size() <= kMaxClientIdLength && std::all_of(id.begin(), id.end(), IsClientIdChar);
}

}  // namespace traceflow
