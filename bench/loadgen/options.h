// The load generator's flags (tracebank_loadgen_bench --help).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace traceflow::loadgen {

struct Options {
  std::string server;                    // tracebank-server binary; "" = next to this build tree
  std::string connect;                   // use a running server at this endpoint instead
  std::vector<std::string> server_args;  // extra flags for the server
  int server_threads = 0;                // --threads for the server; 0 = the server's default
  std::string tmp_dir = "/tmp";
  double scale = 1.0;                    // × the paper scale (800 traces)
  int traces = 800;                      // before scale
  int steps = 313;                       // per trace
  int key_dim = 1024;
  int action_dim = 7;
  int stride = 5;                        // D
  int tasks = 1;                         // 1: every query's candidates are the whole bank
  double failure_fraction = 0.25;        // of the traces, imported with y = 0
  int import_batch_mb = 16;              // request size for ImportTraces
  std::vector<int> levels = {1, 4, 16, 64};
  double rate_hz = 10.0;                 // per session
  double duration_s = 10.0;              // per level
  int deadline_ms = 20;                  // per Retrieve (the sidecar's default, SPEC §10)
  int n_exec = 5;                        // actions executed between two queries
  int k_pos = 16, k_neg = 8, horizon = 10;
  double query_noise = 0.25;             // the rollout's state is near, not on, a stored trace
  int health_calls = 2000;
  bool saturation = true;
  int sat_sessions = 16;
  double sat_start_hz = 10.0;            // total
  double sat_factor = 1.25;
  double sat_duration_s = 5.0;
  int sat_max_steps = 24;
  double sat_stop_misses = 0.05;         // stop stepping once two steps in a row miss more than this share
  double settle_s = 2.0;                 // pause after each level
  double max_seconds = 1800;             // watchdog for the whole run
  bool keep = false;
  std::uint64_t seed = 12345;
};

// Prints the usage and exits with `rc`.
[[noreturn]] void Usage(int rc);

// The flags; prints the usage and exits with 2 on a bad one.
Options ParseFlags(int argc, char** argv);

}  // namespace traceflow::loadgen
