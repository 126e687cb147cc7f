// Timing of a call for deadline tests on a shared machine. A call's wall time includes time
// in which the process was runnable but waiting for a CPU (other processes, parallel tests,
// sanitizers): no code returns on time while it, or the thread holding a lock it needs, is
// not scheduled. Linux reports that wait per thread (/proc/self/task/*/schedstat); a deadline
// test charges the call its wall time minus the longest such wait of any thread of the
// process during the call, and still reports the wall time. Anything else the call waits
// for (a socket, a sleep, a lock whose holder runs) stays charged, so a call that overruns
// its deadline by itself fails the test.
#pragma once

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <string>

namespace traceflow::testing {

// The documented bound (docs/client.md, "Deadlines"; docs/sidecar.md, "Timing"): a client
// call, and a sidecar query's retrieval, return within the deadline plus this much charged
// time. Deadline tests hold every call to it except one scheduling hiccup per phase (never
// later than a second deadline).
inline constexpr std::chrono::microseconds kDeadlineOvershoot{1000};

// Nanoseconds each thread of this process has spent waiting on a run queue, by thread id
// (Linux /proc/self/task/<tid>/schedstat); empty when unknown.
inline std::map<std::string, std::int64_t> RunQueueWaits() {
  std::map<std::string, std::int64_t> out;
  std::error_code ec;
  for (const auto& task : std::filesystem::directory_iterator("/proc/self/task", ec)) {
    std::ifstream in(task.path() / "schedstat");
    std::int64_t on_cpu = 0, waiting = 0;
    if (in >> on_cpu >> waiting) out[task.path().filename().string()] = waiting;
  }
  return out;
}

struct CallTiming {
  std::chrono::microseconds wall{0};     // what a clock on the wall saw
  std::chrono::microseconds starved{0};  // the longest any thread of the process was runnable but not running
  // The time the call is accountable for.
  std::chrono::microseconds charged() const { return wall - starved; }
  std::string ToString() const {
    return "wall " + std::to_string(wall.count()) + " us; the most starved thread waited " +
           std::to_string(starved.count()) + " us for a CPU";
  }
};

// Runs `f()` and returns its timing. The call's thread is not the only one that matters: it
// may wait for a lock held by a libzmq thread (I/O, reaper) that is itself waiting for a CPU,
// so the worst run-queue wait over all threads is what the machine, not the call, spent.
template <typename F>
CallTiming TimeCall(F&& f) {
  const auto w0 = RunQueueWaits();
  const auto t0 = std::chrono::steady_clock::now();
  f();
  const auto t1 = std::chrono::steady_clock::now();
  const auto w1 = RunQueueWaits();
  CallTiming t;
  t.wall = std::chrono::duration_cast<std::chrono::microseconds>(t1 - t0);
  std::int64_t worst_ns = 0;
  for (const auto& [tid, after] : w1) {
    const auto before = w0.find(tid);
    const std::int64_t waited = before == w0.end() ? after : after - before->second;  // new threads: all of it
    worst_ns = std::max(worst_ns, waited);
  }
  t.starved = std::min(t.wall, std::chrono::microseconds(worst_ns / 1000));
  return t;
}

// Worst figures over a series of calls, relative to a deadline.
struct WorstOver {
  std::chrono::microseconds deadline{0};
  std::int64_t wall_us = INT64_MIN;     // worst wall time minus the deadline
  std::int64_t charged_us = INT64_MIN;  // worst charged time minus the deadline
  void Add(const CallTiming& t) {
    wall_us = std::max<std::int64_t>(wall_us, (t.wall - deadline).count());
    charged_us = std::max<std::int64_t>(charged_us, (t.charged() - deadline).count());
  }
  void Print(const char* what) const {
    std::printf("%s: worst return over the %lld ms deadline: %+lld us wall, %+lld us charged\n", what,
                static_cast<long long>(deadline.count() / 1000), static_cast<long long>(wall_us),
                static_cast<long long>(charged_us));
  }
};

}  // namespace traceflow::testing
