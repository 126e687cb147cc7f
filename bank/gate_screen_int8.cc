// The int8 screen (gate_screen.h, "int8 screen"): quantization of rows and queries, and the
// kernels that score int8 rows against quantized queries. Both kernels sum the same
// integers exactly and apply the same two float products, so their scores are bitwise
// equal; the bound (SimilarityGate::Int8ScreenBound) does not depend on either.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>

#include "bank/gate_screen.h"

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && !defined(TRACEFLOW_NO_MULTIVERSION)
#define TF_INT8_X86 1
#include <immintrin.h>
#define TF_INT8_MULTIVERSION __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define TF_INT8_MULTIVERSION
#endif

namespace traceflow::bank::screen {
namespace {

// sqrt of a double sum of squares, rounded up to a float (with a margin for the double
// rounding of the sum itself: at most d·2^-53 relative).
float SqrtUp(double sq, int d) {
  const double n = std::sqrt(sq * (1.0 + (static_cast<double>(d) + 2.0) * 0x1p-52));
  float f = static_cast<float>(n);
  if (static_cast<double>(f) < n) f = std::nextafter(f, std::numeric_limits<float>::infinity());
  return f;
}

// The quantization step of x: max|x_i| / 127 (0 for a zero vector).
float Step(const float* x, int d) {
  float amax = 0.0f;
  for (int i = 0; i < d; ++i) amax = std::max(amax, std::fabs(x[i]));
  return amax / 127.0f;
}

// q_i = round(x_i / s), clamped to [-127, 127] (0 when s = 0).
inline std::int32_t Level(float x, float s) {
  return s > 0.0f ? std::clamp(static_cast<std::int32_t>(std::lrint(x / s)), -127, 127) : 0;
}

// One term of ‖x − s·q‖² in double: s·q_i is exact in double (24 + 7 bits).
inline double ResidueSq(float x, float s, std::int32_t q) {
  const double e = static_cast<double>(x) - static_cast<double>(s) * q;
  return e * e;
}

[[gnu::always_inline]] inline float Finish(std::int32_t dot_u, std::int32_t sum, float qscale, float kscale) {
  // dot_u = Σ (q_i + 128)·k_i; the offset's share is 128·Σk_i.
  const std::int64_t dot = static_cast<std::int64_t>(dot_u) - 128 * static_cast<std::int64_t>(sum);
  return (qscale * kscale) * static_cast<float>(dot);
}

TF_INT8_MULTIVERSION
void BlockInt8Portable(const std::int8_t* keys, int d, const float* scales, const std::int32_t* sums,
                       const std::int32_t* idx, int m, const Int8Queries& q, float* out) {
  const int stride = Int8Stride(d);
  const int ld = q.ld > 0 ? q.ld : q.nq;
  for (int t = 0; t < m; ++t) {
    const std::int64_t r = idx != nullptr ? idx[t] : t;
    const std::int8_t* row = keys + r * stride;
    for (int j = 0; j < q.nq; ++j) {
      const std::uint8_t* u = q.q[j];
      std::int32_t acc = 0;
      for (int i = 0; i < stride; ++i) acc += static_cast<std::int32_t>(u[i]) * row[i];
      out[static_cast<std::ptrdiff_t>(t) * ld + j] = Finish(acc, sums[r], q.scale[j], scales[r]);
    }
  }
}

#if defined(TF_INT8_X86)
#define TF_VNNI_TARGET __attribute__((target("avx512f,avx512bw,avx512vnni")))

typedef std::int32_t I32x16 __attribute__((vector_size(64)));
typedef std::int32_t I32x8 __attribute__((vector_size(32)));
typedef std::int32_t I32x4 __attribute__((vector_size(16)));

// Sum of the 16 lanes, halving with generic shuffles (GCC 12's extract intrinsics and
// _mm512_reduce_add_epi32 pass an undefined vector that -Wmaybe-uninitialized reports).
TF_VNNI_TARGET [[gnu::always_inline]] inline std::int32_t SumLanes(__m512i v) {
  I32x16 x;
  std::memcpy(&x, &v, sizeof x);
  const I32x8 h = __builtin_shufflevector(x, x, 0, 1, 2, 3, 4, 5, 6, 7) +
                  __builtin_shufflevector(x, x, 8, 9, 10, 11, 12, 13, 14, 15);
  const I32x4 q = __builtin_shufflevector(h, h, 0, 1, 2, 3) + __builtin_shufflevector(h, h, 4, 5, 6, 7);
  return (q[0] + q[2]) + (q[1] + q[3]);
}

// Micro-tile: R rows × Q queries, one int32 accumulator vector per pair; per 64 values R
// row loads and Q query loads feed R·Q `vpdpbusd` (64 byte products into 16 int32 lanes).
// With each row load goes a prefetch of the same line of the row `ahead[r]` (an address
// only: a prefetch never faults, so it may point past the keys); none when ahead is null.
template <int R, int Q>
TF_VNNI_TARGET [[gnu::always_inline]] inline void TileVnni(const std::int8_t* const* rows,
                                                           const std::uintptr_t* ahead,
                                                           const std::uint8_t* const* qs, int stride,
                                                           std::int32_t* dots) {
  __m512i acc[R][Q];
  for (int r = 0; r < R; ++r) {
    for (int j = 0; j < Q; ++j) acc[r][j] = _mm512_setzero_si512();
  }
  for (int i = 0; i < stride; i += 64) {
    __m512i k[R];
    for (int r = 0; r < R; ++r) {
      if (ahead != nullptr) {
        __builtin_prefetch(reinterpret_cast<const void*>(ahead[r] + static_cast<std::uintptr_t>(i)));
      }
      k[r] = _mm512_loadu_si512(rows[r] + i);
    }
    for (int j = 0; j < Q; ++j) {
      const __m512i u = _mm512_loadu_si512(qs[j] + i);
      for (int r = 0; r < R; ++r) acc[r][j] = _mm512_dpbusd_epi32(acc[r][j], u, k[r]);
    }
  }
  for (int r = 0; r < R; ++r) {
    for (int j = 0; j < Q; ++j) dots[r * Q + j] = SumLanes(acc[r][j]);
  }
}

template <int R, int Q>
TF_VNNI_TARGET [[gnu::always_inline]] inline void TileOut(
    const std::int8_t* const* rows, const std::uintptr_t* ahead, const std::int64_t* rix, int tr,
    const std::uint8_t* const* qs, const float* qscale, int j0, int stride, const float* scales,
    const std::int32_t* sums, int t0, int ld, float* out) {
  std::int32_t dots[R * Q];
  TileVnni<R, Q>(rows, ahead, qs, stride, dots);
  for (int r = 0; r < tr; ++r) {
    for (int j = 0; j < Q; ++j) {
      out[static_cast<std::ptrdiff_t>(t0 + r) * ld + j0 + j] =
          Finish(dots[r * Q + j], sums[rix[r]], qscale[j0 + j], scales[rix[r]]);
    }
  }
}

// How far ahead of the rows being scored their prefetches reach, in bytes of rows.
constexpr int kPrefetchBytes = 8192;

// Rows R at a time (a short last tile repeats its last row), queries 4 at a time (then the
// 1–3 left). Few rows per tile keep the loads close to one stream in address order: on the
// development VM (Zen 5) eight rows read side by side, 1 kB apart, streamed at half the rate
// of one row after another. Each tile prefetches the rows about kPrefetchBytes ahead (the
// listed rows while there are any, then the rows that follow the last one: the next block
// usually does), which the hardware prefetcher alone does not reach at every 4 kB page.
template <int R>
TF_VNNI_TARGET void BlockVnniRows(const std::int8_t* keys, int d, const float* scales,
                                  const std::int32_t* sums, const std::int32_t* idx, int m,
                                  const Int8Queries& q, float* out) {
  const int stride = Int8Stride(d);
  const int ld = q.ld > 0 ? q.ld : q.nq;
  const int lead = std::max(R, kPrefetchBytes / stride / R * R);  // rows ahead, whole tiles
  const std::int8_t* rows[R];
  std::uintptr_t ahead[R];
  std::int64_t rix[R];
  auto row_index = [&](int t) -> std::int64_t { return idx != nullptr ? idx[t] : t; };
  for (int t0 = 0; t0 < m; t0 += R) {
    const int tr = std::min(R, m - t0);
    for (int r = 0; r < R; ++r) {
      const int t = t0 + std::min(r, tr - 1);
      rix[r] = row_index(t);
      rows[r] = keys + rix[r] * stride;
      const int ta = t0 + lead + r;
      const std::int64_t ra = ta < m ? row_index(ta) : row_index(m - 1) + (ta - m + 1);
      ahead[r] = reinterpret_cast<std::uintptr_t>(keys) +
                 static_cast<std::uintptr_t>(ra) * static_cast<std::uintptr_t>(stride);
    }
    // Only the tile's first group of queries prefetches: the later ones read the same rows.
    int j = 0;
    for (; j + 4 <= q.nq; j += 4) {
      TileOut<R, 4>(rows, j == 0 ? ahead : nullptr, rix, tr, q.q + j, q.scale, j, stride, scales, sums, t0,
                    ld, out);
    }
    const std::uintptr_t* rest_ahead = j == 0 ? ahead : nullptr;
    switch (q.nq - j) {
      case 3:
        TileOut<R, 3>(rows, rest_ahead, rix, tr, q.q + j, q.scale, j, stride, scales, sums, t0, ld, out);
        break;
      case 2:
        TileOut<R, 2>(rows, rest_ahead, rix, tr, q.q + j, q.scale, j, stride, scales, sums, t0, ld, out);
        break;
      case 1:
        TileOut<R, 1>(rows, rest_ahead, rix, tr, q.q + j, q.scale, j, stride, scales, sums, t0, ld, out);
        break;
      default:
        break;
    }
  }
}

// One row at a time for one or two queries (the rows' chains are independent, so the core
// overlaps consecutive rows by itself), two rows at a time for more: per 64 values two row
// loads and four query loads (from L1) feed eight `vpdpbusd`. Against the previous tiles (8
// rows for one or two queries, 4 × 4 for more) on 37,800 rows × 1024, the same process
// alternating the two, a success search took ×0.60–0.74 of the time for one query, ×0.69
// per query for two, ×0.78 for four and ×0.87 for sixteen (against 4 × 4 tiles summed lane by
// lane); a failure search in a band of 12,600 rows ×0.64–0.74 (docs/bank.md).
TF_VNNI_TARGET void BlockInt8Vnni(const std::int8_t* keys, int d, const float* scales,
                                  const std::int32_t* sums, const std::int32_t* idx, int m,
                                  const Int8Queries& q, float* out) {
  if (q.nq <= 2) {
    BlockVnniRows<1>(keys, d, scales, sums, idx, m, q, out);
  } else {
    BlockVnniRows<2>(keys, d, scales, sums, idx, m, q, out);
  }
}
#endif  // TF_INT8_X86

}  // namespace

Int8Row ToInt8Row(const float* x, int d, std::int8_t* out) {
  Int8Row row;
  row.scale = Step(x, d);
  std::int64_t sum = 0;
  double res = 0.0;
  for (int i = 0; i < d; ++i) {
    const std::int32_t q = Level(x[i], row.scale);
    out[i] = static_cast<std::int8_t>(q);
    sum += q;
    res += ResidueSq(x[i], row.scale, q);
  }
  std::fill(out + d, out + Int8Stride(d), std::int8_t{0});
  row.sum = static_cast<std::int32_t>(sum);
  row.residue = SqrtUp(res, d);
  return row;
}

Int8Query ToInt8Query(const float* z, int d, std::uint8_t* out) {
  Int8Query query;
  query.scale = Step(z, d);
  double qsq = 0.0;
  double res = 0.0;
  for (int i = 0; i < d; ++i) {
    const std::int32_t q = Level(z[i], query.scale);
    out[i] = static_cast<std::uint8_t>(q + 128);
    qsq += static_cast<double>(q) * q;
    res += ResidueSq(z[i], query.scale, q);
  }
  std::fill(out + d, out + Int8Stride(d), std::uint8_t{128});
  query.qnorm = SqrtUp(qsq, d);
  query.residue = SqrtUp(res, d);
  return query;
}

bool CpuHasInt8Dot() {
#if defined(TF_INT8_X86)
  static const bool has = [] {
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
           __builtin_cpu_supports("avx512vnni");
  }();
  return has;
#else
  return false;
#endif
}

Int8Kernel ActiveInt8Kernel() {
  Int8Kernel k;
  k.name = "int8 portable";
  k.block = &BlockInt8Portable;
#if defined(TF_INT8_X86)
  const ScreenPath path = screen_path();
  if ((path == ScreenPath::kAuto || path == ScreenPath::kBf16) && CpuHasInt8Dot()) {
    k.name = "int8 avx512_vnni vpdpbusd";
    k.block = &BlockInt8Vnni;
  }
#endif
  return k;
}

}  // namespace traceflow::bank::screen
