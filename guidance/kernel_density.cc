#include "guidance/kernel_density.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include <Eigen/Core>

namespace traceflow::guidance {
namespace {

using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using ConstBlock = Eigen::Map<const RowMatrix, Eigen::Unaligned, Eigen::OuterStride<>>;
using ConstFlat = Eigen::Map<const Eigen::VectorXf>;
using Flat = Eigen::Map<Eigen::VectorXf>;

// Copies the active block of a chunk (H×d, row stride d) into `packed` (H·d_robot).
void PackActive(const ChunkShape& s, const float* chunk, float* packed) {
  if (s.robot_dim == s.dim) {
    std::copy_n(chunk, s.size(), packed);
    return;
  }
  for (int h = 0; h < s.horizon; ++h) {
    std::copy_n(chunk + static_cast<std::size_t>(h) * s.dim, s.robot_dim,
                packed + static_cast<std::size_t>(h) * s.robot_dim);
  }
}

// Writes packed active values back into the active block of a chunk (H×d).
void UnpackActive(const ChunkShape& s, const float* packed, float* chunk) {
  if (s.robot_dim == s.dim) {
    std::copy_n(packed, s.size(), chunk);
    return;
  }
  for (int h = 0; h < s.horizon; ++h) {
    std::copy_n(packed + static_cast<std::size_t>(h) * s.robot_dim, s.robot_dim,
                chunk + static_cast<std::size_t>(h) * s.dim);
  }
}

}  // namespace

Eigen::Map<const Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>> KernelDensity::Packed() const {
  return {centred_.data(), static_cast<Eigen::Index>(count_), static_cast<Eigen::Index>(active_)};
}

KernelDensity::KernelDensity(ChunkShape shape, const float* windows, const float* log_prior,
                             std::size_t count, float sigma)
    : shape_(shape),
      count_(count),
      active_(static_cast<std::size_t>(shape.horizon) * static_cast<std::size_t>(shape.robot_dim)),
      sigma_(sigma),
      log_prior_(log_prior, log_prior + count),
      mean_(active_, 0.0f),
      centred_(count * active_),
      sq_norm_(count),
      a_centred_(active_),
      acc_(active_),
      r_(count) {
  if (count_ == 0) return;
  for (std::size_t i = 0; i < count_; ++i) PackActive(shape_, windows + i * shape_.size(), &centred_[i * active_]);
  // μ in double, so that the centring itself adds no error worth counting.
  std::vector<double> mean(active_, 0.0);
  for (std::size_t i = 0; i < count_; ++i) {
    for (std::size_t j = 0; j < active_; ++j) mean[j] += centred_[i * active_ + j];
  }
  for (std::size_t j = 0; j < active_; ++j) mean_[j] = static_cast<float>(mean[j] / static_cast<double>(count_));
  const ConstFlat mu(mean_.data(), static_cast<Eigen::Index>(active_));
  for (std::size_t i = 0; i < count_; ++i) {
    Flat c(&centred_[i * active_], static_cast<Eigen::Index>(active_));
    c -= mu;
    sq_norm_[i] = c.squaredNorm();
  }
}

void KernelDensity::Logits(const float* a) {
  PackActive(shape_, a, a_centred_.data());
  Flat ac(a_centred_.data(), static_cast<Eigen::Index>(active_));
  ac -= ConstFlat(mean_.data(), static_cast<Eigen::Index>(active_));
  const float a_sq = ac.squaredNorm();
  // All K dot products A'·C_i in one matrix-vector pass over the packed windows.
  Flat dots(r_.data(), static_cast<Eigen::Index>(count_));
  dots.noalias() = Packed() * ac;
  const float inv_two_var = 1.0f / (2.0f * sigma_ * sigma_);
  for (std::size_t i = 0; i < count_; ++i) {
    const float sq = std::max(0.0f, a_sq - 2.0f * r_[i] + sq_norm_[i]);  // ≥ 0 despite rounding
    r_[i] = log_prior_[i] - sq * inv_two_var;
  }
}

void KernelDensity::Responsibilities(const float* a, float* r) {
  if (count_ == 0) return;
  Logits(a);
  Eigen::Map<Eigen::ArrayXf> resp(r_.data(), static_cast<Eigen::Index>(count_));
  // The largest term is exp(0) = 1, so the sum is >= 1 and never 0/0.
  resp = (resp - resp.maxCoeff()).exp();
  resp /= resp.sum();
  std::copy(r_.begin(), r_.end(), r);
}

void KernelDensity::Score(const float* a, float scale, float* score) {
  std::fill(score, score + shape_.size(), 0.0f);
  if (count_ == 0) return;
  Responsibilities(a, r_.data());
  // Σ_i r_i A_i − A = Σ_i r_i C_i − A' since Σ_i r_i = 1.
  const Eigen::Index active = static_cast<Eigen::Index>(active_);
  Flat acc(acc_.data(), active);
  acc.noalias() = Packed().transpose() * ConstFlat(r_.data(), static_cast<Eigen::Index>(count_));
  const float factor = scale / (sigma_ * sigma_);
  acc = factor * (acc - ConstFlat(a_centred_.data(), active));
  UnpackActive(shape_, acc_.data(), score);
}

double KernelDensity::LogDensity(const float* a) const {
  if (count_ == 0) return -std::numeric_limits<double>::infinity();
  const double inv_two_var = 1.0 / (2.0 * static_cast<double>(sigma_) * sigma_);
  double max_logit = -std::numeric_limits<double>::infinity();
  std::vector<double> logits(count_);
  for (std::size_t i = 0; i < count_; ++i) {
    double sq = 0.0;
    for (int h = 0; h < shape_.horizon; ++h) {
      for (int c = 0; c < shape_.robot_dim; ++c) {
        const std::size_t j = static_cast<std::size_t>(h) * shape_.robot_dim + c;
        const double window = static_cast<double>(centred_[i * active_ + j]) + mean_[j];
        const double diff = a[static_cast<std::size_t>(h) * shape_.dim + c] - window;
        sq += diff * diff;
      }
    }
    logits[i] = log_prior_[i] - sq * inv_two_var;
    max_logit = std::max(max_logit, logits[i]);
  }
  double sum = 0.0;
  for (double l : logits) sum += std::exp(l - max_logit);
  return max_logit + std::log(sum);
}

float ActiveBlockNorm(const ChunkShape& shape, const float* chunk) {
  if (shape.robot_dim == shape.dim) return ConstFlat(chunk, static_cast<Eigen::Index>(shape.size())).norm();
  return ConstBlock(chunk, shape.horizon, shape.robot_dim, Eigen::OuterStride<>(shape.dim)).norm();
}

void LogSoftmaxPrior(const float* similarities, std::size_t n, float temperature, float* log_w) {
  if (n == 0) return;
  float max_logit = -std::numeric_limits<float>::infinity();
  for (std::size_t i = 0; i < n; ++i) {
    log_w[i] = temperature * similarities[i];
    max_logit = std::max(max_logit, log_w[i]);
  }
  float sum = 0.0f;
  for (std::size_t i = 0; i < n; ++i) sum += std::exp(log_w[i] - max_logit);
  const float log_norm = max_logit + std::log(sum);
  for (std::size_t i = 0; i < n; ++i) log_w[i] -= log_norm;
}

void LogUniformPrior(std::size_t n, float* log_w) {
  if (n == 0) return;
  const float value = -std::log(static_cast<float>(n));
  std::fill(log_w, log_w + n, value);
}

}  // namespace traceflow::guidance
