#include "bank/gate_screen.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <string_view>
#include <utility>

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && \
    !defined(TRACEFLOW_NO_MULTIVERSION)
#define TF_SCREEN_X86_DISPATCH 1
#include <immintrin.h>
#endif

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

void SplitPairs(const float* q, int d, float* out) {
  for (int c = 0; c + 32 <= d; c += 32) {
    for (int l = 0; l < 16; ++l) {
      out[c + l] = q[c + 2 * l];
      out[c + 16 + l] = q[c + 2 * l + 1];
    }
  }
}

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

// ---------------------------------------------------------------- blocked screen (issue 14)

namespace {

// GCC vectors of W floats and W 32-bit integers.
template <int W>
struct VT;
template <>
struct VT<4> {
  typedef float F __attribute__((vector_size(16)));
  typedef std::uint32_t U __attribute__((vector_size(16)));
  typedef std::int32_t I __attribute__((vector_size(16)));
};
template <>
struct VT<8> {
  typedef float F __attribute__((vector_size(32)));
  typedef std::uint32_t U __attribute__((vector_size(32)));
  typedef std::int32_t I __attribute__((vector_size(32)));
};
template <>
struct VT<16> {
  typedef float F __attribute__((vector_size(64)));
  typedef std::uint32_t U __attribute__((vector_size(64)));
  typedef std::int32_t I __attribute__((vector_size(64)));
};

// One level of a transposing reduction: x and y hold groups of G lanes (the partial sums of
// one accumulator each); *out gets groups of G/2, x's groups then y's, each the sum of its
// group's two halves. (Through a pointer: a vector return value would change the ABI.)
template <int W, int G, int... L>
[[gnu::always_inline]] inline void CombineHalves(const typename VT<W>::F& x,
                                                 const typename VT<W>::F& y,
                                                 typename VT<W>::F* out,
                                                 std::integer_sequence<int, L...>) {
  constexpr int h = G / 2;
  using I = typename VT<W>::I;
  *out = __builtin_shuffle(x, y, I{((L / h) * G + L % h)...}) +
         __builtin_shuffle(x, y, I{((L / h) * G + h + L % h)...});
}

// N vectors (N >= W) to N/W: lane l of result vector i is the sum of input vector W·i + l.
// log2(W) levels of shuffles and adds instead of a scalar sum per accumulator.
template <int W, int G, int N>
[[gnu::always_inline]] inline void ReduceLevels(typename VT<W>::F* v) {
  if constexpr (G > 1) {
    using Seq = std::make_integer_sequence<int, W>;
    for (int i = 0; i < N / 2; ++i) {
      const typename VT<W>::F x = v[2 * i];
      const typename VT<W>::F y = v[2 * i + 1];
      CombineHalves<W, G>(x, y, &v[i], Seq{});
    }
    ReduceLevels<W, G / 2, N / 2>(v);
  }
}

// Portable micro-tile: R bf16 rows × QB float queries, one W-lane accumulator per pair.
// Per chunk of W values: R widened row loads and QB query loads feed R·QB multiply-adds.
// out[r·QB + j] = screened score of row r against query j.
// Software prefetch of the next tile's rows, spread over the query groups of the current
// tile: group `phase` of `period` prefetches the cache lines (32 bf16 values each) whose
// index ≡ phase (mod period). Spread evenly over the tile's compute, the memory system has
// the whole tile's time to deliver the next one; issued all at once, it would not (and a
// lone core cannot keep enough misses in flight to catch up). rows == null: none.
struct Prefetch {
  const std::uint16_t* const* rows = nullptr;
  int phase = 0;
  int period = 1;
  // The first line counter of a tile call: prefetch when it is 0; -1 = never.
  int Start() const { return rows == nullptr ? -1 : (period - phase) % period; }
};

// The rows' bf16 values are widened in pairs: a 32-bit lane holding values 2l and 2l+1
// gives float(2l) = lane << 16 and float(2l+1) = lane & 0xFFFF0000, two plain ALU
// operations per 2W values (GCC 12 turns a 16-to-32-bit vector conversion into several
// shuffles). The queries come split to match (SplitPairs): per 32 values, the 16 of even
// index, then the 16 of odd index. Values past the last full 32 go through a scalar tail.
template <int W, int R, int QB>
[[gnu::always_inline]] inline void TilePortable(const std::uint16_t* const* rows,
                                                const float* const* qs,
                                                const float* const* qsplit, Prefetch pf,
                                                int d, float* out) {
  using F = typename VT<W>::F;
  using U = typename VT<W>::U;
  constexpr int kP = R * QB;
  constexpr int kN = kP > W ? kP : W;
  F acc[kN];
  for (int p = 0; p < kN; ++p) acc[p] = F{};
  const int dv = d / 32 * 32;
  int i = 0;
  int line = pf.Start();
  for (; i < dv; i += 2 * W) {
    if (line >= 0 && i % 32 == 0) {
      if (line == 0) {
        for (int r = 0; r < R; ++r) __builtin_prefetch(pf.rows[r] + i);
      }
      if (++line == pf.period) line = 0;
    }
    F lo[R];
    F hi[R];
    for (int r = 0; r < R; ++r) {
      U u;
      std::memcpy(&u, rows[r] + i, sizeof u);
      const U a = u << 16;
      const U b = u & 0xFFFF0000u;
      std::memcpy(&lo[r], &a, sizeof a);
      std::memcpy(&hi[r], &b, sizeof b);
    }
    const int even = i / 32 * 32 + (i % 32) / 2;
    for (int j = 0; j < QB; ++j) {
      F qe;
      F qo;
      std::memcpy(&qe, qsplit[j] + even, sizeof qe);
      std::memcpy(&qo, qsplit[j] + even + 16, sizeof qo);
      for (int r = 0; r < R; ++r) acc[r * QB + j] += lo[r] * qe + hi[r] * qo;
    }
  }
  ReduceLevels<W, W, kN>(acc);
  float sums[kN];
  std::memcpy(sums, acc, sizeof(F) * (kN / W));
  for (int p = 0; p < kP; ++p) out[p] = sums[p];
  for (; i < d; ++i) {
    for (int r = 0; r < R; ++r) {
      const float k = Widen(rows[r][i]);
      for (int j = 0; j < QB; ++j) out[r * QB + j] += k * qs[j][i];
    }
  }
}

// Walks the m × nq scores in tiles of R rows × QB queries. A tile short of rows or
// queries repeats its last row or query and drops the extra scores, so every tile runs the
// same fully unrolled code. The R rows of a tile (R·2·d bytes, 8 KB at R = 4, D = 1024)
// stay in L1 while every query group passes over them: each row is read from memory once.
// While a tile computes, its query groups prefetch the next tile's rows (Prefetch): with
// many queries a tile computes long enough that the hardware prefetcher alone lets the
// next tile's loads stall (measured: 16 queries over 400 MB of keys took 1.5–2x longer).
template <int R, int QB, typename TileFn>
[[gnu::always_inline]] inline void WalkTiles(const std::uint16_t* keys, int d,
                                             const std::int32_t* idx, int m, int nq, int ld,
                                             TileFn tile, float* out) {
  const std::uint16_t* rows[R];
  const std::uint16_t* next[R];
  float part[R * QB];
  auto row_ptrs = [&](int t0, const std::uint16_t** p) {
    const int tr = std::min(R, m - t0);
    for (int r = 0; r < R; ++r) {
      const int t = t0 + std::min(r, tr - 1);
      const std::int64_t row = idx != nullptr ? idx[t] : t;
      p[r] = keys + row * d;
    }
  };
  if (m > 0) row_ptrs(0, next);
  for (int t0 = 0; t0 < m; t0 += R) {
    const int tr = std::min(R, m - t0);
    for (int r = 0; r < R; ++r) rows[r] = next[r];
    const bool has_next = t0 + R < m;
    if (has_next) row_ptrs(t0 + R, next);
    for (int j0 = 0; j0 < nq; j0 += QB) {
      const int tq = std::min(QB, nq - j0);
      Prefetch pf;
      if (has_next) {
        pf.rows = next;
        pf.phase = j0 / QB;
        pf.period = (nq + QB - 1) / QB;
      }
      tile(rows, j0, tq, pf, part);
      for (int r = 0; r < tr; ++r) {
        for (int j = 0; j < tq; ++j) {
          out[static_cast<std::ptrdiff_t>(t0 + r) * ld + j0 + j] = part[r * QB + j];
        }
      }
    }
  }
}

template <int W, int R, int QB>
[[gnu::always_inline]] inline void BlockPortableShape(const std::uint16_t* keys, int d,
                                                      const std::int32_t* idx, int m,
                                                      const BlockQueries& q, float* out) {
  WalkTiles<R, QB>(
      keys, d, idx, m, q.nq, q.ld > 0 ? q.ld : q.nq,
      [&](const std::uint16_t* const* rows, int j0, int tq, Prefetch pf,
          float* part) {
        const float* qs[QB];
        const float* qsplit[QB];
        for (int j = 0; j < QB; ++j) {
          qs[j] = q.q[j0 + std::min(j, tq - 1)];
          qsplit[j] = q.qsplit[j0 + std::min(j, tq - 1)];
        }
        TilePortable<W, R, QB>(rows, qs, qsplit, pf, d, part);
      },
      out);
}

// Shapes per lane width: 4 × 4 pairs for 16 lanes (16 of 32 zmm registers), 2 × 4 for 8
// and 4 lanes (8 of 16 registers); one or two queries take taller tiles instead.
template <int W>
[[gnu::always_inline]] inline void BlockPortable(const std::uint16_t* keys, int d,
                                                 const std::int32_t* idx, int m,
                                                 const BlockQueries& q, float* out) {
  constexpr int kR = W == 16 ? 4 : 2;
  if (q.nq == 1) {
    BlockPortableShape<W, 2 * kR, 1>(keys, d, idx, m, q, out);
  } else if (q.nq == 2) {
    BlockPortableShape<W, kR, 2>(keys, d, idx, m, q, out);
  } else {
    BlockPortableShape<W, kR, 4>(keys, d, idx, m, q, out);
  }
}

void BlockBaseline(const std::uint16_t* keys, int d, const std::int32_t* idx, int m,
                   const BlockQueries& q, float* out) {
  BlockPortable<4>(keys, d, idx, m, q, out);
}

#if defined(TF_SCREEN_X86_DISPATCH)
__attribute__((target("arch=x86-64-v3"))) void BlockV3(const std::uint16_t* keys, int d,
                                                        const std::int32_t* idx, int m,
                                                        const BlockQueries& q, float* out) {
  BlockPortable<8>(keys, d, idx, m, q, out);
}

__attribute__((target("arch=x86-64-v4"))) void BlockV4(const std::uint16_t* keys, int d,
                                                        const std::int32_t* idx, int m,
                                                        const BlockQueries& q, float* out) {
  BlockPortable<16>(keys, d, idx, m, q, out);
}

#define TF_BF16_TARGET __attribute__((target("avx512f,avx512bw,avx512vl,avx512bf16")))

// Unmasked shuffles through the masked intrinsics: GCC 12's unmasked ones pass an
// undefined vector that -Wmaybe-uninitialized reports; an all-ones mask compiles the same.
TF_BF16_TARGET [[gnu::always_inline]] inline __m512 UnpackLo(__m512 a, __m512 b) {
  return _mm512_mask_unpacklo_ps(_mm512_setzero_ps(), 0xFFFF, a, b);
}
TF_BF16_TARGET [[gnu::always_inline]] inline __m512 UnpackHi(__m512 a, __m512 b) {
  return _mm512_mask_unpackhi_ps(_mm512_setzero_ps(), 0xFFFF, a, b);
}
TF_BF16_TARGET [[gnu::always_inline]] inline __m512 UnpackLo64(__m512 a, __m512 b) {
  return _mm512_castpd_ps(_mm512_mask_unpacklo_pd(_mm512_setzero_pd(), 0xFF,
                                                  _mm512_castps_pd(a), _mm512_castps_pd(b)));
}
TF_BF16_TARGET [[gnu::always_inline]] inline __m512 UnpackHi64(__m512 a, __m512 b) {
  return _mm512_castpd_ps(_mm512_mask_unpackhi_pd(_mm512_setzero_pd(), 0xFF,
                                                  _mm512_castps_pd(a), _mm512_castps_pd(b)));
}
// Chunks (128-bit) 0 and 2 of a, then 0 and 2 of b; Odd: chunks 1 and 3.
TF_BF16_TARGET [[gnu::always_inline]] inline __m512 EvenChunks(__m512 a, __m512 b) {
  return _mm512_mask_shuffle_f32x4(_mm512_setzero_ps(), 0xFFFF, a, b, _MM_SHUFFLE(2, 0, 2, 0));
}
TF_BF16_TARGET [[gnu::always_inline]] inline __m512 OddChunks(__m512 a, __m512 b) {
  return _mm512_mask_shuffle_f32x4(_mm512_setzero_ps(), 0xFFFF, a, b, _MM_SHUFFLE(3, 1, 3, 1));
}

// Sixteen vectors to one: lane p of the result is the sum of v[p]'s 16 lanes (45
// instructions for 16 sums, where 16 separate reductions take about 128).
TF_BF16_TARGET [[gnu::always_inline]] inline __m512 Reduce16(const __m512* v) {
  __m512 w[8];
  for (int i = 0; i < 8; ++i) {
    // per 128-bit chunk: (a0+a2, b0+b2, a1+a3, b1+b3) for a = v[2i], b = v[2i+1]
    w[i] = _mm512_add_ps(UnpackLo(v[2 * i], v[2 * i + 1]), UnpackHi(v[2 * i], v[2 * i + 1]));
  }
  __m512 x[4];
  for (int i = 0; i < 4; ++i) {
    // per chunk: that chunk's partial sums of v[4i], v[4i+1], v[4i+2], v[4i+3]
    x[i] = _mm512_add_ps(UnpackLo64(w[2 * i], w[2 * i + 1]), UnpackHi64(w[2 * i], w[2 * i + 1]));
  }
  // Chunk c of the result: the sum over the four chunks of x[c].
  const __m512 z01 = _mm512_add_ps(EvenChunks(x[0], x[1]), OddChunks(x[0], x[1]));
  const __m512 z23 = _mm512_add_ps(EvenChunks(x[2], x[3]), OddChunks(x[2], x[3]));
  return _mm512_add_ps(EvenChunks(z01, z23), OddChunks(z01, z23));
}

TF_BF16_TARGET [[gnu::always_inline]] inline __m512bh AsBf16(__m512i x) {
  __m512bh b;
  std::memcpy(&b, &x, sizeof b);
  return b;
}

// bf16 micro-tile: R rows × QB queries, both bf16. Per 32 values: R row loads and QB query
// loads feed R·QB `vdpbf16ps` (each 32 products into 16 float lanes).
template <int R, int QB>
TF_BF16_TARGET [[gnu::always_inline]] inline void TileBf16(const std::uint16_t* const* rows,
                                                           const std::uint16_t* const* qs,
                                                           Prefetch pf, int d, float* out) {
  static_assert(R * QB <= 16, "one Reduce16 per tile");
  __m512 acc[16];
  for (int p = 0; p < 16; ++p) acc[p] = _mm512_setzero_ps();
  int i = 0;
  int line = pf.Start();
  for (; i + 32 <= d; i += 32) {
    if (line == 0) {
      for (int r = 0; r < R; ++r) __builtin_prefetch(pf.rows[r] + i);
    }
    if (line >= 0 && ++line == pf.period) line = 0;
    __m512i kr[R];
    for (int r = 0; r < R; ++r) kr[r] = _mm512_loadu_si512(rows[r] + i);
    for (int j = 0; j < QB; ++j) {
      const __m512i qv = _mm512_loadu_si512(qs[j] + i);
      for (int r = 0; r < R; ++r) {
        acc[r * QB + j] = _mm512_dpbf16_ps(acc[r * QB + j], AsBf16(kr[r]), AsBf16(qv));
      }
    }
  }
  if (i < d) {
    // The key rows end at d; the query copies are zero-padded to a multiple of 32.
    const __mmask32 mask = static_cast<__mmask32>((1ull << (d - i)) - 1);
    __m512i kr[R];
    for (int r = 0; r < R; ++r) kr[r] = _mm512_maskz_loadu_epi16(mask, rows[r] + i);
    for (int j = 0; j < QB; ++j) {
      const __m512i qv = _mm512_loadu_si512(qs[j] + i);
      for (int r = 0; r < R; ++r) {
        acc[r * QB + j] = _mm512_dpbf16_ps(acc[r * QB + j], AsBf16(kr[r]), AsBf16(qv));
      }
    }
  }
  alignas(64) float sums[16];
  _mm512_store_ps(sums, Reduce16(acc));
  for (int p = 0; p < R * QB; ++p) out[p] = sums[p];
}

template <int R, int QB>
TF_BF16_TARGET [[gnu::always_inline]] inline void BlockBf16Shape(const std::uint16_t* keys, int d,
                                                                 const std::int32_t* idx, int m,
                                                                 const BlockQueries& q,
                                                                 float* out) {
  WalkTiles<R, QB>(
      keys, d, idx, m, q.nq, q.ld > 0 ? q.ld : q.nq,
      [&](const std::uint16_t* const* rows, int j0, int tq, Prefetch pf,
          float* part) TF_BF16_TARGET {
        const std::uint16_t* qs[QB];
        for (int j = 0; j < QB; ++j) qs[j] = q.q16[j0 + std::min(j, tq - 1)];
        TileBf16<R, QB>(rows, qs, pf, d, part);
      },
      out);
}

// Tiles of 4 rows × 4 queries (16 accumulators, 8 loads per 16 dot instructions); 8 rows
// for one or two queries.
TF_BF16_TARGET void BlockBf16(const std::uint16_t* keys, int d, const std::int32_t* idx, int m,
                              const BlockQueries& q, float* out) {
  if (q.nq == 1) {
    BlockBf16Shape<8, 1>(keys, d, idx, m, q, out);
  } else if (q.nq == 2) {
    BlockBf16Shape<8, 2>(keys, d, idx, m, q, out);
  } else {
    BlockBf16Shape<4, 4>(keys, d, idx, m, q, out);
  }
}
#endif  // TF_SCREEN_X86_DISPATCH

std::atomic<int> g_screen_path{-1};  // -1: not yet read from the environment

}  // namespace

