// Compiled as C++17 (see ws_transport.h).
#include "guidance/serving/ws_transport.h"

#include <atomic>
#include <chrono>
#include <exception>
#include <map>
#include <utility>

#include <asio.hpp>
#include <websocketpp/config/asio_no_tls.hpp>
#include <websocketpp/server.hpp>

namespace traceflow::serving::ws {

namespace {
using Endpoint = websocketpp::server<websocketpp::config::asio>;
using Hdl = websocketpp::connection_hdl;
}  // namespace

struct WsServer::Impl {
  WsOptions options;
  Callbacks callbacks;
  Endpoint endpoint;
  int port = 0;
  std::uint64_t next_id = 1;
  std::map<Hdl, std::uint64_t, std::owner_less<Hdl>> ids;  // accepted connections
  std::atomic<bool> stopping{false};
  std::unique_ptr<asio::steady_timer> stop_timer;

  void Log(const std::string& line) const {
    if (callbacks.log) callbacks.log(line);
  }

  // Sends `text` as a text frame, then closes with 1011 (openpi's INTERNAL_ERROR).
  void FailConnection(Hdl hdl, const std::string& text) {
    websocketpp::lib::error_code ec;
    endpoint.send(hdl, text, websocketpp::frame::opcode::text, ec);
    if (ec) Log("cannot send the error frame: " + ec.message());
    endpoint.close(hdl, websocketpp::close::status::internal_endpoint_error, "request failed", ec);
  }

  void OnOpen(Hdl hdl) {
    const std::uint64_t id = next_id++;
    std::string first, error;
    if (!callbacks.on_open || !callbacks.on_open(id, &first, &error)) {
      Log("connection refused: " + error);
      FailConnection(hdl, error);
      return;
    }
    ids[hdl] = id;
    websocketpp::lib::error_code ec;
    endpoint.send(hdl, first, websocketpp::frame::opcode::binary, ec);
    if (ec) Log("cannot send the metadata frame: " + ec.message());
  }

  void OnMessage(Hdl hdl, const Endpoint::message_ptr& msg) {
    const auto it = ids.find(hdl);
    if (it == ids.end()) return;  // refused or closing
    std::string reply;
    const bool binary = msg->get_opcode() == websocketpp::frame::opcode::binary;
    bool ok = false;
    try {
      ok = callbacks.on_message(it->second, msg->get_payload(), binary, &reply);
    } catch (const std::exception& e) {
      reply = std::string("INTERNAL: ") + e.what();
    }
    websocketpp::lib::error_code ec;
    if (ok) {
      endpoint.send(hdl, reply, websocketpp::frame::opcode::binary, ec);
      if (ec) Log("cannot send a reply: " + ec.message());
    } else {
      Log("request failed: " + reply);
      FailConnection(hdl, reply);
    }
  }

  void OnGone(Hdl hdl) {
    const auto it = ids.find(hdl);
    if (it == ids.end()) return;
    const std::uint64_t id = it->second;
    ids.erase(it);
    if (callbacks.on_close) callbacks.on_close(id);
    if (stopping && ids.empty()) {
      websocketpp::lib::error_code ec;
      endpoint.stop_listening(ec);
      endpoint.stop();  // the last connection closed: no need to wait for the timer
    }
  }

  void OnHttp(Hdl hdl) {
    websocketpp::lib::error_code ec;
    Endpoint::connection_ptr con = endpoint.get_con_from_hdl(hdl, ec);
    if (ec) return;
    if (con->get_resource() == "/healthz") {
      con->set_status(websocketpp::http::status_code::ok);
      con->set_body("OK\n");
    } else {
      con->set_status(websocketpp::http::status_code::not_found);
      con->set_body("not found: the policy server speaks WebSocket (and GET /healthz)\n");
    }
  }

  // In the loop's thread: stop accepting, close every connection, force the end after 1 s.
  void StopInLoop() {
    websocketpp::lib::error_code ec;
    endpoint.stop_listening(ec);
    for (const auto& [hdl, id] : ids) {
      (void)id;
      endpoint.close(hdl, websocketpp::close::status::going_away, "server stopping", ec);
    }
    if (ids.empty()) {
      endpoint.stop();
      return;
    }
    stop_timer = std::make_unique<asio::steady_timer>(endpoint.get_io_service());
    stop_timer->expires_after(std::chrono::seconds(1));
    stop_timer->async_wait([this](const asio::error_code&) { endpoint.stop(); });
  }
};

WsServer::WsServer(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

WsServer::~WsServer() {
  if (impl_ == nullptr) return;
  // Connections still known (a forced stop) are reported gone.
  while (!impl_->ids.empty()) impl_->OnGone(impl_->ids.begin()->first);
}

std::unique_ptr<WsServer> WsServer::Create(const WsOptions& options, Callbacks callbacks, std::string* error) {
  auto impl = std::make_unique<Impl>();
  impl->options = options;
  impl->callbacks = std::move(callbacks);
  Impl* p = impl.get();
  Endpoint& ep = impl->endpoint;
  try {
    ep.clear_access_channels(websocketpp::log::alevel::all);
    ep.clear_error_channels(websocketpp::log::elevel::all);
    websocketpp::lib::error_code ec;
    ep.init_asio(ec);
    if (ec) {
      *error = "cannot initialize asio: " + ec.message();
      return nullptr;
    }
    ep.set_reuse_addr(true);
    ep.set_max_message_size(options.max_message_bytes);
    ep.set_open_handler([p](Hdl hdl) { p->OnOpen(hdl); });
    ep.set_message_handler([p](Hdl hdl, Endpoint::message_ptr msg) { p->OnMessage(hdl, msg); });
    ep.set_close_handler([p](Hdl hdl) { p->OnGone(hdl); });
    ep.set_fail_handler([p](Hdl hdl) { p->OnGone(hdl); });
    ep.set_http_handler([p](Hdl hdl) { p->OnHttp(hdl); });
    if (options.port < 0 || options.port > 65535) {
      *error = "port must be in [0, 65535], got " + std::to_string(options.port);
      return nullptr;
    }
    asio::error_code aec;
    const asio::ip::address address = asio::ip::make_address(options.host, aec);
    if (aec) {
      *error = "invalid host address '" + options.host + "': " + aec.message();
      return nullptr;
    }
    ep.listen(asio::ip::tcp::endpoint(address, static_cast<unsigned short>(options.port)), ec);
    if (ec) {
      *error = "cannot listen on " + options.host + ":" + std::to_string(options.port) + ": " + ec.message();
      return nullptr;
    }
    impl->port = ep.get_local_endpoint(aec).port();
    if (aec) {
      *error = "cannot read the bound port: " + aec.message();
      return nullptr;
    }
    ep.start_accept(ec);
    if (ec) {
      *error = "cannot accept connections: " + ec.message();
      return nullptr;
    }
  } catch (const std::exception& e) {
    *error = std::string("cannot start the WebSocket server: ") + e.what();
    return nullptr;
  }
  return std::unique_ptr<WsServer>(new WsServer(std::move(impl)));
}

int WsServer::port() const { return impl_->port; }

std::string WsServer::Run() {
  try {
    impl_->endpoint.run();
  } catch (const std::exception& e) {
    return std::string("the WebSocket event loop failed: ") + e.what();
  }
  return "";
}

void WsServer::Stop() {
  if (impl_->stopping.exchange(true)) return;
  Impl* p = impl_.get();
  asio::post(impl_->endpoint.get_io_service(), [p] { p->StopInLoop(); });
}

}  // namespace traceflow::serving::ws
