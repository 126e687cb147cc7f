// One DEALER connection speaking the envelope of proto/traceflow/v1 (docs/protocol.md),
// with one request in flight; CallOk calls and parses.
#pragma once

#include <cstdint>
#include <cstdio>
#include <string>

#include <zmq.hpp>

#include "bench/loadgen/common.h"

namespace traceflow::loadgen {

inline constexpr const char* kMethodPrefix = "traceflow.v1.TraceBank/";

struct Reply {
  bool answered = false;       // a reply with our request id arrived in time
  int code = -1;               // traceflow.v1.StatusCode
  std::string message;
  std::string payload;
  std::uint64_t server_time_us = 0;
  double rtt_us = 0;
};

// One DEALER socket with one request in flight. Replies to earlier (timed-out) requests are
// dropped by request id. Not thread-safe: one per thread.

// One DEALER socket with one request in flight. Replies to earlier (timed-out) requests are
// dropped by request id. Not thread-safe: one per thread.
class Connection {
 public:
  Connection(zmq::context_t& ctx, const std::string& endpoint)
      : socket_(ctx, zmq::socket_type::dealer) {
    socket_.set(zmq::sockopt::linger, 0);
    socket_.set(zmq::sockopt::rcvhwm, 0);
    socket_.set(zmq::sockopt::sndhwm, 0);
    socket_.connect(endpoint);
  }

  Reply Call(const std::string& method, const std::string& payload, int deadline_ms, milliseconds wait) {
    v1::RequestEnvelope req;
    req.set_method(std::string(kMethodPrefix) + method);
    req.set_request_id(++next_id_);
    req.set_deadline_ms(static_cast<std::uint32_t>(deadline_ms));
    req.set_payload(payload);
    req.set_protocol_version(1);
    req.SerializeToString(&out_);
    Reply r;
    const auto t0 = Clock::now();
    socket_.send(zmq::buffer(out_), zmq::send_flags::none);
    const auto end = t0 + wait;
    while (true) {
      const auto left = duration_cast<milliseconds>(end - Clock::now());
      zmq::pollitem_t item{static_cast<void*>(socket_), 0, ZMQ_POLLIN, 0};
      // A ceiling of the remaining time, so that a reply at the last moment is not missed.
      zmq::poll(&item, 1, left.count() > 0 ? left + milliseconds(1) : milliseconds(0));
      if ((item.revents & ZMQ_POLLIN) == 0) {
        if (Clock::now() >= end) return r;
        continue;
      }
      zmq::message_t msg;
      if (!socket_.recv(msg, zmq::recv_flags::dontwait)) continue;
      // Skip any leading frames (a delimiter); the envelope is the last frame.
      while (msg.more()) {
        if (!socket_.recv(msg, zmq::recv_flags::none)) break;
      }
      const auto t1 = Clock::now();
      v1::ReplyEnvelope env;
      if (!env.ParseFromArray(msg.data(), static_cast<int>(msg.size()))) continue;
      if (env.request_id() != req.request_id()) continue;  // a late reply to an earlier call
      if (t1 > end) return r;  // arrived, but after the caller's deadline
      r.answered = true;
      r.code = env.code();
      r.message = env.message();
      r.payload = std::move(*env.mutable_payload());
      r.server_time_us = env.server_time_us();
      r.rtt_us = duration<double, std::micro>(t1 - t0).count();
      return r;
    }
  }

 private:
  zmq::socket_t socket_;
  std::uint64_t next_id_ = 0;
  std::string out_;
};

// The name of a traceflow.v1.StatusCode ("NO_REPLY" for -1).
std::string CodeName(int code);

// Calls and parses; prints and returns false unless OK.
template <typename Req, typename Rep>
bool CallOk(Connection& conn, const std::string& method, const Req& req, Rep* rep, int deadline_ms,
            milliseconds wait) {
  const Reply r = conn.Call(method, req.SerializeAsString(), deadline_ms, wait);
  if (!r.answered || r.code != 0) {
    std::fprintf(stderr, "loadgen: %s failed: %s %s\n", method.c_str(), CodeName(r.answered ? r.code : -1).c_str(),
                 r.message.c_str());
    return false;
  }
  if (!rep->ParseFromString(r.payload)) {
    std::fprintf(stderr, "loadgen: %s: unparsable reply\n", method.c_str());
    return false;
  }
  return true;
}

// ---- the synthetic bank -----------------------------------------------------------------------

// splitmix64: deterministic, so that a session can regenerate any trace's keys.

}  // namespace traceflow::loadgen