void SetScreenPath(ScreenPath path) {
  g_screen_path.store(static_cast<int>(path), std::memory_order_relaxed);
}

ScreenPath screen_path() {
  int p = g_screen_path.load(std::memory_order_relaxed);
  if (p < 0) {
    const char* env = std::getenv("TRACEFLOW_GATE_SCREEN");
    const std::string_view v = env != nullptr ? env : "";
    p = static_cast<int>(v == "portable"   ? ScreenPath::kPortable
                         : v == "baseline" ? ScreenPath::kBaseline
                         : v == "bf16"     ? ScreenPath::kBf16
                                           : ScreenPath::kAuto);
    int expected = -1;
    if (!g_screen_path.compare_exchange_strong(expected, p, std::memory_order_relaxed)) p = expected;
  }
  return static_cast<ScreenPath>(p);
}

namespace {

struct Cpu {
  bool bf16 = false;
  bool v4 = false;
  bool v3 = false;
};

const Cpu& DetectCpu() {
  static const Cpu cpu = [] {
    Cpu c;
#if defined(TF_SCREEN_X86_DISPATCH)
    __builtin_cpu_init();
    c.bf16 = __builtin_cpu_supports("avx512bf16") && __builtin_cpu_supports("avx512bw") &&
             __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512f");
    c.v4 = __builtin_cpu_supports("x86-64-v4");
    c.v3 = __builtin_cpu_supports("x86-64-v3");
#endif
    return c;
  }();
  return cpu;
}

}  // namespace

