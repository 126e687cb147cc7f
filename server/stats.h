// ServerStats: request counts, errors by status code and latency percentiles per method,
// plus the count of envelopes that could not be parsed (GetStats, docs/protocol.md).
//
// Memory is bounded: the method set is fixed at construction (any other name is counted
// under kUnknownMethod), and each method keeps the latencies of its most recent
// `reservoir` requests in a ring buffer; percentiles are computed over that window.
// Thread safety: every method may be called from several threads at once.
#pragma once

#include <array>
#include <atomic>
#include <chrono>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <string_view>
#include <vector>

#include "common/status.h"

namespace traceflow::server {

// The name under which requests for a method the server does not know are counted.
inline constexpr std::string_view kUnknownMethod = "<unknown>";

// One method's counters as seen at one moment.
struct MethodSnapshot {
  std::string method;
  std::uint64_t requests = 0;                        // every reply, OK or not
  std::map<std::string, std::uint64_t> errors_by_code;  // code name -> count, non-OK only
  double p50_ms = 0, p90_ms = 0, p99_ms = 0;         // over the recent window; 0 when empty
  double max_ms = 0;                                 // largest since start
};

class ServerStats {
 public:
  // Keeps counters for `methods` and for kUnknownMethod; `reservoir` latencies per method.
  explicit ServerStats(const std::vector<std::string>& methods, std::size_t reservoir = 4096);

  // Counts one reply of `method` (an unknown name counts under kUnknownMethod).
  void Record(std::string_view method, StatusCode code, std::int64_t latency_us);
  // Counts one envelope that could not be parsed at all.
  void RecordMalformed() { malformed_.fetch_add(1, std::memory_order_relaxed); }

  // Every method that has seen at least one request, in name order.
  std::vector<MethodSnapshot> Snapshot() const;
  std::uint64_t malformed() const { return malformed_.load(std::memory_order_relaxed); }
  // Seconds since construction.
  std::uint64_t uptime_s() const;

 private:
  struct Entry {
    mutable std::mutex mu;
    std::uint64_t requests = 0;
    std::array<std::uint64_t, 17> errors{};  // indexed by gRPC code number
    std::vector<std::int64_t> ring;           // latencies, microseconds
    std::size_t next = 0;                     // ring slot written next
    std::int64_t max_us = 0;
  };
  Entry& Find(std::string_view method);

  std::size_t reservoir_;
  std::map<std::string, std::unique_ptr<Entry>, std::less<>> entries_;  // fixed after construction
  std::atomic<std::uint64_t> malformed_{0};
  std::chrono::steady_clock::time_point start_;
};

// The nearest-rank q-quantile (0 < q <= 1) of `values` (reordered); 0 for an empty input.
std::int64_t NearestRankQuantile(std::vector<std::int64_t>& values, double q);

}  // namespace traceflow::server
