// Normalizer: the policy's own action normalization (SPEC §1), so that retrieved windows
// (robot units) land in the coordinates the policy's flow runs in. openpi's conventions,
// no clipping:
//   identity:  y = x
//   z-score:   y = (x − mean) / (std + 1e-6)
//   quantile:  y = 2 (x − q01) / (q99 − q01 + 1e-6) − 1
// Unnormalize is the exact inverse of each. Statistics come from openpi's norm_stats.json
// ({"norm_stats": {"actions": {"mean": [...], "std": [...], "q01": [...], "q99": [...]}, ...}}),
// parsed from text here; reading the file is the caller's I/O.
//
// Pure and immutable after construction: one normalizer may serve several threads at once.
// NaN or Inf in statistics or input is INVALID_ARGUMENT; the output is then left untouched.
// A finite input whose image overflows float32 is INVALID_ARGUMENT too (output then partial).
#pragma once

#include <cstddef>
#include <string>
#include <string_view>
#include <vector>

#include "common/status.h"

namespace traceflow::guidance {

enum class NormalizationKind { kIdentity, kZScore, kQuantile };

// Returns "identity", "zscore" or "quantile".
std::string_view NormalizationKindName(NormalizationKind kind);
// Parses "identity", "zscore" (also "z_score", "z-score") or "quantile"; INVALID_ARGUMENT otherwise.
Result<NormalizationKind> ParseNormalizationKind(std::string_view name);

// One entry of openpi's norm_stats.json. q01 / q99 may be empty (openpi writes them as null
// when unknown).
struct NormStats {
  std::vector<float> mean;
  std::vector<float> std;
  std::vector<float> q01;
  std::vector<float> q99;
};

// Parses openpi's norm_stats.json text and returns the entry `key` (default "actions").
// INVALID_ARGUMENT on malformed JSON, a missing "norm_stats" object or `key` (the message
// lists the keys present), a field that is not an array of numbers, a null / NaN / Inf
// entry, or mean/std (q01/q99) of different lengths.
Result<NormStats> ParseOpenpiNormStats(std::string_view json_text, std::string_view key = "actions");

class Normalizer {
 public:
  // y = x over `dim` columns.
  static Normalizer Identity(int dim);
  // z-score with per-column mean and std. std >= 0 and finite; both of length >= dim; only
  // the first `dim` entries are used (openpi slices its statistics the same way).
  static Result<Normalizer> ZScore(const std::vector<float>& mean, const std::vector<float>& std, int dim);
  // quantile with per-column q01 <= q99, both finite, of length >= dim (first `dim` used).
  static Result<Normalizer> Quantile(const std::vector<float>& q01, const std::vector<float>& q99, int dim);
  // The normalizer of `kind` over the first `dim` columns of `stats`. INVALID_ARGUMENT when
  // the statistics that kind needs are absent or shorter than `dim` (the message names the
  // field, its length and `dim`).
  static Result<Normalizer> FromStats(NormalizationKind kind, const NormStats& stats, int dim);

  // Normalizes `rows` rows of `dim()` values: row r reads in[r·in_stride ...] and writes
  // out[r·out_stride ...]; strides are in floats, >= dim() (0 means dim()). Columns beyond
  // dim() are neither read nor written. `in` and `out` may be the same buffer with equal
  // strides. INVALID_ARGUMENT on NaN/Inf input or a stride below dim().
  Status Normalize(const float* in, std::size_t rows, float* out, std::size_t in_stride = 0,
                   std::size_t out_stride = 0) const;
  // The inverse map, same layout rules: x = y (std + 1e-6) + mean, or
  // x = (y + 1)/2 (q99 − q01 + 1e-6) + q01.
  Status Unnormalize(const float* in, std::size_t rows, float* out, std::size_t in_stride = 0,
                     std::size_t out_stride = 0) const;

  NormalizationKind kind() const { return kind_; }
  int dim() const { return static_cast<int>(offset_.size()); }

  // The ε of openpi's denominators.
  static constexpr double kEpsilon = 1e-6;

 private:
  Normalizer(NormalizationKind kind, std::vector<float> offset, std::vector<float> denom);
  Status Apply(bool forward, const float* in, std::size_t rows, float* out, std::size_t in_stride,
               std::size_t out_stride) const;

  NormalizationKind kind_ = NormalizationKind::kIdentity;
  std::vector<float> offset_;  // mean or q01; 0 for identity
  std::vector<float> denom_;   // std + ε or q99 − q01 + ε; 1 for identity
};

}  // namespace traceflow::guidance
