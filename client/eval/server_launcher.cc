#include "client/eval/server_launcher.h"

#include <unistd.h>

namespace traceflow::eval {

ServerLauncher::~ServerLauncher() { (void)Stop(); }

Status ServerLauncher::Start(const ServerLaunchOptions& options) {
  if (child_.pid() > 0) return Status::FailedPrecondition("ServerLauncher: a server is already running");
  if (!process::IsExecutable(options.binary)) {
    return Status::Unavailable("tracebank-server not found or not executable: " + options.binary);
  }
  options_ = options;
  endpoint_.clear();
  unlink(options.endpoint_file.c_str());
  process::SpawnOptions spawn;
  spawn.argv = {options.binary,   "--db",          options.db_path,           "--bind",
                "tcp://127.0.0.1:*", "--endpoint-file", options.endpoint_file, "--threads",
                std::to_string(options.threads)};
  spawn.log_path = options.log_path;
  if (Status s = child_.Start(spawn); !s.ok()) return Status::Unavailable(s.message());
  Result<std::string> endpoint = process::WaitForLine(child_, options.endpoint_file, options.start_timeout);
  if (endpoint.ok()) {
    endpoint_ = *endpoint;
    return Status::Ok();
  }
  if (endpoint.status().code() == StatusCode::kUnavailable) {  // it exited
    return Status::Unavailable("tracebank-server exited with " + std::to_string(child_.exit_code().value_or(-1)) +
                               " before binding:\n" + FileTail(options.log_path));
  }
  (void)Stop();
  return Status::Unavailable("tracebank-server did not bind within " +
                             std::to_string(options.start_timeout.count()) + " ms:\n" +
                             FileTail(options.log_path));
}

Status ServerLauncher::Stop() {
  if (child_.pid() <= 0) return Status::Ok();
  Result<int> rc = child_.Stop(options_.stop_timeout);
  if (!rc.ok()) {
    if (rc.status().code() != StatusCode::kDeadlineExceeded) return Status::Ok();  // it was gone already
    return Status::Internal("tracebank-server did not stop within " +
                            std::to_string(options_.stop_timeout.count()) + " ms of SIGTERM: killed");
  }
  if (*rc != 0) return Status::Internal("tracebank-server exited with " + std::to_string(*rc));
  return Status::Ok();
}

Result<std::string> FindServerBinary() {
  Result<std::string> found = process::FindNextToExecutable("tracebank-server", {"../server", "../../server"});
  if (!found.ok()) return Status::NotFound(found.status().message() + ": pass --server-binary");
  return found;
}

}  // namespace traceflow::eval
