#include "server/server.h"

#include <cstdio>
#include <filesystem>
#include <fstream>

#include <spdlog/spdlog.h>

namespace traceflow::server {
namespace {

namespace v1 = traceflow::v1;

// Messages read from the ROUTER per poll round, before replies are flushed again.
constexpr int kReadBatch = 256;
constexpr auto kPollInterval = std::chrono::milliseconds(100);

std::string MessageProperty(zmq::message_t& msg, const char* name) {
  const char* value = zmq_msg_gets(msg.handle(), name);
  return value != nullptr ? std::string(value) : std::string();
}

Status WriteEndpointFile(const std::string& path, const std::string& endpoint) {
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp, std::ios::trunc);
    out << endpoint << "\n";
    if (!out.good()) return Status::Unavailable("cannot write " + tmp);
  }
  std::error_code ec;
  std::filesystem::rename(tmp, path, ec);  // atomic: a reader never sees half an endpoint
  if (ec) return Status::Unavailable("cannot rename " + tmp + " to " + path + ": " + ec.message());
  return Status::Ok();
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
  if (!options.endpoint_file.empty()) TF_RETURN_IF_ERROR(WriteEndpointFile(options.endpoint_file, server->endpoint_));
  for (int i = 0; i < options.threads; ++i) server->workers_.emplace_back([s = server.get()] { s->WorkerLoop(); });
  server->io_thread_ = std::thread([s = server.get()] { s->IoLoop(); });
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

    replies_ = std::make_unique<zmq::socket_t>(context_, zmq::socket_type::pull);
    replies_->set(zmq::sockopt::rcvhwm, 0);  // in-flight replies are bounded by the queue limit
    replies_->set(zmq::sockopt::linger, 0);
    char name[64];
    std::snprintf(name, sizeof(name), "inproc://traceflow.replies.%p", static_cast<void*>(this));
    replies_endpoint_ = name;
    replies_->bind(replies_endpoint_);
  } catch (const zmq::error_t& e) {
    return Status::Unavailable("cannot bind " + options_.bind + ": " + e.what());
  }
  return Status::Ok();
}

Server::~Server() { Stop(); }

void Server::Stop() {
  if (stopped_) return;
  stopped_ = true;
  stop_requested_.store(true);
  if (io_thread_.joinable()) io_thread_.join();
  {
    std::lock_guard<std::mutex> lock(mu_);
    workers_exit_ = true;
  }
  work_cv_.notify_all();
  for (std::thread& w : workers_) w.join();
  workers_.clear();
  router_.reset();   // lingers up to linger_ms for replies still on their way out
  replies_.reset();
  if (zap_) zap_->Stop();
  context_.close();
}

void Server::IoLoop() {
  bool stopping = false;
  while (true) {
    if (!stopping && stop_requested_.load()) {
      stopping = true;
      spdlog::info("stopping: no new requests; {} in flight", in_flight_);
    }
    if (stopping && in_flight_ == 0) break;
    try {
      zmq::pollitem_t items[] = {
          {replies_->handle(), 0, ZMQ_POLLIN, 0},
          {router_->handle(), 0, static_cast<short>(stopping ? 0 : ZMQ_POLLIN), 0},
      };
      zmq::poll(items, 2, kPollInterval);
      if ((items[0].revents & ZMQ_POLLIN) != 0) {
        while (true) {
          std::vector<zmq::message_t> parts;
          zmq::message_t part;
          if (!replies_->recv(part, zmq::recv_flags::dontwait)) break;
          bool more = part.more();
          parts.push_back(std::move(part));
          while (more) {
            zmq::message_t next;
            (void)replies_->recv(next, zmq::recv_flags::none);  // the rest of a multipart is there
            more = next.more();
            parts.push_back(std::move(next));
          }
          --in_flight_;
          for (std::size_t i = 0; i < parts.size(); ++i) {
            const auto flags = i + 1 < parts.size() ? zmq::send_flags::sndmore | zmq::send_flags::dontwait
                                                    : zmq::send_flags::dontwait;
            // A ROUTER drops a reply to a peer that is gone or full; nothing blocks.
            if (!router_->send(parts[i], flags)) break;
          }
        }
      }
      if (!stopping && (items[1].revents & ZMQ_POLLIN) != 0) {
        for (int i = 0; i < kReadBatch; ++i) {
          zmq::message_t first;
          if (!router_->recv(first, zmq::recv_flags::dontwait)) break;
          std::vector<zmq::message_t> frames;
          bool more = first.more();
          frames.push_back(std::move(first));
          while (more) {
            zmq::message_t next;
            (void)router_->recv(next, zmq::recv_flags::none);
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
              refuse = Status::ResourceExhausted("request of " + std::to_string(size) +
                                                 " bytes exceeds the limit of " +
                                                 std::to_string(options_.max_request_bytes) + " bytes");
            }
          }
          if (refuse.ok()) {
            std::unique_lock<std::mutex> lock(mu_);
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
              ++in_flight_;
              lock.unlock();
              work_cv_.notify_one();
              continue;
            }
          }
          // The frame in the envelope's place names the request id, if anything does.
          const zmq::message_t& probe = frames[envelope];
          SendReply(route, service_->Refuse(probe.data(), probe.size(), refuse, context));
        }
      }
    } catch (const zmq::error_t& e) {
      if (e.num() == ETERM) break;
      spdlog::error("i/o loop: {}", e.what());
    } catch (const std::exception& e) {
      spdlog::error("i/o loop: {}", e.what());
    }
  }
}

void Server::SendReply(std::vector<zmq::message_t>& route, const v1::ReplyEnvelope& reply) {
  for (zmq::message_t& frame : route) {
    if (!router_->send(frame, zmq::send_flags::sndmore | zmq::send_flags::dontwait)) return;
  }
  zmq::message_t msg = Serialize(reply);
  (void)router_->send(msg, zmq::send_flags::dontwait);
}

void Server::WorkerLoop() {
  zmq::socket_t push(context_, zmq::socket_type::push);
  push.set(zmq::sockopt::sndhwm, 0);
  push.set(zmq::sockopt::linger, 1000);
  push.connect(replies_endpoint_);
  while (true) {
    Job job;
    {
      std::unique_lock<std::mutex> lock(mu_);
      work_cv_.wait(lock, [this] { return !queue_.empty() || workers_exit_; });
      if (queue_.empty()) break;
      job = std::move(queue_.front());
      queue_.pop_front();
      queued_bytes_ -= job.request.size();
    }
    v1::ReplyEnvelope reply;
    try {
      reply = service_->HandleBytes(job.request.data(), job.request.size(), job.context);
    } catch (const std::exception& e) {
      reply.Clear();
      reply.set_code(v1::INTERNAL);
      reply.set_message(std::string("unexpected error: ") + e.what());
    }
    job.request = zmq::message_t();  // free the request before the reply is queued
    try {
      for (zmq::message_t& frame : job.route) push.send(frame, zmq::send_flags::sndmore);
      zmq::message_t msg = Serialize(reply);
      push.send(msg, zmq::send_flags::none);
    } catch (const zmq::error_t& e) {
      spdlog::error("worker: cannot hand a reply to the i/o thread: {}", e.what());
    }
  }
}

}  // namespace traceflow::server
