#include "server/stats.h"

#include <algorithm>
#include <cmath>

namespace traceflow::server {

std::int64_t NearestRankQuantile(std::vector<std::int64_t>& values, double q) {
  if (values.empty()) return 0;
  const double rank = std::ceil(q * static_cast<double>(values.size()));
  std::size_t index = rank < 1.0 ? 0 : static_cast<std::size_t>(rank) - 1;
  index = std::min(index, values.size() - 1);
  std::nth_element(values.begin(), values.begin() + static_cast<std::ptrdiff_t>(index), values.end());
  return values[index];
}

ServerStats::ServerStats(const std::vector<std::string>& methods, std::size_t reservoir)
    : reservoir_(std::max<std::size_t>(reservoir, 1)), start_(std::chrono::steady_clock::now()) {
  for (const std::string& m : methods) entries_.emplace(m, std::make_unique<Entry>());
  entries_.emplace(std::string(kUnknownMethod), std::make_unique<Entry>());
}

ServerStats::Entry& ServerStats::Find(std::string_view method) {
  auto it = entries_.find(method);
  if (it == entries_.end()) it = entries_.find(kUnknownMethod);
  return *it->second;
}

void ServerStats::Record(std::string_view method, StatusCode code, std::int64_t latency_us) {
  Entry& e = Find(method);
  latency_us = std::max<std::int64_t>(latency_us, 0);
  std::lock_guard<std::mutex> lock(e.mu);
  ++e.requests;
  const auto c = static_cast<std::size_t>(code);
  if (code != StatusCode::kOk) ++e.errors[c < e.errors.size() ? c : static_cast<std::size_t>(StatusCode::kUnknown)];
  if (e.ring.size() < reservoir_) {
    e.ring.push_back(latency_us);
  } else {
    e.ring[e.next] = latency_us;
  }
  e.next = (e.next + 1) % reservoir_;
  e.max_us = std::max(e.max_us, latency_us);
}

std::vector<MethodSnapshot> ServerStats::Snapshot() const {
  std::vector<MethodSnapshot> out;
  for (const auto& [name, entry] : entries_) {
    std::vector<std::int64_t> ring;
    MethodSnapshot s;
    {
      std::lock_guard<std::mutex> lock(entry->mu);
      if (entry->requests == 0) continue;
      s.requests = entry->requests;
      for (std::size_t c = 0; c < entry->errors.size(); ++c) {
        if (entry->errors[c] > 0) {
          s.errors_by_code[std::string(StatusCodeName(static_cast<StatusCode>(c)))] = entry->errors[c];
        }
      }
      s.max_ms = static_cast<double>(entry->max_us) / 1000.0;
      ring = entry->ring;
    }
    s.method = name;
    s.p50_ms = static_cast<double>(NearestRankQuantile(ring, 0.50)) / 1000.0;
    s.p90_ms = static_cast<double>(NearestRankQuantile(ring, 0.90)) / 1000.0;
    s.p99_ms = static_cast<double>(NearestRankQuantile(ring, 0.99)) / 1000.0;
    out.push_back(std::move(s));
  }
  return out;
}

std::uint64_t ServerStats::uptime_s() const {
  const auto d = std::chrono::steady_clock::now() - start_;
  return static_cast<std::uint64_t>(std::chrono::duration_cast<std::chrono::seconds>(d).count());
}

}  // namespace traceflow::server
