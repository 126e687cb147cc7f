// Paired significance tests for the evaluator's arms (docs/evaluation.md): the exact
// McNemar test, i.e. a two-sided binomial test on the discordant pairs, in log space so that
// it stays exact (no normal approximation, no underflow) for any number of pairs; the
// paired sign test for counts; and the Wilson score interval of a rate.
//
// Thread safety: pure functions; safe to call concurrently.
#pragma once

#include <cstdint>
#include <vector>

namespace traceflow::eval {

// log P(X <= k) for X ~ Binomial(n, 1/2), computed with log-sum-exp over log C(n, i) − n log 2.
// k < 0 gives −inf; k >= n gives 0.
double LogBinomialHalfCdf(std::int64_t k, std::int64_t n);

// The exact two-sided McNemar p-value for b pairs discordant one way and c the other way:
// min(1, 2 · P(X <= min(b, c))) with X ~ Binomial(b + c, 1/2). 1 when b + c = 0.
// Negative counts are treated as 0.
double McNemarExactP(std::int64_t b, std::int64_t c);

// Discordant pairs of two paired binary outcome vectors of equal length: b = #(x_i && !y_i),
// c = #(!x_i && y_i). Extra entries of the longer vector are ignored.
struct Discordance {
  std::int64_t b = 0;
  std::int64_t c = 0;
};
Discordance CountDiscordant(const std::vector<bool>& x, const std::vector<bool>& y);

// The paired sign test's counts for paired counts (e.g. stages placed per episode):
// b = #(x_i > y_i), c = #(x_i < y_i); ties are dropped. Its exact two-sided p is
// McNemarExactP(b, c) (the same binomial test on the untied pairs).
Discordance CountSigns(const std::vector<int>& x, const std::vector<int>& y);

// The Wilson score interval of k successes in n trials at normal quantile z (1.96: 95 %).
// [0, 1] when n <= 0; k is clamped to [0, n].
struct Interval {
  double low = 0.0;
  double high = 1.0;
};
Interval WilsonInterval(std::int64_t k, std::int64_t n, double z = 1.959963984540054);

}  // namespace traceflow::eval
