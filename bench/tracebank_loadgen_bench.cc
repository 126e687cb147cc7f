// tracebank_loadgen_bench: a load generator for tracebank-server over its real transport.
//
// It starts the server as a child process on a free loopback port with a temporary
// database (or connects to one with --connect), imports a bank at the paper's scale
// (800 demonstrations × 313 steps at D = 1024 with stride 5 ≈ 50k anchors; --scale for
// less), then measures, in one run:
//   1. the transport floor: the round trip of an empty Health call;
//   2. C concurrent sessions (1, 4, 16, 64 by default), each a thread with its own DEALER
//      socket, querying at a fixed rate (10 Hz) like a robot's control loop: throughput,
//      p50/p99 round trip, errors and deadline misses per level, and the transport
//      overhead (round trip − the server's compute_us);
//   3. the saturation point: the total query rate is stepped up until errors or deadline
//      misses appear.
// It evaluates the targets of docs/operations.md ("Capacity") and prints PASS/FAIL for each.
// Everything is bounded: each level runs for a fixed duration, every wait has a timeout,
// a watchdog ends the run after --max-seconds, and the server is killed at exit (also when
// this process dies: PR_SET_PDEATHSIG). Loopback only unless --connect names another host.
//
// The client side is a raw DEALER socket speaking the envelope of proto/traceflow/v1
// (docs/protocol.md): nothing here needs the client library, so what it measures is the
// server plus the transport. The parts live in bench/loadgen/: options (the flags),
// connection (the DEALER and the envelope), workload (the synthetic bank and its import),
// driver (the sessions and the levels), report (statistics and tables); this file starts
// the server, runs the phases and judges the targets.
#include <netinet/in.h>
#include <signal.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <map>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include <zmq.hpp>

#include "bench/loadgen/connection.h"
#include "bench/loadgen/driver.h"
#include "bench/loadgen/options.h"
#include "bench/loadgen/report.h"
#include "bench/loadgen/workload.h"
#include "common/process/child_process.h"

namespace traceflow::loadgen {
namespace {

// ---- the server child process ---------------------------------------------------------------

// The server's pid for the fatal-signal handler and the watchdog, which cannot use the
// ChildProcess that owns it (Run's); 0 when none runs.
std::atomic<pid_t> g_server_pid{0};

void KillServerNow() {
  const pid_t pid = g_server_pid.exchange(0);
  if (pid > 0) ::kill(pid, SIGKILL);
}

extern "C" void OnFatalSignal(int sig) {
  KillServerNow();  // kill() and _exit() are async-signal-safe
  ::_exit(128 + sig);
}

int FreeLoopbackPort() {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  if (fd < 0) return -1;
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  addr.sin_port = 0;
  socklen_t len = sizeof(addr);
  int port = -1;
  if (::bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) == 0 &&
      ::getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len) == 0) {
    port = ntohs(addr.sin_port);
  }
  ::close(fd);
  return port;
}

// The watchdog ends a run that overruns --max-seconds, server included.
class Watchdog {
 public:
  explicit Watchdog(double seconds) {
    thread_ = std::thread([this, seconds] {
      std::unique_lock lock(mu_);
      if (!cv_.wait_for(lock, duration<double>(seconds), [this] { return done_; })) {
        std::fprintf(stderr, "loadgen: FAIL: the run exceeded --max-seconds %.0f; stopping\n", seconds);
        KillServerNow();
        std::_Exit(3);
      }
    });
  }
  ~Watchdog() {
    {
      std::lock_guard lock(mu_);
      done_ = true;
    }
    cv_.notify_all();
    thread_.join();
  }

 private:
  std::mutex mu_;
  std::condition_variable cv_;
  bool done_ = false;
  std::thread thread_;
};

// The server's stage counters (GetStats.stages): count and total time per stage since start.
using StageTotals = std::map<std::string, std::pair<double, double>>;  // stage -> (count, total ms)