bool CpuHasBf16Dot() { return DetectCpu().bf16; }

namespace {

// One or two queries: the legacy screen's kernel (one row at a time, queries in pairs), to
// the blocked kernels' output layout. Both are bound by memory there, and it measured
// about 10% faster than the 8-row blocked tiles at 300k rows.
void BlockRowwise(const std::uint16_t* keys, int d, const std::int32_t* idx, int m,
                  const BlockQueries& q, float* out) {
  const int ld = q.ld > 0 ? q.ld : q.nq;
  if (ld == q.nq) {
    ScreenBlock(keys, d, idx, m, q.q, q.nq, out);
    return;
  }
  constexpr int kChunk = 64;
  float part[kChunk * 2];
  for (int t0 = 0; t0 < m; t0 += kChunk) {
    const int tm = std::min(kChunk, m - t0);
    if (idx != nullptr) {
      ScreenBlock(keys, d, idx + t0, tm, q.q, q.nq, part);
    } else {
      ScreenBlock(keys + static_cast<std::ptrdiff_t>(t0) * d, d, nullptr, tm, q.q, q.nq, part);
    }
    for (int t = 0; t < tm; ++t) {
      for (int j = 0; j < q.nq; ++j) out[static_cast<std::ptrdiff_t>(t0 + t) * ld + j] = part[t * q.nq + j];
    }
  }
}

}  // namespace

