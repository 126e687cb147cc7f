// The --bind address of tracebank-inspect: "HOST:PORT", an IPv6 host in brackets
// ("[::1]:8321"). Pure; safe from several threads.
#pragma once

#include <string>
#include <string_view>

#include "common/status.h"

namespace traceflow::inspect {

struct BindAddress {
  std::string host;      // as the socket API takes it ("127.0.0.1", "::1", "localhost")
  std::string url_host;  // as a URL writes it ("[::1]")
  int port = 0;          // 0: any free port
  bool loopback = false; // 127.0.0.0/8, ::1 or localhost
};

// INVALID_ARGUMENT for a missing host or port, a port outside [0, 65535], or a malformed
// bracketed host.
Result<BindAddress> ParseBindAddress(std::string_view text);

}  // namespace traceflow::inspect
