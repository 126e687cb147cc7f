// ChildProcess and its helpers against real children (/bin/sh scripts): the exit code and
// the log, a ready line, SIGTERM then SIGKILL for a child that ignores SIGTERM, the errors
// of a child that exits early or is never ready, no zombie and no orphan left behind, and
// finding programs next to the executable and on PATH.
#include "common/process/child_process.h"

#include <gtest/gtest.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <filesystem>
#include <string>
#include <thread>

#include "tests/support/temp_dir.h"

namespace traceflow::process {
namespace {

using namespace std::chrono_literals;
using traceflow::testing::TempDir;

SpawnOptions Shell(const std::string& script, const std::string& log = "") {
  SpawnOptions o;
  o.argv = {"/bin/sh", "-c", script};
  o.log_path = log;
  return o;
}

// True when `pid` no longer names a live process (gone, or a zombie nobody reaped yet).
bool Gone(pid_t pid) {
  if (::kill(pid, 0) != 0) return errno == ESRCH;
  const std::string stat = ReadFile("/proc/" + std::to_string(pid) + "/stat");
  const auto close = stat.rfind(')');
  return stat.empty() || (close != std::string::npos && close + 2 < stat.size() && stat[close + 2] == 'Z');
}

bool BecomesGone(pid_t pid, std::chrono::milliseconds within) {
  for (auto end = std::chrono::steady_clock::now() + within; std::chrono::steady_clock::now() < end;) {
    if (Gone(pid)) return true;
    std::this_thread::sleep_for(10ms);
  }
  return Gone(pid);
}

TEST(ChildProcess, RunToExitReturnsTheExitCodeAndLogsStdoutAndStderr) {
  TempDir dir("process");
  const std::string log = dir.File("run.log");
  Result<int> rc = RunToExit(Shell("echo out; echo err >&2; exit 3", log), 10s);
  ASSERT_TRUE(rc.ok()) << rc.status().ToString();
  EXPECT_EQ(*rc, 3);
  EXPECT_EQ(ReadFile(log), "out\nerr\n");
  // Appends by default; truncate_log starts the log afresh.
  ASSERT_TRUE(RunToExit(Shell("echo again", log), 10s).ok());
  EXPECT_EQ(ReadFile(log), "out\nerr\nagain\n");
  SpawnOptions fresh = Shell("echo fresh", log);
  fresh.truncate_log = true;
  ASSERT_TRUE(RunToExit(fresh, 10s).ok());
  EXPECT_EQ(ReadFile(log), "fresh\n");
}

TEST(ChildProcess, StdinIsDevNullUnlessShared) {
  TempDir dir("process");
  const std::string log = dir.File("stdin.log");
  // `read` fails at once on /dev/null's end of file.
  Result<int> rc = RunToExit(Shell("if read line; then echo got; else echo eof; fi", log), 10s);
  ASSERT_TRUE(rc.ok());
  EXPECT_EQ(ReadFile(log), "eof\n");
}

TEST(ChildProcess, WaitForLineReturnsTheAnnouncedLineAndStopEndsTheChild) {
  TempDir dir("process");
  const std::string file = dir.File("endpoint");
  ChildProcess child;
  ASSERT_TRUE(child.Start(Shell("sleep 0.1; printf 'tcp://127.0.0.1:5' > " + file + "; sleep 0.1; echo 555 >> " +
                                file + "; exec sleep 30", dir.File("log")))
                  .ok());
  const pid_t pid = child.pid();
  ASSERT_GT(pid, 0);
  EXPECT_TRUE(child.running());
  Result<std::string> line = WaitForLine(child, file, 10s);
  ASSERT_TRUE(line.ok()) << line.status().ToString();
  EXPECT_EQ(*line, "tcp://127.0.0.1:5555");  // never the half-written first part
  Result<int> rc = child.Stop(10s);
  ASSERT_TRUE(rc.ok()) << rc.status().ToString();
  EXPECT_EQ(*rc, 128 + SIGTERM);
  EXPECT_FALSE(child.running());
  EXPECT_EQ(child.pid(), -1);
  EXPECT_EQ(child.exit_code(), std::optional<int>(128 + SIGTERM));
  EXPECT_TRUE(Gone(pid));
  // A second Stop has nothing to stop.
  EXPECT_EQ(child.Stop(1s).status().code(), StatusCode::kFailedPrecondition);
}

TEST(ChildProcess, StopKillsAChildThatIgnoresSigterm) {
  TempDir dir("process");
  const std::string file = dir.File("ready");
  ChildProcess child;
  // An ignored signal stays ignored across exec: sleep never sees the SIGTERM.
  ASSERT_TRUE(child.Start(Shell("trap '' TERM; echo ready > " + file + "; exec sleep 30")).ok());
  ASSERT_TRUE(WaitForLine(child, file, 10s).ok());
  const pid_t pid = child.pid();
  const auto start = std::chrono::steady_clock::now();
  Result<int> rc = child.Stop(200ms);
  EXPECT_LT(std::chrono::steady_clock::now() - start, 5s);
  EXPECT_EQ(rc.status().code(), StatusCode::kDeadlineExceeded);
  EXPECT_NE(rc.status().message().find("sh did not exit within 200 ms"), std::string::npos) << rc.status().ToString();
  EXPECT_EQ(child.exit_code(), std::optional<int>(128 + SIGKILL));
  EXPECT_TRUE(Gone(pid));
  // Reaped: this process has no child left to wait for.
  EXPECT_EQ(::waitpid(-1, nullptr, WNOHANG), -1);
}

TEST(ChildProcess, AChildThatExitsBeforeItIsReadyIsUnavailableWithItsLog) {
  TempDir dir("process");
  ChildProcess child;
  ASSERT_TRUE(child.Start(Shell("echo cannot bind >&2; exit 4", dir.File("log"))).ok());
  Result<std::string> line = WaitForLine(child, dir.File("never"), 10s);
  ASSERT_EQ(line.status().code(), StatusCode::kUnavailable);
  EXPECT_NE(line.status().message().find("sh exited with 4 before it was ready"), std::string::npos);
  EXPECT_NE(line.status().message().find("cannot bind"), std::string::npos) << line.status().message();
  EXPECT_EQ(child.exit_code(), std::optional<int>(4));
}

TEST(ChildProcess, ANeverReadyChildMissesTheDeadlineAndTheDestructorKillsIt) {
  TempDir dir("process");
  pid_t pid = -1;
  {
    ChildProcess child;
    ASSERT_TRUE(child.Start(Shell("echo starting; exec sleep 30", dir.File("log"))).ok());
    pid = child.pid();
    int polls = 0;
    const Status s = WaitUntilReady(
        child, [&] { return ++polls < 0; }, 150ms, 10ms);
    EXPECT_EQ(s.code(), StatusCode::kDeadlineExceeded);
    EXPECT_NE(s.message().find("not ready within 150 ms"), std::string::npos) << s.message();
    EXPECT_GE(polls, 3);
    EXPECT_TRUE(child.running()) << "a deadline leaves the child to its owner";
  }
  EXPECT_TRUE(Gone(pid));
  EXPECT_EQ(::waitpid(-1, nullptr, WNOHANG), -1);
}

TEST(ChildProcess, RunToExitKillsAProgramThatRunsTooLong) {
  const auto start = std::chrono::steady_clock::now();
  Result<int> rc = RunToExit(Shell("exec sleep 30"), 100ms);
  EXPECT_EQ(rc.status().code(), StatusCode::kDeadlineExceeded);
  EXPECT_LT(std::chrono::steady_clock::now() - start, 5s);
  EXPECT_EQ(::waitpid(-1, nullptr, WNOHANG), -1);
}

TEST(ChildProcess, StartRejectsWhatCannotRun) {
  TempDir dir("process");
  ChildProcess child;
  EXPECT_EQ(child.Start(SpawnOptions{}).code(), StatusCode::kInvalidArgument);
  SpawnOptions missing;
  missing.argv = {dir.File("no-such-program")};
  const Status s = child.Start(missing);
  EXPECT_EQ(s.code(), StatusCode::kUnavailable);
  EXPECT_NE(s.message().find("no-such-program"), std::string::npos);
  SpawnOptions data;
  data.argv = {dir.Write("data.txt", "not a program")};
  EXPECT_EQ(child.Start(data).code(), StatusCode::kUnavailable);
  EXPECT_EQ(child.Start(Shell("true", dir.File("no-such-folder/log"))).code(), StatusCode::kUnavailable);
  EXPECT_EQ(child.WaitFor(0ms), std::optional<int>(-1)) << "never started";
  ASSERT_TRUE(child.Start(Shell("exec sleep 30")).ok());
  EXPECT_EQ(child.Start(Shell("true")).code(), StatusCode::kFailedPrecondition);
  child.Kill();
  EXPECT_FALSE(child.running());
  EXPECT_EQ(child.exit_code(), std::optional<int>(128 + SIGKILL));
}

TEST(ChildProcess, SignalStopsAndContinuesAChild) {
  TempDir dir("process");
  ChildProcess child;
  ASSERT_TRUE(child.Start(Shell("exec sleep 30")).ok());
  ASSERT_TRUE(child.Signal(SIGSTOP).ok());
  ASSERT_TRUE(child.Signal(SIGCONT).ok());
  EXPECT_TRUE(child.running());
  ASSERT_TRUE(child.Signal(SIGTERM).ok());
  EXPECT_EQ(child.WaitFor(10s), std::optional<int>(128 + SIGTERM));
  EXPECT_EQ(child.Signal(SIGTERM).code(), StatusCode::kFailedPrecondition);
}

TEST(ChildProcess, AMovedChildIsOwnedOnce) {
  ChildProcess a;
  ASSERT_TRUE(a.Start(Shell("exec sleep 30")).ok());
  const pid_t pid = a.pid();
  ChildProcess b(std::move(a));
  EXPECT_EQ(a.pid(), -1);  // NOLINT(bugprone-use-after-move): moved-from is defined empty
  EXPECT_EQ(b.pid(), pid);
  ChildProcess c;
  c = std::move(b);
  EXPECT_EQ(c.pid(), pid);
  EXPECT_TRUE(c.running());
  c.Kill();
  EXPECT_TRUE(Gone(pid));
}

// The child dies with its parent even when the parent is killed and never runs a destructor.
TEST(ChildProcess, TheChildDiesWithItsParent) {
  TempDir dir("process");
  const std::string file = dir.File("grandchild.pid");
  const pid_t parent = ::fork();
  ASSERT_GE(parent, 0);
  if (parent == 0) {
    ChildProcess child;
    if (!child.Start(Shell("echo $$ > " + file + "; exec sleep 30")).ok()) ::_exit(1);
    if (!WaitForLine(child, file, 10s).ok()) ::_exit(2);
    ::kill(::getpid(), SIGKILL);  // no destructor, no Stop
    ::_exit(3);
  }
  int status = 0;
  ASSERT_EQ(::waitpid(parent, &status, 0), parent);
  ASSERT_TRUE(WIFSIGNALED(status)) << "the intermediate parent exited with " << WEXITSTATUS(status);
  std::string text = ReadFile(file);
  ASSERT_FALSE(text.empty());
  const pid_t grandchild = static_cast<pid_t>(std::stol(text));
  EXPECT_TRUE(BecomesGone(grandchild, 5s)) << "pid " << grandchild << " outlived its parent";
}

TEST(FindPrograms, NextToTheExecutableAndOnPath) {
  Result<std::string> dir = ExecutableDir();
  ASSERT_TRUE(dir.ok()) << dir.status().ToString();
  Result<std::string> self = FindNextToExecutable("child_process_test");
  ASSERT_TRUE(self.ok()) << self.status().ToString();
  EXPECT_EQ(*self, (std::filesystem::path(*dir) / "child_process_test").string());
  // The relative folders are tried after the executable's own, in order; the result is normalized.
  TempDir tools("process-tools");
  const std::string tool = tools.Write("bin/tool.sh", "#!/bin/sh\nexit 0\n");
  std::filesystem::permissions(tool, std::filesystem::perms::owner_all);
  const std::string rel = std::filesystem::relative(tools.path(), *dir).string();
  Result<std::string> via = FindNextToExecutable("tool.sh", {"no-such-folder", rel + "/./bin"});
  ASSERT_TRUE(via.ok()) << via.status().ToString();
  EXPECT_EQ(*via, std::filesystem::weakly_canonical(tool).string());
  Result<std::string> missing = FindNextToExecutable("no-such-program", {"../elsewhere"});
  ASSERT_EQ(missing.status().code(), StatusCode::kNotFound);
  EXPECT_NE(missing.status().message().find(*dir + "/no-such-program"), std::string::npos);
  EXPECT_NE(missing.status().message().find("elsewhere/no-such-program"), std::string::npos)
      << missing.status().message();

  Result<std::string> sh = FindOnPath("sh");
  ASSERT_TRUE(sh.ok()) << sh.status().ToString();
  EXPECT_TRUE(IsExecutable(*sh));
  EXPECT_EQ(std::filesystem::path(*sh).filename(), "sh");
  EXPECT_EQ(FindOnPath("no-such-program-traceflow").status().code(), StatusCode::kNotFound);
  EXPECT_FALSE(IsExecutable("/"));
}

}  // namespace
}  // namespace traceflow::process
