// The configuration of tracebank-server: one struct with every default written once,
// filled from the command line and an optional TOML/INI file (--config; CLI11 reads it, a
// key is an option's long name, e.g. `threads = 8`). Flags override the file.
// Pure functions: safe to call from several threads at once.
#pragma once

#include <cstddef>
#include <cstdint>
#include <iosfwd>
#include <optional>
#include <string>
#include <string_view>

#include "bank/trace_bank.h"
#include "common/status.h"
#include "server/health_probe.h"

namespace traceflow::server {

struct ServerConfig {
  std::string db_path;                          // the store: an SQLite file or a postgresql:// URL (required)
  std::string bind = "tcp://127.0.0.1:5555";    // ZeroMQ endpoint of the ROUTER; port * = any free port
  int threads = 16;                             // worker threads calling the engine (idle ones cost nothing)
  std::size_t max_request_bytes = 64u << 20;    // larger requests get RESOURCE_EXHAUSTED
  std::size_t max_queued_requests = 1024;       // received, not yet started; beyond: RESOURCE_EXHAUSTED
  std::size_t max_queued_bytes = 1u << 30;      // their total size; beyond: RESOURCE_EXHAUSTED
  std::uint32_t default_deadline_ms = 30000;    // used when a request's deadline_ms is 0
  std::string log_level = "info";               // trace, debug, info, warn, error, critical, off
  std::string endpoint_file;                    // if set, the bound endpoint is written there
  bool insecure = false;                        // allow a non-loopback bind without Curve keys
  std::string curve_secret_key_file;            // the server's Curve secret key (Z85 or zcert)
  std::string curve_authorized_keys_file;       // `<role> <public-key> [name]` per line
  // The /metrics endpoint (Prometheus text format over HTTP, server/metrics_http.h).
  std::string metrics_bind;                     // HOST:PORT to serve it on; "" = none; port 0 = any free port
  bool metrics_allow_remote = false;            // allow a metrics host other than numeric loopback (no auth)
  std::string metrics_port_file;                // if set, the bound metrics port is written there
  // Engine options (bank::TraceBankOptions).
  std::int64_t session_ttl_s = 600;             // idle sessions expire
  std::size_t max_sessions = 10000;             // open sessions at once
  std::size_t trace_cache_mib = 0;              // per-step trace data kept in memory; 0 = AutoTraceCacheBytes()
  std::string synchronous = "full";             // SQLite durability of commits: off, normal, full
  bool gate_screening = true;                   // screen copy in the gate (same results, faster)
  std::string gate_screen_format = "auto";      // auto | int8 | bf16 (auto: int8 where AVX512_VNNI)
  int search_slots = 0;                         // batched search passes at once; 0 = the machine's cores
  int search_batch = 4;                         // searches per combined pass; 1 = never combine
  bool warm_trace_cache = true;                 // fill the trace cache in the background while it has room
  int store_readers = 0;                        // read connections for trace loads; 0 = the machine's cores
  int store_sync_ms = 1000;                     // re-read what other servers committed to the store; 0 = never

  // libzmq's ZMQ_MAXMSGSIZE on the ROUTER: twice the request limit, so that a request
  // between the two limits is still read and answered RESOURCE_EXHAUSTED (a larger one
  // makes libzmq drop the connection).
  std::size_t socket_max_message_bytes() const { return 2 * max_request_bytes; }
  bool curve_enabled() const { return !curve_secret_key_file.empty(); }
  // The engine options these settings describe.
  bank::TraceBankOptions bank_options() const;
};

// The memory limit in a cgroup file: cgroup v2 `memory.max` ("max" = none) or v1
// `memory.limit_in_bytes` (a value near 2^63 = none). nullopt when there is no limit or the
// text is not a number.
std::optional<std::uint64_t> ParseCgroupMemoryLimit(std::string_view text);

// The memory this process may use: the smallest of physical RAM and the limits of its
// cgroups and their parents (/proc/self/cgroup; v2 memory.max, v1 memory.limit_in_bytes).
std::uint64_t MemoryLimitBytes();

// `--trace-cache-mib 0`: a quarter of MemoryLimitBytes(), at least 64 MiB. The cache only
// holds traces that exist, so on a big machine this keeps every bank's per-step data in
// memory (the paper-scale bank needs 1.03 GB) without taking memory from anything else.
std::size_t AutoTraceCacheBytes();

// What the command line asked for.
struct Command {
  enum class Kind { kServe, kKeygen, kHealth, kExit };
  Kind kind = Kind::kExit;
  ServerConfig config;         // kServe
  std::string keygen_prefix;   // kKeygen: writes PREFIX.key and PREFIX.pub
  bool keygen_force = false;   // kKeygen: overwrite existing files
  HealthProbeOptions health;   // kHealth: one Health call to a running server
  int exit_code = 0;           // kExit: 0 after --help / --version, 2 on a usage error
};

// Parses argv (flags, --config FILE, the `keygen` and `health` subcommands) and validates
// the result with ValidateConfig (serving) or ValidateHealthProbeOptions (health). Help,
// version and errors are written to `out` / `err`; a usage error gives kExit with exit_code 2.
Command ParseCommandLine(int argc, const char* const* argv, std::ostream& out, std::ostream& err);

// OK when the settings are usable: a db path, limits in range, a known log level, and the
// security rule of SPEC §9: a bind that is not loopback needs Curve keys unless `insecure`;
// Curve needs both the secret key and the authorized-keys file; a metrics bind is a valid
// HOST:PORT on numeric loopback unless `metrics_allow_remote`. INVALID_ARGUMENT otherwise.
Status ValidateConfig(const ServerConfig& config);

// True for a tcp:// endpoint on a numeric loopback address (127.0.0.0/8 or [::1]).
bool IsLoopbackEndpoint(std::string_view endpoint);

// True for a numeric loopback host: 127.0.0.0/8, ::1 or [::1].
bool IsLoopbackHost(std::string_view host);

// HOST:PORT as --metrics-bind takes it ("127.0.0.1:9464", "[::1]:0", "0.0.0.0:9464").
struct HostPort {
  std::string host;  // an IPv6 address without its brackets
  int port = 0;      // 0-65535; 0 = any free port
};
// INVALID_ARGUMENT when `text` has no host, no port, or a port that is not 0-65535.
Result<HostPort> ParseHostPort(std::string_view text);

}  // namespace traceflow::server
