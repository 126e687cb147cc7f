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
// (docs/protocol.md): nothing in this file needs the client library, so what it measures
// is the server plus the transport.
#include <fcntl.h>
#include <netinet/in.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <map>
#include <mutex>
#include <optional>
#include <sstream>
#include <string>
#include <thread>
#include <vector>
#include <zmq.hpp>

#include "traceflow/v1/envelope.pb.h"
#include "traceflow/v1/tensor.pb.h"
#include "traceflow/v1/tracebank.pb.h"

namespace {

namespace v1 = traceflow::v1;
using Clock = std::chrono::steady_clock;
using std::chrono::duration;
using std::chrono::duration_cast;
using std::chrono::microseconds;
using std::chrono::milliseconds;

constexpr const char* kMethodPrefix = "traceflow.v1.TraceBank/";

// ---- options ------------------------------------------------------------------------------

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

std::vector<int> ParseIntList(const std::string& s) {
  std::vector<int> out;
  std::stringstream in(s);
  std::string item;
  while (std::getline(in, item, ',')) {
    if (!item.empty()) out.push_back(std::stoi(item));
  }
  return out;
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

// ---- the server child process ---------------------------------------------------------------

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

// Starts `argv` with stdout and stderr into `log_path`; the child dies with this process.
pid_t Spawn(const std::vector<std::string>& args, const std::string& log_path) {
  std::vector<char*> argv;
  for (const auto& a : args) argv.push_back(const_cast<char*>(a.c_str()));
  argv.push_back(nullptr);
  const pid_t parent = ::getpid();
  const pid_t pid = ::fork();
  if (pid != 0) return pid;
  ::prctl(PR_SET_PDEATHSIG, SIGKILL);
  if (::getppid() != parent) ::_exit(127);
  const int fd = ::open(log_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  if (fd >= 0) {
    ::dup2(fd, 1);
    ::dup2(fd, 2);
    ::close(fd);
  }
  const int devnull = ::open("/dev/null", O_RDONLY);
  if (devnull >= 0) ::dup2(devnull, 0);
  ::execv(argv[0], argv.data());
  ::_exit(127);
}

// SIGTERM, then SIGKILL after `grace`. Returns the exit status (or -1).
int StopServer(std::chrono::seconds grace) {
  const pid_t pid = g_server_pid.exchange(0);
  if (pid <= 0) return -1;
  ::kill(pid, SIGTERM);
  const auto end = Clock::now() + grace;
  int status = 0;
  while (Clock::now() < end) {
    if (::waitpid(pid, &status, WNOHANG) == pid) return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
    std::this_thread::sleep_for(milliseconds(20));
  }
  ::kill(pid, SIGKILL);
  ::waitpid(pid, &status, 0);
  return -1;
}

std::string FileTail(const std::string& path, std::size_t bytes) {
  std::ifstream in(path, std::ios::binary);
  std::string s((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  return s.size() > bytes ? s.substr(s.size() - bytes) : s;
}

// ---- one connection -------------------------------------------------------------------------

struct Reply {
  bool answered = false;       // a reply with our request id arrived in time
  int code = -1;               // traceflow.v1.StatusCode
  std::string message;
  std::string payload;
  std::uint64_t server_time_us = 0;
  double rtt_us = 0;
};

// One DEALER socket with one request in flight. Replies to earlier (timed-out) requests are
// dropped by request id. Not thread-safe: one per thread.
class Connection {
 public:
  Connection(zmq::context_t& ctx, const std::string& endpoint)
      : socket_(ctx, zmq::socket_type::dealer) {
    socket_.set(zmq::sockopt::linger, 0);
    socket_.set(zmq::sockopt::rcvhwm, 0);
    socket_.set(zmq::sockopt::sndhwm, 0);
    socket_.connect(endpoint);
  }

  Reply Call(const std::string& method, const std::string& payload, int deadline_ms, milliseconds wait) {
    v1::RequestEnvelope req;
    req.set_method(std::string(kMethodPrefix) + method);
    req.set_request_id(++next_id_);
    req.set_deadline_ms(static_cast<std::uint32_t>(deadline_ms));
    req.set_payload(payload);
    req.set_protocol_version(1);
    req.SerializeToString(&out_);
    Reply r;
    const auto t0 = Clock::now();
    socket_.send(zmq::buffer(out_), zmq::send_flags::none);
    const auto end = t0 + wait;
    while (true) {
      const auto left = duration_cast<milliseconds>(end - Clock::now());
      zmq::pollitem_t item{static_cast<void*>(socket_), 0, ZMQ_POLLIN, 0};
      // A ceiling of the remaining time, so that a reply at the last moment is not missed.
      zmq::poll(&item, 1, left.count() > 0 ? left + milliseconds(1) : milliseconds(0));
      if ((item.revents & ZMQ_POLLIN) == 0) {
        if (Clock::now() >= end) return r;
        continue;
      }
      zmq::message_t msg;
      if (!socket_.recv(msg, zmq::recv_flags::dontwait)) continue;
      // Skip any leading frames (a delimiter); the envelope is the last frame.
      while (msg.more()) {
        if (!socket_.recv(msg, zmq::recv_flags::none)) break;
      }
      const auto t1 = Clock::now();
      v1::ReplyEnvelope env;
      if (!env.ParseFromArray(msg.data(), static_cast<int>(msg.size()))) continue;
      if (env.request_id() != req.request_id()) continue;  // a late reply to an earlier call
      if (t1 > end) return r;  // arrived, but after the caller's deadline
      r.answered = true;
      r.code = env.code();
      r.message = env.message();
      r.payload = std::move(*env.mutable_payload());
      r.server_time_us = env.server_time_us();
      r.rtt_us = duration<double, std::micro>(t1 - t0).count();
      return r;
    }
  }

 private:
  zmq::socket_t socket_;
  std::uint64_t next_id_ = 0;
  std::string out_;
};

std::string CodeName(int code) {
  if (code < 0) return "NO_REPLY";
  return v1::StatusCode_IsValid(code) ? v1::StatusCode_Name(static_cast<v1::StatusCode>(code))
                                      : "CODE_" + std::to_string(code);
}

// Calls and parses; prints and returns false unless OK.
template <typename Req, typename Rep>
bool CallOk(Connection& conn, const std::string& method, const Req& req, Rep* rep, int deadline_ms,
            milliseconds wait) {
  const Reply r = conn.Call(method, req.SerializeAsString(), deadline_ms, wait);
  if (!r.answered || r.code != 0) {
    std::fprintf(stderr, "loadgen: %s failed: %s %s\n", method.c_str(), CodeName(r.answered ? r.code : -1).c_str(),
                 r.message.c_str());
    return false;
  }
  if (!rep->ParseFromString(r.payload)) {
    std::fprintf(stderr, "loadgen: %s: unparsable reply\n", method.c_str());
    return false;
  }
  return true;
}

// ---- the synthetic bank -----------------------------------------------------------------------

// splitmix64: deterministic, so that a session can regenerate any trace's keys.
inline std::uint64_t Mix(std::uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

class Rng {
 public:
  explicit Rng(std::uint64_t seed) : state_(Mix(seed)) {}
  std::uint64_t Next() { return state_ = Mix(state_); }
  float Uniform() {  // [-1, 1)
    return static_cast<float>(Next() >> 40) * (2.0f / 16777216.0f) - 1.0f;
  }

 private:
  std::uint64_t state_;
};

// Trace t's key at step s before normalization: base_t + a(s)·dir_task + noise(t, s), with
// a(s) running from -1 to 1 over the trace (progress), and
//   base_t = base_task + 0.5·(cos θ1 B1 + sin θ1 B2 + cos θ2 B3 + sin θ2 B4),
// where θ ∈ [0, 2π)² is the trace's latent variation (say, where the object stood) and B
// random directions of the task. So demonstrations of one task at the same progress are
// alike, a trace's nearest neighbours are those with nearby θ (a stable set from one query
// to the next, as with real demonstrations), and steps of one trace change smoothly
// (progress tracking has something to follow).
struct KeyModel {
  std::uint64_t seed;
  int dim;
  int steps;
  int tasks;

  void Base(int trace, std::vector<float>* base, std::vector<float>* dir) const {
    const auto d = static_cast<std::size_t>(dim);
    base->assign(d, 0.0f);
    dir->resize(d);
    const int task = trace % tasks;
    Rng rt(seed ^ (0x7A5Cull + static_cast<std::uint64_t>(task) * 7919ull));
    Rng rb(seed ^ (0xA5A5ull + static_cast<std::uint64_t>(trace) * 1000003ull));
    constexpr float kTwoPi = 6.2831853f;
    const float t1 = kTwoPi * 0.5f * (rb.Uniform() + 1.0f);
    const float t2 = kTwoPi * 0.5f * (rb.Uniform() + 1.0f);
    const std::array<float, 5> w = {1.0f, 0.5f * std::cos(t1), 0.5f * std::sin(t1), 0.5f * std::cos(t2),
                                    0.5f * std::sin(t2)};
    for (float wi : w) {  // base_task, then B1..B4, drawn in this order from the task's stream
      for (std::size_t j = 0; j < d; ++j) (*base)[j] += wi * rt.Uniform();
    }
    for (auto& v : *dir) v = rt.Uniform();
  }

  // Writes the unit key (noise drawn from `noise_seed`) into out[0..dim).
  void Key(const std::vector<float>& base, const std::vector<float>& dir, int step, std::uint64_t noise_seed,
           float noise, float* out) const {
    const float a = steps > 1 ? 2.0f * static_cast<float>(step) / static_cast<float>(steps - 1) - 1.0f : 0.0f;
    Rng rn(noise_seed);
    double sq = 0;
    for (int j = 0; j < dim; ++j) {
      const float v = base[static_cast<std::size_t>(j)] + a * dir[static_cast<std::size_t>(j)] + noise * rn.Uniform();
      out[j] = v;
      sq += static_cast<double>(v) * v;
    }
    const float inv = static_cast<float>(1.0 / std::sqrt(sq));
    for (int j = 0; j < dim; ++j) out[j] *= inv;
  }

  std::uint64_t StepSeed(int trace, int step) const {
    return seed ^ (static_cast<std::uint64_t>(trace) << 32) ^ static_cast<std::uint64_t>(step) ^ 0x5EEDull;
  }
};

void SetTensor(v1::Tensor* t, std::initializer_list<std::int64_t> shape, std::size_t count,
               const std::function<void(float*)>& fill) {
  t->clear_shape();
  for (auto d : shape) t->add_shape(d);
  t->set_dtype(v1::FLOAT32);
  std::string* data = t->mutable_data();
  data->resize(count * sizeof(float));
  std::vector<float> buf(count);
  fill(buf.data());
  std::memcpy(data->data(), buf.data(), data->size());  // little-endian host (x86-64, arm64)
}

struct BankShape {
  int traces = 0;
  int failures = 0;
  std::int64_t anchors = 0;
  double key_bytes = 0;
  double import_s = 0;
  double mb_per_s = 0;
};

bool IsFailure(int trace, int failures, int traces) {
  // Failures spread evenly over the trace indices (and so over the tasks).
  return failures > 0 && (static_cast<std::int64_t>(trace) * failures) % traces < failures;
}

std::string TaskName(int trace, int tasks) { return "task-" + std::to_string(trace % tasks); }

std::optional<BankShape> BuildBank(Connection& conn, const Options& o, const std::string& bank, const KeyModel& km,
                                   int n_traces) {
  BankShape shape;
  shape.traces = n_traces;
  v1::CreateBankRequest create;
  create.set_name(bank);
  create.set_key_dim(static_cast<std::uint32_t>(o.key_dim));
  create.set_action_dim(static_cast<std::uint32_t>(o.action_dim));
  create.set_anchor_stride(static_cast<std::uint32_t>(o.stride));
  v1::CreateBankReply created;
  if (!CallOk(conn, "CreateBank", create, &created, 10000, milliseconds(15000))) return std::nullopt;

  const std::size_t trace_bytes = static_cast<std::size_t>(o.steps) * static_cast<std::size_t>(o.key_dim) * 4;
  const int per_request =
      std::max<int>(1, static_cast<int>((static_cast<std::size_t>(o.import_batch_mb) << 20) / trace_bytes));
  const int failures = static_cast<int>(std::lround(o.failure_fraction * n_traces));
  shape.failures = 0;
  const auto t0 = Clock::now();
  std::vector<float> base, dir;
  for (int first = 0; first < n_traces; first += per_request) {
    v1::ImportTracesRequest req;
    req.set_bank(bank);
    const int last = std::min(n_traces, first + per_request);
    for (int t = first; t < last; ++t) {
      v1::Trace* tr = req.add_traces();
      tr->set_task(TaskName(t, o.tasks));
      const bool failure = IsFailure(t, failures, n_traces);
      shape.failures += failure ? 1 : 0;
      tr->set_success(!failure);
      km.Base(t, &base, &dir);
      SetTensor(tr->mutable_keys(), {o.steps, o.key_dim}, static_cast<std::size_t>(o.steps) * o.key_dim,
                [&](float* out) {
                  for (int s = 0; s < o.steps; ++s) {
                    km.Key(base, dir, s, km.StepSeed(t, s), 0.25f, out + static_cast<std::size_t>(s) * o.key_dim);
                  }
                });
      SetTensor(tr->mutable_actions(), {o.steps, o.action_dim}, static_cast<std::size_t>(o.steps) * o.action_dim,
                [&](float* out) {
                  for (int s = 0; s < o.steps; ++s) {
                    for (int j = 0; j < o.action_dim; ++j) {
                      out[static_cast<std::size_t>(s) * o.action_dim + j] =
                          std::sin(0.02f * static_cast<float>(s) * static_cast<float>(j + 1) + static_cast<float>(t));
                    }
                  }
                });
    }
    v1::ImportTracesReply rep;
    if (!CallOk(conn, "ImportTraces", req, &rep, 600000, milliseconds(600000))) return std::nullopt;
    if (rep.trace_ids_size() != last - first) {
      std::fprintf(stderr, "loadgen: ImportTraces returned %d ids for %d traces\n", rep.trace_ids_size(), last - first);
      return std::nullopt;
    }
    if ((first / per_request) % 10 == 0) {
      std::printf("  imported %d / %d traces (%.1f s)\n", last, n_traces,
                  duration<double>(Clock::now() - t0).count());
      std::fflush(stdout);
    }
  }
  shape.import_s = duration<double>(Clock::now() - t0).count();
  shape.anchors = static_cast<std::int64_t>(n_traces) * ((o.steps + o.stride - 1) / o.stride);
  shape.key_bytes = static_cast<double>(trace_bytes) * n_traces;
  shape.mb_per_s = shape.key_bytes / 1e6 / shape.import_s;
  return shape;
}

// ---- measurements ---------------------------------------------------------------------------

double Percentile(std::vector<double> v, double q) {
  if (v.empty()) return std::nan("");
  std::sort(v.begin(), v.end());
  const auto rank = static_cast<std::size_t>(std::ceil(q * static_cast<double>(v.size())));
  return v[std::min(v.size() - 1, rank == 0 ? 0 : rank - 1)];
}

struct Samples {
  std::uint64_t sent = 0;
  std::uint64_t ok = 0;
  std::uint64_t timeouts = 0;    // no reply within the deadline
  std::uint64_t late_ticks = 0;  // control ticks skipped: the previous query was still out
  std::uint64_t reopens = 0;     // sessions reopened at a trace's end (not timed)
  std::map<std::string, std::uint64_t> errors;  // code name -> count
  std::vector<double> rtt_us, compute_us, server_us, overhead_us, wire_us;
  // compute_us by the query's place in its rollout, in buckets of kRolloutBucket queries:
  // the tracker advances every cursor a session holds, so the work may grow along a rollout.
  std::vector<std::vector<double>> compute_by_place;
  static constexpr std::uint64_t kRolloutBucket = 8;

  void AddComputeAt(std::uint64_t place, double compute) {
    const std::size_t b = static_cast<std::size_t>(place / kRolloutBucket);
    if (compute_by_place.size() <= b) compute_by_place.resize(b + 1);
    compute_by_place[b].push_back(compute);
  }

  void Merge(const Samples& o) {
    sent += o.sent;
    ok += o.ok;
    timeouts += o.timeouts;
    late_ticks += o.late_ticks;
    reopens += o.reopens;
    for (const auto& [k, v] : o.errors) errors[k] += v;
    for (auto [dst, src] : {std::pair{&rtt_us, &o.rtt_us}, std::pair{&compute_us, &o.compute_us},
                            std::pair{&server_us, &o.server_us}, std::pair{&overhead_us, &o.overhead_us},
                            std::pair{&wire_us, &o.wire_us}}) {
      dst->insert(dst->end(), src->begin(), src->end());
    }
    if (compute_by_place.size() < o.compute_by_place.size()) compute_by_place.resize(o.compute_by_place.size());
    for (std::size_t b = 0; b < o.compute_by_place.size(); ++b) {
      compute_by_place[b].insert(compute_by_place[b].end(), o.compute_by_place[b].begin(),
                                 o.compute_by_place[b].end());
    }
  }
  std::uint64_t ErrorCount() const {
    std::uint64_t n = 0;
    for (const auto& [k, v] : errors) n += v;
    return n;
  }
  std::uint64_t Misses() const { return timeouts + late_ticks + ErrorCount(); }
};

struct Level {
  int sessions = 0;
  double rate_hz = 0;  // per session
  double duration_s = 0;
  double loadavg = 0;  // 1-minute load average at the end (other processes share the cores)
  Samples s;
};

double LoadAverage() {
  double v = 0;
  if (FILE* f = std::fopen("/proc/loadavg", "r")) {
    if (std::fscanf(f, "%lf", &v) != 1) v = 0;
    std::fclose(f);
  }
  return v;
}

struct LoadContext {
  const Options* o;
  zmq::context_t* ctx;
  std::string endpoint;
  std::string bank;
  KeyModel km;
  int n_traces;
  int failures;
};

std::optional<std::uint64_t> OpenSession(Connection& conn, const LoadContext& lc, int trace) {
  v1::OpenSessionRequest req;
  req.set_bank(lc.bank);
  req.set_task(TaskName(trace, lc.o->tasks));
  v1::OpenSessionReply rep;
  if (!CallOk(conn, "OpenSession", req, &rep, 5000, milliseconds(5000))) return std::nullopt;
  return rep.session_id();
}

// One session: a robot that follows a stored success trace (its state near, not on, that
// trace) at a fixed rate; at the trace's end it starts a new rollout (a new session).
// With `health_only` it sends empty Health calls at the same cadence instead: the transport
// floor under the same pacing (idle threads wake up for every call, as they do for Retrieve).
void RunHealthSession(const LoadContext& lc, int index, double rate_hz, Clock::time_point start,
                      Clock::time_point end, Samples* out) {
  Connection conn(*lc.ctx, lc.endpoint);
  Rng pick(lc.o->seed * 7919u + static_cast<std::uint64_t>(index));
  const auto period = duration_cast<Clock::duration>(duration<double>(1.0 / rate_hz));
  const auto phase = duration_cast<Clock::duration>(period * (static_cast<double>(pick.Next() % 1000) / 1000.0));
  const std::string payload = v1::HealthRequest().SerializeAsString();
  for (std::int64_t k = 0;; ++k) {
    const auto t_send = start + phase + k * period;
    if (t_send >= end) break;
    std::this_thread::sleep_until(t_send);
    ++out->sent;
    const Reply r = conn.Call("Health", payload, lc.o->deadline_ms, milliseconds(lc.o->deadline_ms));
    if (!r.answered) {
      ++out->timeouts;
    } else if (r.code != 0) {
      out->errors[CodeName(r.code)]++;
    } else {
      ++out->ok;
      out->rtt_us.push_back(r.rtt_us);
      out->compute_us.push_back(0);
      out->server_us.push_back(static_cast<double>(r.server_time_us));
      out->overhead_us.push_back(r.rtt_us);
      out->wire_us.push_back(r.rtt_us - static_cast<double>(r.server_time_us));
    }
  }
}

// With `health_out`, every other tick sends an empty Health instead of a Retrieve and records
// it there: the A/B pair for the transport overhead, under the same pacing and the same
// machine noise.
void RunSession(const LoadContext& lc, int index, double rate_hz, Clock::time_point start, Clock::time_point end,
                Samples* out, Samples* health_out) {
  const Options& o = *lc.o;
  Connection conn(*lc.ctx, lc.endpoint);
  Rng pick(o.seed * 7919u + static_cast<std::uint64_t>(index));
  auto next_trace = [&]() {
    for (int tries = 0; tries < 1000; ++tries) {
      const int t = static_cast<int>(pick.Next() % static_cast<std::uint64_t>(lc.n_traces));
      if (!IsFailure(t, lc.failures, lc.n_traces)) return t;
    }
    return 0;
  };
  int trace = next_trace();
  auto session = OpenSession(conn, lc, trace);
  if (!session) {
    out->errors["OPEN_SESSION"]++;
    return;
  }
  std::vector<float> base, dir, token(static_cast<std::size_t>(o.key_dim));
  lc.km.Base(trace, &base, &dir);
  int step = 0;
  const auto period = duration_cast<Clock::duration>(duration<double>(1.0 / rate_hz));
  // Sessions start at spread phases, as independent robots would.
  const auto phase = duration_cast<Clock::duration>(period * (static_cast<double>(pick.Next() % 1000) / 1000.0));
  v1::RetrieveRequest req;
  req.set_k_pos(static_cast<std::uint32_t>(o.k_pos));
  req.set_k_neg(static_cast<std::uint32_t>(o.k_neg));
  req.set_horizon(static_cast<std::uint32_t>(o.horizon));
  req.set_scope(v1::SCOPE_SAME_TASK);
  std::string payload;
  const std::string health_payload = v1::HealthRequest().SerializeAsString();
  v1::RetrieveReply rep;
  std::uint64_t queries = 0;
  for (std::int64_t k = 0;; ++k) {
    const auto t_send = start + phase + k * period;
    if (t_send >= end) break;
    std::this_thread::sleep_until(t_send);
    if (health_out != nullptr && (k % 2) == 1) {
      ++health_out->sent;
      const Reply h = conn.Call("Health", health_payload, o.deadline_ms, milliseconds(o.deadline_ms));
      if (!h.answered) {
        ++health_out->timeouts;
      } else if (h.code != 0) {
        health_out->errors[CodeName(h.code)]++;
      } else {
        ++health_out->ok;
        health_out->rtt_us.push_back(h.rtt_us);
        health_out->compute_us.push_back(0);
        health_out->server_us.push_back(static_cast<double>(h.server_time_us));
        health_out->overhead_us.push_back(h.rtt_us);
        health_out->wire_us.push_back(h.rtt_us - static_cast<double>(h.server_time_us));
      }
      continue;
    }
    lc.km.Key(base, dir, step, o.seed ^ (static_cast<std::uint64_t>(index) << 40) ^ queries, static_cast<float>(o.query_noise),
              token.data());
    req.set_session_id(*session);
    req.set_n_exec(static_cast<std::uint32_t>(queries == 0 ? 0 : o.n_exec));
    SetTensor(req.mutable_token(), {o.key_dim}, token.size(),
              [&](float* dst) { std::memcpy(dst, token.data(), token.size() * sizeof(float)); });
    req.SerializeToString(&payload);
    ++out->sent;
    const Reply r = conn.Call("Retrieve", payload, o.deadline_ms, milliseconds(o.deadline_ms));
    ++queries;
    if (!r.answered) {
      ++out->timeouts;
    } else if (r.code != 0) {
      out->errors[CodeName(r.code)]++;
    } else if (!rep.ParseFromString(r.payload)) {
      out->errors["UNPARSABLE_REPLY"]++;
    } else {
      ++out->ok;
      const double compute = static_cast<double>(rep.compute_us());
      out->rtt_us.push_back(r.rtt_us);
      out->compute_us.push_back(compute);
      out->AddComputeAt(queries - 1, compute);
      out->server_us.push_back(static_cast<double>(r.server_time_us));
      out->overhead_us.push_back(r.rtt_us - compute);
      out->wire_us.push_back(r.rtt_us - static_cast<double>(r.server_time_us));
    }
    // A reply later than the next tick means the control loop skipped ticks: resume at the
    // first tick still ahead.
    auto skip_past_ticks = [&](bool count) {
      const auto now = Clock::now();
      if (now <= start + phase + (k + 1) * period) return;
      const std::int64_t due = (now - (start + phase)) / period;  // the last tick already due
      if (count) out->late_ticks += static_cast<std::uint64_t>(due - k);
      k = due;
    };
    skip_past_ticks(true);
    step += o.n_exec;
    if (step >= o.steps) {  // the rollout ended: the next one is a new session (not timed)
      v1::CloseSessionRequest close;
      close.set_session_id(*session);
      v1::CloseSessionReply closed;
      CallOk(conn, "CloseSession", close, &closed, 5000, milliseconds(5000));
      trace = next_trace();
      session = OpenSession(conn, lc, trace);
      if (!session) {
        out->errors["OPEN_SESSION"]++;
        return;
      }
      lc.km.Base(trace, &base, &dir);
      step = 0;
      queries = 0;
      ++out->reopens;
      skip_past_ticks(false);
    }
  }
  v1::CloseSessionRequest close;
  close.set_session_id(*session);
  v1::CloseSessionReply closed;
  conn.Call("CloseSession", close.SerializeAsString(), 5000, milliseconds(2000));
}

Level RunLevel(const LoadContext& lc, int sessions, double rate_hz, double duration_s, bool health_only = false,
               Samples* health_ab = nullptr) {
  Level level;
  level.sessions = sessions;
  level.rate_hz = rate_hz;
  level.duration_s = duration_s;
  std::vector<Samples> per(static_cast<std::size_t>(sessions));
  std::vector<std::thread> threads;
  // Sessions open before the timed window starts.
  const auto start = Clock::now() + milliseconds(300 + 5 * sessions);
  const auto end = start + duration_cast<Clock::duration>(duration<double>(duration_s));
  for (int i = 0; i < sessions; ++i) {
    Samples* out = &per[static_cast<std::size_t>(i)];
    if (health_only) {
      threads.emplace_back(RunHealthSession, std::cref(lc), i + 1000 * sessions, rate_hz, start, end, out);
    } else {
      threads.emplace_back(RunSession, std::cref(lc), i + 1000 * sessions, rate_hz, start, end, out,
                           i == 0 ? health_ab : nullptr);
    }
  }
  for (auto& t : threads) t.join();
  for (const auto& s : per) level.s.Merge(s);
  level.loadavg = LoadAverage();
  // Let late replies and the server's queue drain before the next level starts.
  std::this_thread::sleep_for(duration<double>(lc.o->settle_s));
  return level;
}

struct Floor {
  double p50_us = 0, p99_us = 0, mean_us = 0;
  int n = 0;
};

std::optional<Floor> MeasureHealth(Connection& conn, int calls) {
  const std::string payload = v1::HealthRequest().SerializeAsString();
  std::vector<double> rtt;
  rtt.reserve(static_cast<std::size_t>(calls));
  for (int i = 0; i < calls; ++i) {
    const Reply r = conn.Call("Health", payload, 1000, milliseconds(2000));
    if (!r.answered || r.code != 0) {
      std::fprintf(stderr, "loadgen: Health failed: %s\n", CodeName(r.answered ? r.code : -1).c_str());
      return std::nullopt;
    }
    rtt.push_back(r.rtt_us);
  }
  Floor f;
  f.n = calls;
  f.p50_us = Percentile(rtt, 0.50);
  f.p99_us = Percentile(rtt, 0.99);
  double sum = 0;
  for (double v : rtt) sum += v;
  f.mean_us = sum / static_cast<double>(rtt.size());
  return f;
}

std::string ErrorsString(const Samples& s) {
  std::string out;
  for (const auto& [k, v] : s.errors) out += (out.empty() ? "" : ",") + k + "=" + std::to_string(v);
  return out.empty() ? "-" : out;
}

void PrintLevelHeader() {
  std::printf("%8s %7s %8s %8s %6s %6s %5s %4s %7s %7s %7s %7s %9s %9s %8s %5s  %s\n", "sessions", "rate/s",
              "total/s", "achieved", "sent", "ok", "t/o", "late", "p50 ms", "p90 ms", "p99 ms", "max ms", "compute50",
              "compute99", "overhd50", "load", "errors");
}

// Engine compute by the query's place in its rollout (1-based query numbers).
void PrintComputeByPlace(const Level& l) {
  std::printf("compute by place in the rollout, %d session%s (query: p50/p99 ms):", l.sessions,
              l.sessions == 1 ? "" : "s");
  const auto& by = l.s.compute_by_place;
  for (std::size_t b = 0; b < by.size(); ++b) {
    if (by[b].empty()) continue;
    const std::uint64_t first = b * Samples::kRolloutBucket + 1, last = first + Samples::kRolloutBucket - 1;
    std::printf(" %llu-%llu: %.2f/%.2f", static_cast<unsigned long long>(first), static_cast<unsigned long long>(last),
                Percentile(by[b], 0.5) / 1e3, Percentile(by[b], 0.99) / 1e3);
  }
  std::printf("\n");
}

void PrintLevel(const Level& l) {
  const auto& s = l.s;
  const double ms = 1e-3;
  std::printf("%8d %7.1f %8.1f %8.1f %6llu %6llu %5llu %4llu %7.2f %7.2f %7.2f %7.2f %9.2f %9.2f %8.3f %5.2f  %s\n",
              l.sessions, l.rate_hz, l.rate_hz * l.sessions, static_cast<double>(s.ok) / l.duration_s,
              static_cast<unsigned long long>(s.sent), static_cast<unsigned long long>(s.ok),
              static_cast<unsigned long long>(s.timeouts), static_cast<unsigned long long>(s.late_ticks),
              Percentile(s.rtt_us, 0.5) * ms, Percentile(s.rtt_us, 0.9) * ms, Percentile(s.rtt_us, 0.99) * ms,
              Percentile(s.rtt_us, 1.0) * ms, Percentile(s.compute_us, 0.5) * ms, Percentile(s.compute_us, 0.99) * ms,
              Percentile(s.overhead_us, 0.5) * ms, l.loadavg, ErrorsString(s).c_str());
  std::fflush(stdout);
}

std::string Shell(const char* cmd) {
  std::string out;
  if (FILE* p = ::popen(cmd, "r")) {
    std::array<char, 256> buf{};
    while (std::fgets(buf.data(), static_cast<int>(buf.size()), p)) out += buf.data();
    ::pclose(p);
  }
  while (!out.empty() && (out.back() == '\n' || out.back() == ' ')) out.pop_back();
  return out;
}

void PrintMachine() {
  std::printf("machine: nproc=%u, cpu=\"%s\", loadavg=\"%s\", mem=%s\n", std::thread::hardware_concurrency(),
              Shell("grep -m1 'model name' /proc/cpuinfo | sed 's/.*: //'").c_str(),
              Shell("cut -d' ' -f1-3 /proc/loadavg").c_str(),
              Shell("awk '/MemTotal/ {printf \"%.1f GiB\", $2/1048576}' /proc/meminfo").c_str());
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

int Run(const Options& o, const char* argv0) {
  PrintMachine();
  Watchdog watchdog(o.max_seconds);
  namespace fs = std::filesystem;

  std::string tmp;
  std::string endpoint = o.connect;
  std::string log_path;
  if (endpoint.empty()) {
    std::string server = o.server;
    if (server.empty()) {
      std::error_code ec;
      fs::path self = fs::read_symlink("/proc/self/exe", ec);
      if (ec) self = fs::absolute(argv0);
      server = (self.parent_path().parent_path() / "server" / "tracebank-server").string();
    }
    if (::access(server.c_str(), X_OK) != 0) {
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
    const pid_t pid = Spawn(args, log_path);
    if (pid < 0) {
      std::fprintf(stderr, "loadgen: fork failed\n");
      return 2;
    }
    g_server_pid = pid;
  }

  zmq::context_t ctx(2);
  int rc = 0;
  {
    Connection admin(ctx, endpoint);
    // Wait until the server answers Health (bounded).
    const auto ready_by = Clock::now() + std::chrono::seconds(30);
    bool ready = false;
    while (Clock::now() < ready_by) {
      const pid_t pid = g_server_pid.load();
      int status = 0;
      if (pid > 0 && ::waitpid(pid, &status, WNOHANG) == pid) {
        g_server_pid = 0;
        std::fprintf(stderr, "loadgen: the server exited during start-up; log:\n%s\n", FileTail(log_path, 4000).c_str());
        return 2;
      }
      const Reply r = admin.Call("Health", v1::HealthRequest().SerializeAsString(), 500, milliseconds(500));
      if (r.answered && r.code == 0) {
        ready = true;
        break;
      }
    }
    if (!ready) {
      std::fprintf(stderr, "loadgen: the server did not answer Health within 30 s\n");
      KillServerNow();
      return 2;
    }

    const int n_traces = std::max(1, static_cast<int>(std::lround(o.traces * o.scale)));
    const std::string bank = o.connect.empty() ? "loadgen" : "loadgen-" + std::to_string(::getpid());
    const KeyModel km{o.seed, o.key_dim, o.steps, o.tasks};
    std::printf("bank: %d traces x %d steps, key_dim %d, action_dim %d, stride %d, %d task(s), %.0f%% failures\n",
                n_traces, o.steps, o.key_dim, o.action_dim, o.stride, o.tasks, 100 * o.failure_fraction);
    std::fflush(stdout);
    const auto shape = BuildBank(admin, o, bank, km, n_traces);
    if (!shape) {
      if (!log_path.empty()) std::fprintf(stderr, "server log:\n%s\n", FileTail(log_path, 4000).c_str());
      KillServerNow();
      return 1;
    }
    std::printf("import: %d traces (%d failures), %lld anchors, %.0f MB of keys in %.1f s (%.0f MB/s of keys)\n",
                shape->traces, shape->failures, static_cast<long long>(shape->anchors), shape->key_bytes / 1e6,
                shape->import_s, shape->mb_per_s);
    if (!log_path.empty()) {
      std::printf("server RSS after import: %s\n",
                  Shell(("grep VmRSS /proc/" + std::to_string(g_server_pid.load()) + "/status | tr -s ' '").c_str())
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
    const Level paced_health = RunLevel(lc, 1, o.rate_hz, o.duration_s, /*health_only=*/true);
    std::printf("(Health alone, paced)\n");
    PrintLevel(paced_health);
    // Warm the trace cache and the page cache a little so that level 1 is not all cold.
    std::printf("(warm-up, not counted)\n");
    PrintLevel(RunLevel(lc, 4, o.rate_hz, std::min(2.0, o.duration_s)));
    std::vector<Level> levels;
    // One session alternating Retrieve and Health tick by tick: transport overhead A/B.
    Level ab_health;
    ab_health.sessions = 1;
    ab_health.rate_hz = o.rate_hz / 2;
    ab_health.duration_s = o.duration_s;
    Level ab = RunLevel(lc, 1, o.rate_hz, o.duration_s, false, &ab_health.s);
    ab.rate_hz = o.rate_hz / 2;
    ab_health.loadavg = ab.loadavg;
    std::printf("(A/B: one session alternating Retrieve and Health, %.1f Hz each)\n", o.rate_hz / 2);
    PrintLevel(ab);
    PrintLevel(ab_health);
    for (int c : o.levels) {
      levels.push_back(RunLevel(lc, c, o.rate_hz, o.duration_s));
      PrintLevel(levels.back());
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
                  Shell(("grep VmRSS /proc/" + std::to_string(g_server_pid.load()) + "/status | tr -s ' '").c_str())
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
      if (sixteen != nullptr) {
        const double p99 = Percentile(sixteen->s.rtt_us, 0.99);
        const bool ok16 = sixteen->s.Misses() == 0 && p99 <= 3 * service;
        std::printf("  [%s] 16 sessions x %.0f Hz: %llu errors/misses, p99 %.3f ms <= 3 x %.3f ms = %.3f ms\n",
                    ok16 ? "PASS" : "FAIL", sixteen->rate_hz, static_cast<unsigned long long>(sixteen->s.Misses()),
                    p99 / 1e3, service / 1e3, 3 * service / 1e3);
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

  if (g_server_pid.load() > 0) {
    const int status = StopServer(std::chrono::seconds(20));
    std::printf("server stopped (exit status %d)\n", status);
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

int main(int argc, char** argv) {
  const Options o = ParseFlags(argc, argv);
  struct sigaction sa{};
  sa.sa_handler = OnFatalSignal;
  ::sigaction(SIGINT, &sa, nullptr);
  ::sigaction(SIGTERM, &sa, nullptr);
  ::sigaction(SIGHUP, &sa, nullptr);
  try {
    const int rc = Run(o, argv[0]);
    KillServerNow();
    return rc;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "loadgen: %s\n", e.what());
    KillServerNow();
    return 1;
  }
}
