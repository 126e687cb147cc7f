// The bridge's control loop on this machine (docs/bridge.md, issue 12 "Measure"): tick
// error at 50 Hz (p50 / p99 / max of tick start − deadline), chunk latency and the
// fraction of held ticks, with a guided traceflow-policy-server and the bank on loopback,
// then again after the bank is killed (queries run unguided; the loop must not notice).
// Starts the three processes it needs from the build tree (like deploy/sim-deployment.sh)
// and runs the bridge's ControlLoop in this process on the simulated packing scene.
//
// The loop requests ahead by default (lead from the measured chunk latency, docs/bridge.md
// "Requesting ahead"); --lead-ticks 0 requests after the last row instead.
//
// --no-breaker gives the policy server a sidecar config with the circuit breaker off
// (docs/sidecar.md): every query then waits its deadline on the killed bank.
//
//   bridge_loop_bench [--build DIR] [--episodes N] [--demos M] [--lead-ticks L] [--no-breaker]
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

#include "client/bridge/control_loop.h"
#include "client/bridge/packing_scene.h"
#include "client/bridge/sim_arm.h"
#include "client/bridge/websocket_policy_connection.h"
#include "common/process/child_process.h"

namespace {

using namespace traceflow;
using namespace traceflow::bridge;

// Starts `args` with stdout/stderr appended to `log`; false (with a message) if it cannot.
bool Spawn(process::ChildProcess& child, const std::vector<std::string>& args, const std::string& log) {
  process::SpawnOptions options;
  options.argv = args;
  options.log_path = log;
  const Status st = child.Start(options);
  if (!st.ok()) std::fprintf(stderr, "%s\n", st.ToString().c_str());
  return st.ok();
}

// Runs `args` to completion (at most 5 minutes); its exit code, or -1.
int RunToExit(const std::vector<std::string>& args, const std::string& log) {
  process::SpawnOptions options;
  options.argv = args;
  options.log_path = log;
  const Result<int> rc = process::RunToExit(options, std::chrono::minutes(5));
  return rc.ok() ? *rc : -1;
}

struct Phase {
  std::vector<double> p50, p99, max, lat50, lat99;
  long ticks = 0, held = 0, guided = 0, chunks = 0, late = 0, successes = 0;
  int max_lead = 0;
};

void Print(const char* name, const Phase& p) {
  auto mean = [](const std::vector<double>& v) {
    double s = 0;
    for (double x : v) s += x;
    return v.empty() ? 0.0 : s / static_cast<double>(v.size());
  };
  auto top = [](const std::vector<double>& v) { return v.empty() ? 0.0 : *std::max_element(v.begin(), v.end()); };
  std::printf("%-26s episodes %zu  ticks %ld  tick error p50 %.3f ms  p99 %.3f ms (worst episode %.3f)  max %.3f ms\n",
              name, p.p50.size(), p.ticks, mean(p.p50), mean(p.p99), top(p.p99), top(p.max));
  std::printf("%-26s chunk latency p50 %.2f ms  p99 %.2f ms (worst %.2f)  held ticks %ld (%.2f %%)  guided chunks %ld/%ld\n",
              "", mean(p.lat50), mean(p.lat99), top(p.lat99), p.held,
              100.0 * static_cast<double>(p.held) / std::max(1L, p.ticks), p.guided, p.chunks);
  std::printf("%-26s late chunks %ld  largest lead %d ticks  successes %ld/%zu\n", "", p.late, p.max_lead,
              p.successes, p.p50.size());
}

}  // namespace

