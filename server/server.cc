#include "server/server.h"

#include <algorithm>
#include <cerrno>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>

#include <poll.h>
#include <sys/eventfd.h>
#include <unistd.h>

#include <spdlog/spdlog.h>

#include "common/atomic_file.h"

namespace traceflow::server {
namespace {

namespace v1 = traceflow::v1;

// The waiting thread's poll() timeout: only a safety net (see WaitForRequests).
constexpr int kSafetyPollMs = 1000;

std::string MessageProperty(zmq::message_t& msg, const char* name) {
  const char* value = zmq_msg_gets(msg.handle(), name);
  return value != nullptr ? std::string(value) : std::string();
}


zmq::message_t Serialize(const v1::ReplyEnvelope& reply) {
  zmq::message_t msg(reply.ByteSizeLong());
  reply.SerializeToArray(msg.data(), static_cast<int>(msg.size()));
  return msg;
}

}  // namespace

Server::Server(Service* service, ServerOptions options)
    : service_(service), options_(std::move(options)), context_(1) {}

Result<std::unique_ptr<Server>> Server::Start(Service* service, const ServerOptions& options) {
  std::unique_ptr<Server> server(new Server(service, options));
  if (!options.curve_secret_key.empty()) {
    if (!zmq_has("curve")) return Status::Unavailable("this libzmq was built without CurveZMQ");
    if (!IsZ85Key(options.curve_secret_key)) return Status::InvalidArgument("the Curve secret key is not Z85");
    TF_ASSIGN_OR_RETURN(server->zap_, ZapHandler::Start(server->context_, options.authorized_keys));
  }
  TF_RETURN_IF_ERROR(server->Bind());
  server->wake_fd_ = ::eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK);  // Stop wakes the waiting thread
  if (server->wake_fd_ < 0) return Status::Unavailable(std::string("eventfd: ") + std::strerror(errno));
  if (!options.endpoint_file.empty()) {
    TF_RETURN_IF_ERROR(WriteFileAtomically(options.endpoint_file, server->endpoint_ + "\n"));
  }
  // Thread creation is a full barrier: the socket made here is safe to use from the pool.
  const int threads = std::max(1, options.threads);
  for (int i = 0; i < threads; ++i) server->workers_.emplace_back([s = server.get()] { s->WorkerLoop(); });
  return server;
}

Status Server::Bind() {
  try {
    router_ = std::make_unique<zmq::socket_t>(context_, zmq::socket_type::router);
    router_->set(zmq::sockopt::linger, options_.linger_ms);
    router_->set(zmq::sockopt::maxmsgsize, static_cast<std::int64_t>(2 * options_.max_request_bytes));
    if (options_.bind.find('[') != std::string::npos) router_->set(zmq::sockopt::ipv6, 1);
    if (!options_.curve_secret_key.empty()) {
      router_->set(zmq::sockopt::curve_server, 1);
      router_->set(zmq::sockopt::curve_secretkey, options_.curve_secret_key);  // 40 chars of Z85
      router_->set(zmq::sockopt::zap_domain, "traceflow");
    }
    router_->bind(options_.bind);
    endpoint_ = router_->get(zmq::sockopt::last_endpoint);
    router_fd_ = static_cast<int>(router_->get(zmq::sockopt::fd));
  } catch (const zmq::error_t& e) {
    return Status::Unavailable("cannot bind " + options_.bind + ": " + e.what());
  }
  return Status::Ok();
}

Server::~Server() { Stop(); }

void Server::Stop() {
  if (stopped_) return;
  stopped_ = true;
  std::size_t queued = 0;
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_requested_.store(true);
    queued = queue_.size();
  }
  spdlog::info("stopping: no new requests; {} queued, the running ones finish", queued);
  work_cv_.notify_all();
  const std::uint64_t one = 1;
  if (wake_fd_ >= 0 && ::write(wake_fd_, &one, sizeof one) < 0) spdlog::error("waking the waiting thread failed");
  for (std::thread& w : workers_) w.join();
  workers_.clear();
  if (wake_fd_ >= 0) ::close(wake_fd_);
  wake_fd_ = -1;
  {
    std::lock_guard<std::mutex> lock(socket_mu_);
    router_.reset();  // lingers up to linger_ms for replies still on their way out
  }
  if (zap_) zap_->Stop();
  context_.close();
}

Server::Job Server::PopLocked() {
  Job job = std::move(queue_.front());
  queue_.pop_front();
  queued_bytes_ -= job.request.size();
  return job;
}

