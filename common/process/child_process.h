// ChildProcess: the project's one way to run another program. A child is started from an
// argv with its stdout and stderr in a log file, waited for (until it writes a ready line
// or answers a probe), and stopped with SIGTERM, then SIGKILL after a grace period. The
// evaluator's ServerLauncher, the tests' ServerProcess and the benchmarks all use it.
//
// No zombies, no orphans: every exit is reaped (WaitFor, Stop, Kill, the destructor); the
// destructor kills and reaps a child that still runs; with die_with_parent (the default)
// the child gets PR_SET_PDEATHSIG(SIGKILL), so it dies with this process whatever kills it.
// Linux delivers that signal when the *thread* that started the child ends: start
// long-lived children from a thread that outlives them.
//
// Thread safety: a ChildProcess has one owner; it is not thread-safe. The free functions
// are safe to call from several threads.
#pragma once

#include <signal.h>
#include <sys/types.h>

#include <chrono>
#include <cstddef>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include "common/status.h"

namespace traceflow::process {

struct SpawnOptions {
  std::vector<std::string> argv;  // argv[0] is the program's path (PATH is not searched)
  std::string log_path;           // the child's stdout and stderr; empty: this process's own
  bool truncate_log = false;      // false: append (a restarted server keeps its earlier log)
  bool stdin_devnull = true;      // false: the child shares this process's stdin
  bool die_with_parent = true;    // PR_SET_PDEATHSIG(SIGKILL) in the child
};

class ChildProcess {
 public:
  ChildProcess() = default;
  ~ChildProcess();  // Kill() when a child still runs
  ChildProcess(ChildProcess&& other) noexcept;
  ChildProcess& operator=(ChildProcess&& other) noexcept;
  ChildProcess(const ChildProcess&) = delete;
  ChildProcess& operator=(const ChildProcess&) = delete;

  // Starts the program. INVALID_ARGUMENT for an empty argv; UNAVAILABLE when the program is
  // not an executable file, the log cannot be opened or fork fails; FAILED_PRECONDITION
  // while an earlier child of this object still runs.
  Status Start(const SpawnOptions& options);

  // Waits up to `timeout` for the child to end and reaps it: its exit code, or 128 + the
  // signal that ended it; nullopt while it still runs. Once reaped, every call returns the
  // same code; -1 when no child was ever started.
  std::optional<int> WaitFor(std::chrono::milliseconds timeout);

  // Sends `sig`, waits up to `grace`, then SIGKILLs (and reaps) a child still running.
  // The exit code (128 + signal when one ended it); DEADLINE_EXCEEDED when it had to be
  // killed (it is gone either way); FAILED_PRECONDITION when none was started or it has been
  // reaped already (a child that ended by itself and was not reaped yet gives its code).
  Result<int> Stop(std::chrono::milliseconds grace, int sig = SIGTERM);

  // SIGKILL and reap (bounded: 5 s); nothing when no child runs.
  void Kill();

  // Sends `sig` (e.g. SIGSTOP) without waiting; FAILED_PRECONDITION when no child runs.
  Status Signal(int sig);

  // True while the child runs (reaps it when it has ended).
  bool running();
  // The child's pid while it runs (before it is reaped); -1 otherwise.
  pid_t pid() const { return pid_; }
  // The exit code once reaped (as WaitFor returns it).
  std::optional<int> exit_code() const { return exit_code_; }
  const std::string& log_path() const { return log_path_; }
  // The program's file name (for messages); "" before Start.
  const std::string& name() const { return name_; }
  // The last `max_bytes` of the log ("" when there is none), for error messages.
  std::string LogTail(std::size_t max_bytes = 2000) const;

 private:
  pid_t pid_ = -1;
  std::optional<int> exit_code_;
  std::string log_path_;
  std::string name_;
};

// Polls `ready` every `poll` until it returns true. UNAVAILABLE (with the exit code and the
// log's tail) when the child ends first; DEADLINE_EXCEEDED (with the log's tail) after
// `timeout`. The child is left running on a deadline: the caller decides.
Status WaitUntilReady(ChildProcess& child, const std::function<bool()>& ready, std::chrono::milliseconds timeout,
                      std::chrono::milliseconds poll = std::chrono::milliseconds(10));

// Waits (as WaitUntilReady) until the file at `path` holds a complete line, the way a
// server announces where it listens (--endpoint-file, --port-file); that line without its
// newline. Remove the file before starting the child.
Result<std::string> WaitForLine(ChildProcess& child, const std::string& path, std::chrono::milliseconds timeout);

// Runs a program to completion: its exit code (128 + signal). DEADLINE_EXCEEDED when it
// runs past `timeout` (it is killed); the errors of ChildProcess::Start.
Result<int> RunToExit(const SpawnOptions& options, std::chrono::milliseconds timeout);

// True when `path` is a regular file this process may execute.
bool IsExecutable(const std::string& path);

// The folder of the running executable (/proc/self/exe); NOT_FOUND when it cannot be read.
Result<std::string> ExecutableDir();

// `name` in the running executable's folder, then in each of `relative_dirs` (relative to
// that folder, in order): the first executable's normalized path. NOT_FOUND listing the
// places tried.
Result<std::string> FindNextToExecutable(const std::string& name, const std::vector<std::string>& relative_dirs = {});

// The first executable `name` in the folders of $PATH (/usr/bin:/bin when unset);
// NOT_FOUND when there is none.
Result<std::string> FindOnPath(const std::string& name);

// The whole file ("" when unreadable), and its last `max_bytes`.
std::string ReadFile(const std::string& path);
std::string FileTail(const std::string& path, std::size_t max_bytes = 2000);

}  // namespace traceflow::process
