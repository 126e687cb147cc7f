// The server's metrics in the Prometheus text exposition format, version 0.0.4
// (docs/operations.md, "Metrics (Prometheus)"): a small writer of that format, and the
// rendering of the server's own counters and gauges with it. The HTTP endpoint that serves
// the text is server/metrics_http.h.
//
// Thread safety: a MetricsWriter belongs to one thread; RenderServerMetrics may be called
// from several threads at once (it reads the stats' atomics and the engine's thread-safe
// calls).
#pragma once

#include <cstdint>
#include <initializer_list>
#include <string>
#include <string_view>

#include "bank/trace_bank.h"
#include "server/stats.h"

namespace traceflow::server {

// `value` as a label value between double quotes: backslash, double quote and line feed
// escaped as \\, \" and \n (everything else, UTF-8 included, as it is).
std::string EscapeLabelValue(std::string_view value);

// `text` as a HELP text: backslash and line feed escaped as \\ and \n.
std::string EscapeHelp(std::string_view text);

// A number as a sample value: integers exactly, others in the shortest form that reads back
// as the same double; +Inf, -Inf and NaN as the format spells them.
std::string FormatSampleValue(double value);

struct MetricLabel {
  std::string_view name;   // [a-zA-Z_][a-zA-Z0-9_]*, not starting with "__"
  std::string_view value;  // any UTF-8; escaped when written
};

// Appends metric families to a text. Each family starts with Family() and its samples
// follow; names and label names are the caller's (constants in this program), values are
// escaped here.
class MetricsWriter {
 public:
  // "# HELP name help" and "# TYPE name type" (counter, gauge, histogram, untyped).
  void Family(std::string_view name, std::string_view type, std::string_view help);
  // One sample line: `name{label="value",...} value`.
  void Sample(std::string_view name, std::initializer_list<MetricLabel> labels, double value);
  // A histogram's samples from per-bucket (not cumulative) counts: name_bucket with le per
  // bound (seconds) and "+Inf", cumulative; then name_sum (seconds) and name_count.
  // `counts` has bounds.size() + 1 entries, the last one above every bound.
  void Histogram(std::string_view name, std::initializer_list<MetricLabel> labels, const double* bounds,
                 const std::uint64_t* counts, std::size_t n_bounds, double sum);

  const std::string& text() const { return text_; }

 private:
  // name{labels[,extra_name="extra_value"]} value\n
  void Line(std::string_view name, std::initializer_list<MetricLabel> labels, const MetricLabel* extra,
            std::string_view value);

  std::string text_;
};

// Everything /metrics shows for this server: request counts by method and code, the
// request-latency histograms, open sessions, banks, each bank's anchors and traces, uptime,
// late reads, malformed requests and store errors. A bank gauge the store cannot read at
// this moment is left out (the failure is counted in tracebank_store_errors_total).
std::string RenderServerMetrics(const ServerStats& stats, bank::TraceBank& bank);

}  // namespace traceflow::server
