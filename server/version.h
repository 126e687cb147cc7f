// The server's version string, defined once (reported by Health, GetInfo and --version).
#pragma once

namespace traceflow::server {

inline constexpr const char* kServerVersion = "0.1.0";

}  // namespace traceflow::server
