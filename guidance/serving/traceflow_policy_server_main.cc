// traceflow-policy-server: a C++ policy with the TraceFlow sidecar inside, served over
// openpi's WebSocket + msgpack protocol (SPEC §11, docs/policy-server.md). The built-in
// policy is the packing task's mock (demos and tests).
//   traceflow-policy-server --bank packing [--bank-endpoint tcp://127.0.0.1:5555] [--port 8000]
//                           [--config policy-server.json] [--sidecar-config sidecar.json] ...
// Prints "listening on ws://HOST:PORT" on stdout once it accepts connections (with --port 0
// the port is a free one; --port-file also writes it to a file). Exit codes: 0 after SIGINT
// or SIGTERM, 1 when it cannot start, 2 on a usage error.
#include <pthread.h>
#include <signal.h>

#include <cstdio>
#include <fstream>
#include <iostream>
#include <memory>
#include <string>
#include <thread>

#include <CLI/CLI.hpp>

#include "guidance/serving/policy_server.h"
#include "guidance/serving/policy_server_config.h"

namespace {

using traceflow::Status;
using traceflow::serving::PolicyServerConfig;

int Fail(const Status& status) {
  std::cerr << "traceflow-policy-server: " << status.ToString() << "\n";
  return 1;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"traceflow-policy-server: serves a policy with the TraceFlow sidecar inside over openpi's "
               "WebSocket protocol (docs/policy-server.md). Built-in policy: the packing task's mock."};
  std::string config_path, port_file;
  PolicyServerConfig flags;
  int port = -1, replan = -1;
  std::uint64_t seed = 0;
  app.add_option("--config", config_path, "policy server config file (JSON, docs/policy-server.md); flags override it")
      ->check(CLI::ExistingFile);
  app.add_option("--bank", flags.bank, "the bank to retrieve from and record into");
  app.add_option("--bank-endpoint", flags.bank_endpoint, "the tracebank-server (default tcp://127.0.0.1:5555)");
  app.add_option("--host", flags.host, "address to bind the WebSocket server to")->capture_default_str();
  app.add_option("--port", port, "WebSocket port (default 8000; 0 = a free port, printed on stdout)");
  app.add_option("--port-file", port_file, "also write the bound port to this file");
  app.add_option("--sidecar-config", flags.sidecar_config, "a sidecar config file (docs/sidecar.md) instead of the defaults")
      ->check(CLI::ExistingFile);
  app.add_option("--replan-interval", replan, "n_exec when a client does not send traceflow/n_exec (0 = the policy's)");
  app.add_option("--seed", seed, "seed of the mock policy's flow and observation noise");
  bool no_record = false;
  app.add_flag("--no-record", no_record, "do not record episodes into the bank");
  CLI11_PARSE(app, argc, argv);

  PolicyServerConfig config;
  if (!config_path.empty()) {
    traceflow::Result<PolicyServerConfig> loaded = traceflow::serving::LoadPolicyServerConfig(config_path);
    if (!loaded.ok()) {
      std::cerr << "traceflow-policy-server: " << loaded.status().ToString() << "\n";
      return 2;
    }
    config = std::move(loaded).value();
  }
  if (!flags.bank.empty()) config.bank = flags.bank;
  if (!flags.bank_endpoint.empty()) config.bank_endpoint = flags.bank_endpoint;
  if (app.count("--host") > 0) config.host = flags.host;
  if (port >= 0) config.port = port;
  if (!flags.sidecar_config.empty()) config.sidecar_config = flags.sidecar_config;
  if (replan >= 0) config.replan_interval = replan;
  if (app.count("--seed") > 0) config.seed = seed;
  if (no_record) config.record = false;
  if (Status valid = config.Validate(); !valid.ok()) {
    std::cerr << "traceflow-policy-server: " << valid.ToString() << "\n";
    return 2;
  }

  // Signals are taken by sigwait below; threads started from here on block them.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGTERM);
  sigaddset(&signals, SIGINT);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);
  signal(SIGPIPE, SIG_IGN);

  traceflow::Result<std::unique_ptr<traceflow::serving::PolicyService>> service =
      traceflow::serving::MakeService(config);
  if (!service.ok()) return Fail(service.status());
  traceflow::serving::PolicyServerOptions options;
  options.host = config.host;
  options.port = config.port;
  options.max_message_bytes = config.max_message_bytes;
  options.log = [](const std::string& line) { std::cerr << "traceflow-policy-server: " << line << "\n"; };
  traceflow::Result<std::unique_ptr<traceflow::serving::PolicyServer>> server =
      traceflow::serving::PolicyServer::Create(options, std::move(service).value());
  if (!server.ok()) return Fail(server.status());
  traceflow::serving::PolicyServer& s = **server;
  if (!port_file.empty()) {
    std::ofstream out(port_file + ".tmp");
    out << s.port() << "\n";
    out.close();
    if (!out || std::rename((port_file + ".tmp").c_str(), port_file.c_str()) != 0) {
      return Fail(Status::Unavailable("cannot write the port file " + port_file));
    }
  }
  std::cout << "listening on ws://" << config.host << ":" << s.port() << std::endl;

  std::thread waiter([&s, signals] {
    int sig = 0;
    sigwait(&signals, &sig);
    s.Stop();
  });
  const Status run = s.Run();
  // Wake the waiter if the loop ended on its own (an error).
  pthread_kill(waiter.native_handle(), SIGTERM);
  waiter.join();
  std::cerr << "traceflow-policy-server: stopped after " << s.requests() << " requests (" << s.failed_requests()
            << " failed)\n";
  if (!run.ok()) return Fail(run);
  return 0;
}
