#include "bank/gate_screen.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

// Clones: AVX-512 (x86-64-v4: 16 lanes, FMA), AVX2 + FMA (x86-64-v3), SSE2 baseline; the
// loader picks the best the CPU has. Their scores differ in the last bits, which the bound
// covers.
#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && \
    !defined(TRACEFLOW_NO_MULTIVERSION)
#define TF_SCREEN_MULTIVERSION \
  __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define TF_SCREEN_MULTIVERSION
#endif

namespace traceflow::bank::screen {
namespace {

typedef float V16 __attribute__((vector_size(64)));
typedef std::uint16_t U16x16 __attribute__((vector_size(32)));
typedef std::uint32_t U32x16 __attribute__((vector_size(64)));

// Sixteen bf16 values widened to floats (a bf16 value is the top half of a float). Through a
// pointer: a vector return value would change the ABI of the narrower clones.
[[gnu::always_inline]] inline void Load16(const std::uint16_t* p, V16* out) {
  U16x16 h;
  std::memcpy(&h, p, sizeof h);
  const U32x16 w = __builtin_convertvector(h, U32x16) << 16;
  std::memcpy(out, &w, sizeof *out);
}

[[gnu::always_inline]] inline float Widen(std::uint16_t h) {
  const std::uint32_t w = static_cast<std::uint32_t>(h) << 16;
  float f;
  std::memcpy(&f, &w, sizeof f);
  return f;
}

[[gnu::always_inline]] inline float Sum16(const V16& v) {
  float s = 0.0f;
  for (int l = 0; l < 16; ++l) s += v[l];
  return s;
}

// One bf16 row against two queries: the row is widened once for both.
[[gnu::always_inline]] inline void Row2(const std::uint16_t* __restrict row, const float* __restrict qa,
                                        const float* __restrict qb, int d, float* out) {
  V16 a0{}, a1{}, b0{}, b1{};
  int i = 0;
  for (; i + 32 <= d; i += 32) {
    V16 r0, r1, q0, q1;
    Load16(row + i, &r0);
    Load16(row + i + 16, &r1);
    std::memcpy(&q0, qa + i, sizeof q0);
    std::memcpy(&q1, qa + i + 16, sizeof q1);
    a0 += r0 * q0;
    a1 += r1 * q1;
    std::memcpy(&q0, qb + i, sizeof q0);
    std::memcpy(&q1, qb + i + 16, sizeof q1);
    b0 += r0 * q0;
    b1 += r1 * q1;
  }
  float sa = Sum16(a0 + a1);
  float sb = Sum16(b0 + b1);
  for (; i < d; ++i) {
    const float r = Widen(row[i]);
    sa += r * qa[i];
    sb += r * qb[i];
  }
  out[0] = sa;
  out[1] = sb;
}

[[gnu::always_inline]] inline float Row1(const std::uint16_t* __restrict row, const float* __restrict q,
                                         int d) {
  V16 a0{}, a1{};
  int i = 0;
  for (; i + 32 <= d; i += 32) {
    V16 r0, r1, q0, q1;
    Load16(row + i, &r0);
    Load16(row + i + 16, &r1);
    std::memcpy(&q0, q + i, sizeof q0);
    std::memcpy(&q1, q + i + 16, sizeof q1);
    a0 += r0 * q0;
    a1 += r1 * q1;
  }
  float s = Sum16(a0 + a1);
  for (; i < d; ++i) s += Widen(row[i]) * q[i];
  return s;
}

}  // namespace

std::uint16_t ToBf16(float x) {
  std::uint32_t u;
  std::memcpy(&u, &x, sizeof u);
  u += 0x7FFFu + ((u >> 16) & 1u);  // finite input never carries into NaN
  return static_cast<std::uint16_t>(u >> 16);
}

void ToBf16Row(const float* x, std::size_t n, std::uint16_t* out) {
  for (std::size_t i = 0; i < n; ++i) out[i] = ToBf16(x[i]);
}

float NormUp(const float* x, int d) {
  double sq = 0.0;
  for (int i = 0; i < d; ++i) sq += static_cast<double>(x[i]) * x[i];
  const double n = std::sqrt(sq);
  float f = static_cast<float>(n);
  if (static_cast<double>(f) < n) f = std::nextafter(f, std::numeric_limits<float>::infinity());
  return f;
}

// Rows go in tiles of 16 and queries in pairs over each tile, as in the exact kernel: the
// tile's rows stay in L1/L2 while every pair of queries runs over them.
TF_SCREEN_MULTIVERSION
void ScreenBlock(const std::uint16_t* keys, int d, const std::int32_t* idx, int m,
                 const float* const* q, int nq, float* out) {
  constexpr int kTileRows = 16;
  for (int t0 = 0; t0 < m; t0 += kTileRows) {
    const int t1 = std::min(m, t0 + kTileRows);
    auto row_of = [&](int t) {
      const std::int64_t r = idx != nullptr ? idx[t] : t;
      return keys + r * d;
    };
    int j = 0;
    for (; j + 2 <= nq; j += 2) {
      for (int t = t0; t < t1; ++t) {
        Row2(row_of(t), q[j], q[j + 1], d, out + static_cast<std::ptrdiff_t>(t) * nq + j);
      }
    }
    for (; j < nq; ++j) {
      for (int t = t0; t < t1; ++t) out[static_cast<std::ptrdiff_t>(t) * nq + j] = Row1(row_of(t), q[j], d);
    }
  }
}

}  // namespace traceflow::bank::screen
