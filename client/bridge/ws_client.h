// WsClient: one WebSocket client connection on websocketpp 0.8 with standalone asio, for
// the bridge's policy connection. websocketpp 0.8.2 does not compile as C++20 with GCC 12,
// so ws_client.cc is its own C++17 target (traceflow_bridge_ws) and this header uses std
// types only.
//
// Threading: Connect starts the connection's asio thread; SendBinary, Receive and Close may
// be called from one other thread (the policy connection's). Errors are returned as text
// ("" = success): no exception leaves this file.
#pragma once

#include <cstddef>
#include <memory>
#include <string>

namespace traceflow::bridge::ws {

enum class Frame { kTimeout, kBinary, kText, kClosed };

class WsClient {
 public:
  WsClient();
  ~WsClient();  // closes and joins
  WsClient(const WsClient&) = delete;
  WsClient& operator=(const WsClient&) = delete;

  // Opens `uri` (ws://host:port/path), waiting at most timeout_s for the handshake.
  // Returns "" or what failed. Call once per WsClient.
  std::string Connect(const std::string& uri, double timeout_s, std::size_t max_message_bytes = 64u << 20);
  // Queues one binary frame. "" or what failed (closed).
  std::string SendBinary(const std::string& payload);
  // Waits at most timeout_s for the next frame. kClosed once the connection is gone (its
  // reason in *payload) and nothing is left to read.
  Frame Receive(std::string* payload, double timeout_s);
  // Closes (normal closure) without waiting for the peer. Idempotent.
  void Close();
  // True while open.
  bool open() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace traceflow::bridge::ws