BlockedKernel ActiveBlockedKernel(int nq) {
  const ScreenPath path = screen_path();
  BlockedKernel k;
  k.name = "portable baseline";
  k.block = &BlockBaseline;
  if (path == ScreenPath::kBaseline) return k;
#if defined(TF_SCREEN_X86_DISPATCH)
  const Cpu& cpu = DetectCpu();
  const bool bf16 = cpu.bf16 && ((path == ScreenPath::kAuto && nq >= kBf16MinQueries) ||
                                 path == ScreenPath::kBf16);
  if (!bf16 && nq < kBf16MinQueries && path != ScreenPath::kBf16) {
    k.name = "rowwise (legacy screen kernel)";
    k.block = &BlockRowwise;
  } else if (bf16) {
    k.name = "avx512_bf16 vdpbf16ps";
    k.bf16_queries = true;
    k.block = &BlockBf16;
  } else if (cpu.v4) {
    k.name = "portable x86-64-v4";
    k.block = &BlockV4;
  } else if (cpu.v3) {
    k.name = "portable x86-64-v3";
    k.block = &BlockV3;
  }
#else
  if (nq < kBf16MinQueries) {
    k.name = "rowwise (legacy screen kernel)";
    k.block = &BlockRowwise;
  }
#endif
  return k;
}

}  // namespace traceflow::bank::screen
