#include "server/client_reports.h"

#include <algorithm>

namespace traceflow::server {

bool ClientReports::Update(const v1::ClientReport& report, Clock::time_point now) {
  const bool ok = ValidClientId(report.client_id()) && v1::ClientReport::BreakerState_IsValid(report.breaker());
  std::lock_guard lock(mu_);
  if (!ok) {
    ++ignored_;
    return false;
  }
  auto it = clients_.find(report.client_id());
  if (it == clients_.end()) {
    if (clients_.size() >= kMaxClients) {
      clients_.erase(std::min_element(clients_.begin(), clients_.end(),
                                      [](const auto& a, const auto& b) { return a.second.at < b.second.at; }));
    }
    it = clients_.emplace(report.client_id(), Stored{}).first;
    it->second.entry.client_id = report.client_id();
  }
  Entry& e = it->second.entry;
  e.breaker = report.breaker();
  e.breaker_trips = report.breaker_trips();
  e.breaker_skips = report.breaker_skips();
  e.queries = report.queries();
  e.guided = report.guided();
  it->second.at = now;
  return true;
}

std::vector<ClientReports::Entry> ClientReports::Snapshot(Clock::time_point now) const {
  std::vector<Entry> out;
  std::lock_guard lock(mu_);
  for (const auto& [id, s] : clients_) {
    if (now - s.at > kForgetAfter) continue;
    Entry e = s.entry;
    e.age_s = std::max(0.0, std::chrono::duration<double>(now - s.at).count());
    out.push_back(std::move(e));
  }
  return out;
}

std::uint64_t ClientReports::ignored() const {
  std::lock_guard lock(mu_);
  return ignored_;
}

}  // namespace traceflow::server
