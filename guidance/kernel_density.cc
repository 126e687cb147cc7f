#include "guidance/kernel_density.h"

#include <algorithm>
#include <cstring>
#include <cmath>
#include <limits>

#include <Eigen/Core>

#include "guidance/score_kernel.h"

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && !defined(TRACEFLOW_NO_MULTIVERSION)
// AVX2 clone chosen at load time on CPUs that have it; SSE2 baseline elsewhere.
#define TF_GUIDANCE_MULTIVERSION __attribute__((target_clones("avx2", "default")))
#else
#define TF_GUIDANCE_MULTIVERSION
#endif

namespace traceflow::guidance {
namespace {

// Eight float lanes (GCC vector extension): one AVX register, or two SSE registers in the
// baseline clone. Loads go through memcpy, so no alignment is assumed.
using V8 = float __attribute__((vector_size(32)));

// (Vectors pass by pointer and reference: a 32-byte vector by value would change the
// calling convention between the AVX2 and the baseline clone.)
[[gnu::always_inline]] inline void Load8(V8* v, const float* p) { std::memcpy(v, p, sizeof *v); }

[[gnu::always_inline]] inline float Sum8(const V8& v) {
  float lanes[8];
  std::memcpy(lanes, &v, sizeof v);
  return ((lanes[0] + lanes[4]) + (lanes[1] + lanes[5])) + ((lanes[2] + lanes[6]) + (lanes[3] + lanes[7]));
}

// out[i] = C_i · a for the `count` packed rows C_i of n floats: one pass over the rows,
// four independent 8-lane chains (the add latency, not the loads, bounds one chain).
TF_GUIDANCE_MULTIVERSION void PackedDots(const float* c, std::size_t count, std::size_t n, const float* a,
                                         float* out) {
  for (std::size_t i = 0; i < count; ++i) {
    const float* row = c + i * n;
    V8 s0{}, s1{}, s2{}, s3{}, r, x;
    std::size_t j = 0;
    for (; j + 32 <= n; j += 32) {
      Load8(&r, row + j), Load8(&x, a + j), s0 += r * x;
      Load8(&r, row + j + 8), Load8(&x, a + j + 8), s1 += r * x;
      Load8(&r, row + j + 16), Load8(&x, a + j + 16), s2 += r * x;
      Load8(&r, row + j + 24), Load8(&x, a + j + 24), s3 += r * x;
    }
    for (; j + 8 <= n; j += 8) Load8(&r, row + j), Load8(&x, a + j), s0 += r * x;
    s0 += s1;
    s2 += s3;
    s0 += s2;
    float sum = Sum8(s0);
    for (; j < n; ++j) sum += row[j] * a[j];
    out[i] = sum;
  }
}

// acc = Σ_i r_i C_i over the `count` packed rows C_i of n floats, 32 columns at a time.
TF_GUIDANCE_MULTIVERSION void PackedWeightedSum(const float* c, std::size_t count, std::size_t n,
                                                const float* r, float* acc) {
  std::size_t j = 0;
  for (; j + 32 <= n; j += 32) {
    V8 s0{}, s1{}, s2{}, s3{}, v;
    for (std::size_t i = 0; i < count; ++i) {
      const float* row = c + i * n + j;
      const float w = r[i];
      Load8(&v, row), s0 += w * v;
      Load8(&v, row + 8), s1 += w * v;
      Load8(&v, row + 16), s2 += w * v;
      Load8(&v, row + 24), s3 += w * v;
    }
    std::memcpy(acc + j, &s0, sizeof s0);
    std::memcpy(acc + j + 8, &s1, sizeof s1);
    std::memcpy(acc + j + 16, &s2, sizeof s2);
    std::memcpy(acc + j + 24, &s3, sizeof s3);
  }
  for (; j + 8 <= n; j += 8) {
    V8 s{}, v;
    for (std::size_t i = 0; i < count; ++i) Load8(&v, c + i * n + j), s += r[i] * v;
    std::memcpy(acc + j, &s, sizeof s);
  }
  for (; j < n; ++j) {
    float s = 0.0f;
    for (std::size_t i = 0; i < count; ++i) s += r[i] * c[i * n + j];
    acc[j] = s;
  }
}

// out = x − mu over n floats; returns Σ out².
TF_GUIDANCE_MULTIVERSION float SubtractSquaredNorm(const float* x, const float* mu, float* out, std::size_t n) {
  V8 s0{}, s1{}, v, m;
  std::size_t j = 0;
  for (; j + 16 <= n; j += 16) {
    Load8(&v, x + j), Load8(&m, mu + j), v -= m, std::memcpy(out + j, &v, sizeof v), s0 += v * v;
    Load8(&v, x + j + 8), Load8(&m, mu + j + 8), v -= m, std::memcpy(out + j + 8, &v, sizeof v), s1 += v * v;
  }
  for (; j + 8 <= n; j += 8) Load8(&v, x + j), Load8(&m, mu + j), v -= m, std::memcpy(out + j, &v, sizeof v), s0 += v * v;
  s0 += s1;
  float sum = Sum8(s0);
  for (; j < n; ++j) {
    out[j] = x[j] - mu[j];
    sum += out[j] * out[j];
  }
  return sum;
}

// out = factor · (acc − x) over n floats; returns Σ out².
TF_GUIDANCE_MULTIVERSION float ScaledDifferenceSquaredNorm(const float* acc, const float* x, float factor, float* out,
                                                           std::size_t n) {
  V8 s0{}, s1{}, v, w;
  std::size_t j = 0;
  for (; j + 16 <= n; j += 16) {
    Load8(&v, acc + j), Load8(&w, x + j), v = factor * (v - w), std::memcpy(out + j, &v, sizeof v), s0 += v * v;
    Load8(&v, acc + j + 8), Load8(&w, x + j + 8), v = factor * (v - w), std::memcpy(out + j + 8, &v, sizeof v), s1 += v * v;
  }
  for (; j + 8 <= n; j += 8) {
    Load8(&v, acc + j), Load8(&w, x + j), v = factor * (v - w), std::memcpy(out + j, &v, sizeof v), s0 += v * v;
  }
  s0 += s1;
  float sum = Sum8(s0);
  for (; j < n; ++j) {
    out[j] = factor * (acc[j] - x[j]);
    sum += out[j] * out[j];
  }
  return sum;
}

// Σ x² over n floats.
TF_GUIDANCE_MULTIVERSION float SquaredNormKernel(const float* x, std::size_t n) {
  V8 s0{}, s1{}, s2{}, s3{}, v;
  std::size_t j = 0;
  for (; j + 32 <= n; j += 32) {
    Load8(&v, x + j), s0 += v * v;
    Load8(&v, x + j + 8), s1 += v * v;
    Load8(&v, x + j + 16), s2 += v * v;
    Load8(&v, x + j + 24), s3 += v * v;
  }
  for (; j + 8 <= n; j += 8) Load8(&v, x + j), s0 += v * v;
  s0 += s1;
  s2 += s3;
  s0 += s2;
  float sum = Sum8(s0);
  for (; j < n; ++j) sum += x[j] * x[j];
  return sum;
}

// out = a + b over n floats; returns Σ out².
TF_GUIDANCE_MULTIVERSION float AddSquaredNormKernel(const float* a, const float* b, float* out, std::size_t n) {
  V8 s0{}, s1{}, v, w;
  std::size_t j = 0;
  for (; j + 16 <= n; j += 16) {
    Load8(&v, a + j), Load8(&w, b + j), v += w, std::memcpy(out + j, &v, sizeof v), s0 += v * v;
    Load8(&v, a + j + 8), Load8(&w, b + j + 8), v += w, std::memcpy(out + j + 8, &v, sizeof v), s1 += v * v;
  }
  for (; j + 8 <= n; j += 8) Load8(&v, a + j), Load8(&w, b + j), v += w, std::memcpy(out + j, &v, sizeof v), s0 += v * v;
  s0 += s1;
  float sum = Sum8(s0);
  for (; j < n; ++j) {
    out[j] = a[j] + b[j];
    sum += out[j] * out[j];
  }
  return sum;
}

// True when no value is NaN or infinite: x − x is 0 for finite x and NaN otherwise, and a
// sum of zeros is exactly zero.
TF_GUIDANCE_MULTIVERSION bool AllFiniteKernel(const float* x, std::size_t n) {
  V8 z0{}, z1{}, v;
  std::size_t j = 0;
  for (; j + 16 <= n; j += 16) {
    Load8(&v, x + j), z0 += v - v;
    Load8(&v, x + j + 8), z1 += v - v;
  }
  for (; j + 8 <= n; j += 8) Load8(&v, x + j), z0 += v - v;
  z0 += z1;
  float z = Sum8(z0);
  for (; j < n; ++j) z += x[j] - x[j];
  return z == 0.0f;
}

// True when every value is finite and |x| <= bound: the finiteness test above plus a
// running maximum of |x| (a NaN never wins a comparison, so the first test catches it).
TF_GUIDANCE_MULTIVERSION bool AllWithinKernel(const float* x, std::size_t n, float bound) {
  V8 z{}, m{}, v;
  std::size_t j = 0;
  for (; j + 8 <= n; j += 8) {
    Load8(&v, x + j);
    z += v - v;
    const V8 a = v < 0 ? -v : v;
    m = a > m ? a : m;
  }
  float zs = Sum8(z);
  float lanes[8];
  std::memcpy(lanes, &m, sizeof m);
  float mx = 0.0f;
  for (float l : lanes) mx = std::max(mx, l);
  for (; j < n; ++j) {
    zs += x[j] - x[j];
    mx = std::max(mx, std::fabs(x[j]));
  }
  return zs == 0.0f && mx <= bound;
}

// Σ x² in double, for the rare chunk whose float sum of squares overflows.
double SquaredNormDouble(const float* x, std::size_t n) {
  double s = 0.0;
  for (std::size_t j = 0; j < n; ++j) s += static_cast<double>(x[j]) * x[j];
  return s;
}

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

}  // namespace

KernelDensity::KernelDensity(ChunkShape shape, const float* windows, const float* log_prior,
                             std::size_t count, float sigma)
    : shape_(shape),
      count_(count),
      active_(static_cast<std::size_t>(shape.horizon) * static_cast<std::size_t>(shape.robot_dim)),
      stride_(detail::PaddedLength(active_)),
      sigma_(sigma),
      log_prior_(log_prior, log_prior + count),
      mean_(active_, 0.0f),
      centred_(count * stride_, 0.0f),
      sq_norm_(count),
      a_centred_(stride_, 0.0f),
      acc_(stride_),
      r_(count),
      logits_(count) {
  if (count_ == 0) return;
  std::vector<float> rows(count_ * active_);
  for (std::size_t i = 0; i < count_; ++i) PackActive(shape_, windows + i * shape_.size(), &rows[i * active_]);
  // μ in double, so that the centring itself adds no error worth counting.
  std::vector<double> mean(active_, 0.0);
  for (std::size_t i = 0; i < count_; ++i) {
    for (std::size_t j = 0; j < active_; ++j) mean[j] += rows[i * active_ + j];
  }
  for (std::size_t j = 0; j < active_; ++j) mean_[j] = static_cast<float>(mean[j] / static_cast<double>(count_));
  const ConstFlat mu(mean_.data(), static_cast<Eigen::Index>(active_));
  for (std::size_t i = 0; i < count_; ++i) {
    Flat c(&rows[i * active_], static_cast<Eigen::Index>(active_));
    c -= mu;
    sq_norm_[i] = c.squaredNorm();
    for (std::size_t j = 0; j < active_; ++j) centred_[detail::BlockedOffset(count_, stride_, i, j)] = c[static_cast<Eigen::Index>(j)];
  }
}

void KernelDensity::EnsureRows() {
  if (centred_rows_.size() == count_ * active_) return;
  centred_rows_.resize(count_ * active_);
  for (std::size_t i = 0; i < count_; ++i) {
    for (std::size_t j = 0; j < active_; ++j) {
      centred_rows_[i * active_ + j] = centred_[detail::BlockedOffset(count_, stride_, i, j)];
    }
  }
}

void KernelDensity::Logits(const float* a) {
  // A' = A − μ, packed, in one pass.
  if (shape_.robot_dim == shape_.dim) {
    SubtractSquaredNorm(a, mean_.data(), a_centred_.data(), active_);
  } else {
    const auto dr = static_cast<std::size_t>(shape_.robot_dim);
    for (int h = 0; h < shape_.horizon; ++h) {
      const std::size_t row = static_cast<std::size_t>(h) * dr;
      SubtractSquaredNorm(a + static_cast<std::size_t>(h) * shape_.dim, &mean_[row], &a_centred_[row], dr);
    }
  }
  // All K dot products A'·C_i in one pass over the packed windows.
  PackedDots(centred_rows_.data(), count_, active_, a_centred_.data(), r_.data());
  // ‖A − A_i‖² = ‖A'‖² − 2 A'·C_i + ‖C_i‖². The ‖A'‖² term is the same for every window and
  // cancels in the normalization, so it is left out: far from the windows it would dwarf
  // the terms that tell them apart and float rounding would erase the difference. The
  // logits are formed in double, where no product of in-range inputs overflows.
  const double inv_two_var = 1.0 / (2.0 * static_cast<double>(sigma_) * sigma_);
  for (std::size_t i = 0; i < count_; ++i) {
    logits_[i] = static_cast<double>(log_prior_[i]) -
                 (static_cast<double>(sq_norm_[i]) - 2.0 * static_cast<double>(r_[i])) * inv_two_var;
  }
}

void KernelDensity::ComputeResponsibilities(const float* a) {
  Logits(a);
  // The largest term is exp(0) = 1, so the sum is >= 1 and never 0/0.
  const double max_logit = *std::max_element(logits_.begin(), logits_.end());
  double sum = 0.0;
  for (std::size_t i = 0; i < count_; ++i) sum += (logits_[i] = std::exp(logits_[i] - max_logit));
  for (std::size_t i = 0; i < count_; ++i) r_[i] = static_cast<float>(logits_[i] / sum);
}

void KernelDensity::Responsibilities(const float* a, float* r) {
  if (count_ == 0) return;
  EnsureRows();
  ComputeResponsibilities(a);
  std::copy(r_.begin(), r_.end(), r);
}

float KernelDensity::Score(const float* a, float scale, float* score) {
  if (count_ == 0) {
    std::fill(score, score + shape_.size(), 0.0f);
    return 0.0f;
  }
  switch (kernel_) {
    case ScoreKernel::kFused:
    case ScoreKernel::kFusedPortable: return ScoreFused(a, scale, score);
    case ScoreKernel::kTwoPass: break;
  }
  return ScoreTwoPass(a, scale, score);
}

namespace detail {
Isa KernelIsa(ScoreKernel kernel) {
  switch (kernel) {
    case ScoreKernel::kFused: return Isa::kAvx2Fma;
    case ScoreKernel::kFusedPortable:
    case ScoreKernel::kTwoPass: break;
  }
  return Isa::kBaseline;
}
}  // namespace detail

float KernelDensity::ScoreFused(const float* a, float scale, float* score) {
  const detail::Isa isa = detail::KernelIsa(kernel_);
  const bool flat = shape_.robot_dim == shape_.dim;
  const auto dr = static_cast<std::size_t>(shape_.robot_dim);
  if (flat) {
    detail::Subtract(isa, a, mean_.data(), a_centred_.data(), active_);
  } else {
    for (int h = 0; h < shape_.horizon; ++h) {
      const std::size_t row = static_cast<std::size_t>(h) * dr;
      detail::Subtract(isa, a + static_cast<std::size_t>(h) * shape_.dim, &mean_[row], &a_centred_[row], dr);
    }
  }
  detail::FusedScoreInput in;
  in.windows = centred_.data();
  in.sq_norm = sq_norm_.data();
  in.log_prior = log_prior_.data();
  in.count = count_;
  in.n = active_;
  in.stride = stride_;
  in.a_centred = a_centred_.data();
  in.inv_two_var = 1.0 / (2.0 * static_cast<double>(sigma_) * sigma_);
  in.factor = scale / (sigma_ * sigma_);
  // A full-width chunk is the packed block itself: the pass writes the score in place.
  // Otherwise it writes the packed block into acc_, spread here over the rows.
  float sq = detail::FusedScore(isa, in, acc_.data(), flat ? score : acc_.data());
  if (!flat) {
    for (int h = 0; h < shape_.horizon; ++h) {
      float* out = score + static_cast<std::size_t>(h) * shape_.dim;
      std::copy_n(&acc_[static_cast<std::size_t>(h) * dr], dr, out);
      std::fill(out + dr, out + shape_.dim, 0.0f);  // padded columns get no guidance
    }
  }
  // Squares of in-range scores can overflow a float sum even though the score and its norm
  // do not: the norm is then computed in double.
  if (!std::isfinite(sq)) return static_cast<float>(std::sqrt(SquaredNormDouble(score, shape_.size())));
  return std::sqrt(sq);
}

float KernelDensity::ScoreTwoPass(const float* a, float scale, float* score) {
  EnsureRows();
  ComputeResponsibilities(a);
  // Σ_i r_i A_i − A = Σ_i r_i C_i − A' since Σ_i r_i = 1.
  PackedWeightedSum(centred_rows_.data(), count_, active_, r_.data(), acc_.data());
  const float factor = scale / (sigma_ * sigma_);
  float sq = 0.0f;
  if (shape_.robot_dim == shape_.dim) {
    sq = ScaledDifferenceSquaredNorm(acc_.data(), a_centred_.data(), factor, score, active_);
    if (!std::isfinite(sq)) sq = static_cast<float>(SquaredNormDouble(score, active_));
  } else {
    const auto dr = static_cast<std::size_t>(shape_.robot_dim);
    for (int h = 0; h < shape_.horizon; ++h) {
      const std::size_t row = static_cast<std::size_t>(h) * dr;
      float* out = score + static_cast<std::size_t>(h) * shape_.dim;
      sq += ScaledDifferenceSquaredNorm(&acc_[row], &a_centred_[row], factor, out, dr);
      std::fill(out + dr, out + shape_.dim, 0.0f);  // padded columns get no guidance
    }
    if (!std::isfinite(sq)) sq = static_cast<float>(SquaredNormDouble(score, shape_.size()));
  }
  // Beyond float's range the norm itself is computed in double (squares of in-range
  // scores can overflow a float sum even though the score and its norm do not).
  if (!std::isfinite(sq)) return static_cast<float>(std::sqrt(SquaredNormDouble(score, shape_.size())));
  return std::sqrt(sq);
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
        const double window = static_cast<double>(centred_[detail::BlockedOffset(count_, stride_, i, j)]) + mean_[j];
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
  if (shape.robot_dim == shape.dim) return std::sqrt(SquaredNorm(chunk, shape.size()));
  return ConstBlock(chunk, shape.horizon, shape.robot_dim, Eigen::OuterStride<>(shape.dim)).norm();
}

float SquaredNorm(const float* x, std::size_t n) { return SquaredNormKernel(x, n); }

float AddSquaredNorm(const float* a, const float* b, float* out, std::size_t n) {
  const float sq = AddSquaredNormKernel(a, b, out, n);
  if (std::isfinite(sq)) return sq;
  return static_cast<float>(std::min(SquaredNormDouble(out, n),
                                     static_cast<double>(std::numeric_limits<float>::max())));
}

bool AllFinite(const float* x, std::size_t n) { return AllFiniteKernel(x, n); }

bool AllWithin(const float* x, std::size_t n, float bound) { return AllWithinKernel(x, n, bound); }

void LogSoftmaxPrior(const float* similarities, std::size_t n, float temperature, float* log_w) {
  if (n == 0) return;
  // In double: temperature · a of a finite similarity never overflows there, and the
  // log-weights of the losing windows may then round to -inf as floats (weight 0).
  std::vector<double> logit(n);
  double max_logit = -std::numeric_limits<double>::infinity();
  for (std::size_t i = 0; i < n; ++i) {
    logit[i] = static_cast<double>(temperature) * similarities[i];
    max_logit = std::max(max_logit, logit[i]);
  }
  double sum = 0.0;
  for (std::size_t i = 0; i < n; ++i) sum += std::exp(logit[i] - max_logit);
  const double log_norm = max_logit + std::log(sum);
  for (std::size_t i = 0; i < n; ++i) log_w[i] = static_cast<float>(logit[i] - log_norm);
}

void LogUniformPrior(std::size_t n, float* log_w) {
  if (n == 0) return;
  const float value = -std::log(static_cast<float>(n));
  std::fill(log_w, log_w + n, value);
}

}  // namespace traceflow::guidance
