// ServerStats: request counts, errors by status code and latency percentiles per method,
// plus the count of envelopes that could not be parsed (GetStats, docs/protocol.md).
//
// Memory is bounded: the method set is fixed at construction (any other name is counted
// under kUnknownMethod), and each method keeps the latencies of its most recent
// `reservoir` requests in a ring buffer; percentiles are computed over that window.
// Record also counts every reply by code and into a fixed latency histogram since start
// (atomics, no lock, no allocation), which /metrics exports (server/metrics.h).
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
#include "server/client_reports.h"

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

// One stage's timings as seen at one moment (docs/operations.md §6, "Stages").
struct StageSnapshot {
  std::string stage;  // "Retrieve.queue", "Retrieve.engine.success_search", ...
  std::uint64_t count = 0;
  double mean_ms = 0;                        // over the recent window
  double p50_ms = 0, p90_ms = 0, p99_ms = 0;  // over the recent window
  double max_ms = 0;                         // largest since start
  double total_ms = 0;                       // sum since start (a mean over any span: Δtotal / Δcount)
};

// The per-request stages every method is timed in, in the order a request meets them:
// queue (receipt to a thread taking it), parse (the envelope), handle (the method: payload
// parse, the work, payload encoding), encode (the reply envelope), reply (to the socket).
inline constexpr std::string_view kRequestStages[] = {"queue", "parse", "handle", "encode", "reply"};
// Retrieve's engine, inside "handle": the session's previous query, the cursors, the two
// searches, the windows, and the whole engine call (compute_us).
inline constexpr std::string_view kRetrieveEngineStages[] = {
    "engine.session_wait", "engine.advance", "engine.success_search", "engine.failure_search",
    "engine.windows",      "engine.total"};

// The upper bounds (Prometheus `le`) of the request-latency histogram, in microseconds:
// 100 µs to 10 s. One more bucket (+Inf) counts the slower replies.
inline constexpr std::array<std::int64_t, 16> kLatencyBucketsUs = {
    100, 250, 500, 1'000, 2'500, 5'000, 10'000, 25'000, 50'000, 100'000, 250'000, 500'000,
    1'000'000, 2'500'000, 5'000'000, 10'000'000};
inline constexpr std::size_t kStatusCodes = 17;  // gRPC codes 0 (OK) to 16

// One method's counters since start, as /metrics exports them. Each value is read on its
// own: while requests run, values read together may be a few requests apart.
struct MethodCounters {
  std::string method;                                  // full name, or kUnknownMethod
  std::array<std::uint64_t, kStatusCodes> by_code{};   // replies by gRPC code number, OK included
  // Replies per latency bucket, not cumulative: [i] has latency <= kLatencyBucketsUs[i]
  // and above the bound before; the last one the rest (+Inf).
  std::array<std::uint64_t, kLatencyBucketsUs.size() + 1> buckets{};
  std::uint64_t sum_us = 0;  // the latencies' sum, microseconds
};

// The histogram bucket a latency of `us` falls in (index into MethodCounters::buckets).
std::size_t LatencyBucket(std::int64_t us);

class ServerStats {
 public:
  // Keeps counters for `methods` and for kUnknownMethod; `reservoir` latencies per method.
  explicit ServerStats(const std::vector<std::string>& methods, std::size_t reservoir = 4096);

  // Counts one reply of `method` (an unknown name counts under kUnknownMethod).
  void Record(std::string_view method, StatusCode code, std::int64_t latency_us);
  // Adds one timing of `stage` of `method` (full or short name: "Retrieve" and
  // "traceflow.v1.TraceBank/Retrieve" are the same); an unknown method or stage is ignored.
  void RecordStage(std::string_view method, std::string_view stage, std::int64_t us);
  // Every stage that has seen at least one timing, by method then in the order above.
  std::vector<StageSnapshot> StageSnapshots() const;
  // Counts requests that the server's socket did not signal and a periodic check found
  // (Server: a missed wake-up; expected to stay 0).
  void RecordLateReads(std::uint64_t n) { late_reads_.fetch_add(n, std::memory_order_relaxed); }
  std::uint64_t late_reads() const { return late_reads_.load(std::memory_order_relaxed); }
  // Counts one envelope that could not be parsed at all.
  void RecordMalformed() { malformed_.fetch_add(1, std::memory_order_relaxed); }

  // Every method that has seen at least one request, in name order.
  std::vector<MethodSnapshot> Snapshot() const;
  // Every method's counters (kUnknownMethod's too), requests or not, in name order.
  std::vector<MethodCounters> Counters() const;
  std::uint64_t malformed() const { return malformed_.load(std::memory_order_relaxed); }
  // The sidecars' latest reports (OpenSession and Retrieve carry them), for /metrics.
  ClientReports& client_reports() { return client_reports_; }
  const ClientReports& client_reports() const { return client_reports_; }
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
    std::int64_t sum_us = 0;  // read for stages only
    // Since start, written without mu (methods only, not stages).
    std::array<std::atomic<std::uint64_t>, kStatusCodes> by_code{};
    std::array<std::atomic<std::uint64_t>, kLatencyBucketsUs.size() + 1> buckets{};
    std::atomic<std::uint64_t> total_us{0};
    // With mu held: one timing (>= 0) into the ring of `reservoir` slots, max and sum.
    void AddLocked(std::int64_t us, std::size_t reservoir);
  };
  Entry& Find(std::string_view method);

  std::size_t reservoir_;
  std::map<std::string, std::unique_ptr<Entry>, std::less<>> entries_;  // fixed after construction
  // Keyed by "<short method>.<stage>"; fixed after construction, listed in `stage_order_`.
  std::map<std::string, std::unique_ptr<Entry>, std::less<>> stages_;
  std::vector<std::string> stage_order_;
  std::atomic<std::uint64_t> malformed_{0};
  std::atomic<std::uint64_t> late_reads_{0};
  ClientReports client_reports_;
  std::chrono::steady_clock::time_point start_;
};

// The nearest-rank q-quantile (0 < q <= 1) of `values` (reordered); 0 for an empty input.
std::int64_t NearestRankQuantile(std::vector<std::int64_t>& values, double q);

}  // namespace traceflow::server
