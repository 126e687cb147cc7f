// SimilarityGate: the rows of both outcomes, their screen copies (bf16 or int8, flat or in
// progress buckets), the screens' proven error bounds and the settings. The search is
// similarity_gate_search.cc.
#include "bank/similarity_gate.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "bank/gate_screen.h"
#include "common/finite.h"

namespace traceflow::bank {

Status SimilarityGate::CheckVector(const float* x, std::int32_t d, const std::string& what) {
  TF_RETURN_IF_ERROR(CheckFinite(x, static_cast<std::size_t>(d), what));
  double sq = 0.0;
  for (std::int32_t i = 0; i < d; ++i) sq += static_cast<double>(x[i]) * x[i];
  if (sq > kMaxSquaredNorm) {
    return Status::InvalidArgument(what + " has squared norm " + std::to_string(sq) +
                                   " above the gate's bound (keys and queries are unit vectors)");
  }
  return Status::Ok();
}

SimilarityGate::SimilarityGate(std::int32_t key_dim) : key_dim_(key_dim) { failure_.bucketed = true; }

int SimilarityGate::BucketOf(float progress) {
  const float f = std::floor(progress * static_cast<float>(kProgressBuckets));
  if (!(f >= 0.0f)) return 0;
  if (f >= static_cast<float>(kProgressBuckets - 1)) return kProgressBuckets - 1;
  return static_cast<int>(f);
}

void SimilarityGate::ClearScreen(Part* p, bool release) {
  p->keys16.clear();
  p->norms.clear();
  p->keys8.clear();
  p->scales8.clear();
  p->sums8.clear();
  p->residues8.clear();
  p->buckets.clear();
  p->screen_rows = 0;
  if (release) ShrinkScreen(p);
}

void SimilarityGate::ShrinkScreen(Part* p) {
  p->keys16.shrink_to_fit();
  p->norms.shrink_to_fit();
  p->keys8.shrink_to_fit();
  p->scales8.shrink_to_fit();
  p->sums8.shrink_to_fit();
  p->residues8.shrink_to_fit();
  p->buckets.shrink_to_fit();
  for (Part::Bucket& b : p->buckets) {
    b.keys16.shrink_to_fit();
    b.keys8.shrink_to_fit();
    b.scales8.shrink_to_fit();
    b.sums8.shrink_to_fit();
    b.rows.shrink_to_fit();
  }
}

bool SimilarityGate::int8_screen() const {
  const bool wanted =
      format_ == ScreenFormat::kInt8 || (format_ == ScreenFormat::kAuto && screen::CpuHasInt8Dot());
  return wanted && key_dim_ > 0 && key_dim_ <= screen::kInt8MaxDim;
}

void SimilarityGate::SetScreenFormat(ScreenFormat format) {
  format_ = format;
  for (Part* p : {&success_, &failure_}) {
    ClearScreen(p, true);
    if (screening_) ExtendScreen(p, 0);
  }
}

void SimilarityGate::SetFailureBuckets(bool on) {
  failure_.bucketed = on;
  ClearScreen(&failure_, true);
  if (screening_) ExtendScreen(&failure_, 0);
}

void SimilarityGate::Reserve(Outcome outcome, std::int64_t rows) {
  if (rows <= 0 || key_dim_ <= 0) return;
  Part& p = part(outcome);
  p.keys.reserve(static_cast<std::size_t>(rows) * static_cast<std::size_t>(key_dim_));
  p.refs.reserve(static_cast<std::size_t>(rows));
  if (screening_) {
    const std::size_t n = static_cast<std::size_t>(rows);
    if (int8_screen()) {
      p.residues8.reserve(n);
      if (!p.bucketed) {
        p.keys8.reserve(n * static_cast<std::size_t>(screen::Int8Stride(key_dim_)));
        p.scales8.reserve(n);
        p.sums8.reserve(n);
      }
    } else if (!p.bucketed) {
      p.keys16.reserve(n * static_cast<std::size_t>(key_dim_));
    }
    p.norms.reserve(n);
  }
}

void SimilarityGate::SetScreening(bool on) {
  screening_ = on;
  for (Part* p : {&success_, &failure_}) {
    ClearScreen(p, !on);
    if (on) ExtendScreen(p, 0);
  }
}

namespace {
// Where row r's screen copy goes: appended to its bucket's copy (bucket != nullptr), or at
// its place in the part's own copy, sized beforehand.
template <class Vec>
typename Vec::value_type* ScreenRowSlot(Vec* bucket, Vec* flat, std::size_t r, std::size_t stride) {
  if (bucket == nullptr) return flat->data() + r * stride;
  bucket->resize(bucket->size() + stride);
  return bucket->data() + bucket->size() - stride;
}
}  // namespace

void SimilarityGate::ExtendScreen(Part* p, std::size_t from) const {
  const std::size_t d = static_cast<std::size_t>(key_dim_);
  const std::size_t n = p->refs.size();
  const bool int8 = int8_screen();
  const std::size_t stride = int8 ? static_cast<std::size_t>(screen::Int8Stride(key_dim_)) : d;
  p->norms.resize(n);
  if (int8) p->residues8.resize(n);
  if (p->bucketed && p->buckets.empty()) p->buckets.resize(kProgressBuckets);
  if (!p->bucketed) {
    if (int8) {
      p->keys8.resize(n * stride);
      p->scales8.resize(n);
      p->sums8.resize(n);
    } else {
      p->keys16.resize(n * stride);
    }
  }
  for (std::size_t r = from; r < n; ++r) {
    const float* k = p->keys.data() + r * d;
    Part::Bucket* b = nullptr;
    if (p->bucketed) {
      b = &p->buckets[static_cast<std::size_t>(BucketOf(p->refs[r].progress))];
      b->rows.push_back(static_cast<std::int64_t>(r));
    }
    if (int8) {
      const screen::Int8Row row = screen::ToInt8Row(
          k, key_dim_, ScreenRowSlot(b != nullptr ? &b->keys8 : nullptr, &p->keys8, r, stride));
      if (b != nullptr) {
        b->scales8.push_back(row.scale);
        b->sums8.push_back(row.sum);
      } else {
        p->scales8[r] = row.scale;
        p->sums8[r] = row.sum;
      }
      p->residues8[r] = row.residue;
    } else {
      screen::ToBf16Row(k, d, ScreenRowSlot(b != nullptr ? &b->keys16 : nullptr, &p->keys16, r, stride));
    }
    p->norms[r] = screen::NormUp(k, key_dim_);
  }
  p->screen_rows = static_cast<std::int64_t>(n);
}

float SimilarityGate::ScreenErrorFactor(std::int32_t key_dim) {
  // |exact − screened| <= (2^-8 + γ_d·(2 + 2^-8))·Σ|k_i||q_i| <= that·‖k‖‖q‖, with
  // γ_d = d·u/(1 − d·u), u = 2^-24: the bf16 rounding of the key, then the float rounding
  // of the exact and of the screened dot product (any summation order). 4u more covers
  // rounding the sum screened + bound, and ×1.001 the float products forming the bound.
  constexpr double u = 1.0 / 16777216.0;
  const double du = static_cast<double>(key_dim) * u;
  if (key_dim <= 0 || du >= 0.01) return std::numeric_limits<float>::infinity();
  const double gamma = du / (1.0 - du);
  const double c = (1.0 / 256.0 + gamma * (2.0 + 1.0 / 256.0) + 4.0 * u) * 1.001;
  return static_cast<float>(c) * (1.0f + 1e-6f);
}

float SimilarityGate::ScreenErrorFactorBf16Dot(std::int32_t key_dim) {
  // The bf16 dot kernel scores k'·q' where k' and q' are the bf16 roundings of k and q with
  // bf16 denormals read as zero (vdpbf16ps: DAZ, FTZ, round to nearest even), so
  // |k'_i − k_i| <= ε|k_i| + η with ε = 2^-8, η = 2^-126, and likewise for q. Per term,
  //   |k'_i q'_i − k_i q_i| <= (2ε + ε²)|k_i q_i| + η(1 + ε)(|k_i| + |q_i|) + η².
  // A bf16 × bf16 product is exact in float (8 + 8 significand bits); the float sums of the
  // kernel (lanes, pairs, the reduction: each term in at most D − 1 additions) err by at
  // most γ_D·Σ|k'_i q'_i| <= γ_D(1 + ε)²Σ|k_i q_i| + (η terms), the exact kernel by
  // γ_D·Σ|k_i q_i|. With Σ|k_i q_i| <= ‖k‖‖q‖ the relative part is
  //   2ε + ε² + γ_D(1 + (1 + ε)²),
  // plus 4u for rounding s̃ ± B and ×1.001 for the float products forming B, as in
  // ScreenErrorFactor. The η terms go to ScreenAbsSlackBf16Dot.
  constexpr double u = 1.0 / 16777216.0;
  constexpr double eps = 1.0 / 256.0;
  const double du = static_cast<double>(key_dim) * u;
  if (key_dim <= 0 || du >= 0.01) return std::numeric_limits<float>::infinity();
  const double gamma = du / (1.0 - du);
  const double c = (2.0 * eps + eps * eps + gamma * (1.0 + (1.0 + eps) * (1.0 + eps)) + 4.0 * u) * 1.001;
  return static_cast<float>(c) * (1.0f + 1e-6f);
}

float SimilarityGate::ScreenAbsSlackBf16Dot(std::int32_t key_dim) {
  // The absolute part: η(1 + ε)·(Σ|k_i| + Σ|q_i|) + D·η² from the operands (Σ|x_i| <=
  // √D·‖x‖ <= √D·10^6 under kMaxSquaredNorm), times 1 + γ_D for the kernel's sums; flushed
  // partial sums, at most 2^-126 each over at most 2D operations; gradual underflow in the
  // exact kernel, at most 2^-150 per operation over 2D. Doubled for the float arithmetic
  // that applies it. At D = 1024 this is about 1.5e-30: it only matters for keys or
  // queries with values near FLT_MIN.
  if (key_dim <= 0) return std::numeric_limits<float>::infinity();
  constexpr double eps = 1.0 / 256.0;
  const double eta = std::ldexp(1.0, -126);
  const double d = static_cast<double>(key_dim);
  const double max_norm = std::sqrt(kMaxSquaredNorm);
  const double du = d / 16777216.0;
  const double gamma = du < 0.5 ? du / (1.0 - du) : 1.0;
  const double operands = eta * (1.0 + eps) * 2.0 * std::sqrt(d) * max_norm + d * eta * eta;
  const double a =
      2.0 * (operands * (1.0 + gamma) + 2.0 * d * eta + 2.0 * d * std::ldexp(1.0, -150));
  float f = static_cast<float>(a);
  if (static_cast<double>(f) < a) f = std::nextafter(f, std::numeric_limits<float>::infinity());
  return f;
}

SimilarityGate::Int8Bound SimilarityGate::Int8ScreenBound(std::int32_t key_dim, float query_norm,
                                                          float query_scale, float query_qnorm,
                                                          float query_residue) {
  // With e_z = z − s_z q_z and e_k = k − s_k q_k (real arithmetic),
  //   z·k = s_z s_k (q_z·q_k) + e_z·k + s_z q_z·e_k,
  // so |z·k − s_z s_k (q_z·q_k)| <= ‖e_z‖‖k‖ + s_z‖q_z‖‖e_k‖ (Cauchy–Schwarz). The integer
  // dot is exact; the screened score (s_z·s_k)·float(dot) rounds three times (<= 3u of
  // ‖s_z q_z‖‖s_k q_k‖ <= 4‖z‖‖k‖, as |e_i| <= |x_i| per value); the exact kernel errs by
  // γ_D‖z‖‖k‖; rounding s̃ ± B by u(|s̃| + B) <= 7u‖z‖‖k‖. So a = ‖e_z‖ + (γ_D + 40u)‖z‖
  // and b = s_z‖q_z‖, each ×1.001 for the float products and sums forming B. Underflow
  // (subnormal scales or products) errs by far less than kScreenAbsSlack for D <=
  // kInt8MaxDim.
  constexpr double u = 1.0 / 16777216.0;
  const double du = static_cast<double>(key_dim) * u;
  Int8Bound out;
  if (key_dim <= 0 || key_dim > screen::kInt8MaxDim || du >= 0.01) {
    out.a = std::numeric_limits<float>::infinity();
    out.b = std::numeric_limits<float>::infinity();
    return out;
  }
  const double gamma = du / (1.0 - du);
  const double a = (static_cast<double>(query_residue) + (gamma + 40.0 * u) * query_norm) * 1.001;
  const double b = static_cast<double>(query_scale) * query_qnorm * 1.001;
  out.a = static_cast<float>(a) * (1.0f + 1e-6f);
  out.b = static_cast<float>(b) * (1.0f + 1e-6f);
  return out;
}

Status SimilarityGate::CheckRow(const float* key, const AnchorRef& ref) const {
  if (key == nullptr) return Status::InvalidArgument("gate row: null key");
  TF_RETURN_IF_ERROR(CheckVector(key, key_dim_, "gate row key"));
  if (ref.step < 0) {
    return Status::InvalidArgument("gate row: negative step " + std::to_string(ref.step));
  }
  if (!std::isfinite(ref.progress)) {
    return Status::InvalidArgument("gate row: non-finite progress");
  }
  return Status::Ok();
}

Status SimilarityGate::Append(Outcome outcome, const float* key, std::int32_t dim,
                              const AnchorRef& ref) {
  return AppendRows(outcome, key, 1, dim, &ref);
}

Status SimilarityGate::AppendRows(Outcome outcome, const float* keys, std::int64_t n,
                                  std::int32_t dim, const AnchorRef* refs) {
  if (key_dim_ <= 0) return Status::InvalidArgument("gate has a non-positive key_dim");
  if (dim != key_dim_) {
    return Status::InvalidArgument("gate row dim " + std::to_string(dim) +
                                   " != key_dim " + std::to_string(key_dim_));
  }
  if (n < 0) return Status::InvalidArgument("gate rows: negative count");
  if (n == 0) return Status::Ok();
  if (keys == nullptr || refs == nullptr) return Status::InvalidArgument("gate rows: null input");
  for (std::int64_t i = 0; i < n; ++i) {
    Status s = CheckRow(keys + i * dim, refs[i]);
    if (!s.ok()) return s.WithContext("row " + std::to_string(i));
  }
  Part& p = part(outcome);
  const std::size_t old_n = p.refs.size();
  p.keys.insert(p.keys.end(), keys, keys + n * dim);
  p.refs.insert(p.refs.end(), refs, refs + n);
  if (screening_) ExtendScreen(&p, old_n);
  for (std::int64_t i = 0; i < n; ++i) p.max_round = std::max(p.max_round, refs[i].round);
  return Status::Ok();
}

void SimilarityGate::Clear() {
  for (Part* p : {&success_, &failure_}) {
    p->keys.clear();
    p->refs.clear();
    ClearScreen(p, false);
    p->max_round = std::numeric_limits<std::int64_t>::min();
  }
}

void SimilarityGate::ShrinkToFit() {
  for (Part* p : {&success_, &failure_}) {
    p->keys.shrink_to_fit();
    p->refs.shrink_to_fit();
    ShrinkScreen(p);
  }
}

std::size_t SimilarityGate::MemoryBytes() const {
  std::size_t b = sizeof(*this);
  for (const Part* p : {&success_, &failure_}) {
    b += p->keys.capacity() * sizeof(float) + p->refs.capacity() * sizeof(AnchorRef) +
         p->keys16.capacity() * sizeof(std::uint16_t) + p->norms.capacity() * sizeof(float) +
         p->buckets.capacity() * sizeof(Part::Bucket) + p->keys8.capacity() +
         p->scales8.capacity() * sizeof(float) + p->sums8.capacity() * sizeof(std::int32_t) +
         p->residues8.capacity() * sizeof(float);
    for (const Part::Bucket& bk : p->buckets) {
      b += bk.keys16.capacity() * sizeof(std::uint16_t) + bk.rows.capacity() * sizeof(std::int64_t) +
           bk.keys8.capacity() + bk.scales8.capacity() * sizeof(float) +
           bk.sums8.capacity() * sizeof(std::int32_t);
    }
  }
  return b;
}

}  // namespace traceflow::bank