void Server::Wake(std::size_t n) {
  for (std::size_t i = 0; i < n; ++i) work_cv_.notify_one();
}

void Server::WorkerLoop() {
  while (true) {
    Job job;
    {
      std::unique_lock<std::mutex> lock(mu_);
      ++idle_;
      work_cv_.wait(lock, [this] { return !queue_.empty() || !waiting_role_taken_ || stop_requested_.load(); });
      --idle_;
      // Nobody reads and no other thread is free to: read rather than run, so that requests
      // are still received, timed and refused while every other thread is busy (at most
      // threads - 1 run at once); the queued ones go to the next thread that comes free.
      const bool must_read =
          !waiting_role_taken_ && idle_ == 0 && options_.threads > 1 && !stop_requested_.load();
      if (!queue_.empty() && !must_read) {
        job = PopLocked();
        // Nobody may be polling while every thread was busy: let an idle one take the role.
        if (!waiting_role_taken_ || !queue_.empty()) work_cv_.notify_one();
        lock.unlock();
        Run(job);
        continue;
      }
      if (stop_requested_.load()) return;  // nothing queued is left behind: reads stop with the flag
      if (waiting_role_taken_) continue;    // a job went to another thread first
      waiting_role_taken_ = true;
    }
    // The waiting role, until this thread has a request of its own to run.
    bool have_job = false;
    std::size_t left = 0;
    while (!have_job && !stop_requested_.load()) {
      WaitForRequests();
      std::lock_guard<std::mutex> lock(mu_);
      // Run the request here only when another thread is free to wait in this one's place
      // (or there is no other thread): while every other thread is busy, this one stays the
      // reader, so that requests are still received, timed and, past the queue limit,
      // refused; the queued ones go to the first thread that comes free.
      if (queue_.empty() || (idle_ == 0 && options_.threads > 1)) continue;
      job = PopLocked();
      left = queue_.size();
      have_job = true;
    }
    {
      std::lock_guard<std::mutex> lock(mu_);
      waiting_role_taken_ = false;
    }
    // The thread that read a request runs it: a lone request costs no hand-off. Wake one
    // thread to wait in its place (off this request's path) and one per further request.
    Wake(left + 1);
    if (have_job) Run(job);
  }
}

void Server::WaitForRequests() {
  while (!stop_requested_.load()) {
    pollfd p[2] = {{router_fd_, POLLIN, 0}, {wake_fd_, POLLIN, 0}};
    // The socket's FD only says "its state may have changed": read whatever is there either
    // way (a spurious wake-up reads nothing). Every thread that uses the socket reads what
    // came before it lets go, so the FD signals every request; the timeout is a safety net
    // whose finds are counted (GetStats.late_reads, expected to stay 0).
    const int ready = ::poll(p, 2, kSafetyPollMs);
    if (ready < 0 && errno != EINTR) spdlog::error("poll on the server socket: {}", std::strerror(errno));
    if (stop_requested_.load()) return;
    std::size_t queued = 0;
    {
      std::lock_guard<std::mutex> lock(socket_mu_);
      queued = ReadRequestsLocked();
    }
    if (ready == 0 && queued > 0) {
      service_->stats().RecordLateReads(queued);
      spdlog::warn("{} request(s) were read only by the periodic check: the socket did not signal them", queued);
    }
    if (queued > 0) return;
  }
}

