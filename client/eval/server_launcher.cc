#include "client/eval/server_launcher.h"

#include <filesystem>
#include <fstream>
#include <optional>
#include <sstream>
#include <thread>

#include <fcntl.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

namespace traceflow::eval {
namespace {

// Waits up to `timeout` for `pid`; its exit code (128 + signal when killed), or nullopt.
std::optional<int> WaitFor(pid_t pid, std::chrono::milliseconds timeout) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (true) {
    int status = 0;
    const pid_t r = waitpid(pid, &status, WNOHANG);
    if (r == pid) return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
    if (r < 0) return -1;
    if (std::chrono::steady_clock::now() >= end) return std::nullopt;
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
}

std::string ReadAll(const std::string& path) {
  std::ifstream in(path);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

bool IsExecutable(const std::string& path) {
  struct stat st {};
  return stat(path.c_str(), &st) == 0 && S_ISREG(st.st_mode) && access(path.c_str(), X_OK) == 0;
}

}  // namespace

std::string FileTail(const std::string& path, std::size_t max_bytes) {
  const std::string all = ReadAll(path);
  return all.size() <= max_bytes ? all : all.substr(all.size() - max_bytes);
}

ServerLauncher::~ServerLauncher() { (void)Stop(); }

Status ServerLauncher::Start(const ServerLaunchOptions& options) {
  if (pid_ > 0) return Status::FailedPrecondition("ServerLauncher: a server is already running");
  if (!IsExecutable(options.binary)) {
    return Status::Unavailable("tracebank-server not found or not executable: " + options.binary);
  }
  options_ = options;
  unlink(options.endpoint_file.c_str());
  const std::vector<std::string> args = {options.binary,
                                         "--db",
                                         options.db_path,
                                         "--bind",
                                         "tcp://127.0.0.1:*",
                                         "--endpoint-file",
                                         options.endpoint_file,
                                         "--threads",
                                         std::to_string(options.threads)};
  std::vector<char*> argv;
  for (const std::string& a : args) argv.push_back(const_cast<char*>(a.c_str()));
  argv.push_back(nullptr);
  // Opened before fork: the child only calls async-signal-safe functions.
  const int log_fd = open(options.log_path.c_str(), O_WRONLY | O_CREAT | O_APPEND | O_CLOEXEC, 0644);
  if (log_fd < 0) return Status::Unavailable("cannot open the server log " + options.log_path);
  const pid_t parent = getpid();
  const pid_t pid = fork();
  if (pid < 0) {
    close(log_fd);
    return Status::Unavailable("fork failed");
  }
  if (pid == 0) {
    // Child: die with the evaluator, whatever kills it.
    prctl(PR_SET_PDEATHSIG, SIGKILL);
    if (getppid() != parent) _exit(127);
    dup2(log_fd, 1);
    dup2(log_fd, 2);
    execv(argv[0], argv.data());
    _exit(127);
  }
  close(log_fd);
  pid_ = pid;
  const auto end = std::chrono::steady_clock::now() + options.start_timeout;
  while (std::chrono::steady_clock::now() < end) {
    std::string e = ReadAll(options.endpoint_file);
    if (!e.empty() && e.back() == '\n') {
      e.pop_back();
      endpoint_ = e;
      return Status::Ok();
    }
    if (std::optional<int> rc = WaitFor(pid_, std::chrono::milliseconds(0))) {
      pid_ = -1;
      return Status::Unavailable("tracebank-server exited with " + std::to_string(*rc) +
                                 " before binding:\n" + FileTail(options.log_path));
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  (void)Stop();
  return Status::Unavailable("tracebank-server did not bind within " +
                             std::to_string(options.start_timeout.count()) + " ms:\n" +
                             FileTail(options.log_path));
}

Status ServerLauncher::Stop() {
  if (pid_ <= 0) return Status::Ok();
  kill(pid_, SIGTERM);
  std::optional<int> rc = WaitFor(pid_, options_.stop_timeout);
  if (!rc) {
    kill(pid_, SIGKILL);
    rc = WaitFor(pid_, std::chrono::milliseconds(5000));
    pid_ = -1;
    return Status::Internal("tracebank-server did not stop within " +
                            std::to_string(options_.stop_timeout.count()) + " ms of SIGTERM: killed");
  }
  pid_ = -1;
  if (*rc != 0) return Status::Internal("tracebank-server exited with " + std::to_string(*rc));
  return Status::Ok();
}

Result<std::string> FindServerBinary() {
  std::error_code ec;
  const std::filesystem::path self = std::filesystem::read_symlink("/proc/self/exe", ec);
  if (ec) return Status::NotFound("cannot resolve /proc/self/exe: pass --server-binary");
  const std::filesystem::path dir = self.parent_path();
  std::string tried;
  for (const std::filesystem::path& candidate :
       {dir / "tracebank-server", dir / ".." / "server" / "tracebank-server",
        dir / ".." / ".." / "server" / "tracebank-server"}) {
    const std::string p = candidate.lexically_normal().string();
    if (IsExecutable(p)) return p;
    tried += (tried.empty() ? "" : ", ") + p;
  }
  return Status::NotFound("tracebank-server not found (tried " + tried + "): pass --server-binary");
}

}  // namespace traceflow::eval
