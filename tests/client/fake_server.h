// FakeServer: a scripted TraceBank stand-in for client and sidecar tests. A ROUTER socket
// on a loopback ephemeral port, served by one thread; a handler decides per request what
// happens: answer (with one or several envelopes, e.g. a stale id first), delay, drop, or
// reply with an error. Optionally CurveZMQ with a ZAP handler that admits a set of client
// keys. Every request received is recorded (envelope, peer identity, arrival time).
#pragma once

#include <atomic>
#include <chrono>
#include <functional>
#include <mutex>
#include <optional>
#include <set>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#include <google/protobuf/message.h>
#include <zmq.hpp>

#include "common/status.h"
#include "traceflow/v1/envelope.pb.h"

namespace traceflow::testing {

using TestClock = std::chrono::steady_clock;

// What the fake server does with one request.
struct FakeAction {
  std::chrono::milliseconds delay{0};                 // wait this long before replying
  bool drop = false;                                  // never reply
  std::vector<traceflow::v1::ReplyEnvelope> replies;  // sent in order after the delay
};

struct ReceivedRequest {
  traceflow::v1::RequestEnvelope envelope;
  std::string identity;  // the ROUTER's routing id of the peer socket
  TestClock::time_point at;
};

// Server-side Curve settings: the secret key and, if non-empty, the client public keys
// (Z85) the ZAP handler admits; every other client is rejected with status 400.
struct FakeCurve {
  std::string server_public;
  std::string server_secret;
  std::set<std::string> allowed_clients;
};

using FakeHandler = std::function<FakeAction(const traceflow::v1::RequestEnvelope& request, int index)>;

// An OK reply carrying `reply` for `request`.
inline FakeAction Answer(const traceflow::v1::RequestEnvelope& request,
                         const google::protobuf::Message& reply) {
  FakeAction a;
  auto& env = a.replies.emplace_back();
  env.set_request_id(request.request_id());
  env.set_code(traceflow::v1::OK);
  reply.SerializeToString(env.mutable_payload());
  env.set_server_time_us(7);
  return a;
}

// An error reply with `code` and `message`.
inline FakeAction ErrorReply(const traceflow::v1::RequestEnvelope& request, traceflow::v1::StatusCode code,
                             const std::string& message) {
  FakeAction a;
  auto& env = a.replies.emplace_back();
  env.set_request_id(request.request_id());
  env.set_code(code);
  env.set_message(message);
  return a;
}

inline FakeAction Drop() {
  FakeAction a;
  a.drop = true;
  return a;
}

inline FakeAction Delayed(FakeAction a, std::chrono::milliseconds delay) {
  a.delay = delay;
  return a;
}

class FakeServer {
 public:
  explicit FakeServer(FakeHandler handler, std::optional<FakeCurve> curve = std::nullopt,
                      const std::string& bind = "tcp://127.0.0.1:*")
      : handler_(std::move(handler)), curve_(std::move(curve)), router_(context_, zmq::socket_type::router) {
    if (curve_) {
      zap_.emplace(context_, zmq::socket_type::rep);
      zap_->set(zmq::sockopt::linger, 0);
      zap_->bind("inproc://zeromq.zap.01");
      router_.set(zmq::sockopt::curve_server, 1);
      router_.set(zmq::sockopt::curve_secretkey, curve_->server_secret);
      router_.set(zmq::sockopt::zap_domain, "traceflow-test");
    }
    router_.set(zmq::sockopt::linger, 0);
    router_.bind(bind);
    endpoint_ = router_.get(zmq::sockopt::last_endpoint);
    thread_ = std::thread([this] { Run(); });
  }
  ~FakeServer() { Stop(); }
  FakeServer(const FakeServer&) = delete;
  FakeServer& operator=(const FakeServer&) = delete;

  // Stops the thread and closes the socket (peers then see the server vanish).
  void Stop() {
    stop_ = true;
    if (thread_.joinable()) thread_.join();
  }

  const std::string& endpoint() const { return endpoint_; }

  void set_handler(FakeHandler handler) {
    std::lock_guard<std::mutex> lock(mu_);
    handler_ = std::move(handler);
  }

  std::vector<ReceivedRequest> requests() const {
    std::lock_guard<std::mutex> lock(mu_);
    return requests_;
  }

