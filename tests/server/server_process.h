// The real tracebank-server as a child process, and a raw ZeroMQ DEALER to talk to it.
// The process handling is common/process/child_process.h's; every wait is bounded and the
// destructor kills a child that is still running.
#pragma once

#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <fstream>
#include <optional>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <zmq.hpp>

#include "common/process/child_process.h"
#include "traceflow/v1/envelope.pb.h"

namespace traceflow::server::testing {

using namespace std::chrono_literals;
using process::ReadFile;

// Stops process `pid` (SIGSTOP) and waits, bounded, until the kernel reports it stopped
// (/proc/<pid>/stat state T): kill() only queues the signal, and a server thread running on
// another core may still answer a request sent right after it.
inline ::testing::AssertionResult FreezeProcess(pid_t pid, std::chrono::milliseconds timeout = 2s) {
  if (kill(pid, SIGSTOP) != 0) return ::testing::AssertionFailure() << "kill(SIGSTOP) failed";
  const auto end = std::chrono::steady_clock::now() + timeout;
  const std::string stat_path = "/proc/" + std::to_string(pid) + "/stat";
  while (std::chrono::steady_clock::now() < end) {
    std::ifstream in(stat_path);
    std::string line;
    std::getline(in, line);
    const std::size_t close = line.rfind(')');  // the name may hold spaces: the state follows ") "
    if (close != std::string::npos && close + 2 < line.size() &&
        (line[close + 2] == 'T' || line[close + 2] == 't')) {
      return ::testing::AssertionSuccess();
    }
    std::this_thread::sleep_for(1ms);
  }
  return ::testing::AssertionFailure() << "process " << pid << " did not stop";
}

// Starts `args` (args[0] = the program) with stdout and stderr appended to `log`.
inline ::testing::AssertionResult StartChild(process::ChildProcess& child, const std::vector<std::string>& args,
                                             const std::string& log) {
  process::SpawnOptions options;
  options.argv = args;
  options.log_path = log;
  const Status s = child.Start(options);
  if (!s.ok()) return ::testing::AssertionFailure() << s.ToString();
  return ::testing::AssertionSuccess();
}

// Runs a command to completion (bounded); its exit code, -2 when it had to be killed, -1
// when it could not start.
inline int RunToExit(const std::vector<std::string>& args, const std::string& log,
                     std::chrono::milliseconds timeout = 20s) {
  process::SpawnOptions options;
  options.argv = args;
  options.log_path = log;
  const Result<int> rc = process::RunToExit(options, timeout);
  if (rc.ok()) return *rc;
  return rc.status().code() == StatusCode::kDeadlineExceeded ? -2 : -1;
}

class ServerProcess {
 public:
  explicit ServerProcess(std::string dir) : dir_(std::move(dir)) {}
  ServerProcess(const ServerProcess&) = delete;
  ServerProcess& operator=(const ServerProcess&) = delete;

  // Starts the server with `extra` flags on `bind` (default: a free loopback port; a restart
  // passes the endpoint() of the server before it); waits until it has bound.
  ::testing::AssertionResult Start(const std::vector<std::string>& extra,
                                   const std::string& bind = "tcp://127.0.0.1:*") {
    const std::string endpoint_file = dir_ + "/endpoint";
    unlink(endpoint_file.c_str());
    std::vector<std::string> args = {TRACEFLOW_SERVER_BINARY, "--db", store_.empty() ? db() : store_, "--bind", bind,
                                     "--endpoint-file", endpoint_file, "--log-level", "debug"};
    args.insert(args.end(), extra.begin(), extra.end());
    if (auto started = StartChild(child_, args, log()); !started) return started;
    Result<std::string> endpoint = process::WaitForLine(child_, endpoint_file, 20s);
    if (!endpoint.ok()) {
      child_.Kill();
      return ::testing::AssertionFailure() << endpoint.status().ToString();
    }
    endpoint_ = *endpoint;
    return ::testing::AssertionSuccess();
  }

  // Sends `sig` and waits (bounded) for the exit code; -2 if it had to be killed, -1 when
  // no server was started.
  int Stop(int sig = SIGTERM, std::chrono::milliseconds timeout = 20s) {
    if (child_.pid() < 0) return -1;
    const Result<int> rc = child_.Stop(timeout, sig);
    if (rc.ok()) return *rc;
    return rc.status().code() == StatusCode::kDeadlineExceeded ? -2 : -1;
  }

  void Kill() { child_.Kill(); }
  // The store to serve instead of db(): a PostgreSQL URL (replica tests).
  void set_store(const std::string& store) { store_ = store; }

  bool running() { return child_.running(); }
  pid_t pid() const { return child_.pid(); }
  const std::string& endpoint() const { return endpoint_; }
  std::string db() const { return dir_ + "/bank.db"; }
  std::string log() const { return dir_ + "/server.log"; }

 private:
  std::string dir_;
  std::string store_;
  process::ChildProcess child_;  // its destructor kills a server still running
  std::string endpoint_;
};

// Curve keys of a test client (Z85).
struct ClientKeys {
  std::string server_public;
  std::string public_key;
  std::string secret_key;
};

// A raw DEALER (or REQ) connected to the server; every receive is bounded by a poll timeout.
class RawClient {
 public:
  RawClient(zmq::context_t& ctx, const std::string& endpoint, const ClientKeys* curve = nullptr,
            zmq::socket_type type = zmq::socket_type::dealer)
      : socket_(ctx, type) {
    socket_.set(zmq::sockopt::linger, 0);
    if (curve != nullptr) {
      socket_.set(zmq::sockopt::curve_serverkey, curve->server_public);
      socket_.set(zmq::sockopt::curve_publickey, curve->public_key);
      socket_.set(zmq::sockopt::curve_secretkey, curve->secret_key);
    }
    socket_.connect(endpoint);
  }

  void SendFrames(const std::vector<std::string>& frames) {
    for (std::size_t i = 0; i < frames.size(); ++i) {
      socket_.send(zmq::buffer(frames[i]), i + 1 < frames.size() ? zmq::send_flags::sndmore : zmq::send_flags::none);
    }
  }

  // The frames of the next message, or nullopt after `timeout`.
  std::optional<std::vector<std::string>> RecvFrames(std::chrono::milliseconds timeout = 10s) {
    zmq::pollitem_t item{socket_.handle(), 0, ZMQ_POLLIN, 0};
    if (zmq::poll(&item, 1, timeout) == 0) return std::nullopt;
    std::vector<std::string> frames;
    while (true) {
      zmq::message_t m;
      if (!socket_.recv(m, zmq::recv_flags::dontwait)) break;
      frames.push_back(m.to_string());
      if (!m.more()) break;
    }
    return frames;
  }

  // Sends one envelope (one frame) and returns the one-frame reply, or nullopt on timeout.
  std::optional<traceflow::v1::ReplyEnvelope> Call(const traceflow::v1::RequestEnvelope& request,
                                                   std::chrono::milliseconds timeout = 10s) {
    SendFrames({request.SerializeAsString()});
    return Recv(timeout);
  }

  std::optional<traceflow::v1::ReplyEnvelope> Recv(std::chrono::milliseconds timeout = 10s) {
    auto frames = RecvFrames(timeout);
    if (!frames) return std::nullopt;
    EXPECT_EQ(frames->size(), 1u) << "a reply to a DEALER is one frame";
    traceflow::v1::ReplyEnvelope reply;
    EXPECT_TRUE(reply.ParseFromString(frames->back()));
    return reply;
  }

  zmq::socket_t& socket() { return socket_; }

 private:
  zmq::socket_t socket_;
};

}  // namespace traceflow::server::testing
