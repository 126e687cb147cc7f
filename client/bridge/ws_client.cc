#include "client/bridge/ws_client.h"

#include <chrono>
#include <condition_variable>
#include <deque>
#include <exception>
#include <mutex>
#include <thread>
#include <utility>

#include <websocketpp/client.hpp>
#include <websocketpp/config/asio_no_tls_client.hpp>

namespace traceflow::bridge::ws {

using Endpoint = websocketpp::client<websocketpp::config::asio_client>;

struct WsClient::Impl {
  Endpoint endpoint;
  websocketpp::connection_hdl hdl;
  std::thread thread;
  mutable std::mutex mu;
  std::condition_variable cv;
  std::deque<std::pair<Frame, std::string>> frames;
  bool opened = false;
  bool closed = false;
  std::string close_reason;
};

WsClient::WsClient() : impl_(std::make_unique<Impl>()) {}

WsClient::~WsClient() {
  Close();
  if (impl_->thread.joinable()) impl_->thread.join();
}

std::string WsClient::Connect(const std::string& uri, double timeout_s, std::size_t max_message_bytes) {
  Impl* impl = impl_.get();
  try {
    impl->endpoint.clear_access_channels(websocketpp::log::alevel::all);
    impl->endpoint.clear_error_channels(websocketpp::log::elevel::all);
    impl->endpoint.init_asio();
    impl->endpoint.set_max_message_size(max_message_bytes);
    impl->endpoint.set_open_handler([impl](websocketpp::connection_hdl) {
      std::lock_guard<std::mutex> lock(impl->mu);
      impl->opened = true;
      impl->cv.notify_all();
    });
    auto on_gone = [impl](websocketpp::connection_hdl hdl, bool failed) {
      std::string reason;
      try {
        auto con = impl->endpoint.get_con_from_hdl(hdl);
        reason = failed ? con->get_ec().message() : con->get_remote_close_reason();
        if (reason.empty()) reason = failed ? "connection failed" : "closed by the server";
      } catch (const std::exception& e) {
        reason = e.what();
      }
      std::lock_guard<std::mutex> lock(impl->mu);
      impl->closed = true;
      impl->close_reason = reason;
      impl->cv.notify_all();
    };
    impl->endpoint.set_close_handler([on_gone](websocketpp::connection_hdl hdl) { on_gone(hdl, false); });
    impl->endpoint.set_fail_handler([on_gone](websocketpp::connection_hdl hdl) { on_gone(hdl, true); });
    impl->endpoint.set_message_handler([impl](websocketpp::connection_hdl, Endpoint::message_ptr msg) {
      const bool binary = msg->get_opcode() == websocketpp::frame::opcode::binary;
      std::lock_guard<std::mutex> lock(impl->mu);
      impl->frames.emplace_back(binary ? Frame::kBinary : Frame::kText, msg->get_payload());
      impl->cv.notify_all();
    });
    websocketpp::lib::error_code ec;
    Endpoint::connection_ptr con = impl->endpoint.get_connection(uri, ec);
    if (ec) return "bad uri " + uri + ": " + ec.message();
    con->set_open_handshake_timeout(static_cast<long>(timeout_s * 1000.0));
    impl->hdl = con->get_handle();
    impl->endpoint.connect(con);
    impl->thread = std::thread([impl] {
      try {
        impl->endpoint.run();
      } catch (const std::exception& e) {
        std::lock_guard<std::mutex> lock(impl->mu);
        impl->closed = true;
        impl->close_reason = e.what();
        impl->cv.notify_all();
      }
      std::lock_guard<std::mutex> lock(impl->mu);
      impl->closed = true;
      impl->cv.notify_all();
    });
  } catch (const std::exception& e) {
    return std::string("websocket: ") + e.what();
  }
  std::unique_lock<std::mutex> lock(impl->mu);
  impl->cv.wait_for(lock, std::chrono::duration<double>(timeout_s + 0.5), [impl] { return impl->opened || impl->closed; });
  if (impl->opened && !impl->closed) return "";
  const std::string reason = impl->closed ? impl->close_reason : "handshake timed out";
  lock.unlock();
  Close();
  return "cannot connect to " + uri + ": " + reason;
}

std::string WsClient::SendBinary(const std::string& payload) {
  {
    std::lock_guard<std::mutex> lock(impl_->mu);
    if (!impl_->opened || impl_->closed) return "not connected";
  }
  websocketpp::lib::error_code ec;
  impl_->endpoint.send(impl_->hdl, payload, websocketpp::frame::opcode::binary, ec);
  return ec ? "send failed: " + ec.message() : "";
}

Frame WsClient::Receive(std::string* payload, double timeout_s) {
  std::unique_lock<std::mutex> lock(impl_->mu);
  impl_->cv.wait_for(lock, std::chrono::duration<double>(timeout_s),
                     [this] { return !impl_->frames.empty() || impl_->closed; });
  if (!impl_->frames.empty()) {
    Frame kind = impl_->frames.front().first;
    payload->swap(impl_->frames.front().second);
    impl_->frames.pop_front();
    return kind;
  }
  if (impl_->closed) {
    *payload = impl_->close_reason;
    return Frame::kClosed;
  }
  return Frame::kTimeout;
}

void WsClient::Close() {
  bool was_open = false;
  {
    std::lock_guard<std::mutex> lock(impl_->mu);
    was_open = impl_->opened && !impl_->closed;
  }
  try {
    if (was_open) {
      websocketpp::lib::error_code ec;
      impl_->endpoint.close(impl_->hdl, websocketpp::close::status::normal, "bye", ec);
    }
    // Without waiting for the peer's answer: the asio loop ends once the socket is gone.
    impl_->endpoint.stop_perpetual();
    if (!was_open) impl_->endpoint.stop();
  } catch (const std::exception&) {
  }
  // A peer that never answers the close: stop the loop after a short grace.
  if (impl_->thread.joinable()) {
    std::unique_lock<std::mutex> lock(impl_->mu);
    if (!impl_->cv.wait_for(lock, std::chrono::milliseconds(500), [this] { return impl_->closed; })) {
      lock.unlock();
      impl_->endpoint.stop();
    }
  }
}

bool WsClient::open() const {
  std::lock_guard<std::mutex> lock(impl_->mu);
  return impl_->opened && !impl_->closed;
}

}  // namespace traceflow::bridge::ws