  // Requests received for `method` (a short name, e.g. "Health").
  int count(const std::string& method) const {
    std::lock_guard<std::mutex> lock(mu_);
    int n = 0;
    for (const auto& r : requests_) n += r.envelope.method() == "traceflow.v1.TraceBank/" + method;
    return n;
  }

  int zap_rejections() const { return zap_rejections_; }

 private:
  void Run() {
    while (!stop_) {
      std::vector<zmq::pollitem_t> items{{router_.handle(), 0, ZMQ_POLLIN, 0}};
      if (zap_) items.push_back({zap_->handle(), 0, ZMQ_POLLIN, 0});
      zmq::poll(items.data(), items.size(), std::chrono::milliseconds(5));
      if (zap_ && (items[1].revents & ZMQ_POLLIN)) ServeZap();
      if (!(items[0].revents & ZMQ_POLLIN)) continue;
      std::vector<zmq::message_t> frames;
      while (true) {
        zmq::message_t f;
        if (!router_.recv(f, zmq::recv_flags::dontwait)) break;
        const bool more = f.more();
        frames.push_back(std::move(f));
        if (!more) break;
      }
      if (frames.size() < 2) continue;
      ReceivedRequest rec;
      rec.identity = frames.front().to_string();
      rec.at = TestClock::now();
      if (!rec.envelope.ParseFromArray(frames.back().data(), static_cast<int>(frames.back().size())))
        continue;
      FakeAction action;
      {
        std::lock_guard<std::mutex> lock(mu_);
        requests_.push_back(rec);
        action = handler_(rec.envelope, static_cast<int>(requests_.size()) - 1);
      }
      const auto until = TestClock::now() + action.delay;
      while (!stop_ && TestClock::now() < until) std::this_thread::sleep_for(std::chrono::milliseconds(1));
      if (action.drop || stop_) continue;
      for (const auto& env : action.replies) {
        std::string bytes;
        env.SerializeToString(&bytes);
        router_.send(zmq::buffer(rec.identity), zmq::send_flags::sndmore);
        router_.send(zmq::buffer(bytes), zmq::send_flags::none);
      }
    }
  }

  // ZAP (RFC 27): admit the client keys in `allowed_clients`, reject the rest.
  void ServeZap() {
    std::vector<zmq::message_t> frames;
    while (true) {
      zmq::message_t f;
      if (!zap_->recv(f, zmq::recv_flags::dontwait)) break;
      const bool more = f.more();
      frames.push_back(std::move(f));
      if (!more) break;
    }
    if (frames.size() < 6) return;
    std::string status = "400";
    if (frames.size() >= 7 && frames[5].to_string() == "CURVE" && frames[6].size() == 32) {
      char z85[41] = {};
      zmq_z85_encode(z85, static_cast<const std::uint8_t*>(frames[6].data()), 32);
      if (curve_->allowed_clients.empty() || curve_->allowed_clients.count(z85) > 0) status = "200";
    }
    if (status != "200") ++zap_rejections_;
    const std::string version = frames[0].to_string();
    const std::string request_id = frames[1].to_string();
    zap_->send(zmq::buffer(version), zmq::send_flags::sndmore);
    zap_->send(zmq::buffer(request_id), zmq::send_flags::sndmore);
    zap_->send(zmq::buffer(status), zmq::send_flags::sndmore);
    zap_->send(zmq::str_buffer("test"), zmq::send_flags::sndmore);
    zap_->send(zmq::str_buffer(""), zmq::send_flags::sndmore);
    zap_->send(zmq::str_buffer(""), zmq::send_flags::none);
  }

  FakeHandler handler_;
  std::optional<FakeCurve> curve_;
  zmq::context_t context_{1};
  std::optional<zmq::socket_t> zap_;
  zmq::socket_t router_;
  std::string endpoint_;
  std::thread thread_;
  std::atomic<bool> stop_{false};
  std::atomic<int> zap_rejections_{0};
  mutable std::mutex mu_;
  std::vector<ReceivedRequest> requests_;
};

// A loopback endpoint on which nothing listens (a port just bound and released).
inline std::string UnusedEndpoint() {
  zmq::context_t ctx(1);
  zmq::socket_t s(ctx, zmq::socket_type::router);
  s.set(zmq::sockopt::linger, 0);
  s.bind("tcp://127.0.0.1:*");
  std::string ep = s.get(zmq::sockopt::last_endpoint);
  s.close();
  return ep;
}

}  // namespace traceflow::testing
