// tracebank-inspect: a read-only web inspector of a running tracebank-server
// (docs/inspector.md). A separate process and a client of the server's contract: it calls
// only Health, GetInfo, GetStats, ListEpisodes and ExportTraces (through ReadOnlyBank), and
// serves plain HTML pages with server-side SVG charts (no script, nothing fetched from
// outside) on a loopback address unless --allow-remote.
//
//   tracebank-inspect [--server tcp://127.0.0.1:5555] [--bind 127.0.0.1:8321] [--port-file F]
//                     [--page-size 50] [--curve-server-key F --curve-secret-key F]
#include <httplib.h>
#include <signal.h>

#include <CLI/CLI.hpp>
#include <cstdio>
#include <fstream>
#include <string>
#include <thread>

#include "client/inspect/bank_reader.h"
#include "client/inspect/bind_address.h"
#include "client/inspect/inspector.h"
#include "common/atomic_file.h"

namespace inspect = traceflow::inspect;
using traceflow::Status;

namespace {

int Fail(const std::string& message) {
  std::fprintf(stderr, "tracebank-inspect: %s\n", message.c_str());
  return 1;
}


}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"tracebank-inspect: a read-only web inspector of a tracebank-server"};
  std::string server = "tcp://127.0.0.1:5555";
  std::string curve_server_key, curve_client_secret;
  std::string bind = "127.0.0.1:8321";
  std::string port_file;
  bool allow_remote = false;
  int deadline_ms = 2000;
  std::int64_t page_size = 50;
  app.add_option("--server", server, "tracebank-server endpoint")->capture_default_str()->envname("TRACEFLOW_SERVER");
  app.add_option("--deadline-ms", deadline_ms, "Deadline of each call to the server")
      ->capture_default_str()->check(CLI::Range(1, 600000));
  app.add_option("--curve-server-key", curve_server_key, "File with the server's Curve public key");
  app.add_option("--curve-secret-key", curve_client_secret, "File with this client's Curve secret key");
  app.add_option("--bind", bind, "HOST:PORT of the web pages (port 0: a free port)")->capture_default_str();
  app.add_flag("--allow-remote", allow_remote, "Allow a --bind host that is not a loopback address");
  app.add_option("--port-file", port_file, "Write the bound port to this file once listening");
  app.add_option("--page-size", page_size, "Episodes per page")->capture_default_str()->check(CLI::Range(1, 100000));
  CLI11_PARSE(app, argc, argv);

  auto address = inspect::ParseBindAddress(bind);
  if (!address.ok()) return Fail(address.status().ToString());
  if (!address->loopback && !allow_remote) {
    return Fail("--bind " + bind + " is not a loopback address; pass --allow-remote to serve other hosts "
                "(the pages are not authenticated)");
  }

  traceflow::client::ClientOptions options;
  options.endpoint = server;
  options.deadline = std::chrono::milliseconds(deadline_ms);
  options.retries = 1;
  if (!curve_server_key.empty() || !curve_client_secret.empty()) {
    if (curve_server_key.empty() || curve_client_secret.empty()) {
      return Fail("Curve needs both --curve-server-key and --curve-secret-key");
    }
    auto keys = traceflow::client::LoadCurveClientKeys(curve_server_key, curve_client_secret);
    if (!keys.ok()) return Fail(keys.status().ToString());
    options.curve = std::move(keys).value();
  }

  // SIGINT and SIGTERM are taken by one thread (sigwait), which stops the HTTP server; they
  // are blocked before any other thread (ZeroMQ's, httplib's) starts, so none of them gets one.
  sigset_t stop_signals;
  sigemptyset(&stop_signals);
  sigaddset(&stop_signals, SIGINT);
  sigaddset(&stop_signals, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &stop_signals, nullptr);

  auto reader = inspect::ReadOnlyBank::Create(options);
  if (!reader.ok()) return Fail(reader.status().ToString());
  inspect::Inspector inspector(reader->get(), {page_size, server});

  httplib::Server http;
  auto handle = [&inspector](const httplib::Request& req, httplib::Response& res) {
    inspect::Params params(req.params.begin(), req.params.end());
    inspect::Response page = inspector.Handle(req.method, req.path, params);
    res.status = page.status;
    if (page.status == 405) res.set_header("Allow", "GET, HEAD");
    res.set_header("Cache-Control", "no-store");
    res.set_content(page.html, "text/html; charset=utf-8");
  };
  http.Get(".*", handle);  // GET and HEAD
  // Every other method is answered (405) before routing, so before httplib reads or
  // requires a body: a POST without Content-Length is a 405 too, not a 400. (Methods
  // httplib does not parse at all, such as TRACE, get its own 400.)
  http.set_pre_routing_handler([&handle](const httplib::Request& req, httplib::Response& res) {
    if (req.method == "GET" || req.method == "HEAD") return httplib::Server::HandlerResponse::Unhandled;
    handle(req, res);
    return httplib::Server::HandlerResponse::Handled;
  });
  http.set_exception_handler([](const httplib::Request&, httplib::Response& res, std::exception_ptr) {
    res.status = 500;
    res.set_content("<!DOCTYPE html><html lang=\"en\"><head><title>Internal error</title></head><body>"
                    "<h1>Internal error</h1></body></html>\n",
                    "text/html; charset=utf-8");
  });

  int port = address->port;
  if (port == 0) {
    port = http.bind_to_any_port(address->host);
    if (port < 0) return Fail("cannot bind " + bind);
  } else if (!http.bind_to_port(address->host, port)) {
    return Fail("cannot bind " + bind);
  }
  if (!port_file.empty()) {
    traceflow::Status written = traceflow::WriteFileAtomically(port_file, std::to_string(port) + "\n");
    if (!written.ok()) return Fail(written.ToString());
  }
  std::thread stopper([&http, stop_signals]() {
    int sig = 0;
    sigwait(&stop_signals, &sig);
    http.stop();
  });
  std::fprintf(stderr, "tracebank-inspect: serving http://%s:%d/ for %s\n", address->url_host.c_str(), port,
               server.c_str());
  const bool listened = http.listen_after_bind();
  // Ends the stopper when the server stopped on its own (a listen error).
  if (stopper.joinable()) {
    pthread_kill(stopper.native_handle(), SIGTERM);
    stopper.join();
  }
  return listened ? 0 : Fail("the HTTP server stopped with an error");
}
