#include "client/eval/mcnemar.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <numbers>

namespace traceflow::eval {

double LogBinomialHalfCdf(std::int64_t k, std::int64_t n) {
  if (n < 0 || k < 0) return -std::numeric_limits<double>::infinity();
  if (k >= n) return 0.0;
  const double nd = static_cast<double>(n);
  const double log_norm = std::lgamma(nd + 1.0) - nd * std::numbers::ln2;
  // Terms grow with i for i <= n/2, so the largest is at i = k (k < n/2) or near n/2.
  const std::int64_t peak = std::min(k, n / 2);
  const auto log_term = [&](std::int64_t i) {
    const double id = static_cast<double>(i);
    return log_norm - std::lgamma(id + 1.0) - std::lgamma(nd - id + 1.0);
  };
  const double top = log_term(peak);
  double sum = 0.0;
  for (std::int64_t i = 0; i <= k; ++i) sum += std::exp(log_term(i) - top);
  return std::min(0.0, top + std::log(sum));
}

double McNemarExactP(std::int64_t b, std::int64_t c) {
  b = std::max<std::int64_t>(b, 0);
  c = std::max<std::int64_t>(c, 0);
  const std::int64_t n = b + c;
  if (n == 0) return 1.0;
  const double log_p = std::numbers::ln2 + LogBinomialHalfCdf(std::min(b, c), n);
  return log_p >= 0.0 ? 1.0 : std::exp(log_p);
}

Discordance CountDiscordant(const std::vector<bool>& x, const std::vector<bool>& y) {
  Discordance d;
  const std::size_t n = std::min(x.size(), y.size());
  for (std::size_t i = 0; i < n; ++i) {
    if (x[i] && !y[i]) ++d.b;
    if (!x[i] && y[i]) ++d.c;
  }
  return d;
}

Discordance CountSigns(const std::vector<int>& x, const std::vector<int>& y) {
  Discordance d;
  const std::size_t n = std::min(x.size(), y.size());
  for (std::size_t i = 0; i < n; ++i) {
    if (x[i] > y[i]) ++d.b;
    if (x[i] < y[i]) ++d.c;
  }
  return d;
}

Interval WilsonInterval(std::int64_t k, std::int64_t n, double z) {
  if (n <= 0) return {0.0, 1.0};
  k = std::clamp<std::int64_t>(k, 0, n);
  const double nn = static_cast<double>(n);
  const double p = static_cast<double>(k) / nn;
  const double z2 = z * z;
  const double denom = 1.0 + z2 / nn;
  const double centre = (p + z2 / (2.0 * nn)) / denom;
  const double half = z * std::sqrt(p * (1.0 - p) / nn + z2 / (4.0 * nn * nn)) / denom;
  return {std::max(0.0, centre - half), std::min(1.0, centre + half)};
}

}  // namespace traceflow::eval
