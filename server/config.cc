#include "server/config.h"

#include <arpa/inet.h>
#include <unistd.h>

#include <algorithm>
#include <charconv>
#include <fstream>
#include <ostream>
#include <sstream>
#include <thread>

#include <CLI/CLI.hpp>

#include "server/version.h"

namespace traceflow::server {
namespace {

const std::vector<std::string> kLogLevels = {"trace", "debug", "info", "warn", "error", "critical", "off"};
const std::vector<std::string> kSynchronous = {"off", "normal", "full"};
const std::vector<std::string> kScreenFormats = {"auto", "int8", "bf16"};

bool Contains(const std::vector<std::string>& set, const std::string& v) {
  for (const std::string& s : set) {
    if (s == v) return true;
  }
  return false;
}

}  // namespace

std::optional<std::uint64_t> ParseCgroupMemoryLimit(std::string_view text) {
  while (!text.empty() && (text.back() == '\n' || text.back() == ' ')) text.remove_suffix(1);
  std::uint64_t v = 0;
  const auto [end, ec] = std::from_chars(text.data(), text.data() + text.size(), v);
  if (text.empty() || ec != std::errc() || end != text.data() + text.size()) return std::nullopt;  // "max", junk
  if (v >= (std::uint64_t{1} << 62)) return std::nullopt;  // v1 writes ~2^63 (rounded to pages) for none
  return v;
}

std::uint64_t MemoryLimitBytes() {
  const long pages = ::sysconf(_SC_PHYS_PAGES), page = ::sysconf(_SC_PAGE_SIZE);
  std::uint64_t limit = pages > 0 && page > 0 ? static_cast<std::uint64_t>(pages) * static_cast<std::uint64_t>(page)
                                              : std::uint64_t{4} << 30;  // unknown: assume 4 GiB
  auto read_limit = [](const std::string& file) -> std::optional<std::uint64_t> {
    std::ifstream in(file);
    if (!in) return std::nullopt;
    std::stringstream text;
    text << in.rdbuf();
    return ParseCgroupMemoryLimit(text.str());
  };
  // Every group this process is in, and every group above it, may set a limit: cgroup v2
  // ("0::/system.slice/x.service" in /proc/self/cgroup) in memory.max, v1 ("4:memory:/x")
  // in memory/.../memory.limit_in_bytes. In a container the groups are "/".
  auto walk = [&](std::string g, const std::string& root, const char* file) {
    while (!g.empty() && g.front() == '/') {
      if (const auto cg = read_limit(root + (g == "/" ? "" : g) + "/" + file)) limit = std::min(limit, *cg);
      if (g == "/") break;
      const auto slash = g.find_last_of('/');
      g = slash == 0 ? "/" : g.substr(0, slash);
    }
  };
  std::ifstream groups("/proc/self/cgroup");
  std::string line;
  while (std::getline(groups, line)) {
    if (line.rfind("0::", 0) == 0) {
      walk(line.substr(3), "/sys/fs/cgroup", "memory.max");
    } else if (const auto at = line.find(":memory:"); at != std::string::npos) {
      walk(line.substr(at + 8), "/sys/fs/cgroup/memory", "memory.limit_in_bytes");
    }
  }
  return limit;
}

std::size_t AutoTraceCacheBytes() {
  return static_cast<std::size_t>(std::max<std::uint64_t>(MemoryLimitBytes() / 4, std::uint64_t{64} << 20));
}

bank::TraceBankOptions ServerConfig::bank_options() const {
  bank::TraceBankOptions o;
  o.session_ttl_ms = session_ttl_s * 1000;
  o.store_sync_interval_ms = store_sync_ms;
  o.max_sessions = max_sessions;
  o.trace_cache_bytes = trace_cache_mib > 0 ? trace_cache_mib << 20 : AutoTraceCacheBytes();
  o.gate_screening = gate_screening;
  o.gate_screen_format = gate_screen_format == "int8"   ? bank::ScreenFormat::kInt8
                         : gate_screen_format == "bf16" ? bank::ScreenFormat::kBf16
                                                        : bank::ScreenFormat::kAuto;
  o.search_slots = search_slots > 0 ? search_slots : static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  o.search_batch = search_batch;
  o.warm_trace_cache = warm_trace_cache;
  o.store.read_connections =
      store_readers > 0 ? store_readers : static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  o.store.synchronous = synchronous == "off"      ? bank::Synchronous::kOff
                        : synchronous == "normal" ? bank::Synchronous::kNormal
                                                  : bank::Synchronous::kFull;
  return o;
}

bool IsLoopbackHost(std::string_view host) {
  std::string h(host);
  if (h.size() > 2 && h.front() == '[' && h.back() == ']') h = h.substr(1, h.size() - 2);
  in6_addr a6{};
  if (inet_pton(AF_INET6, h.c_str(), &a6) == 1) return IN6_IS_ADDR_LOOPBACK(&a6);
  in_addr a4{};
  if (inet_pton(AF_INET, h.c_str(), &a4) != 1) return false;
  return (ntohl(a4.s_addr) >> 24) == 127;
}

bool IsLoopbackEndpoint(std::string_view endpoint) {
  constexpr std::string_view kTcp = "tcp://";
  if (endpoint.substr(0, kTcp.size()) != kTcp) return false;
  std::string_view rest = endpoint.substr(kTcp.size());
  const auto colon = rest.rfind(':');
  if (colon == std::string_view::npos) return false;
  const std::string host(rest.substr(0, colon));
  if (host.size() > 2 && host.front() == '[' && host.back() == ']') {
    in6_addr a6{};
    return inet_pton(AF_INET6, host.substr(1, host.size() - 2).c_str(), &a6) == 1 && IN6_IS_ADDR_LOOPBACK(&a6);
  }
  in_addr a4{};
  if (inet_pton(AF_INET, host.c_str(), &a4) != 1) return false;
  return (ntohl(a4.s_addr) >> 24) == 127;
}

Result<HostPort> ParseHostPort(std::string_view text) {
  const auto colon = text.rfind(':');
  if (colon == std::string_view::npos || colon == 0) {
    return Status::InvalidArgument("'" + std::string(text) + "' is not HOST:PORT (e.g. 127.0.0.1:9464)");
  }
  HostPort out;
  std::string_view host = text.substr(0, colon);
  if (host.front() == '[') {
    if (host.size() < 3 || host.back() != ']') {
      return Status::InvalidArgument("'" + std::string(text) + "': an IPv6 host is written [addr]:PORT");
    }
    host = host.substr(1, host.size() - 2);
  } else if (host.find(':') != std::string_view::npos) {
    return Status::InvalidArgument("'" + std::string(text) + "': an IPv6 host is written [addr]:PORT");
  }
  const std::string_view port = text.substr(colon + 1);
  const auto [end, ec] = std::from_chars(port.data(), port.data() + port.size(), out.port);
  if (port.empty() || ec != std::errc() || end != port.data() + port.size() || out.port < 0 || out.port > 65535) {
    return Status::InvalidArgument("'" + std::string(text) + "': the port must be a number in [0, 65535]");
  }
  out.host = std::string(host);
  return out;
}

Status ValidateConfig(const ServerConfig& c) {
  if (c.db_path.empty()) {
    return Status::InvalidArgument("--db (or --store) is required: the TraceBank SQLite file or a postgresql:// URL");
  }
  if (c.store_sync_ms < 0 || c.store_sync_ms > 3600000) {
    return Status::InvalidArgument("--store-sync-ms must be in [0, 3600000]");
  }
  if (c.bind.empty()) return Status::InvalidArgument("--bind is empty");
  if (c.threads < 1 || c.threads > 256) return Status::InvalidArgument("--threads must be in [1, 256]");
  if (c.max_request_bytes < 1024 || c.max_request_bytes > (std::size_t{1} << 30)) {
    return Status::InvalidArgument("--max-request-bytes must be in [1 KiB, 1 GiB]");
  }
  if (c.max_queued_requests < 1 || c.max_queued_requests > 1000000) {
    return Status::InvalidArgument("--max-queued-requests must be in [1, 1000000]");
  }
  if (c.max_queued_bytes < c.max_request_bytes) {
    return Status::InvalidArgument("--max-queued-bytes must be at least --max-request-bytes");
  }
  if (c.default_deadline_ms < 1) return Status::InvalidArgument("--default-deadline-ms must be >= 1");
  if (c.session_ttl_s < 1) return Status::InvalidArgument("--session-ttl-s must be >= 1");
  if (c.max_sessions < 1) return Status::InvalidArgument("--max-sessions must be >= 1");
  if (c.search_slots < 0 || c.search_slots > 256) return Status::InvalidArgument("--search-slots must be in [0, 256]");
  if (c.search_batch < 1 || c.search_batch > 16) return Status::InvalidArgument("--search-batch must be in [1, 16]");
  if (c.store_readers < 0 || c.store_readers > bank::kMaxReadConnections) {
    return Status::InvalidArgument("--store-readers must be in [0, " + std::to_string(bank::kMaxReadConnections) +
                                   "]");
  }
  if (c.trace_cache_mib > (std::size_t{1} << 24)) return Status::InvalidArgument("--trace-cache-mib is too large");
  if (!Contains(kLogLevels, c.log_level)) return Status::InvalidArgument("unknown --log-level '" + c.log_level + "'");
  if (!Contains(kSynchronous, c.synchronous)) {
    return Status::InvalidArgument("unknown --synchronous '" + c.synchronous + "' (off, normal, full)");
  }
  if (!Contains(kScreenFormats, c.gate_screen_format)) {
    return Status::InvalidArgument("unknown --gate-screen-format '" + c.gate_screen_format +
                                   "' (auto, int8, bf16)");
  }
  if (c.curve_secret_key_file.empty() != c.curve_authorized_keys_file.empty()) {
    return Status::InvalidArgument(
        "Curve needs both --curve-secret-key (the server's secret key) and --curve-authorized-keys");
  }
  if (!IsLoopbackEndpoint(c.bind) && !c.curve_enabled() && !c.insecure) {
    return Status::InvalidArgument("refusing to bind " + c.bind +
                                   " without authentication: a bind other than numeric loopback "
                                   "(127.0.0.0/8, [::1]) needs --curve-secret-key and --curve-authorized-keys, "
                                   "or --insecure to accept every client as admin");
  }
  if (!c.metrics_bind.empty()) {
    TF_ASSIGN_OR_RETURN(const HostPort metrics, ParseHostPort(c.metrics_bind));
    if (!IsLoopbackHost(metrics.host) && !c.metrics_allow_remote) {
      return Status::InvalidArgument("refusing --metrics-bind " + c.metrics_bind +
                                     ": /metrics has no authentication; bind numeric loopback (127.0.0.0/8, "
                                     "[::1]) or pass --metrics-allow-remote");
    }
  } else if (!c.metrics_port_file.empty()) {
    return Status::InvalidArgument("--metrics-port-file needs --metrics-bind");
  }
  return Status::Ok();
}

Command ParseCommandLine(int argc, const char* const* argv, std::ostream& out, std::ostream& err) {
  Command cmd;
  ServerConfig& c = cmd.config;
  CLI::App app("tracebank-server: the TraceBank engine behind a ZeroMQ ROUTER (docs/protocol.md)",
               "tracebank-server");
  app.set_config("--config", "", "Read options from a TOML or INI file (keys are the long option names)");
  app.set_version_flag("--version", kServerVersion);
  app.add_option("--db,--store", c.db_path,
                 "The store: a TraceBank SQLite file (created if missing) or a PostgreSQL URL postgresql://USER@HOST/DB "
                 "(the schema is created in it; several servers may share one: docs/operations.md)");
  app.add_option("--bind", c.bind, "ZeroMQ endpoint to bind, e.g. tcp://127.0.0.1:5555 (port * = any free port)")
      ->capture_default_str();
  app.add_option("--threads", c.threads, "Worker threads")->capture_default_str();
  app.add_option("--max-request-bytes", c.max_request_bytes,
                 "Largest request answered (bigger: RESOURCE_EXHAUSTED; over twice this the connection is dropped); "
                 "accepts suffixes such as 64MiB")
      ->transform(CLI::AsSizeValue(false))
      ->capture_default_str();
  app.add_option("--max-queued-requests", c.max_queued_requests, "Requests waiting for a worker before new ones get "
                                                                 "RESOURCE_EXHAUSTED")
      ->capture_default_str();
  app.add_option("--max-queued-bytes", c.max_queued_bytes,
                 "Total size of the requests waiting for a worker before new ones get RESOURCE_EXHAUSTED")
      ->transform(CLI::AsSizeValue(false))
      ->capture_default_str();
  app.add_option("--default-deadline-ms", c.default_deadline_ms, "Deadline of a request whose deadline_ms is 0")
      ->capture_default_str();
  app.add_option("--log-level", c.log_level, "trace, debug (one line per request), info, warn, error, critical, off")
      ->check(CLI::IsMember(kLogLevels))
      ->capture_default_str();
  app.add_option("--endpoint-file", c.endpoint_file, "Write the bound endpoint (with the real port) to this file");
  app.add_flag("--insecure", c.insecure, "Allow a non-loopback bind without Curve (every client is admin)");
  app.add_option("--curve-secret-key", c.curve_secret_key_file, "File with the server's Curve secret key (Z85)");
  app.add_option("--curve-authorized-keys", c.curve_authorized_keys_file,
                 "File of authorized client keys: `<reader|admin> <z85-public-key> [name]` per line");
  app.add_option("--metrics-bind", c.metrics_bind,
                 "Serve GET /metrics (Prometheus text format, no authentication) over HTTP on HOST:PORT, e.g. "
                 "127.0.0.1:9464 (port 0 = any free port; default: no endpoint)");
  app.add_flag("--metrics-allow-remote", c.metrics_allow_remote,
               "Allow a --metrics-bind host other than numeric loopback (anyone who reaches it reads the metrics)");
  app.add_option("--metrics-port-file", c.metrics_port_file,
                 "Write the bound metrics port to this file (needs --metrics-bind)");
  app.add_option("--session-ttl-s", c.session_ttl_s, "Idle sessions expire after this many seconds")
      ->capture_default_str();
  app.add_option("--max-sessions", c.max_sessions, "Open sessions at once")->capture_default_str();
  app.add_option("--trace-cache-mib", c.trace_cache_mib,
                 "Per-step trace data kept in memory, MiB (0 = a quarter of the memory this server may use: "
                 "physical RAM or its cgroup's limit)")
      ->capture_default_str();
  app.add_option("--synchronous", c.synchronous, "SQLite durability of commits: off, normal, full")
      ->check(CLI::IsMember(kSynchronous))
      ->capture_default_str();
  app.add_option(
         "--gate-screening", c.gate_screening,
         "Screen rows with a narrower copy of the keys before scoring them exactly: the same results, "
         "a half (bf16) or a quarter (int8) of the bytes read per search (true or false)")
      ->capture_default_str();
  app.add_option("--gate-screen-format", c.gate_screen_format,
                 "The screen copy's format: auto (int8 where the CPU has AVX512_VNNI, else bf16), int8 "
                 "(1.25x the key memory) or bf16 (1.5x); the same results with each")
      ->check(CLI::IsMember(kScreenFormats))
      ->capture_default_str();
  app.add_option("--warm-trace-cache", c.warm_trace_cache,
                 "Load traces into the trace cache in the background (low priority) while it has room, at start "
                 "and after imports and stacks (true or false)")
      ->capture_default_str();
  app.add_option("--search-slots", c.search_slots,
                 "Search passes over the keys that may run at once (0 = the machine's cores)")
      ->capture_default_str();
  app.add_option("--search-batch", c.search_batch,
                 "Concurrent searches combined into one pass when every slot is busy (1 = never combine; "
                 "needs --threads above --search-slots)")
      ->capture_default_str();

  app.add_option("--store-sync-ms", c.store_sync_ms,
                 "Every this many ms, load the banks, rounds and pins other servers or processes committed to the "
                 "store (PostgreSQL also wakes on their NOTIFY at once); 0 = never")
      ->capture_default_str();
  app.add_option("--store-readers", c.store_readers,
                 "SQLite connections that load traces into the trace cache in parallel with each other and with "
                 "writes (0 = the machine's cores)")
      ->capture_default_str();

  CLI::App* keygen = app.add_subcommand("keygen", "Write a new Curve key pair: PREFIX.key (secret, 0600), PREFIX.pub");
  keygen->add_option("--out", cmd.keygen_prefix, "Path prefix of the two files")->required();
  keygen->add_flag("--force", cmd.keygen_force, "Overwrite existing files");

  HealthProbeOptions& h = cmd.health;
  CLI::App* health = app.add_subcommand(
      "health", "One Health call to a running server: exit 0 and print it when SERVING, 1 with the reason otherwise");
  health->add_option("--endpoint", h.endpoint, "The server's ZeroMQ endpoint")->capture_default_str();
  health->add_option("--timeout-ms", h.timeout_ms, "Budget of the call, retries included")->capture_default_str();
  health->add_option("--curve-server-key", h.curve_server_key_file, "File with the server's Curve public key");
  health->add_option("--curve-public-key", h.curve_public_key_file,
                     "File with this probe's Curve public key (default: derived from the secret key)");
  health->add_option("--curve-secret-key", h.curve_secret_key_file,
                     "File with this probe's Curve secret key (a reader key is enough)");

  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    const int rc = app.exit(e, out, err);
    cmd.kind = Command::Kind::kExit;
    cmd.exit_code = rc == 0 ? 0 : 2;
    return cmd;
  }
  if (keygen->parsed()) {
    cmd.kind = Command::Kind::kKeygen;
    return cmd;
  }
  // A command whose options do not validate ends with exit status 2 and the reason.
  auto checked = [&](Command::Kind kind, const char* who, const Status& valid) {
    if (valid.ok()) {
      cmd.kind = kind;
    } else {
      err << who << ": " << valid.message() << "\nRun with --help for more information.\n";
      cmd.kind = Command::Kind::kExit;
      cmd.exit_code = 2;
    }
    return cmd;
  };
  if (health->parsed()) {
    return checked(Command::Kind::kHealth, "tracebank-server health", ValidateHealthProbeOptions(h));
  }
  return checked(Command::Kind::kServe, "tracebank-server", ValidateConfig(c));
}

}  // namespace traceflow::server
