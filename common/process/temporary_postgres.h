// A throwaway PostgreSQL server for tests and benchmarks (the store's tests, fleet_bench):
// initdb in a temporary folder, postgres on a free loopback port and a Unix socket in that
// folder, stopped and removed afterwards. Never a production database.
// Run as root (CI), the server runs as the unprivileged user `nobody` (initdb refuses
// root). The binaries come from Debian's postgresql-15 (deploy/install-deps.sh); without
// them Start fails with a message naming the package, and the tests fail, never skip.
#pragma once

#include <arpa/inet.h>
#include <netinet/in.h>
#include <pwd.h>
#include <stdlib.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cstdio>
#include <filesystem>
#include <memory>
#include <string>
#include <vector>

#include "common/process/child_process.h"  // ReadFile

namespace traceflow::process {

class TemporaryPostgres {
 public:
  // Starts a server; on failure returns null and says why in `error`. fsync off (tests):
  // the tests crash postgres, never the machine, and a crash keeps what the kernel holds;
  // benchmarks of write latency ask for fsync on.
  static std::unique_ptr<TemporaryPostgres> Start(std::string& error, bool fsync = false) {
    std::unique_ptr<TemporaryPostgres> s(new TemporaryPostgres());
    s->fsync_ = fsync;
    if (!s->Init(error)) return nullptr;
    return s;
  }

  ~TemporaryPostgres() {
    Stop();
    std::error_code ec;
    std::filesystem::remove_all(dir_, ec);
  }
  TemporaryPostgres(const TemporaryPostgres&) = delete;
  TemporaryPostgres& operator=(const TemporaryPostgres&) = delete;

  int port() const { return port_; }
  const std::string& dir() const { return dir_; }

  // The URL of the database `postgres` as the superuser `traceflow`, with search_path set
  // to `schema` when given.
  std::string Url(const std::string& schema = "") const {
    std::string url = "postgresql://traceflow@127.0.0.1:" + std::to_string(port_) + "/postgres";
    if (!schema.empty()) url += "?options=-csearch_path%3D" + schema;
    return url;
  }

  // A new, empty schema (s1, s2, ...) and the URL whose tables live in it: one store per
  // test, without the cost of a database per test.
  std::string FreshStoreUrl() {
    const std::string schema = "s" + std::to_string(++schemas_);
    std::string error;
    if (!Psql("CREATE SCHEMA " + schema, error)) return "postgresql://schema-creation-failed/" + error;
    return Url(schema);
  }

  // Runs SQL through psql; false with psql's output in `error` on failure.
  bool Psql(const std::string& sql, std::string& error, std::string* output = nullptr) const {
    const std::string out = dir_ + "/psql.out";
    const std::string cmd = Bin("psql") + " -X -q -t -A -v ON_ERROR_STOP=1 -h 127.0.0.1 -p " + std::to_string(port_) +
                            " -U traceflow -d postgres -c " + Quote(sql) + " > " + out + " 2>&1";
    const bool ok = std::system(cmd.c_str()) == 0;
    const std::string text = ReadFile(out);
    if (output != nullptr) *output = text;
    if (!ok) error = "psql failed: " + text;
    return ok;
  }

  // Stops the server at once (SIGQUIT to postgres: no shutdown checkpoint, as a crash);
  // committed data survives (the WAL is on disk).
  bool Stop() {
    if (!running_) return true;
    running_ = false;
    return Run(Bin("pg_ctl") + " -D " + dir_ + "/data -m immediate -w -t 30 stop");
  }

  // Starts the stopped server again on the same port.
  bool Restart() {
    if (running_) return true;
    running_ = Run(StartCommand());
    return running_;
  }

  // The server's log, for failure messages.
  std::string Log() const { return ReadFile(dir_ + "/server.log"); }

 private:
  TemporaryPostgres() = default;

  static std::string Quote(const std::string& s) {
    std::string q = "'";
    for (char c : s) q += c == '\'' ? std::string("'\\''") : std::string(1, c);
    return q + "'";
  }

  static std::string FindBinDir() {
    namespace fs = std::filesystem;
    std::error_code ec;
    std::string best;
    if (fs::is_directory("/usr/lib/postgresql", ec)) {
      for (const auto& e : fs::directory_iterator("/usr/lib/postgresql", ec)) {
        const std::string bin = e.path().string() + "/bin";
        if (fs::exists(bin + "/initdb", ec) && bin > best) best = bin;
      }
    }
    return best;
  }

  std::string Bin(const std::string& name) const { return bin_ + "/" + name; }

  // Runs a server command, as `nobody` when this process is root.
  bool Run(const std::string& cmd) const {
    const std::string as = ::geteuid() == 0 ? "runuser -u nobody -- " : "";
    const std::string full = "timeout 60 " + as + cmd + " >> " + dir_ + "/commands.log 2>&1";
    return std::system(full.c_str()) == 0;
  }

  std::string StartCommand() const {
    return Bin("pg_ctl") + " -D " + dir_ + "/data -l " + dir_ + "/server.log -w -t 30 -o " +
           Quote("-c listen_addresses=127.0.0.1 -p " + std::to_string(port_) + " -k " + dir_ +
                 (fsync_ ? "" : " -c fsync=off -c full_page_writes=off") + " -c max_connections=200") +
           " start";
  }

  static int FreePort() {
    const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
    if (fd < 0) return 0;
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = 0;
    socklen_t len = sizeof a;
    int port = 0;
    if (::bind(fd, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0 &&
        ::getsockname(fd, reinterpret_cast<sockaddr*>(&a), &len) == 0) {
      port = ntohs(a.sin_port);
    }
    ::close(fd);
    return port;
  }

  bool Init(std::string& error) {
    bin_ = FindBinDir();
    if (bin_.empty()) {
      error = "no PostgreSQL server binaries under /usr/lib/postgresql/*/bin: install postgresql-15 "
              "(deploy/install-deps.sh)";
      return false;
    }
    std::string tmpl = (std::filesystem::temp_directory_path() / "traceflow-pg-XXXXXX").string();
    if (::mkdtemp(tmpl.data()) == nullptr) {
      error = "cannot make a temp folder " + tmpl;
      return false;
    }
    dir_ = tmpl;
    if (::geteuid() == 0) {
      const passwd* nobody = ::getpwnam("nobody");
      if (nobody == nullptr || ::chown(dir_.c_str(), nobody->pw_uid, nobody->pw_gid) != 0) {
        error = "cannot hand " + dir_ + " to the user nobody";
        return false;
      }
    }
    if (!Run(Bin("initdb") + " -D " + dir_ + "/data -U traceflow --auth=trust -E UTF8 --no-locale -N")) {
      error = "initdb failed: " + CommandsLog();
      return false;
    }
    for (int attempt = 0; attempt < 5 && !running_; ++attempt) {
      port_ = FreePort();
      if (port_ == 0) continue;
      running_ = Run(StartCommand());
    }
    if (!running_) {
      error = "postgres did not start: " + CommandsLog() + Log();
      return false;
    }
    return true;
  }

  std::string CommandsLog() const { return ReadFile(dir_ + "/commands.log"); }

  std::string bin_;
  std::string dir_;
  int port_ = 0;
  bool running_ = false;
  bool fsync_ = false;
  int schemas_ = 0;
};

}  // namespace traceflow::process
