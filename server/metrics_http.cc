#include "server/metrics_http.h"

#include <algorithm>
#include <chrono>
#include <filesystem>
#include <fstream>

#include <sys/socket.h>

#include <httplib.h>

#include "common/atomic_file.h"

namespace traceflow::server {

Result<std::unique_ptr<MetricsHttpServer>> MetricsHttpServer::Start(const MetricsHttpOptions& options,
                                                                    Render render) {
  std::unique_ptr<MetricsHttpServer> server(new MetricsHttpServer());
  server->http_ = std::make_unique<httplib::Server>();
  httplib::Server& http = *server->http_;
  const int threads = std::max(1, options.threads);
  http.new_task_queue = [threads] { return new httplib::ThreadPool(static_cast<std::size_t>(threads)); };
  http.set_read_timeout(options.timeout_s, 0);
  http.set_write_timeout(options.timeout_s, 0);
  http.set_payload_max_length(64 * 1024);  // a scrape has no body
  // SO_REUSEADDR only: httplib's default also sets SO_REUSEPORT, with which a second server
  // binds the same port without an error and takes half of the scrapes.
  http.set_socket_options([](int sock) {
    const int yes = 1;
    ::setsockopt(sock, SOL_SOCKET, SO_REUSEADDR, &yes, sizeof yes);
  });
  http.Get("/metrics", [render = std::move(render)](const httplib::Request&, httplib::Response& res) {
    res.set_content(render(), std::string(kMetricsContentType).c_str());
  });

  const int port = options.port == 0 ? http.bind_to_any_port(options.host)
                                     : (http.bind_to_port(options.host, options.port) ? options.port : -1);
  if (port <= 0) {
    return Status::Unavailable("cannot bind the metrics endpoint to " + options.host + ":" +
                               std::to_string(options.port));
  }
  server->port_ = port;
  MetricsHttpServer* self = server.get();
  server->thread_ = std::thread([self] {
    self->http_->listen_after_bind();
    self->done_.store(true);
  });
  if (!options.port_file.empty()) {
    const Status written = WriteFileAtomically(options.port_file, std::to_string(port) + "\n");
    if (!written.ok()) {
      server->Stop();
      return written;
    }
  }
  return server;
}

MetricsHttpServer::~MetricsHttpServer() { Stop(); }

void MetricsHttpServer::Stop() {
  if (http_ == nullptr) return;
  // httplib's stop() acts only once the accept loop runs (it closes the listening socket
  // and the loop ends): until then, or until the loop ended by itself, wait for it.
  while (thread_.joinable()) {
    if (done_.load()) {
      thread_.join();
    } else if (http_->is_running()) {
      http_->stop();
      thread_.join();
    } else {
      std::this_thread::sleep_for(std::chrono::milliseconds(1));
    }
  }
  http_.reset();
}

}  // namespace traceflow::server
