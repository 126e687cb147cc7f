#include "guidance/normalizer.h"

#include <cmath>
#include <limits>
#include <utility>

#include <nlohmann/json.hpp>

#include "common/finite.h"

namespace traceflow::guidance {
namespace {

using nlohmann::json;

Status CheckStat(const std::vector<float>& v, std::string_view name, int dim) {
  if (static_cast<int>(v.size()) < dim) {
    return Status::InvalidArgument("normalizer statistic '" + std::string(name) + "' has " +
                                   std::to_string(v.size()) +
                                   " entries, fewer than d_robot = " + std::to_string(dim));
  }
  return CheckFinite(v.data(), static_cast<std::size_t>(dim),
                     "normalizer statistic '" + std::string(name) + "'");
}

// Reads `entry[field]` as an array of finite floats; absent or null gives an empty vector.
Result<std::vector<float>> ReadArray(const json& entry, const std::string& field, const std::string& where) {
  std::vector<float> out;
  const auto it = entry.find(field);
  if (it == entry.end() || it->is_null()) return out;
  if (!it->is_array()) return Status::InvalidArgument(where + "." + field + " is not an array");
  out.reserve(it->size());
  for (std::size_t i = 0; i < it->size(); ++i) {
    const json& x = (*it)[i];
    if (x.is_null()) {
      return Status::InvalidArgument(where + "." + field + "[" + std::to_string(i) +
                                     "] is null (a NaN or Inf in the stats that wrote it)");
    }
    if (!x.is_number())
      return Status::InvalidArgument(where + "." + field + "[" + std::to_string(i) + "] is not a number");
    const double d = x.get<double>();
    if (!std::isfinite(d) || std::fabs(d) > std::numeric_limits<float>::max()) {
      return Status::InvalidArgument(where + "." + field + "[" + std::to_string(i) +
                                     "] is not a finite float32");
    }
    out.push_back(static_cast<float>(d));
  }
  return out;
}

}  // namespace

std::string_view NormalizationKindName(NormalizationKind kind) {
  switch (kind) {
    case NormalizationKind::kIdentity:
      return "identity";
    case NormalizationKind::kZScore:
      return "zscore";
    case NormalizationKind::kQuantile:
      return "quantile";
  }
  return "identity";
}

Result<NormalizationKind> ParseNormalizationKind(std::string_view name) {
  if (name == "identity") return NormalizationKind::kIdentity;
  if (name == "zscore" || name == "z_score" || name == "z-score") return NormalizationKind::kZScore;
  if (name == "quantile") return NormalizationKind::kQuantile;
  return Status::InvalidArgument("unknown normalization '" + std::string(name) +
                                 "' (expected identity, zscore or quantile)");
}

Result<NormStats> ParseOpenpiNormStats(std::string_view json_text, std::string_view key) {
  const json doc = json::parse(json_text, nullptr, /*allow_exceptions=*/false);
  if (doc.is_discarded()) return Status::InvalidArgument("norm stats: not valid JSON");
  if (!doc.is_object() || !doc.contains("norm_stats") || !doc["norm_stats"].is_object()) {
    return Status::InvalidArgument(
        "norm stats: no top-level \"norm_stats\" object (openpi's norm_stats.json format)");
  }
  const json& all = doc["norm_stats"];
  const auto it = all.find(std::string(key));
  if (it == all.end()) {
    std::string present;
    for (const auto& [k, v] : all.items()) present += (present.empty() ? "" : ", ") + k;
    return Status::InvalidArgument("norm stats: no entry \"" + std::string(key) +
                                   "\" (present: " + (present.empty() ? "none" : present) + ")");
  }
  if (!it->is_object())
    return Status::InvalidArgument("norm stats: entry \"" + std::string(key) + "\" is not an object");
  const std::string where = "norm_stats." + std::string(key);
  NormStats stats;
  TF_ASSIGN_OR_RETURN(stats.mean, ReadArray(*it, "mean", where));
  TF_ASSIGN_OR_RETURN(stats.std, ReadArray(*it, "std", where));
  TF_ASSIGN_OR_RETURN(stats.q01, ReadArray(*it, "q01", where));
  TF_ASSIGN_OR_RETURN(stats.q99, ReadArray(*it, "q99", where));
  if (stats.mean.size() != stats.std.size()) {
    return Status::InvalidArgument(where + ": mean has " + std::to_string(stats.mean.size()) +
                                   " entries, std " + std::to_string(stats.std.size()));
  }
  if (stats.q01.size() != stats.q99.size()) {
    return Status::InvalidArgument(where + ": q01 has " + std::to_string(stats.q01.size()) +
                                   " entries, q99 " + std::to_string(stats.q99.size()));
  }
  return stats;
}

Normalizer::Normalizer(NormalizationKind kind, std::vector<float> offset, std::vector<float> denom)
    : kind_(kind), offset_(std::move(offset)), denom_(std::move(denom)) {}

Normalizer Normalizer::Identity(int dim) {
  const auto n = static_cast<std::size_t>(std::max(dim, 0));
  return Normalizer(NormalizationKind::kIdentity, std::vector<float>(n, 0.0f), std::vector<float>(n, 1.0f));
}

Result<Normalizer> Normalizer::ZScore(const std::vector<float>& mean, const std::vector<float>& std,
                                      int dim) {
  if (dim < 1)
    return Status::InvalidArgument("normalizer dimension must be >= 1, got " + std::to_string(dim));
  TF_RETURN_IF_ERROR(CheckStat(mean, "mean", dim));
  TF_RETURN_IF_ERROR(CheckStat(std, "std", dim));
  std::vector<float> offset(mean.begin(), mean.begin() + dim);
  std::vector<float> denom(static_cast<std::size_t>(dim));
  for (int j = 0; j < dim; ++j) {
    if (std[j] < 0.0f) {
      return Status::InvalidArgument("normalizer std[" + std::to_string(j) + "] is negative (" +
                                     std::to_string(std[j]) + ")");
    }
    denom[j] = static_cast<float>(static_cast<double>(std[j]) + kEpsilon);
  }
  return Normalizer(NormalizationKind::kZScore, std::move(offset), std::move(denom));
}

Result<Normalizer> Normalizer::Quantile(const std::vector<float>& q01, const std::vector<float>& q99,
                                        int dim) {
  if (dim < 1)
    return Status::InvalidArgument("normalizer dimension must be >= 1, got " + std::to_string(dim));
  TF_RETURN_IF_ERROR(CheckStat(q01, "q01", dim));
  TF_RETURN_IF_ERROR(CheckStat(q99, "q99", dim));
  std::vector<float> offset(q01.begin(), q01.begin() + dim);
  std::vector<float> denom(static_cast<std::size_t>(dim));
  for (int j = 0; j < dim; ++j) {
    if (q99[j] < q01[j]) {
      return Status::InvalidArgument("normalizer q99[" + std::to_string(j) + "] = " + std::to_string(q99[j]) +
                                     " is below q01 = " + std::to_string(q01[j]));
    }
    denom[j] = static_cast<float>(static_cast<double>(q99[j]) - static_cast<double>(q01[j]) + kEpsilon);
  }
  return Normalizer(NormalizationKind::kQuantile, std::move(offset), std::move(denom));
}

Result<Normalizer> Normalizer::FromStats(NormalizationKind kind, const NormStats& stats, int dim) {
  switch (kind) {
    case NormalizationKind::kIdentity:
      if (dim < 1)
        return Status::InvalidArgument("normalizer dimension must be >= 1, got " + std::to_string(dim));
      return Identity(dim);
    case NormalizationKind::kZScore:
      if (stats.mean.empty() || stats.std.empty()) {
        return Status::InvalidArgument("z-score normalization needs mean and std statistics");
      }
      return ZScore(stats.mean, stats.std, dim);
    case NormalizationKind::kQuantile:
      if (stats.q01.empty() || stats.q99.empty()) {
        return Status::InvalidArgument(
            "quantile normalization needs q01 and q99 statistics (absent or null)");
      }
      return Quantile(stats.q01, stats.q99, dim);
  }
  return Status::InvalidArgument("unknown normalization kind");
}

Status Normalizer::Apply(bool forward, const float* in, std::size_t rows, float* out, std::size_t in_stride,
                         std::size_t out_stride) const {
  const std::size_t d = offset_.size();
  if (in_stride == 0) in_stride = d;
  if (out_stride == 0) out_stride = d;
  if (in_stride < d || out_stride < d) {
    return Status::InvalidArgument("normalizer strides (" + std::to_string(in_stride) + ", " +
                                   std::to_string(out_stride) + ") are below its dimension " +
                                   std::to_string(d));
  }
  for (std::size_t r = 0; r < rows; ++r) {
    const std::size_t bad = FirstNonFinite(in + r * in_stride, d);
    if (bad != d) {
      return Status::InvalidArgument(std::string(forward ? "normalizer" : "unnormalizer") +
                                     " input holds a non-finite value at row " + std::to_string(r) +
                                     ", column " + std::to_string(bad));
    }
  }
  const float* off = offset_.data();
  const float* den = denom_.data();
  for (std::size_t r = 0; r < rows; ++r) {
    const float* x = in + r * in_stride;
    float* y = out + r * out_stride;
    switch (kind_) {
      case NormalizationKind::kIdentity:
        for (std::size_t j = 0; j < d; ++j) y[j] = x[j];
        break;
      case NormalizationKind::kZScore:
        if (forward) {
          for (std::size_t j = 0; j < d; ++j) y[j] = (x[j] - off[j]) / den[j];
        } else {
          for (std::size_t j = 0; j < d; ++j) y[j] = x[j] * den[j] + off[j];
        }
        break;
      case NormalizationKind::kQuantile:
        if (forward) {
          for (std::size_t j = 0; j < d; ++j) y[j] = (x[j] - off[j]) / den[j] * 2.0f - 1.0f;
        } else {
          for (std::size_t j = 0; j < d; ++j) y[j] = (x[j] + 1.0f) * 0.5f * den[j] + off[j];
        }
        break;
    }
  }
  // A finite input far outside the statistics' range can still overflow float32.
  for (std::size_t r = 0; r < rows; ++r) {
    const std::size_t bad = FirstNonFinite(out + r * out_stride, d);
    if (bad != d) {
      return Status::InvalidArgument(std::string(forward ? "normalized" : "unnormalized") +
                                     " value overflows float32 at row " + std::to_string(r) + ", column " +
                                     std::to_string(bad));
    }
  }
  return Status::Ok();
}

Status Normalizer::Normalize(const float* in, std::size_t rows, float* out, std::size_t in_stride,
                             std::size_t out_stride) const {
  return Apply(true, in, rows, out, in_stride, out_stride);
}

Status Normalizer::Unnormalize(const float* in, std::size_t rows, float* out, std::size_t in_stride,
                               std::size_t out_stride) const {
  return Apply(false, in, rows, out, in_stride, out_stride);
}

}  // namespace traceflow::guidance
