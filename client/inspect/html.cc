#include "client/inspect/html.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdio>
#include <limits>

namespace traceflow::inspect {

std::string Escape(std::string_view text) {
  std::string out;
  out.reserve(text.size());
  for (char c : text) {
    switch (c) {
      case '&': out += "&amp;"; break;
      case '<': out += "&lt;"; break;
      case '>': out += "&gt;"; break;
      case '"': out += "&quot;"; break;
      case '\'': out += "&#39;"; break;
      default: out += c;
    }
  }
  return out;
}

std::string Num(std::int64_t value) { return Escape(std::to_string(value)); }

std::string Num(double value, int digits) {
  if (!std::isfinite(value)) return "\u2014";
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.*f", std::clamp(digits, 0, 12), value);
  return Escape(buf);
}

std::optional<RateInterval> WilsonInterval(std::int64_t successes, std::int64_t trials) {
  if (trials <= 0 || successes < 0 || successes > trials) return std::nullopt;
  constexpr double z = 1.959964;
  const double n = static_cast<double>(trials);
  const double p = static_cast<double>(successes) / n;
  const double denom = 1 + z * z / n;
  const double center = (p + z * z / (2 * n)) / denom;
  const double half = z * std::sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom;
  return RateInterval{p, std::max(0.0, center - half), std::min(1.0, center + half)};
}

std::optional<PageSpan> Paginate(std::int64_t total, std::int64_t page_size, std::int64_t page) {
  if (page_size < 1 || total < 0) return std::nullopt;
  PageSpan s;
  s.pages = std::max<std::int64_t>(1, total / page_size + (total % page_size != 0 ? 1 : 0));
  if (page < 1 || page > s.pages) return std::nullopt;
  s.page = page;
  s.begin = (page - 1) * page_size;
  s.end = std::min(total, s.begin + page_size);
  return s;
}

bool ValidBankName(std::string_view name) {
  if (name.empty() || name.size() > 128) return false;
  auto alnum = [](char c) { return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9'); };
  if (!alnum(name[0])) return false;
  return std::all_of(name.begin(), name.end(), [&](char c) { return alnum(c) || c == '_' || c == '.' || c == '-'; });
}

std::optional<std::int64_t> ParseInt(std::string_view text, std::int64_t min, std::int64_t max) {
  if (text.empty() || text.size() > 20) return std::nullopt;
  std::int64_t v = 0;
  const char* end = text.data() + text.size();
  auto [ptr, ec] = std::from_chars(text.data(), end, v);
  if (ec != std::errc() || ptr != end || v < min || v > max) return std::nullopt;
  return v;
}

namespace {

constexpr const char* kColours[] = {"#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e",
                                    "#17becf", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22"};

// The plot area and the map from data units to pixels.
struct Frame {
  double left = 60, right, top = 28, bottom;
  double x0, x1, y0, y1;
  Frame(const ChartOptions& o, double xmin, double xmax, double ymin, double ymax)
      : right(o.width - 16.0), bottom(o.height - 44.0), x0(xmin), x1(xmax), y0(ymin), y1(ymax) {
    if (!(x1 > x0)) { x0 -= 0.5; x1 += 0.5; }
    if (!(y1 > y0)) { y0 -= 0.5; y1 += 0.5; }
  }
  double X(double x) const { return left + (x - x0) / (x1 - x0) * (right - left); }
  double Y(double y) const { return bottom - (y - y0) / (y1 - y0) * (bottom - top); }
};

std::string Px(double v) { return Num(v, 1); }

std::string Open(const ChartOptions& o) {
  std::string s = "<svg role=\"img\" width=\"" + Num(std::int64_t{o.width}) + "\" height=\"" +
                  Num(std::int64_t{o.height}) + "\" viewBox=\"0 0 " + Num(std::int64_t{o.width}) + " " +
                  Num(std::int64_t{o.height}) + "\" aria-label=\"" + Escape(o.title) + "\">";
  s += "<title>" + Escape(o.title) + "</title>";
  s += "<rect x=\"0\" y=\"0\" width=\"" + Num(std::int64_t{o.width}) + "\" height=\"" +
       Num(std::int64_t{o.height}) + "\" fill=\"#ffffff\"/>";
  return s;
}

// Axes, five ticks each, and the axis labels.
std::string Axes(const Frame& f, const ChartOptions& o, int x_digits, int y_digits) {
  std::string s = "<g stroke=\"#333\" stroke-width=\"1\" fill=\"none\">";
  s += "<line x1=\"" + Px(f.left) + "\" y1=\"" + Px(f.bottom) + "\" x2=\"" + Px(f.right) + "\" y2=\"" + Px(f.bottom) + "\"/>";
  s += "<line x1=\"" + Px(f.left) + "\" y1=\"" + Px(f.top) + "\" x2=\"" + Px(f.left) + "\" y2=\"" + Px(f.bottom) + "\"/>";
  s += "</g><g font-family=\"sans-serif\" font-size=\"11\" fill=\"#333\">";
  std::vector<double> xs;
  if (o.integer_x) {
    // Whole numbers only (at most about eight labels): rounds have no halves.
    const double first = std::ceil(f.x0) + 0.0, last = std::floor(f.x1);  // + 0.0: no "-0"
    const double step = std::max(1.0, std::ceil((last - first) / 8.0));
    for (double v = first; v <= last; v += step) xs.push_back(v);
    x_digits = 0;
  } else {
    for (int i = 0; i <= 4; ++i) xs.push_back(f.x0 + (f.x1 - f.x0) * i / 4.0);
  }
  for (double xv : xs) {
    s += "<text x=\"" + Px(f.X(xv)) + "\" y=\"" + Px(f.bottom + 14) + "\" text-anchor=\"middle\">" +
         Num(xv, x_digits) + "</text>";
  }
  for (int i = 0; i <= 4; ++i) {
    const double yv = f.y0 + (f.y1 - f.y0) * i / 4.0;
    s += "<text x=\"" + Px(f.left - 6) + "\" y=\"" + Px(f.Y(yv) + 4) + "\" text-anchor=\"end\">" +
         Num(yv, y_digits) + "</text>";
    s += "<line x1=\"" + Px(f.left) + "\" y1=\"" + Px(f.Y(yv)) + "\" x2=\"" + Px(f.right) + "\" y2=\"" +
         Px(f.Y(yv)) + "\" stroke=\"#e5e5e5\"/>";
  }
  s += "<text x=\"" + Px((f.left + f.right) / 2) + "\" y=\"" + Px(f.bottom + 32) + "\" text-anchor=\"middle\">" +
       Escape(o.x_label) + "</text>";
  s += "<text x=\"14\" y=\"" + Px((f.top + f.bottom) / 2) + "\" text-anchor=\"middle\" transform=\"rotate(-90 14 " +
       Px((f.top + f.bottom) / 2) + ")\">" + Escape(o.y_label) + "</text></g>";
  return s;
}

void Extend(double v, double* lo, double* hi) {
  if (!std::isfinite(v)) return;
  *lo = std::min(*lo, v);
  *hi = std::max(*hi, v);
}

}  // namespace

std::string LineChart(const std::vector<Series>& series, const ChartOptions& o) {
  constexpr double inf = std::numeric_limits<double>::infinity();
  double xmin = inf, xmax = -inf, ymin = inf, ymax = -inf;
  for (const Series& s : series) {
    for (std::size_t i = 0; i < std::min(s.x.size(), s.y.size()); ++i) {
      if (!std::isfinite(s.x[i]) || !std::isfinite(s.y[i])) continue;
      Extend(s.x[i], &xmin, &xmax);
      Extend(s.y[i], &ymin, &ymax);
    }
  }
  if (xmin > xmax) { xmin = 0; xmax = 1; }
  if (ymin > ymax) { ymin = 0; ymax = 1; }
  const Frame f(o, xmin, xmax, o.y_min.value_or(ymin), o.y_max.value_or(ymax));
  std::string out = Open(o) + Axes(f, o, 2, 2);
  for (std::size_t k = 0; k < series.size(); ++k) {
    const Series& s = series[k];
    const char* colour = kColours[k % (sizeof kColours / sizeof kColours[0])];
    std::string pts;
    for (std::size_t i = 0; i < std::min(s.x.size(), s.y.size()); ++i) {
      if (!std::isfinite(s.x[i]) || !std::isfinite(s.y[i])) continue;
      if (!pts.empty()) pts += ' ';
      pts += Px(f.X(s.x[i])) + "," + Px(f.Y(s.y[i]));
    }
    out += "<polyline class=\"series\" fill=\"none\" stroke=\"" + std::string(colour) +
           "\" stroke-width=\"1.5\" points=\"" + pts + "\"><title>" + Escape(s.name) + "</title></polyline>";
    if (series.size() > 1) {
      const double ly = f.top - 14, lx = f.left + 8 + 90.0 * static_cast<double>(k % 6);
      const double row = static_cast<double>(k / 6) * 12;
      out += "<g font-family=\"sans-serif\" font-size=\"11\"><line x1=\"" + Px(lx) + "\" y1=\"" + Px(ly + row) +
             "\" x2=\"" + Px(lx + 14) + "\" y2=\"" + Px(ly + row) + "\" stroke=\"" + colour +
             "\" stroke-width=\"2\"/><text x=\"" + Px(lx + 18) + "\" y=\"" + Px(ly + row + 4) + "\" fill=\"#333\">" +
             Escape(s.name) + "</text></g>";
    }
  }
  return out + "</svg>";
}

std::string IntervalChart(const std::vector<IntervalPoint>& points, const ChartOptions& o) {
  constexpr double inf = std::numeric_limits<double>::infinity();
  double xmin = inf, xmax = -inf;
  for (const IntervalPoint& p : points) Extend(p.x, &xmin, &xmax);
  if (xmin > xmax) { xmin = 0; xmax = 1; }
  // Half a step of room on both sides, so the outer bars are not on the axes.
  const Frame f(o, xmin - 0.5, xmax + 0.5, o.y_min.value_or(0.0), o.y_max.value_or(1.0));
  std::string out = Open(o) + Axes(f, o, 1, 2);
  std::string line;
  for (const IntervalPoint& p : points) {
    if (!std::isfinite(p.x) || !std::isfinite(p.y) || !std::isfinite(p.low) || !std::isfinite(p.high)) continue;
    const double x = f.X(p.x);
    out += "<g class=\"interval\"><title>" + Escape(p.label) + ": " + Num(p.y, 3) + " [" + Num(p.low, 3) + ", " +
           Num(p.high, 3) + "]</title>";
    out += "<line x1=\"" + Px(x) + "\" y1=\"" + Px(f.Y(p.low)) + "\" x2=\"" + Px(x) + "\" y2=\"" + Px(f.Y(p.high)) +
           "\" stroke=\"#1f77b4\" stroke-width=\"2\"/>";
    for (double v : {p.low, p.high}) {
      out += "<line x1=\"" + Px(x - 6) + "\" y1=\"" + Px(f.Y(v)) + "\" x2=\"" + Px(x + 6) + "\" y2=\"" + Px(f.Y(v)) +
             "\" stroke=\"#1f77b4\" stroke-width=\"2\"/>";
    }
    out += "<circle cx=\"" + Px(x) + "\" cy=\"" + Px(f.Y(p.y)) + "\" r=\"4\" fill=\"#d62728\"/></g>";
    if (!line.empty()) line += ' ';
    line += Px(x) + "," + Px(f.Y(p.y));
  }
  out += "<polyline fill=\"none\" stroke=\"#d62728\" stroke-dasharray=\"4 3\" points=\"" + line + "\"/>";
  return out + "</svg>";
}

}  // namespace traceflow::inspect