StageTotals FetchStages(Connection& admin) {
  StageTotals out;
  v1::GetStatsReply stats;
  if (!CallOk(admin, "GetStats", v1::GetStatsRequest(), &stats, 2000, milliseconds(5000))) return out;
  for (const auto& st : stats.stages()) out[st.stage()] = {static_cast<double>(st.count()), st.total_ms()};
  return out;
}

// The mean time (ms) of `method`.`stage` between two scrapes of the counters; 0 if none ran.
double StageMean(const StageTotals& before, const StageTotals& after, const std::string& method,
                 const std::string& stage) {
  const std::string key = method + "." + stage;
  const auto a = after.find(key);
  if (a == after.end()) return 0.0;
  const auto b = before.find(key);
  const double n = a->second.first - (b == before.end() ? 0.0 : b->second.first);
  const double t = a->second.second - (b == before.end() ? 0.0 : b->second.second);
  return n > 0 ? t / n : 0.0;
}

// Where a level's mean round trip went: the server's stages (means over the level, from the
// counters' differences) and the rest, outside the server (the client's measured wire time).
void PrintStages(const char* method, const StageTotals& before, const StageTotals& after, const Level& l) {
  auto mean = [&](const std::string& stage) { return StageMean(before, after, method, stage); };
  double wire = 0, rtt = 0;
  for (double v : l.s.wire_us) wire += v;
  for (double v : l.s.rtt_us) rtt += v;
  const double n = static_cast<double>(l.s.rtt_us.size());
  std::printf("  stages, %s, mean ms: round trip %.3f = outside the server %.3f + queue %.3f + parse %.3f + handle "
              "%.3f + encode %.3f + reply %.3f",
              method, n > 0 ? rtt / n / 1000 : 0.0, n > 0 ? wire / n / 1000 : 0.0, mean("queue"), mean("parse"),
              mean("handle"), mean("encode"), mean("reply"));
  if (std::string(method) == "Retrieve") {
    std::printf("; engine %.3f (session wait %.3f, cursors %.3f, success search %.3f, failure search %.3f, windows %.3f)",
                mean("engine.total"), mean("engine.session_wait"), mean("engine.advance"),
                mean("engine.success_search"), mean("engine.failure_search"), mean("engine.windows"));
  }
  std::printf("\n");
}

