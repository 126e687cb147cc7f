// ServerLauncher: runs tracebank-server as a child process for the evaluator, on loopback
// with port * and --endpoint-file, on an embedded SQLite file, and stops it again. A thin
// layer over process::ChildProcess (common/process/child_process.h), which does the work.
//
// No orphans: the child is started with PR_SET_PDEATHSIG (SIGKILL), so it dies with the
// evaluator even if the evaluator is killed; Stop() sends SIGTERM and waits (bounded),
// escalating to SIGKILL; the destructor calls Stop() on every path, errors included.
//
// Thread safety: not thread-safe; one owner starts and stops the server.
#pragma once

#include <chrono>
#include <string>
#include <vector>

#include <sys/types.h>

#include "common/process/child_process.h"
#include "common/status.h"

namespace traceflow::eval {

struct ServerLaunchOptions {
  std::string binary;                              // path of tracebank-server (required)
  std::string db_path;                             // the SQLite file (created if absent)
  std::string endpoint_file;                       // where the server writes its bound endpoint
  std::string log_path;                            // the server's stdout and stderr
  int threads = 2;                                 // --threads of the server
  std::chrono::milliseconds start_timeout{20000};  // to bind and write the endpoint file
  std::chrono::milliseconds stop_timeout{10000};   // after SIGTERM, before SIGKILL
};

class ServerLauncher {
 public:
  ServerLauncher() = default;
  ~ServerLauncher();
  ServerLauncher(const ServerLauncher&) = delete;
  ServerLauncher& operator=(const ServerLauncher&) = delete;

  // Starts the server and waits until it has written its endpoint. UNAVAILABLE (with the
  // tail of its log) when it cannot be spawned, exits early or does not bind in time;
  // FAILED_PRECONDITION when one is already running.
  Status Start(const ServerLaunchOptions& options);
  // SIGTERM, then waits up to stop_timeout (SIGKILL after). INTERNAL when the server's exit
  // code was not 0 (the server is gone either way). OK when none runs.
  Status Stop();

  // The bound endpoint ("tcp://127.0.0.1:PORT"), empty before Start.
  const std::string& endpoint() const { return endpoint_; }
  bool running() const { return child_.pid() > 0; }
  pid_t pid() const { return child_.pid(); }

 private:
  ServerLaunchOptions options_;
  process::ChildProcess child_;
  std::string endpoint_;
};

// The tracebank-server binary the evaluator uses when none is given: `tracebank-server`
// next to the running executable, then in ../server/ and ../../server/ relative to it (the
// build tree's layout). NOT_FOUND listing the places tried.
Result<std::string> FindServerBinary();

// The last `max_bytes` of a file (for error messages); "" when unreadable.
using process::FileTail;

}  // namespace traceflow::eval
