#include "bench/loadgen/options.h"

#include <cstdio>
#include <cstdlib>
#include <sstream>
#include <stdexcept>

namespace traceflow::loadgen {

namespace {

std::vector<int> ParseIntList(const std::string& s) {
  std::vector<int> out;
  std::stringstream in(s);
  std::string item;
  while (std::getline(in, item, ',')) {
    if (!item.empty()) out.push_back(std::stoi(item));
  }
  return out;
}

}  // namespace

[[noreturn]] void Usage(int rc) {
  std::printf(
      "usage: tracebank_loadgen_bench [flags]\n"
      "  --server PATH          tracebank-server binary (default: ../server/tracebank-server\n"
      "                         relative to this binary's folder)\n"
      "  --connect ENDPOINT     use a running server (no child process, loopback or a CurveZMQ-\n"
      "                         free test endpoint); a bank 'loadgen-<pid>' is created in it\n"
      "  --server-arg ARG       extra server flag (repeatable)\n"
      "  --server-threads N     server worker threads (default: the server's own default)\n"
      "  --tmp-dir DIR          where the temporary database goes (default /tmp)\n"
      "  --scale X              × 800 traces (default 1: ~50k anchors, ~1 GB of keys)\n"
      "  --traces N --steps L --key-dim D --action-dim A --stride S --tasks T\n"
      "  --failure-fraction F   share of traces imported as failures (default 0.25)\n"
      "  --levels 1,4,16,64     concurrent sessions per level\n"
      "  --rate HZ              queries per second per session (default 10)\n"
      "  --duration S           seconds per level (default 10)\n"
      "  --deadline-ms MS       per query (default 20, the sidecar's)\n"
      "  --n-exec N --k-pos K --k-neg K --horizon H\n"
      "  --health-calls N       sequential Health calls for the transport floor (default 2000)\n"
      "  --no-saturation        skip the saturation search\n"
      "  --sat-sessions N --sat-start HZ --sat-factor X --sat-duration S --sat-max-steps N\n"
      "  --sat-stop-misses F    stop the saturation steps once two steps in a row miss more than F (0.05)\n"
      "  --settle S             pause after each level (default 2)\n"
      "  --max-seconds S        watchdog for the whole run (default 1800)\n"
      "  --quick                --scale 0.1 --duration 3 --sat-duration 2 --health-calls 500\n"
      "  --keep                 keep the temporary folder (database, server log)\n");
  std::exit(rc);
}

Options ParseFlags(int argc, char** argv) {
  Options o;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto next = [&]() -> std::string {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "loadgen: %s needs a value\n", a.c_str());
        Usage(2);
      }
      return argv[++i];
    };
    try {
      if (a == "--help" || a == "-h") Usage(0);
      else if (a == "--server") o.server = next();
      else if (a == "--connect") o.connect = next();
      else if (a == "--server-arg") o.server_args.push_back(next());
      else if (a == "--server-threads") o.server_threads = std::stoi(next());
      else if (a == "--tmp-dir") o.tmp_dir = next();
      else if (a == "--scale") o.scale = std::stod(next());
      else if (a == "--traces") o.traces = std::stoi(next());
      else if (a == "--steps") o.steps = std::stoi(next());
      else if (a == "--key-dim") o.key_dim = std::stoi(next());
      else if (a == "--action-dim") o.action_dim = std::stoi(next());
      else if (a == "--stride") o.stride = std::stoi(next());
      else if (a == "--tasks") o.tasks = std::stoi(next());
      else if (a == "--failure-fraction") o.failure_fraction = std::stod(next());
      else if (a == "--import-batch-mb") o.import_batch_mb = std::stoi(next());
      else if (a == "--levels") o.levels = ParseIntList(next());
      else if (a == "--rate") o.rate_hz = std::stod(next());
      else if (a == "--duration") o.duration_s = std::stod(next());
      else if (a == "--deadline-ms") o.deadline_ms = std::stoi(next());
      else if (a == "--n-exec") o.n_exec = std::stoi(next());
      else if (a == "--k-pos") o.k_pos = std::stoi(next());
      else if (a == "--k-neg") o.k_neg = std::stoi(next());
      else if (a == "--horizon") o.horizon = std::stoi(next());
      else if (a == "--health-calls") o.health_calls = std::stoi(next());
      else if (a == "--no-saturation") o.saturation = false;
      else if (a == "--sat-sessions") o.sat_sessions = std::stoi(next());
      else if (a == "--sat-start") o.sat_start_hz = std::stod(next());
      else if (a == "--sat-factor") o.sat_factor = std::stod(next());
      else if (a == "--sat-duration") o.sat_duration_s = std::stod(next());
      else if (a == "--sat-max-steps") o.sat_max_steps = std::stoi(next());
      else if (a == "--sat-stop-misses") o.sat_stop_misses = std::stod(next());
      else if (a == "--max-seconds") o.max_seconds = std::stod(next());
      else if (a == "--settle") o.settle_s = std::stod(next());
      else if (a == "--seed") o.seed = std::stoull(next());
      else if (a == "--keep") o.keep = true;
      else if (a == "--quick") {
        o.scale = 0.1;
        o.duration_s = 3;
        o.sat_duration_s = 2;
        o.health_calls = 500;
      } else {
        std::fprintf(stderr, "loadgen: unknown flag %s\n", a.c_str());
        Usage(2);
      }
    } catch (const std::exception&) {
      std::fprintf(stderr, "loadgen: bad value for %s\n", a.c_str());
      Usage(2);
    }
  }
  const bool bad = o.scale <= 0 || o.traces < 1 || o.steps < 1 || o.key_dim < 1 || o.action_dim < 1 ||
                   o.stride < 1 || o.tasks < 1 || o.rate_hz <= 0 || o.duration_s <= 0 ||
                   o.deadline_ms < 1 || o.levels.empty() || o.sat_factor <= 1.0 || o.sat_sessions < 1 ||
                   o.failure_fraction < 0 || o.failure_fraction >= 1 || o.import_batch_mb < 1;
  if (bad) {
    std::fprintf(stderr, "loadgen: a flag is out of range\n");
    Usage(2);
  }
  for (int c : o.levels) {
    if (c < 1 || c > 1024) Usage(2);
  }
  return o;
}

}  // namespace traceflow::loadgen
