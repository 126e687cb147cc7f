// MetricsHttpServer: the optional HTTP endpoint of tracebank-server that serves GET
// /metrics in the Prometheus text format (--metrics-bind; docs/operations.md, "Metrics
// (Prometheus)"). Every other path is 404. It has no authentication, which is why the
// configuration refuses a host other than loopback unless --metrics-allow-remote is given.
// Built on cpp-httplib, whose header stays out of this one (it includes <resolv.h>, whose
// `_res` macro breaks Eigen's headers when they come after it: a file that includes both
// includes httplib.h last).
//
// Thread safety: Start, Stop and the destructor are called by one owner thread; `render`
// is called from the endpoint's own threads, one call per scrape, several at once.
#pragma once

#include <atomic>
#include <functional>
#include <memory>
#include <string>
#include <string_view>
#include <thread>

#include "common/status.h"

namespace httplib {
class Server;
}  // namespace httplib

namespace traceflow::server {

// The Content-Type of the Prometheus text format.
inline constexpr std::string_view kMetricsContentType = "text/plain; version=0.0.4; charset=utf-8";

struct MetricsHttpOptions {
  std::string host = "127.0.0.1";  // numeric address (IPv6 without brackets) or name to bind
  int port = 0;                    // 0 = any free port (port() says which)
  std::string port_file;           // if set, the bound port is written there (one line)
  int threads = 2;                 // scrapes served at once
  int timeout_s = 5;               // read and write timeout of a connection
};

class MetricsHttpServer {
 public:
  // The text of one scrape (RenderServerMetrics).
  using Render = std::function<std::string()>;

  // Binds, writes the port file and starts serving. UNAVAILABLE if the address cannot be
  // bound or the port file cannot be written.
  static Result<std::unique_ptr<MetricsHttpServer>> Start(const MetricsHttpOptions& options, Render render);
  ~MetricsHttpServer();  // Stop()
  MetricsHttpServer(const MetricsHttpServer&) = delete;
  MetricsHttpServer& operator=(const MetricsHttpServer&) = delete;

  // The port actually bound.
  int port() const { return port_; }
  // Stops accepting, ends the open connections and joins the threads. Idempotent.
  void Stop();

 private:
  MetricsHttpServer() = default;

  std::unique_ptr<httplib::Server> http_;
  std::thread thread_;             // runs httplib's accept loop
  std::atomic<bool> done_{false};  // the accept loop has returned
  int port_ = 0;
};

}  // namespace traceflow::server