int main(int argc, char** argv) {
  std::string build = "build";
  int episodes = 5;
  int demos = 20;
  int lead_ticks = -1;
  bool breaker = true;
  const char* usage =
      "usage: bridge_loop_bench [--build DIR] [--episodes N] [--demos M] [--lead-ticks L] [--no-breaker]\n"
      "  the bridge's 50 Hz loop against a guided policy server and the bank on loopback, then\n"
      "  with the bank killed (docs/bridge.md). --build: the build tree with the binaries\n"
      "  (default build); --lead-ticks 0 requests after the last row; --no-breaker turns the\n"
      "  sidecar's circuit breaker off.\n";
  for (int i = 1; i < argc; ++i) {
    const std::string flag = argv[i];
    if (flag == "--help" || flag == "-h") {
      std::fputs(usage, stdout);
      return 0;
    }
    if (flag == "--no-breaker") {
      breaker = false;
      continue;
    }
    const bool takes_value =
        flag == "--build" || flag == "--episodes" || flag == "--demos" || flag == "--lead-ticks";
    if (!takes_value || i + 1 >= argc) {
      std::fprintf(stderr, "bridge_loop_bench: %s %s\n%s",
                   takes_value ? "missing value after" : "unknown flag", flag.c_str(), usage);
      return 2;
    }
    const char* value = argv[++i];
    if (flag == "--build")
      build = value;
    else if (flag == "--episodes")
      episodes = std::atoi(value);
    else if (flag == "--demos")
      demos = std::atoi(value);
    else
      lead_ticks = std::atoi(value);
  }
  build = std::filesystem::absolute(build).string();
  const std::string work =
      (std::filesystem::temp_directory_path() / ("bridge-bench-" + std::to_string(getpid()))).string();
  std::filesystem::create_directories(work);
  const std::string log = work + "/processes.log";
  if (RunToExit({build + "/client/bridge/traceflow-sim-seed", "--out", work, "--demos", std::to_string(demos)}, log) != 0) {
    std::fprintf(stderr, "traceflow-sim-seed failed (built? --build %s); log %s\n", build.c_str(), log.c_str());
    return 1;
  }
  process::ChildProcess bank;
  const bool bank_started = Spawn(bank,
                                  {build + "/server/tracebank-server", "--db", work + "/bank.db", "--bind",
                                   "tcp://127.0.0.1:*", "--endpoint-file", work + "/bank.endpoint"},
                                  log);
  const Result<std::string> announced = process::WaitForLine(bank, work + "/bank.endpoint", std::chrono::seconds(20));
  const std::string endpoint = announced.ok() ? *announced : "";
  if (!bank_started || endpoint.empty()) {
    std::fprintf(stderr, "tracebank-server did not start; log %s\n", log.c_str());
    return 1;
  }
  const std::string admin = build + "/client/admin/tracebank-admin";
  if (RunToExit({admin, "--server", endpoint, "create", "--bank", "bench", "--action-dim", "3", "--head",
                 work + "/retrieval_head.safetensors"}, log) != 0 ||
      RunToExit({admin, "--server", endpoint, "import", "--bank", "bench", work + "/demos.hdf5", "--keys", "",
                 "--head-inputs", "obs/head_inputs", "--gripper", "gripper", "--task", "packing"}, log) != 0) {
    std::fprintf(stderr, "creating the bank failed; log %s\n", log.c_str());
    return 1;
  }
  std::vector<std::string> policy_args = {build + "/guidance/serving/traceflow-policy-server", "--bank", "bench",
                                          "--bank-endpoint", endpoint, "--port", "0", "--port-file",
                                          work + "/policy.port"};
  if (!breaker) {
    // The policy server's defaults (deadline 20 ms, session deadline 200 ms), breaker off.
    std::ofstream(work + "/sidecar.json")
        << R"({"bank": "bench", "chunk": {"horizon": 10, "dim": 3, "robot_dim": 3}, "deadline_ms": 20, )"
        << R"("session_deadline_ms": 200, "breaker": {"enabled": false}})";
    policy_args.push_back("--sidecar-config");
    policy_args.push_back(work + "/sidecar.json");
  }
  process::ChildProcess policy_server;
  const bool policy_started = Spawn(policy_server, policy_args, log);
  const Result<std::string> port_line =
      process::WaitForLine(policy_server, work + "/policy.port", std::chrono::seconds(20));
  const std::string port = port_line.ok() ? *port_line : "";
  if (!policy_started || port.empty()) {
    std::fprintf(stderr, "traceflow-policy-server did not start; log %s\n", log.c_str());
    return 1;
  }

  WebSocketPolicyOptions ws;
  ws.uri = "ws://127.0.0.1:" + port;
  WebSocketPolicyConnection policy(ws);
  (void)policy.Start();
  if (!policy.WaitConnected(20)) {
    std::fprintf(stderr, "no policy server: %s\n", policy.last_error().c_str());
    return 1;
  }
  const mock::PackingTaskConfig task;
  auto sim = SimArm::Create(PackingScene::ArmConfig(task));
  PackingScene scene(sim->get(), task);
  ControlLoopConfig config;
  config.n_exec = task.n_exec;
  config.max_ticks = task.max_steps + 60;
  config.task = "packing";
  config.lead_ticks = lead_ticks;
  ControlLoop loop(config, PackingScene::Limits(task), sim->get(), &policy, &scene);

  auto run_phase = [&](const char* name, int first_seed) {
    Phase p;
    for (int e = 0; e < episodes; ++e) {
      (void)scene.Reset(static_cast<std::uint64_t>(first_seed + e));
      Result<EpisodeReport> r = loop.RunEpisode(std::string(name) + "-" + std::to_string(e));
      if (!r.ok()) {
        std::fprintf(stderr, "%s\n", r.status().ToString().c_str());
        continue;
      }
      p.p50.push_back(r->tick_error_p50_ms);
      p.p99.push_back(r->tick_error_p99_ms);
      p.max.push_back(r->tick_error_max_ms);
      p.lat50.push_back(r->chunk_latency_p50_ms);
      p.lat99.push_back(r->chunk_latency_p99_ms);
      p.ticks += r->ticks;
      p.held += r->held_ticks;
      p.guided += r->guided_chunks;
      p.chunks += r->chunks;
      p.late += r->late_chunks;
      p.max_lead = std::max(p.max_lead, r->max_lead_ticks);
      p.successes += scene.outcome().success ? 1 : 0;
    }
    return p;
  };
  std::printf("bridge control loop at %.0f Hz, n_exec %d, lead %s, packing mock, %d demos in the bank, breaker %s\n",
              config.rate_hz, config.n_exec, lead_ticks < 0 ? "auto" : std::to_string(lead_ticks).c_str(), demos,
              breaker ? "on" : "off");
  const Phase with_bank = run_phase("bank-up", 100);
  Print("guided, bank on loopback", with_bank);
  bank.Kill();
  const Phase without_bank = run_phase("bank-down", 100);
  Print("bank killed (unguided)", without_bank);
  (void)policy_server.Stop(std::chrono::seconds(10));
  std::filesystem::remove_all(work);
  return 0;
}
