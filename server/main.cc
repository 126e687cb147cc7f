// tracebank-server: the TraceBank engine behind a ZeroMQ ROUTER (docs/protocol.md).
//   tracebank-server --db bank.db [--bind tcp://127.0.0.1:5555] [--config server.toml] ...
//   tracebank-server keygen --out PREFIX
//   tracebank-server health [--endpoint tcp://127.0.0.1:5555] [--timeout-ms 2000] [--curve-...]
// Exit codes: 0 after a clean shutdown (SIGTERM/SIGINT: in-flight requests finish, the WAL
// is checkpointed), 1 when the server cannot start or checkpoint, 2 on a usage error.
// `health` exits 0 when the server answered SERVING, 1 otherwise (server/health_probe.h).
#include <pthread.h>
#include <signal.h>

#include <algorithm>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <memory>
#include <thread>

#if defined(__GLIBC__)
#include <malloc.h>  // mallopt
#endif

#include <google/protobuf/stubs/logging.h>
#include <spdlog/sinks/stdout_sinks.h>
#include <spdlog/spdlog.h>

#include "bank/postgres_db.h"
#include "bank/trace_bank.h"
#include "server/auth.h"
#include "server/config.h"
#include "server/health_probe.h"
#include "server/metrics.h"
#include "server/metrics_http.h"
#include "server/server.h"
#include "server/service.h"
#include "server/version.h"

