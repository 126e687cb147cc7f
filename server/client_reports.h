// ClientReports: the latest ClientReport of each sidecar (proto ClientReport, carried by
// OpenSession and Retrieve requests), for /metrics (docs/operations.md, "Sidecars on
// /metrics"). Informational only: the server never acts on a report.
//
// Bounded: at most kMaxClients clients; a new client beyond that replaces the one heard
// from longest ago. A client not heard from for kForgetAfter is dropped from snapshots.
// A malformed report (client id empty, too long or outside [A-Za-z0-9_.:@/-], an unknown
// breaker state) is ignored and counted.
//
// Thread safety: every method may be called from several threads at once (one mutex; an
// Update is a map lookup and a copy of six numbers).
#pragma once

#include <chrono>
#include <cstdint>
#include <map>
#include <mutex>
#include <string>
#include <string_view>
#include <vector>

#include "common/client_id.h"
#include "traceflow/v1/tracebank.pb.h"

namespace traceflow::server {

// Client ids: traceflow::ValidClientId (common/client_id.h), the sidecar's rule too.
using traceflow::ValidClientId;

class ClientReports {
 public:
  using Clock = std::chrono::steady_clock;
  static constexpr std::size_t kMaxClients = 1024;
  static constexpr std::chrono::minutes kForgetAfter{10};

  struct Entry {
    std::string client_id;
    v1::ClientReport::BreakerState breaker = v1::ClientReport::BREAKER_STATE_UNSPECIFIED;
    std::uint64_t breaker_trips = 0, breaker_skips = 0, queries = 0, guided = 0;
    double age_s = 0;  // seconds since the report (at Snapshot)
  };

  // Keeps `report` as its client's latest, heard at `now`. False (and counted) when malformed.
  bool Update(const v1::ClientReport& report, Clock::time_point now = Clock::now());
  // The clients heard from within kForgetAfter of `now`, by client id.
  std::vector<Entry> Snapshot(Clock::time_point now = Clock::now()) const;
  std::uint64_t ignored() const;

 private:
  struct Stored {
    Entry entry;
    Clock::time_point at;
  };
  mutable std::mutex mu_;
  std::map<std::string, Stored, std::less<>> clients_;  // guarded by mu_
  std::uint64_t ignored_ = 0;                           // guarded by mu_
};

}  // namespace traceflow::server
