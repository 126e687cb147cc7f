// Pure helpers of the inspector's pages: HTML escaping, number formatting, the Wilson
// interval of a success rate, pagination arithmetic, validation of the names and numbers a
// URL carries, and server-side SVG charts. No I/O; safe to call from several threads.
#pragma once

#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

namespace traceflow::inspect {

// `text` with & < > " ' replaced by entities: safe inside an element or a quoted attribute.
std::string Escape(std::string_view text);
// An integer as escaped text.
std::string Num(std::int64_t value);
// A double with `digits` decimals as escaped text; "—" for NaN or infinity.
std::string Num(double value, int digits);

// A 95 % Wilson score interval of `successes` out of `trials` (z = 1.959964).
struct RateInterval {
  double rate = 0;  // successes / trials
  double low = 0;
  double high = 0;
};
// Empty when trials <= 0 or successes is outside [0, trials].
std::optional<RateInterval> WilsonInterval(std::int64_t successes, std::int64_t trials);

// One page of a list of `total` items, `page_size` per page, pages numbered from 1.
struct PageSpan {
  std::int64_t page = 1;
  std::int64_t pages = 1;  // at least 1, also for an empty list
  std::int64_t begin = 0;  // first item on the page (index)
  std::int64_t end = 0;    // one past the last
};
// Empty when page_size < 1, total < 0, or page is outside [1, pages].
std::optional<PageSpan> Paginate(std::int64_t total, std::int64_t page_size, std::int64_t page);

// Whether `name` is a bank name the server accepts: 1-128 chars of [A-Za-z0-9_.-], the
// first a letter or digit.
bool ValidBankName(std::string_view name);
// A decimal integer in [min, max] with no sign other than a leading '-', no spaces and
// no leading '+'; empty otherwise (also on overflow).
std::optional<std::int64_t> ParseInt(std::string_view text, std::int64_t min, std::int64_t max);

// A server-side SVG chart (no script, no external reference). Coordinates are data units;
// the chart maps them onto its plot area. NaN or infinite points are skipped.
struct Series {
  std::string name;
  std::vector<double> x, y;  // same length
};
struct IntervalPoint {
  double x = 0, y = 0, low = 0, high = 0;
  std::string label;  // shown under the point (e.g. the round)
};
struct ChartOptions {
  int width = 640, height = 280;  // pixels
  std::string title;              // the SVG's <title> (its accessible name)
  std::string x_label, y_label;
  std::optional<double> y_min, y_max;  // default: the data's range
  bool integer_x = false;              // x ticks at whole numbers only (rounds)
};
// Polylines, one colour each, with a legend when there are several.
std::string LineChart(const std::vector<Series>& series, const ChartOptions& options);
// Points with vertical interval bars (the paper's Fig. 3 shape), y in [0, 1] by default.
std::string IntervalChart(const std::vector<IntervalPoint>& points, const ChartOptions& options);

}  // namespace traceflow::inspect
