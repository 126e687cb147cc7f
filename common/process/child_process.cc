#include "common/process/child_process.h"

#include <fcntl.h>
#include <sys/prctl.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <thread>
#include <utility>

namespace traceflow::process {
namespace {

using std::chrono::milliseconds;

std::string Program(const std::vector<std::string>& argv) {
  return std::filesystem::path(argv.front()).filename().string();
}

}  // namespace

ChildProcess::~ChildProcess() { Kill(); }

ChildProcess::ChildProcess(ChildProcess&& other) noexcept
    : pid_(std::exchange(other.pid_, -1)),
      exit_code_(std::exchange(other.exit_code_, std::nullopt)),
      log_path_(std::move(other.log_path_)),
      name_(std::move(other.name_)) {}

ChildProcess& ChildProcess::operator=(ChildProcess&& other) noexcept {
  if (this != &other) {
    Kill();
    pid_ = std::exchange(other.pid_, -1);
    exit_code_ = std::exchange(other.exit_code_, std::nullopt);
    log_path_ = std::move(other.log_path_);
    name_ = std::move(other.name_);
  }
  return *this;
}

Status ChildProcess::Start(const SpawnOptions& options) {
  if (options.argv.empty()) return Status::InvalidArgument("ChildProcess: empty argv");
  if (running()) {
    return Status::FailedPrecondition("ChildProcess: " + Program(options.argv) + " is started while pid " +
                                      std::to_string(pid_) + " still runs");
  }
  if (!IsExecutable(options.argv.front())) {
    return Status::Unavailable("not found or not executable: " + options.argv.front());
  }
  // Everything the child needs is prepared here: after fork it only calls async-signal-safe
  // functions (prctl, getppid, dup2, execv, _exit).
  std::vector<char*> argv;
  argv.reserve(options.argv.size() + 1);
  for (const std::string& a : options.argv) argv.push_back(const_cast<char*>(a.c_str()));
  argv.push_back(nullptr);
  int log_fd = -1;
  if (!options.log_path.empty()) {
    const int flags = O_WRONLY | O_CREAT | O_CLOEXEC | (options.truncate_log ? O_TRUNC : O_APPEND);
    log_fd = ::open(options.log_path.c_str(), flags, 0644);
    if (log_fd < 0) return Status::Unavailable("cannot open the log " + options.log_path + ": " + std::strerror(errno));
  }
  int null_fd = -1;
  if (options.stdin_devnull) null_fd = ::open("/dev/null", O_RDONLY | O_CLOEXEC);
  const pid_t parent = ::getpid();
  const pid_t pid = ::fork();
  if (pid == 0) {
    if (options.die_with_parent) {
      ::prctl(PR_SET_PDEATHSIG, SIGKILL);
      if (::getppid() != parent) ::_exit(127);  // the parent died before prctl
    }
    if (log_fd >= 0) {
      ::dup2(log_fd, 1);
      ::dup2(log_fd, 2);
    }
    if (null_fd >= 0) ::dup2(null_fd, 0);
    ::execv(argv[0], argv.data());
    ::_exit(127);
  }
  const int fork_errno = errno;
  if (log_fd >= 0) ::close(log_fd);
  if (null_fd >= 0) ::close(null_fd);
  if (pid < 0) return Status::Unavailable("fork failed for " + Program(options.argv) + ": " + std::strerror(fork_errno));
  pid_ = pid;
  exit_code_.reset();
  log_path_ = options.log_path;
  name_ = Program(options.argv);
  return Status::Ok();
}

std::optional<int> ChildProcess::WaitFor(milliseconds timeout) {
  if (pid_ <= 0) return exit_code_.has_value() ? exit_code_ : std::optional<int>(-1);
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (true) {
    int status = 0;
    const pid_t r = ::waitpid(pid_, &status, WNOHANG);
    if (r == pid_) {
      exit_code_ = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
      pid_ = -1;
      return exit_code_;
    }
    if (r < 0 && errno != EINTR) {  // not our child any more (reaped elsewhere)
      exit_code_ = -1;
      pid_ = -1;
      return exit_code_;
    }
    if (std::chrono::steady_clock::now() >= end) return std::nullopt;
    std::this_thread::sleep_for(milliseconds(5));
  }
}

Result<int> ChildProcess::Stop(milliseconds grace, int sig) {
  if (pid_ <= 0) return Status::FailedPrecondition("ChildProcess: no child runs");
  ::kill(pid_, sig);  // harmless on one that has ended and waits to be reaped
  if (std::optional<int> rc = WaitFor(grace)) return *rc;
  Kill();
  return Status::DeadlineExceeded(name_ + " did not exit within " + std::to_string(grace.count()) + " ms of signal " +
                                  std::to_string(sig) + ": killed");
}

void ChildProcess::Kill() {
  if (pid_ <= 0) return;
  ::kill(pid_, SIGKILL);
  (void)WaitFor(milliseconds(5000));
}

Status ChildProcess::Signal(int sig) {
  if (pid_ <= 0) return Status::FailedPrecondition("ChildProcess: no child runs");
  if (::kill(pid_, sig) != 0) return Status::Unavailable(std::string("kill failed: ") + std::strerror(errno));
  return Status::Ok();
}

bool ChildProcess::running() { return pid_ > 0 && !WaitFor(milliseconds(0)).has_value(); }

std::string ChildProcess::LogTail(std::size_t max_bytes) const {
  return log_path_.empty() ? std::string() : FileTail(log_path_, max_bytes);
}

Status WaitUntilReady(ChildProcess& child, const std::function<bool()>& ready, milliseconds timeout,
                      milliseconds poll) {
  const auto end = std::chrono::steady_clock::now() + timeout;
  while (true) {
    if (ready()) return Status::Ok();
    if (std::optional<int> rc = child.WaitFor(milliseconds(0))) {
      return Status::Unavailable(child.name() + " exited with " + std::to_string(*rc) + " before it was ready:\n" +
                                 child.LogTail());
    }
    if (std::chrono::steady_clock::now() >= end) {
      return Status::DeadlineExceeded(child.name() + " was not ready within " + std::to_string(timeout.count()) +
                                      " ms:\n" + child.LogTail());
    }
    std::this_thread::sleep_for(poll);
  }
}

Result<std::string> WaitForLine(ChildProcess& child, const std::string& path, milliseconds timeout) {
  std::string line;
  const Status s = WaitUntilReady(
      child,
      [&] {
        line = ReadFile(path);
        return !line.empty() && line.back() == '\n';
      },
      timeout);
  if (!s.ok()) return s;
  line.pop_back();
  return line;
}

Result<int> RunToExit(const SpawnOptions& options, milliseconds timeout) {
  ChildProcess child;
  if (Status s = child.Start(options); !s.ok()) return s;
  if (std::optional<int> rc = child.WaitFor(timeout)) return *rc;
  child.Kill();
  return Status::DeadlineExceeded(Program(options.argv) + " ran past " + std::to_string(timeout.count()) +
                                  " ms: killed");
}

bool IsExecutable(const std::string& path) {
  struct stat st {};
  return ::stat(path.c_str(), &st) == 0 && S_ISREG(st.st_mode) && ::access(path.c_str(), X_OK) == 0;
}

Result<std::string> ExecutableDir() {
  std::error_code ec;
  const std::filesystem::path self = std::filesystem::read_symlink("/proc/self/exe", ec);
  if (ec) return Status::NotFound("cannot resolve /proc/self/exe: " + ec.message());
  return self.parent_path().string();
}

Result<std::string> FindNextToExecutable(const std::string& name, const std::vector<std::string>& relative_dirs) {
  Result<std::string> dir = ExecutableDir();
  if (!dir.ok()) return dir.status();
  std::vector<std::filesystem::path> candidates = {std::filesystem::path(*dir) / name};
  for (const std::string& rel : relative_dirs) candidates.push_back(std::filesystem::path(*dir) / rel / name);
  std::string tried;
  for (const std::filesystem::path& candidate : candidates) {
    const std::string p = candidate.lexically_normal().string();
    if (IsExecutable(p)) return p;
    tried += (tried.empty() ? "" : ", ") + p;
  }
  return Status::NotFound(name + " not found (tried " + tried + ")");
}

Result<std::string> FindOnPath(const std::string& name) {
  const char* path = std::getenv("PATH");
  std::stringstream ss(path != nullptr ? path : "/usr/bin:/bin");
  std::string dir;
  while (std::getline(ss, dir, ':')) {
    if (dir.empty()) continue;
    const std::string candidate = dir + "/" + name;
    if (IsExecutable(candidate)) return candidate;
  }
  return Status::NotFound(name + " is not on PATH");
}

std::string ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

std::string FileTail(const std::string& path, std::size_t max_bytes) {
  const std::string all = ReadFile(path);
  return all.size() <= max_bytes ? all : all.substr(all.size() - max_bytes);
}

}  // namespace traceflow::process