namespace {

using traceflow::server::Command;
using traceflow::server::ServerConfig;

void SetUpLogging(const std::string& level) {
  auto logger = spdlog::stderr_logger_mt("tracebank");
  logger->set_pattern("%Y-%m-%dT%H:%M:%S.%e%z %l %v");
  logger->set_level(spdlog::level::from_str(level));
  logger->flush_on(spdlog::level::info);
  spdlog::set_default_logger(logger);
  // protobuf complains on stderr about e.g. invalid UTF-8 in a bad request: keep that in
  // our log, at debug level (the request itself is answered INVALID_ARGUMENT).
  google::protobuf::SetLogHandler([](google::protobuf::LogLevel lvl, const char* file, int line,
                                     const std::string& message) {
    if (lvl >= google::protobuf::LOGLEVEL_FATAL) {
      spdlog::critical("protobuf {}:{}: {}", file, line, message);
    } else {
      spdlog::debug("protobuf {}:{}: {}", file, line, message);
    }
  });
}

// glibc gives each thread that allocates under contention an arena of its own, up to 8 per
// core, and an arena keeps what was freed in it. With more workers than cores (the default:
// 16), the decoded copies of import batches stay spread over up to 16 arenas: RSS after
// importing the paper-scale bank was 1.15 GB instead of 0.50 GB with one arena per core
// (docs/operations.md, "Memory"). MALLOC_ARENA_MAX in the environment still decides.
void LimitMallocArenas() {
#if defined(__GLIBC__)
  if (std::getenv("MALLOC_ARENA_MAX") != nullptr) return;
  const int arenas = static_cast<int>(std::max(2u, std::thread::hardware_concurrency()));
  if (mallopt(M_ARENA_MAX, arenas) == 1) spdlog::debug("malloc arenas: at most {}", arenas);
#endif
}

int Serve(const ServerConfig& config) {
  SetUpLogging(config.log_level);
  LimitMallocArenas();
  // Signals are taken by sigwait below; every thread started from here on blocks them.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGINT);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);
  signal(SIGPIPE, SIG_IGN);

  traceflow::server::ServerOptions options;
  options.bind = config.bind;
  options.threads = config.threads;
  options.max_request_bytes = config.max_request_bytes;
  options.max_queued_requests = config.max_queued_requests;
  options.max_queued_bytes = config.max_queued_bytes;
  options.endpoint_file = config.endpoint_file;
  if (config.curve_enabled()) {
    auto secret = traceflow::server::ReadZ85KeyFile(config.curve_secret_key_file, "secret-key");
    if (!secret.ok()) {
      spdlog::critical("cannot load the Curve secret key: {}", secret.status().ToString());
      return 1;
    }
    auto keys = traceflow::server::LoadAuthorizedKeys(config.curve_authorized_keys_file);
    if (!keys.ok()) {
      spdlog::critical("cannot load the authorized keys: {}", keys.status().ToString());
      return 1;
    }
    options.curve_secret_key = *secret;
    options.authorized_keys = *keys;
  }

  const traceflow::bank::TraceBankOptions bank_options = config.bank_options();
  auto bank = traceflow::bank::TraceBank::Open(config.db_path, bank_options);
  if (!bank.ok()) {
    spdlog::critical("cannot open the TraceBank {}: {}", traceflow::bank::postgres::Redact(config.db_path),
                     bank.status().ToString());
    return 1;
  }
  spdlog::info("trace cache {} MiB{}, {} store readers, {} search slots", bank_options.trace_cache_bytes >> 20,
               config.trace_cache_mib == 0 ? " (a quarter of the memory this server may use)" : "",
               bank_options.store.read_connections, bank_options.search_slots);
  traceflow::server::ServiceOptions service_options;
  service_options.default_deadline_ms = config.default_deadline_ms;
  service_options.max_request_bytes = config.max_request_bytes;
  traceflow::server::Service service(bank->get(), service_options);

  // Before the ROUTER: a metrics address that cannot be bound stops the start before the
  // endpoint file is written.
  std::unique_ptr<traceflow::server::MetricsHttpServer> metrics;
  if (!config.metrics_bind.empty()) {
    const auto where = traceflow::server::ParseHostPort(config.metrics_bind);  // validated: ok
    traceflow::server::MetricsHttpOptions metrics_options;
    metrics_options.host = where->host;
    metrics_options.port = where->port;
    metrics_options.port_file = config.metrics_port_file;
    traceflow::bank::TraceBank* engine = bank->get();
    auto started = traceflow::server::MetricsHttpServer::Start(
        metrics_options, [&service, engine] { return traceflow::server::RenderServerMetrics(service.stats(), *engine); });
    if (!started.ok()) {
      spdlog::critical("cannot start the metrics endpoint: {}", started.status().ToString());
      return 1;
    }
    metrics = std::move(*started);
    const bool v6 = where->host.find(':') != std::string::npos;
    spdlog::info("metrics on http://{}{}{}:{}/metrics{}", v6 ? "[" : "", where->host, v6 ? "]" : "", metrics->port(),
                 traceflow::server::IsLoopbackHost(where->host) ? "" : " (INSECURE: reachable without authentication)");
  }

  auto server = traceflow::server::Server::Start(&service, options);
  if (!server.ok()) {
    spdlog::critical("cannot start: {}", server.status().ToString());
    return 1;
  }
  spdlog::info("tracebank-server {} listening on {} (db {}, {} workers, {}, request limit {} bytes)",
               traceflow::server::kServerVersion, (*server)->endpoint(), (*bank)->store().Location(), config.threads,
               config.curve_enabled() ? "CurveZMQ with " + std::to_string(options.authorized_keys.size()) +
                                            " authorized keys"
                                      : std::string(config.insecure ? "INSECURE: no authentication"
                                                                    : "loopback, no authentication"),
               config.max_request_bytes);

  if (config.insecure && !traceflow::server::IsLoopbackEndpoint(config.bind) && !config.curve_enabled()) {
    spdlog::warn("--insecure: {} accepts every client without authentication, as admin", (*server)->endpoint());
  }

  int sig = 0;
  while (sigwait(&signals, &sig) != 0) {
  }
  spdlog::info("signal {}: shutting down", sig);
  if (metrics != nullptr) metrics->Stop();
  (*server)->Stop();
  const traceflow::Status checkpoint = (*bank)->Checkpoint();
  if (!checkpoint.ok()) {
    spdlog::error("WAL checkpoint failed: {}", checkpoint.ToString());
    return 1;
  }
  spdlog::info((*bank)->store().IsPostgres() ? "stopped" : "stopped; WAL checkpointed");
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  const Command cmd = traceflow::server::ParseCommandLine(argc, argv, std::cout, std::cerr);
  switch (cmd.kind) {
    case Command::Kind::kExit:
      return cmd.exit_code;
    case Command::Kind::kKeygen: {
      const traceflow::Status s = traceflow::server::WriteKeyPair(cmd.keygen_prefix, cmd.keygen_force);
      if (!s.ok()) {
        std::cerr << "tracebank-server keygen: " << s.ToString() << "\n";
        return 1;
      }
      std::cout << "wrote " << cmd.keygen_prefix << ".key (secret, mode 0600) and " << cmd.keygen_prefix
                << ".pub\n";
      return 0;
    }
    case Command::Kind::kHealth: {
      const traceflow::Result<std::string> line = traceflow::server::ProbeHealth(cmd.health);
      if (!line.ok()) {
        std::cerr << "tracebank-server health: unhealthy: " << line.status().ToString() << "\n";
        return 1;
      }
      std::cout << *line << "\n";
      return 0;
    }
    case Command::Kind::kServe:
      return Serve(cmd.config);
  }
  return 1;
}