int Run(const Options& o) {
  PrintMachine();
  Watchdog watchdog(o.max_seconds);
  namespace fs = std::filesystem;

  std::string tmp;
  std::string endpoint = o.connect;
  std::string log_path;
  traceflow::process::ChildProcess server_child;  // killed and reaped on every return
  struct ForgetPid {
    ~ForgetPid() { g_server_pid = 0; }  // before server_child reaps it: no stale pid for the handler
  } forget_pid;
  if (endpoint.empty()) {
    std::string server = o.server;
    if (server.empty()) {
      auto found = traceflow::process::FindNextToExecutable("tracebank-server", {"../server"});
      if (!found.ok()) {
        std::fprintf(stderr, "loadgen: %s (use --server)\n", found.status().message().c_str());
        return 2;
      }
      server = *found;
    }
    if (!traceflow::process::IsExecutable(server)) {
      std::fprintf(stderr, "loadgen: no server binary at %s (use --server)\n", server.c_str());
      return 2;
    }
    std::string pattern = o.tmp_dir + "/tracebank-loadgen-XXXXXX";
    if (::mkdtemp(pattern.data()) == nullptr) {
      std::fprintf(stderr, "loadgen: cannot create a folder under %s\n", o.tmp_dir.c_str());
      return 2;
    }
    tmp = pattern;
    const int port = FreeLoopbackPort();
    endpoint = "tcp://127.0.0.1:" + std::to_string(port);
    log_path = tmp + "/server.log";
    std::vector<std::string> args = {server, "--db", tmp + "/loadgen.db", "--bind", endpoint, "--log-level", "warn"};
    if (o.server_threads > 0) {  // else the server's default
      args.push_back("--threads");
      args.push_back(std::to_string(o.server_threads));
    }
    args.insert(args.end(), o.server_args.begin(), o.server_args.end());
    std::string cmdline;
    for (const auto& a : args) cmdline += (cmdline.empty() ? "" : " ") + a;
    std::printf("server: %s\n", cmdline.c_str());
    traceflow::process::SpawnOptions spawn;
    spawn.argv = args;
    spawn.log_path = log_path;
    spawn.truncate_log = true;
    if (const traceflow::Status s = server_child.Start(spawn); !s.ok()) {
      std::fprintf(stderr, "loadgen: %s\n", s.ToString().c_str());
      return 2;
    }
    g_server_pid = server_child.pid();
  }

  zmq::context_t ctx(2);
  int rc = 0;
  {
    Connection admin(ctx, endpoint);
    // Wait until the server answers Health (bounded).
    const auto answers_health = [&] {
      const Reply r = admin.Call("Health", v1::HealthRequest().SerializeAsString(), 500, milliseconds(500));
      return r.answered && r.code == 0;
    };
    if (server_child.pid() > 0) {
      const traceflow::Status ready =
          traceflow::process::WaitUntilReady(server_child, answers_health, std::chrono::seconds(30), milliseconds(0));
      if (!ready.ok()) {
        g_server_pid = 0;
        std::fprintf(stderr, "loadgen: the server did not start: %s\n", ready.ToString().c_str());
        return 2;
      }
    } else {
      bool ready = false;
      for (const auto ready_by = Clock::now() + std::chrono::seconds(30); !ready && Clock::now() < ready_by;) {
        ready = answers_health();
      }
      if (!ready) {
        std::fprintf(stderr, "loadgen: the server did not answer Health within 30 s\n");
        return 2;
      }
    }

    const int n_traces = std::max(1, static_cast<int>(std::lround(o.traces * o.scale)));
    const std::string bank = o.connect.empty() ? "loadgen" : "loadgen-" + std::to_string(::getpid());
    const KeyModel km{o.seed, o.key_dim, o.steps, o.tasks};
    std::printf("bank: %d traces x %d steps, key_dim %d, action_dim %d, stride %d, %d task(s), %.0f%% failures\n",
                n_traces, o.steps, o.key_dim, o.action_dim, o.stride, o.tasks, 100 * o.failure_fraction);
    std::fflush(stdout);
    const auto shape = BuildBank(admin, o, bank, km, n_traces);
    if (!shape) {
      if (!log_path.empty()) std::fprintf(stderr, "server log:\n%s\n", traceflow::process::FileTail(log_path, 4000).c_str());
      KillServerNow();
      return 1;
    }
    std::printf("import: %d traces (%d failures), %lld anchors, %.0f MB of keys in %.1f s (%.0f MB/s of keys)\n",
                shape->traces, shape->failures, static_cast<long long>(shape->anchors), shape->key_bytes / 1e6,
                shape->import_s, shape->mb_per_s);
    if (!log_path.empty()) {
      std::printf("server RSS after import: %s\n",
                  Shell(("grep VmRSS /proc/" + std::to_string(server_child.pid()) + "/status | tr -s ' '").c_str())
                      .c_str());
    }

    const auto floor = MeasureHealth(admin, o.health_calls);
    if (!floor) {
      KillServerNow();
      return 1;
    }
    std::printf("transport floor (Health, %d sequential calls): p50 %.1f us, p99 %.1f us, mean %.1f us\n", floor->n,
                floor->p50_us, floor->p99_us, floor->mean_us);

    LoadContext lc{&o, &ctx, endpoint, bank, km, n_traces, shape->failures};
    std::printf("\nlevels: %.1f Hz per session, %.1f s each, deadline %d ms, K+ %d, K- %d, H %d, n_exec %d\n",
                o.rate_hz, o.duration_s, o.deadline_ms, o.k_pos, o.k_neg, o.horizon, o.n_exec);
    PrintLevelHeader();
    // Health at the same cadence as one session: the floor for the transport overhead.
    StageTotals stages_before = FetchStages(admin);
    const Level paced_health = RunLevel(lc, 1, o.rate_hz, o.duration_s, /*health_only=*/true);
    std::printf("(Health alone, paced)\n");
    PrintLevel(paced_health);
    StageTotals stages_after = FetchStages(admin);
    PrintStages("Health", stages_before, stages_after, paced_health);
    // Warm the trace cache and the page cache a little so that level 1 is not all cold.
    std::printf("(warm-up, not counted)\n");
    PrintLevel(RunLevel(lc, 4, o.rate_hz, std::min(2.0, o.duration_s)));
    std::vector<Level> levels;
    // One session alternating Retrieve and Health tick by tick: transport overhead A/B.
    Level ab_health;
    ab_health.sessions = 1;
    ab_health.rate_hz = o.rate_hz / 2;
    ab_health.duration_s = o.duration_s;
    stages_before = FetchStages(admin);
    Level ab = RunLevel(lc, 1, o.rate_hz, o.duration_s, false, &ab_health.s);
    stages_after = FetchStages(admin);
    ab.rate_hz = o.rate_hz / 2;
    ab_health.loadavg = ab.loadavg;
    std::printf("(A/B: one session alternating Retrieve and Health, %.1f Hz each)\n", o.rate_hz / 2);
    PrintLevel(ab);
    PrintLevel(ab_health);
    PrintStages("Retrieve", stages_before, stages_after, ab);
    PrintStages("Health", stages_before, stages_after, ab_health);
    std::map<int, std::pair<StageTotals, StageTotals>> level_stages;  // sessions -> before, after
    std::map<int, Level> health_floor;                                // sessions -> Health alone
    for (int c : o.levels) {
      stages_before = FetchStages(admin);
      levels.push_back(RunLevel(lc, c, o.rate_hz, o.duration_s));
      PrintLevel(levels.back());
      stages_after = FetchStages(admin);
      PrintStages("Retrieve", stages_before, stages_after, levels.back());
      level_stages[c] = {stages_before, stages_after};
      if (c > 1) {
        // The same sessions and cadence with empty Health calls: what this machine and the
        // transport alone miss at this rate (the floor under the level's misses).
        health_floor[c] = RunLevel(lc, c, o.rate_hz, o.duration_s, /*health_only=*/true);
        std::printf("(Health alone, paced, %d sessions: the floor at this rate)\n", c);
        PrintLevel(health_floor[c]);
      }
    }
    for (const Level& l : levels) {
      if (l.sessions == 1 || l.sessions == 16) PrintComputeByPlace(l);
    }

    // Saturation: the first step with a miss ends the zero-miss search; stepping goes on
    // (for the knee) until two steps in a row miss more than --sat-stop-misses of their ticks.
    std::vector<Level> sat;
    double best_rate = 0;        // highest achieved rate with zero misses, below the first miss
    double best_rate_1pct = 0;   // highest achieved rate with at most 1% misses
    std::string first_fail;
    if (o.saturation) {
      std::printf("\nsaturation: %d sessions, total rate x%.2f per step, %.1f s each\n", o.sat_sessions, o.sat_factor,
                  o.sat_duration_s);
      PrintLevelHeader();
      double total = o.sat_start_hz;
      int over_in_a_row = 0;  // one bad 5 s window on a shared VM is not the knee
      for (int i = 0; i < o.sat_max_steps; ++i, total *= o.sat_factor) {
        sat.push_back(RunLevel(lc, o.sat_sessions, total / o.sat_sessions, o.sat_duration_s));
        const Samples& s = sat.back().s;
        PrintLevel(sat.back());
        const double achieved = static_cast<double>(s.ok) / o.sat_duration_s;
        const double miss_fraction =
            s.sent == 0 ? 1.0 : static_cast<double>(s.Misses()) / static_cast<double>(s.sent + s.late_ticks);
        if (miss_fraction <= 0.01) best_rate_1pct = std::max(best_rate_1pct, achieved);
        if (first_fail.empty()) {
          if (s.Misses() > 0 || s.ok == 0) {
            std::ostringstream why;
            why << total << " Hz (" << s.timeouts << " timeouts, " << s.late_ticks << " late ticks, " << s.ErrorCount()
                << " errors)";
            first_fail = why.str();
          } else {
            best_rate = achieved;
          }
        }
        over_in_a_row = miss_fraction > o.sat_stop_misses ? over_in_a_row + 1 : 0;
        if (over_in_a_row >= 2 || s.ok == 0) break;
      }
    }

    // Cross-check with the server's own view.
    v1::GetStatsReply stats;
    if (CallOk(admin, "GetStats", v1::GetStatsRequest(), &stats, 2000, milliseconds(5000))) {
      for (const auto& m : stats.methods()) {
        if (m.method() != std::string(kMethodPrefix) + "Retrieve") continue;
        std::uint64_t errors = 0;
        std::string by_code;
        for (const auto& [code, n] : m.errors_by_code()) {
          errors += n;
          by_code += (by_code.empty() ? "" : ", ") + code + " " + std::to_string(n);
        }
        std::printf("\nserver GetStats, Retrieve (whole run): %llu requests, %llu errors (%s), p50 %.2f ms (latest "
                    "4096), p99 %.2f ms, max %.2f ms\n",
                    static_cast<unsigned long long>(m.requests()), static_cast<unsigned long long>(errors),
                    by_code.empty() ? "none" : by_code.c_str(), m.p50_ms(), m.p99_ms(), m.max_ms());
      }
      std::printf("server search combining: %llu searches in %llu passes over the keys, %llu answered by a "
                  "shared pass, largest batch %llu\n",
                  static_cast<unsigned long long>(stats.searches()),
                  static_cast<unsigned long long>(stats.search_passes()),
                  static_cast<unsigned long long>(stats.batched_searches()),
                  static_cast<unsigned long long>(stats.largest_batch()));
    }

    if (!log_path.empty()) {
      std::printf("server RSS at the end: %s\n",
                  Shell(("grep VmRSS /proc/" + std::to_string(server_child.pid()) + "/status | tr -s ' '").c_str())
                      .c_str());
    }

    // ---- targets ----
    std::printf("\ntargets:\n");
    const Level* one = nullptr;
    const Level* sixteen = nullptr;
    for (const auto& l : levels) {
      if (l.sessions == 1) one = &l;
      if (l.sessions == 16) sixteen = &l;
    }
    if (one != nullptr && !one->s.rtt_us.empty()) {
      const double service = Percentile(one->s.rtt_us, 0.5);
      const double over = Percentile(one->s.overhead_us, 0.5);
      const double wire = Percentile(one->s.wire_us, 0.5);
      std::printf("  single-session service time (p50 round trip at 1 session): %.3f ms (compute p50 %.3f ms)\n",
                  service / 1e3, Percentile(one->s.compute_us, 0.5) / 1e3);
      const double paced = Percentile(paced_health.s.rtt_us, 0.5);
      const double ab_over = Percentile(ab.s.overhead_us, 0.5);
      const double ab_wire = Percentile(ab.s.wire_us, 0.5);
      const double ab_health_p50 = Percentile(ab_health.s.rtt_us, 0.5);
      const bool ok = ab_over <= 2 * ab_health_p50;
      std::printf("  [%s] transport overhead (A/B, same session) p50 %.1f us (round trip - compute_us; outside the "
                  "server %.1f us) <= 2 x Health p50 %.1f us\n",
                  ok ? "PASS" : "FAIL", ab_over, ab_wire, ab_health_p50);
      std::printf("         at 1 session: overhead p50 %.1f us (outside the server %.1f us); Health paced alone p50 "
                  "%.1f us, back-to-back p50 %.1f us\n",
                  over, wire, paced, floor->p50_us);
      // Issue targets for the round trip and the compute per query (docs/operations.md §7).
      for (const Level* l : {one, sixteen}) {
        if (l == nullptr || l->s.overhead_us.empty()) continue;
        const double o50 = Percentile(l->s.overhead_us, 0.5);
        std::printf("  [%s] Retrieve overhead at %d session(s): p50 %.1f us <= 2 x Health paced alone p50 %.1f us\n",
                    o50 <= 2 * paced ? "PASS" : "FAIL", l->sessions, o50, paced);
      }
      const auto st = level_stages.find(1);
      if (st != level_stages.end()) {
        auto mean = [&](const std::string& stage) {
          return StageMean(st->second.first, st->second.second, "Retrieve", stage);
        };
        const double total = mean("engine.total"), scan = mean("engine.success_search");
        if (scan > 0) {
          std::printf("  [%s] compute per query at 1 session: mean %.3f ms <= 1.25 x the success search's mean %.3f ms "
                      "(ratio %.2f; means, from the server's stage totals)\n",
                      total <= 1.25 * scan ? "PASS" : "FAIL", total, scan, total / scan);
        }
        const double c50 = Percentile(one->s.compute_us, 0.5), c99 = Percentile(one->s.compute_us, 0.99);
        std::printf("  [%s] compute tail at 1 session: p99 %.3f ms <= 2 x p50 %.3f ms\n", c99 <= 2 * c50 ? "PASS" : "FAIL",
                    c99 / 1e3, c50 / 1e3);
      }
      if (sixteen != nullptr) {
        const double p99 = Percentile(sixteen->s.rtt_us, 0.99);
        const bool ok16 = sixteen->s.Misses() == 0 && p99 <= 3 * service;
        std::printf("  [%s] 16 sessions x %.0f Hz: %llu errors/misses, p99 %.3f ms <= 3 x %.3f ms = %.3f ms\n",
                    ok16 ? "PASS" : "FAIL", sixteen->rate_hz, static_cast<unsigned long long>(sixteen->s.Misses()),
                    p99 / 1e3, service / 1e3, 3 * service / 1e3);
        if (const auto f = health_floor.find(16); f != health_floor.end() && !f->second.s.rtt_us.empty()) {
          const Samples& h = f->second.s;
          std::uint64_t slow = 0;
          for (double v : h.rtt_us) slow += v > o.deadline_ms * 1e3 ? 1 : 0;
          std::printf(
              "  [info] the floor at 16 sessions x %.0f Hz, empty Health at the same cadence: %llu of %llu "
              "missed or over %d ms, p99 %.3f ms, max %.3f ms\n",
              sixteen->rate_hz, static_cast<unsigned long long>(h.Misses() + slow),
              static_cast<unsigned long long>(h.sent), o.deadline_ms, Percentile(h.rtt_us, 0.99) / 1e3,
              *std::max_element(h.rtt_us.begin(), h.rtt_us.end()) / 1e3);
        }
      }
    }
    if (o.saturation) {
      std::printf("  saturation (%d sessions, deadline %d ms): highest total rate with zero errors and misses "
                  "%.1f Hz (first step with a miss: %s); highest with <= 1%% misses %.1f Hz\n",
                  o.sat_sessions, o.deadline_ms, best_rate, first_fail.empty() ? "none" : first_fail.c_str(),
                  best_rate_1pct);
    }
    bool any_error = false;
    for (const auto& l : levels) any_error = any_error || l.s.ErrorCount() > 0;
    rc = 0;
    if (any_error) std::printf("  note: some level had error replies (see the errors column)\n");
  }

  if (server_child.pid() > 0) {
    const traceflow::Result<int> status = server_child.Stop(std::chrono::seconds(20));
    g_server_pid = 0;
    std::printf("server stopped (exit status %d)\n", status.ok() ? *status : -1);
  }
  if (!tmp.empty()) {
    if (o.keep) {
      std::printf("kept %s\n", tmp.c_str());
    } else {
      std::error_code ec;
      fs::remove_all(tmp, ec);
    }
  }
  return rc;
}

}  // namespace
}  // namespace traceflow::loadgen

int main(int argc, char** argv) {
  using namespace traceflow::loadgen;
  const Options o = ParseFlags(argc, argv);
  struct sigaction sa{};
  sa.sa_handler = OnFatalSignal;
  ::sigaction(SIGINT, &sa, nullptr);
  ::sigaction(SIGTERM, &sa, nullptr);
  ::sigaction(SIGHUP, &sa, nullptr);
  try {
    const int rc = Run(o);
    KillServerNow();
    return rc;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "loadgen: %s\n", e.what());
    KillServerNow();
    return 1;
  }
}
