// WsServer: the WebSocket server transport of the policy server, on websocketpp 0.8 with
// standalone asio. websocketpp 0.8.2 does not compile as C++20 with GCC 12, so this file and
// ws_transport.cc are compiled as C++17 (their own target) and this header uses std types
// only; PolicyServer (C++20) drives it through these callbacks.
//
// Threading: Run() runs the asio event loop in the calling thread; every callback is called
// from that thread, one at a time. Stop() is thread-safe.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>

namespace traceflow::serving::ws {

struct Callbacks {
  // A connection opened (after the handshake). Return true and set `first_frame` to the
  // binary frame to send first; return false and set `error` to refuse it (the error is
  // sent as a text frame, then the connection closes).
  std::function<bool(std::uint64_t id, std::string* first_frame, std::string* error)> on_open;
  // One frame. Return true with `reply` to send it as a binary frame; return false with
  // `reply` holding the error: it is sent as a text frame and the connection closes.
  std::function<bool(std::uint64_t id, const std::string& payload, bool binary, std::string* reply)> on_message;
  // The connection `id` (one that on_open accepted) is gone.
  std::function<void(std::uint64_t id)> on_close;
  // One line of diagnostics (refused requests, socket errors); may be empty.
  std::function<void(const std::string& line)> log;
};

struct WsOptions {
  std::string host = "127.0.0.1";
  int port = 8000;  // 0: a free port
  std::size_t max_message_bytes = 64u << 20;
};

class WsServer {
 public:
  // Binds and listens. Returns nullptr with `error` set when it cannot.
  static std::unique_ptr<WsServer> Create(const WsOptions& options, Callbacks callbacks, std::string* error);
  ~WsServer();
  WsServer(const WsServer&) = delete;
  WsServer& operator=(const WsServer&) = delete;

  // The bound port.
  int port() const;
  // Serves until Stop(); returns "" after a Stop, else what failed.
  std::string Run();
  // Stops listening, closes every connection (going away) and makes Run return within about
  // a second even if a peer does not answer the close. Thread-safe; idempotent.
  void Stop();

 private:
  struct Impl;
  explicit WsServer(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace traceflow::serving::ws
