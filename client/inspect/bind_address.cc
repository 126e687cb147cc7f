#include "client/inspect/bind_address.h"

#include <arpa/inet.h>

#include "client/inspect/html.h"

namespace traceflow::inspect {

Result<BindAddress> ParseBindAddress(std::string_view text) {
  const std::string what = "--bind " + std::string(text) + ": ";
  const auto colon = text.rfind(':');
  if (colon == std::string_view::npos) return Status::InvalidArgument(what + "expected HOST:PORT");
  std::string_view host = text.substr(0, colon);
  const auto port = ParseInt(text.substr(colon + 1), 0, 65535);
  if (!port) return Status::InvalidArgument(what + "the port must be an integer in [0, 65535]");
  BindAddress a;
  a.port = static_cast<int>(*port);
  if (!host.empty() && host.front() == '[') {
    if (host.size() < 3 || host.back() != ']') return Status::InvalidArgument(what + "malformed [IPv6] host");
    host = host.substr(1, host.size() - 2);
    in6_addr v6{};
    if (inet_pton(AF_INET6, std::string(host).c_str(), &v6) != 1) {
      return Status::InvalidArgument(what + "not an IPv6 address");
    }
    a.loopback = IN6_IS_ADDR_LOOPBACK(&v6);
    a.host = std::string(host);
    a.url_host = "[" + a.host + "]";
    return a;
  }
  if (host.empty()) return Status::InvalidArgument(what + "expected HOST:PORT");
  if (host.find(':') != std::string_view::npos) return Status::InvalidArgument(what + "write an IPv6 host in brackets");
  a.host = std::string(host);
  a.url_host = a.host;
  in_addr v4{};
  if (inet_pton(AF_INET, a.host.c_str(), &v4) == 1) {
    a.loopback = (ntohl(v4.s_addr) >> 24) == 127;
  } else {
    a.loopback = a.host == "localhost";
  }
  return a;
}

}  // namespace traceflow::inspect
