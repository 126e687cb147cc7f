// Server: the ZeroMQ front end of tracebank-server. A pool of identical threads shares one
// ROUTER socket on the configured endpoint (leader/followers): one of them at a time waits
// for the socket; when requests arrive it reads them (checking the framing, the size limit
// and the queue limit, and each message's role from its Curve User-Id), hands the waiting
// role to another thread, and runs the first request itself; further requests go to a
// queue that the other threads take from. A thread that finishes a request sends its reply
// on the socket itself; while every other thread is busy, one thread keeps reading rather
// than running (at most threads - 1 requests run at once, so requests are still received,
// timed from receipt and refused past the queue limit). So a lone request costs no hand-off
// between threads of the server:
// the thread that read it runs it and replies (docs/operations.md §7, "The round trip").
// The socket is used by one thread at a time (`socket_mu_`); the waiting thread polls the
// socket's ZMQ_FD without touching the socket, and every thread that used the socket reads
// what arrived before it lets go (the FD is edge-triggered), so no request is left unread.
// With Curve a ZapHandler checks every client key (auth.h). The framing rules are in
// docs/protocol.md.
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
  void WorkerLoop();
  // The waiting role: polls the socket's FD until requests were queued or the server stops.
  void WaitForRequests();
  // Runs one request and sends its reply.
  void Run(Job& job);
  // With socket_mu_ held: reads every message waiting on the ROUTER (nothing once the server
  // stops), refuses the bad ones at once and queues the others; returns how many it queued.
  std::size_t ReadRequestsLocked();
  // With socket_mu_ held: sends route + reply on the ROUTER.
  void SendLocked(std::vector<zmq::message_t>& route, zmq::message_t& reply);
  // With mu_ held and queue_ not empty: takes the oldest queued request.
  Job PopLocked();
  // Wakes up to `n` threads waiting for work (or for the waiting role).
  void Wake(std::size_t n);

  Service* service_;
  ServerOptions options_;
  std::string endpoint_;
  zmq::context_t context_;
  std::unique_ptr<ZapHandler> zap_;
  std::mutex socket_mu_;                   // held while a thread uses router_
  std::unique_ptr<zmq::socket_t> router_;  // guarded by socket_mu_ (after Start)
  int router_fd_ = -1;                     // its ZMQ_FD, polled without the lock
  int wake_fd_ = -1;                       // eventfd: Stop wakes the waiting thread

  std::mutex mu_;
  std::condition_variable work_cv_;
  std::deque<Job> queue_;          // guarded by mu_
  std::size_t queued_bytes_ = 0;   // guarded by mu_: request bytes in queue_
  bool waiting_role_taken_ = false;  // guarded by mu_: a thread polls the socket
  std::size_t idle_ = 0;             // guarded by mu_: threads waiting for work

  std::atomic<bool> stop_requested_{false};
  std::vector<std::thread> workers_;
  bool stopped_ = false;
};

}  // namespace traceflow::server
