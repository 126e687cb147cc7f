// The real tracebank-server as a child process, and a raw ZeroMQ DEALER to talk to it.
// Every wait is bounded; the destructor kills a child that is still running.
#pragma once

#include <fcntl.h>
#include <signal.h>
#include <spawn.h>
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

#include "traceflow/v1/envelope.pb.h"

extern char** environ;

namespace traceflow::server::testing {

using namespace std::chrono_literals;

// Runs `args` (args[0] = the program) with stdout and stderr to `log`; returns the pid or -1.
inline pid_t Spawn(const std::vector<std::string>& args, const std::string& log) {
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, 1, log.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
  posix_spawn_file_actions_adddup2(&actions, 1, 2);
  std::vector<char*> argv;
  for (const std::string& a : args) argv.push_back(const_cast<char*>(a.c_str()));
  argv.push_back(nullptr);
  pid_t pid = -1;
  const int rc = posix_spawn(&pid, argv[0], &actions, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&actions);
  return rc == 0 ? pid : -1;
}

// Waits up to `timeout` for `pid`; returns its exit code, 128+signal, or nullopt (still running).
inline std::optional<int> WaitFor(pid_t pid, std::chrono::milliseconds timeout) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (true) {
    int status = 0;
    const pid_t r = waitpid(pid, &status, WNOHANG);
    if (r == pid) return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
    if (r < 0) return -1;
    if (std::chrono::steady_clock::now() > end) return std::nullopt;
    std::this_thread::sleep_for(10ms);
  }
}

inline std::string ReadFile(const std::string& path) {
  std::ifstream in(path);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

// Runs a command to completion (bounded); returns its exit code.
inline int RunToExit(const std::vector<std::string>& args, const std::string& log,
                     std::chrono::milliseconds timeout = 20s) {
  const pid_t pid = Spawn(args, log);
  if (pid < 0) return -1;
  std::optional<int> rc = WaitFor(pid, timeout);
  if (!rc) {
    kill(pid, SIGKILL);
    rc = WaitFor(pid, 5s);
    return -2;
  }
  return *rc;
}

class ServerProcess {
 public:
  explicit ServerProcess(std::string dir) : dir_(std::move(dir)) {}
  ~ServerProcess() { Kill(); }
  ServerProcess(const ServerProcess&) = delete;
  ServerProcess& operator=(const ServerProcess&) = delete;

  // Starts the server with `extra` flags on `bind` (default: a free loopback port; a restart
  // passes the endpoint() of the server before it); waits until it has bound.
  ::testing::AssertionResult Start(const std::vector<std::string>& extra,
                                   const std::string& bind = "tcp://127.0.0.1:*") {
    const std::string endpoint_file = dir_ + "/endpoint";
    unlink(endpoint_file.c_str());
    std::vector<std::string> args = {TRACEFLOW_SERVER_BINARY, "--db", db(), "--bind", bind,
                                     "--endpoint-file", endpoint_file, "--log-level", "debug"};
    args.insert(args.end(), extra.begin(), extra.end());
    pid_ = Spawn(args, log());
    if (pid_ < 0) return ::testing::AssertionFailure() << "cannot spawn " << TRACEFLOW_SERVER_BINARY;
    const auto end = std::chrono::steady_clock::now() + 20s;
    while (std::chrono::steady_clock::now() < end) {
      std::string e = ReadFile(endpoint_file);
      if (!e.empty() && e.back() == '\n') {
        e.pop_back();
        endpoint_ = e;
        return ::testing::AssertionSuccess();
      }
      if (std::optional<int> rc = WaitFor(pid_, 0ms)) {
        pid_ = -1;
        return ::testing::AssertionFailure() << "server exited with " << *rc << ":\n" << ReadFile(log());
      }
      std::this_thread::sleep_for(10ms);
    }
    return ::testing::AssertionFailure() << "server did not bind within 20 s:\n" << ReadFile(log());
  }

  // Sends `sig` and waits (bounded) for the exit code; -2 if it had to be killed.
  int Stop(int sig = SIGTERM, std::chrono::milliseconds timeout = 20s) {
    if (pid_ < 0) return -1;
    kill(pid_, sig);
    std::optional<int> rc = WaitFor(pid_, timeout);
    if (!rc) {
      Kill();
      return -2;
    }
    pid_ = -1;
    return *rc;
  }

  void Kill() {
    if (pid_ < 0) return;
    kill(pid_, SIGKILL);
    (void)WaitFor(pid_, 5s);
    pid_ = -1;
  }

  bool running() { return pid_ >= 0 && !WaitFor(pid_, 0ms).has_value(); }
  pid_t pid() const { return pid_; }
  const std::string& endpoint() const { return endpoint_; }
  std::string db() const { return dir_ + "/bank.db"; }
  std::string log() const { return dir_ + "/server.log"; }

 private:
  std::string dir_;
  pid_t pid_ = -1;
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
