#include "server/metrics.h"

#include <array>
#include <utility>
#include <cmath>
#include <cstdio>
#include <cstdlib>

#include <spdlog/spdlog.h>

#include "bank/trace_store.h"
#include "server/version.h"

namespace traceflow::server {

std::string EscapeLabelValue(std::string_view value) {
  std::string out;
  out.reserve(value.size());
  for (char ch : value) {
    switch (ch) {
      case '\\': out += "\\\\"; break;
      case '"': out += "\\\""; break;
      case '\n': out += "\\n"; break;
      default: out += ch;
    }
  }
  return out;
}

std::string EscapeHelp(std::string_view text) {
  std::string out;
  out.reserve(text.size());
  for (char ch : text) {
    switch (ch) {
      case '\\': out += "\\\\"; break;
      case '\n': out += "\\n"; break;
      default: out += ch;
    }
  }
  return out;
}

std::string FormatSampleValue(double value) {
  if (std::isnan(value)) return "NaN";
  if (std::isinf(value)) return value > 0 ? "+Inf" : "-Inf";
  char buf[32];
  // Counts are integers below 2^53 (exact in a double): no exponent, no ".0".
  if (value == std::trunc(value) && std::fabs(value) < 9007199254740992.0) {
    std::snprintf(buf, sizeof buf, "%.0f", value);
    return buf;
  }
  // The fewest significant digits that read back as the same double, in %g's form (0.1 and
  // 0.0001, not 0.10000000000000001 or 1e-04).
  for (int digits = 1; digits <= 17; ++digits) {
    std::snprintf(buf, sizeof buf, "%.*g", digits, value);
    if (std::strtod(buf, nullptr) == value) break;
  }
  return buf;
}

void MetricsWriter::Family(std::string_view name, std::string_view type, std::string_view help) {
  text_ += "# HELP ";
  text_ += name;
  text_ += ' ';
  text_ += EscapeHelp(help);
  text_ += "\n# TYPE ";
  text_ += name;
  text_ += ' ';
  text_ += type;
  text_ += '\n';
}

void MetricsWriter::Line(std::string_view name, std::initializer_list<MetricLabel> labels, const MetricLabel* extra,
                         std::string_view value) {
  text_ += name;
  if (labels.size() > 0 || extra != nullptr) {
    text_ += '{';
    bool first = true;
    auto add = [&](const MetricLabel& l) {
      if (!first) text_ += ',';
      first = false;
      text_ += l.name;
      text_ += "=\"";
      text_ += EscapeLabelValue(l.value);
      text_ += '"';
    };
    for (const MetricLabel& l : labels) add(l);
    if (extra != nullptr) add(*extra);
    text_ += '}';
  }
  text_ += ' ';
  text_ += value;
  text_ += '\n';
}

void MetricsWriter::Sample(std::string_view name, std::initializer_list<MetricLabel> labels, double value) {
  Line(name, labels, nullptr, FormatSampleValue(value));
}

void MetricsWriter::Histogram(std::string_view name, std::initializer_list<MetricLabel> labels, const double* bounds,
                              const std::uint64_t* counts, std::size_t n_bounds, double sum) {
  const std::string bucket = std::string(name) + "_bucket";
  std::uint64_t cumulative = 0;
  for (std::size_t i = 0; i <= n_bounds; ++i) {
    cumulative += counts[i];
    const std::string le = i < n_bounds ? FormatSampleValue(bounds[i]) : "+Inf";
    const MetricLabel le_label{"le", le};
    Line(bucket, labels, &le_label, FormatSampleValue(static_cast<double>(cumulative)));
  }
  Line(std::string(name) + "_sum", labels, nullptr, FormatSampleValue(sum));
  Line(std::string(name) + "_count", labels, nullptr, FormatSampleValue(static_cast<double>(cumulative)));
}

namespace {

// "traceflow.v1.TraceBank/Retrieve" -> "Retrieve"; kUnknownMethod stays as it is.
std::string_view ShortName(std::string_view method) {
  const std::size_t slash = method.rfind('/');
  return slash == std::string_view::npos ? method : method.substr(slash + 1);
}

}  // namespace

std::string RenderServerMetrics(const ServerStats& stats, bank::TraceBank& bank) {
  const std::vector<MethodCounters> methods = stats.Counters();
  MetricsWriter w;

  w.Family("tracebank_build_info", "gauge", "Always 1; the server's version in a label");
  w.Sample("tracebank_build_info", {{"version", kServerVersion}}, 1);
  w.Family("tracebank_uptime_seconds", "gauge", "Seconds since the server started");
  w.Sample("tracebank_uptime_seconds", {}, static_cast<double>(stats.uptime_s()));

  w.Family("tracebank_requests_total", "counter",
           "Replies by method and status code (the requests GetStats counts: answered or refused, not malformed)");
  for (const MethodCounters& m : methods) {
    const std::string_view method = ShortName(m.method);
    for (std::size_t c = 0; c < kStatusCodes; ++c) {
      // Every known method shows code OK, even at 0, so that a rate() has a series from the start.
      const bool always = c == 0 && m.method != kUnknownMethod;
      if (m.by_code[c] == 0 && !always) continue;
      w.Sample("tracebank_requests_total",
               {{"method", method}, {"code", StatusCodeName(static_cast<StatusCode>(c))}},
               static_cast<double>(m.by_code[c]));
    }
  }

  static const std::array<double, kLatencyBucketsUs.size()> kBoundsS = [] {
    std::array<double, kLatencyBucketsUs.size()> b{};
    for (std::size_t i = 0; i < b.size(); ++i) b[i] = static_cast<double>(kLatencyBucketsUs[i]) / 1e6;
    return b;
  }();
  w.Family("tracebank_request_duration_seconds", "histogram",
           "Time from receipt to reply of each request, by method (every code)");
  for (const MethodCounters& m : methods) {
    std::uint64_t n = 0;
    for (std::uint64_t b : m.buckets) n += b;
    if (n == 0 && m.method == kUnknownMethod) continue;
    w.Histogram("tracebank_request_duration_seconds", {{"method", ShortName(m.method)}}, kBoundsS.data(),
                m.buckets.data(), kBoundsS.size(), static_cast<double>(m.sum_us) / 1e6);
  }

  w.Family("tracebank_malformed_requests_total", "counter", "Requests that were not a readable RequestEnvelope");
  w.Sample("tracebank_malformed_requests_total", {}, static_cast<double>(stats.malformed()));
  w.Family("tracebank_late_reads_total", "counter",
           "Requests found by the periodic check instead of the socket's signal (a missed wake-up; expected 0)");
  w.Sample("tracebank_late_reads_total", {}, static_cast<double>(stats.late_reads()));
  w.Family("tracebank_open_sessions", "gauge", "Retrieval sessions open now");
  w.Sample("tracebank_open_sessions", {}, static_cast<double>(bank.SessionCount()));

  // Read before the store error counter, so that a failure here is counted in this scrape.
  const Result<std::vector<bank::BankInfo>> banks = bank.ListBanks();
  if (banks.ok()) {
    std::vector<std::pair<std::string, bank::BankStats>> per_bank;
    for (const bank::BankInfo& info : *banks) {
      Result<bank::BankStats> s = bank.store().Stats(info.name);
      if (s.ok()) {
        per_bank.emplace_back(info.name, *s);
      } else {
        spdlog::warn("metrics: cannot read the stats of bank '{}': {}", info.name, s.status().ToString());
      }
    }
    w.Family("tracebank_banks", "gauge", "Banks in the store");
    w.Sample("tracebank_banks", {}, static_cast<double>(banks->size()));
    w.Family("tracebank_anchors", "gauge", "Anchors of each bank at its latest round, by outcome");
    for (const auto& [name, s] : per_bank) {
      w.Sample("tracebank_anchors", {{"bank", name}, {"outcome", "success"}}, static_cast<double>(s.anchors.success));
      w.Sample("tracebank_anchors", {{"bank", name}, {"outcome", "failure"}}, static_cast<double>(s.anchors.failure));
    }
    w.Family("tracebank_traces", "gauge", "Traces of each bank at its latest round, by outcome");
    for (const auto& [name, s] : per_bank) {
      w.Sample("tracebank_traces", {{"bank", name}, {"outcome", "success"}}, static_cast<double>(s.traces.success));
      w.Sample("tracebank_traces", {{"bank", name}, {"outcome", "failure"}}, static_cast<double>(s.traces.failure));
    }
  } else {
    spdlog::warn("metrics: cannot list the banks: {}", banks.status().ToString());
  }
  // The sidecars' own reports (ClientReport): their breakers as of their latest request.
  const std::vector<ClientReports::Entry> clients = stats.client_reports().Snapshot();
  w.Family("tracebank_sidecar_breaker_state", "gauge",
           "1 for the circuit-breaker state a sidecar reported with its latest request, 0 for the others");
  for (const ClientReports::Entry& c : clients) {
    for (const auto& [state, name] : {std::pair{v1::ClientReport::BREAKER_STATE_CLOSED, "closed"},
                                      std::pair{v1::ClientReport::BREAKER_STATE_OPEN, "open"},
                                      std::pair{v1::ClientReport::BREAKER_STATE_HALF_OPEN, "half_open"}}) {
      w.Sample("tracebank_sidecar_breaker_state", {{"client", c.client_id}, {"state", name}},
               c.breaker == state ? 1.0 : 0.0);
    }
  }
  auto per_client = [&](const char* name, const char* help, std::uint64_t ClientReports::Entry::*field) {
    w.Family(name, "counter", help);
    for (const ClientReports::Entry& c : clients) w.Sample(name, {{"client", c.client_id}}, static_cast<double>(c.*field));
  };
  per_client("tracebank_sidecar_breaker_trips_total", "Times a sidecar's circuit breaker opened (as it reported)",
             &ClientReports::Entry::breaker_trips);
  per_client("tracebank_sidecar_breaker_skips_total",
             "Queries a sidecar ran unguided without calling the bank while its breaker was open (as it reported)",
             &ClientReports::Entry::breaker_skips);
  per_client("tracebank_sidecar_queries_total", "Queries a sidecar ran since it started (as it reported)",
             &ClientReports::Entry::queries);
  per_client("tracebank_sidecar_guided_queries_total", "Queries a sidecar ran guided (as it reported)",
             &ClientReports::Entry::guided);
  w.Family("tracebank_sidecar_report_age_seconds", "gauge",
           "Seconds since a sidecar's latest report (it grows while the sidecar sends nothing, e.g. its breaker is open)");
  for (const ClientReports::Entry& c : clients) {
    w.Sample("tracebank_sidecar_report_age_seconds", {{"client", c.client_id}}, c.age_s);
  }
  w.Family("tracebank_sidecar_reports_ignored_total", "counter",
           "ClientReports that were malformed (client id, breaker state) and not kept");
  w.Sample("tracebank_sidecar_reports_ignored_total", {}, static_cast<double>(stats.client_reports().ignored()));

  w.Family("tracebank_store_errors_total", "counter",
           "SQLite calls that failed in this process (each became the error of a store call)");
  w.Sample("tracebank_store_errors_total", {}, static_cast<double>(bank::StoreFailures()));
  return w.text();
}

}  // namespace traceflow::server
