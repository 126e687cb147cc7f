// Server: the ZeroMQ front end of tracebank-server. One I/O thread owns a ROUTER socket on
// the configured endpoint, checks the framing, the size limit and the queue limit, reads
// each message's role (Curve User-Id), and hands requests to a pool of worker threads that
// call the Service; workers return replies over an inproc PUSH/PULL pipe and the I/O thread
// sends them (ZeroMQ sockets are used by one thread each). With Curve a ZapHandler checks
// every client key (auth.h). The framing rules are in docs/protocol.md.
//
// Thread safety: Start, Stop and the destructor are called by one owner thread.
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstddef>
#include <deque>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include <zmq.hpp>

#include "common/status.h"
#include "server/auth.h"
#include "server/service.h"

namespace traceflow::server {

struct ServerOptions {
  std::string bind = "tcp://127.0.0.1:5555";  // ZeroMQ endpoint of the ROUTER
  int threads = 4;                            // worker threads
  std::size_t max_request_bytes = 64u << 20;  // app limit: larger requests get RESOURCE_EXHAUSTED
  std::size_t max_queued_requests = 1024;     // waiting for a worker; more get RESOURCE_EXHAUSTED
  std::size_t max_queued_bytes = 1u << 30;    // their total size; more get RESOURCE_EXHAUSTED
  std::string endpoint_file;                  // if set, the bound endpoint is written there
  std::string curve_secret_key;               // the server's Curve secret key (Z85); "" = no Curve
  std::vector<AuthorizedKey> authorized_keys; // with Curve: the clients let in, with their roles
  int linger_ms = 1000;                       // at shutdown, time to flush the last replies
};

class Server {
 public:
  // Binds (ZMQ_MAXMSGSIZE = 2 x max_request_bytes), writes the endpoint file and starts the
  // threads. UNAVAILABLE if the endpoint cannot be bound; INVALID_ARGUMENT on a bad key.
  // `service` must outlive the Server.
  static Result<std::unique_ptr<Server>> Start(Service* service, const ServerOptions& options);
  ~Server();  // Stop()
  Server(const Server&) = delete;
  Server& operator=(const Server&) = delete;

  // The endpoint actually bound (e.g. tcp://127.0.0.1:41817 for a bind on port *).
  const std::string& endpoint() const { return endpoint_; }

  // Stops reading new requests, lets every received request finish and its reply go out,
  // then stops the threads. Idempotent.
  void Stop();

 private:
  struct Job {
    std::vector<zmq::message_t> route;  // routing id (+ empty delimiter for REQ peers)
    zmq::message_t request;             // the serialized RequestEnvelope
    CallContext context;
  };

  Server(Service* service, ServerOptions options);
  Status Bind();
  void IoLoop();
  void WorkerLoop();
  // Reads one multipart message from the ROUTER and queues or refuses it.
  void ReadRequest();
  // Sends route + reply on the ROUTER (I/O thread only).
  void SendReply(std::vector<zmq::message_t>& route, const traceflow::v1::ReplyEnvelope& reply);

  Service* service_;
  ServerOptions options_;
  std::string endpoint_;
  zmq::context_t context_;
  std::unique_ptr<ZapHandler> zap_;
  std::unique_ptr<zmq::socket_t> router_;
  std::unique_ptr<zmq::socket_t> replies_;  // PULL: replies from the workers
  std::string replies_endpoint_;

  std::mutex mu_;
  std::condition_variable work_cv_;
  std::deque<Job> queue_;          // guarded by mu_
  std::size_t queued_bytes_ = 0;   // guarded by mu_: request bytes in queue_
  bool workers_exit_ = false;      // guarded by mu_
  std::size_t in_flight_ = 0;      // queued or running; I/O thread only

  std::atomic<bool> stop_requested_{false};
  std::thread io_thread_;
  std::vector<std::thread> workers_;
  bool stopped_ = false;
};

}  // namespace traceflow::server
