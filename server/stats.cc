#include "server/stats.h"

#include <algorithm>
#include <cmath>
#include <cstring>

namespace traceflow::server {

std::int64_t NearestRankQuantile(std::vector<std::int64_t>& values, double q) {
  if (values.empty()) return 0;
  const double rank = std::ceil(q * static_cast<double>(values.size()));
  std::size_t index = rank < 1.0 ? 0 : static_cast<std::size_t>(rank) - 1;
  index = std::min(index, values.size() - 1);
  std::nth_element(values.begin(), values.begin() + static_cast<std::ptrdiff_t>(index), values.end());
  return values[index];
}

namespace {

// "traceflow.v1.TraceBank/Retrieve" -> "Retrieve"; a short name stays as it is.
std::string_view ShortMethod(std::string_view method) {
  const std::size_t slash = method.rfind('/');
  return slash == std::string_view::npos ? method : method.substr(slash + 1);
}

}  // namespace

ServerStats::ServerStats(const std::vector<std::string>& methods, std::size_t reservoir)
    : reservoir_(std::max<std::size_t>(reservoir, 1)), start_(std::chrono::steady_clock::now()) {
  for (const std::string& m : methods) entries_.emplace(m, std::make_unique<Entry>());
  entries_.emplace(std::string(kUnknownMethod), std::make_unique<Entry>());
  auto add_stage = [this](std::string name) {
    if (stages_.emplace(name, std::make_unique<Entry>()).second) stage_order_.push_back(std::move(name));
  };
  for (const std::string& m : methods) {
    const std::string short_name(ShortMethod(m));
    for (std::string_view stage : kRequestStages) add_stage(short_name + "." + std::string(stage));
    if (short_name == "Retrieve") {
      for (std::string_view stage : kRetrieveEngineStages) add_stage(short_name + "." + std::string(stage));
    }
  }
}


ServerStats::Entry& ServerStats::Find(std::string_view method) {
  auto it = entries_.find(method);
  if (it == entries_.end()) it = entries_.find(kUnknownMethod);
  return *it->second;
}

std::size_t LatencyBucket(std::int64_t us) {
  const auto* it = std::lower_bound(kLatencyBucketsUs.begin(), kLatencyBucketsUs.end(), us);
  return static_cast<std::size_t>(it - kLatencyBucketsUs.begin());
}

void ServerStats::Record(std::string_view method, StatusCode code, std::int64_t latency_us) {
  Entry& e = Find(method);
  latency_us = std::max<std::int64_t>(latency_us, 0);
  const auto raw = static_cast<std::size_t>(code);
  const std::size_t c = raw < kStatusCodes ? raw : static_cast<std::size_t>(StatusCode::kUnknown);
  e.by_code[c].fetch_add(1, std::memory_order_relaxed);
  e.buckets[LatencyBucket(latency_us)].fetch_add(1, std::memory_order_relaxed);
  e.total_us.fetch_add(static_cast<std::uint64_t>(latency_us), std::memory_order_relaxed);
  std::lock_guard<std::mutex> lock(e.mu);
  ++e.requests;
  if (code != StatusCode::kOk) ++e.errors[c];
  e.AddLocked(latency_us, reservoir_);
}

std::vector<MethodCounters> ServerStats::Counters() const {
  std::vector<MethodCounters> out;
  out.reserve(entries_.size());
  for (const auto& [name, entry] : entries_) {
    MethodCounters m;
    m.method = name;
    for (std::size_t c = 0; c < kStatusCodes; ++c) m.by_code[c] = entry->by_code[c].load(std::memory_order_relaxed);
    for (std::size_t b = 0; b < m.buckets.size(); ++b) m.buckets[b] = entry->buckets[b].load(std::memory_order_relaxed);
    m.sum_us = entry->total_us.load(std::memory_order_relaxed);
    out.push_back(std::move(m));
  }
  return out;
}

void ServerStats::Entry::AddLocked(std::int64_t us, std::size_t reservoir) {
  if (ring.size() < reservoir) {
    ring.push_back(us);
  } else {
    ring[next] = us;
  }
  next = (next + 1) % reservoir;
  max_us = std::max(max_us, us);
  sum_us += us;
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

void ServerStats::RecordStage(std::string_view method, std::string_view stage, std::int64_t us) {
  char key[128];
  const std::string_view m = ShortMethod(method);
  if (m.size() + stage.size() + 1 > sizeof(key)) return;
  std::memcpy(key, m.data(), m.size());
  key[m.size()] = '.';
  std::memcpy(key + m.size() + 1, stage.data(), stage.size());
  auto it = stages_.find(std::string_view(key, m.size() + 1 + stage.size()));
  if (it == stages_.end()) return;
  Entry& e = *it->second;
  us = std::max<std::int64_t>(us, 0);
  std::lock_guard<std::mutex> lock(e.mu);
  ++e.requests;
  e.AddLocked(us, reservoir_);
}

std::vector<StageSnapshot> ServerStats::StageSnapshots() const {
  std::vector<StageSnapshot> out;
  for (const std::string& name : stage_order_) {
    const Entry& entry = *stages_.find(name)->second;
    std::vector<std::int64_t> ring;
    StageSnapshot s;
    {
      std::lock_guard<std::mutex> lock(entry.mu);
      if (entry.requests == 0) continue;
      s.count = entry.requests;
      s.max_ms = static_cast<double>(entry.max_us) / 1000.0;
      s.total_ms = static_cast<double>(entry.sum_us) / 1000.0;
      ring = entry.ring;
    }
    s.stage = name;
    double sum = 0.0;
    for (std::int64_t v : ring) sum += static_cast<double>(v);
    s.mean_ms = ring.empty() ? 0.0 : sum / static_cast<double>(ring.size()) / 1000.0;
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