std::size_t Server::ReadRequestsLocked() {
  std::size_t queued = 0;
  if (stop_requested_.load()) return 0;
  try {
    // Until EAGAIN: after that, the next message raises the FD again (it is edge-triggered).
    while (true) {
      zmq::message_t first;
      if (!router_->recv(first, zmq::recv_flags::dontwait)) break;
      std::vector<zmq::message_t> frames;
      bool more = first.more();
      frames.push_back(std::move(first));
      while (more) {
        zmq::message_t next;
        (void)router_->recv(next, zmq::recv_flags::none);  // the rest of a multipart is there
        more = next.more();
        frames.push_back(std::move(next));
      }
      if (frames.size() < 2) continue;  // a ROUTER always prepends the routing id
      CallContext context;
      context.received = std::chrono::steady_clock::now();
      zmq::message_t& last = frames.back();
      context.peer = MessageProperty(last, "Peer-Address");
      if (context.peer.empty()) context.peer = "?";
      if (!options_.curve_secret_key.empty()) {
        const std::string user = MessageProperty(last, "User-Id");
        context.role = RoleFromUserId(user).value_or(Role::kReader);
        context.peer += "/" + user;
      } else {
        context.role = Role::kAdmin;
      }
      // DEALER: [id, envelope]; REQ: [id, "", envelope]. Anything else is bad framing.
      const std::size_t data_frames = frames.size() - 1;
      std::vector<zmq::message_t> route;
      route.push_back(std::move(frames[0]));
      Status refuse;
      std::size_t envelope = 1;
      if (data_frames >= 2 && frames[1].size() == 0) {
        route.push_back(std::move(frames[1]));
        envelope = 2;
        if (data_frames != 2) {
          refuse = Status::InvalidArgument("expected one frame after the empty delimiter, got " +
                                           std::to_string(data_frames - 1));
        }
      } else if (data_frames != 1) {
        refuse = Status::InvalidArgument("expected one frame (the RequestEnvelope), got " +
                                         std::to_string(data_frames));
      }
      if (refuse.ok()) {
        const std::size_t size = frames[envelope].size();
        if (size > options_.max_request_bytes) {
          refuse = Status::ResourceExhausted("request of " + std::to_string(size) + " bytes exceeds the limit of " +
                                             std::to_string(options_.max_request_bytes) + " bytes");
        }
      }
      if (refuse.ok()) {
        std::lock_guard<std::mutex> lock(mu_);
        const std::size_t size = frames[envelope].size();
        // The first request always fits, so that one as large as the limit can run.
        if (queue_.size() >= options_.max_queued_requests ||
            (!queue_.empty() && queued_bytes_ + size > options_.max_queued_bytes)) {
          refuse = Status::ResourceExhausted("server overloaded: " + std::to_string(queue_.size()) +
                                             " requests (" + std::to_string(queued_bytes_) +
                                             " bytes) are waiting; retry later");
        } else {
          queued_bytes_ += size;
          queue_.push_back(Job{std::move(route), std::move(frames[envelope]), std::move(context)});
          ++queued;
          continue;
        }
      }
      // The frame in the envelope's place names the request id, if anything does.
      const zmq::message_t& probe = frames[envelope];
      zmq::message_t msg = Serialize(service_->Refuse(probe.data(), probe.size(), refuse, context));
      SendLocked(route, msg);
    }
  } catch (const zmq::error_t& e) {
    spdlog::error("reading requests: {}", e.what());
  }
  return queued;
}

void Server::SendLocked(std::vector<zmq::message_t>& route, zmq::message_t& reply) {
  // A ROUTER drops a reply to a peer that is gone or full; nothing blocks.
  for (zmq::message_t& frame : route) {
    if (!router_->send(frame, zmq::send_flags::sndmore | zmq::send_flags::dontwait)) return;
  }
  (void)router_->send(reply, zmq::send_flags::dontwait);
}

void Server::Run(Job& job) {
  using Clock = std::chrono::steady_clock;
  std::string method;
  v1::ReplyEnvelope reply;
  try {
    reply = service_->HandleBytes(job.request.data(), job.request.size(), job.context, &method);
  } catch (const std::exception& e) {
    reply.Clear();
    reply.set_code(v1::INTERNAL);
    reply.set_message(std::string("unexpected error: ") + e.what());
  }
  job.request = zmq::message_t();  // free the request before the reply is built
  const Clock::time_point encode_start = Clock::now();
  zmq::message_t msg = Serialize(reply);
  const Clock::time_point send_start = Clock::now();
  std::size_t queued = 0;
  Clock::time_point sent;
  {
    std::lock_guard<std::mutex> lock(socket_mu_);
    try {
      SendLocked(job.route, msg);
    } catch (const zmq::error_t& e) {
      spdlog::error("sending a reply: {}", e.what());
    }
    sent = Clock::now();
    // A send may take the FD's wake-up for requests that arrived meanwhile: read them now,
    // or the waiting thread would sleep through them.
    queued = ReadRequestsLocked();
  }
  if (!method.empty()) {
    ServerStats& stats = service_->stats();
    stats.RecordStage(method, "encode",
                      std::chrono::duration_cast<std::chrono::microseconds>(send_start - encode_start).count());
    stats.RecordStage(method, "reply",
                      std::chrono::duration_cast<std::chrono::microseconds>(sent - send_start).count());
  }
  // This thread takes one of them when it loops; wake others for the rest.
  if (queued > 1) Wake(queued - 1);
}

}  // namespace traceflow::server
