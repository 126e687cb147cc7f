// The exact float32 kernel of the SimilarityGate (gate_exact.h). Built with -ffp-contract=off
// (bank/CMakeLists.txt): no multiply-add is ever fused, whatever the target.
#include "bank/gate_exact.h"

#include <algorithm>
#include <cstddef>
#include <cstring>

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && \
    !defined(TRACEFLOW_NO_MULTIVERSION)
// AVX2 clone chosen at load time on CPUs that have it; SSE2 baseline elsewhere. No FMA in
// either, so both clones produce bitwise identical scores.
#define TF_GATE_MULTIVERSION __attribute__((target_clones("avx2", "default")))
#else
#define TF_GATE_MULTIVERSION
#endif

namespace traceflow::bank::exact {
namespace {

constexpr int kLanes = 32;  // four independent 8-lane accumulators per (row, query)

// Eight float lanes; the AVX2 clone keeps one in a ymm register, the SSE2 clone in two xmm.
typedef float V8 __attribute__((vector_size(32)));

// The per-(row, query) arithmetic, shared by DotRow1 and DotRow2 so that a batched score is
// bitwise equal to the single-query score (and both clones give the same bits, as neither
// fuses multiply-add): 32 lane sums in index order, then the d % 32 tail into the low
// lanes, then a fixed tree reduction.
[[gnu::always_inline]] inline float FinishLanes(float* lanes, const float* row, const float* q,
                                                int i, int d) {
  for (int l = 0; l < d - i; ++l) lanes[l] += row[i + l] * q[i + l];
  for (int w = kLanes / 2; w >= 1; w /= 2) {
    for (int l = 0; l < w; ++l) lanes[l] += lanes[l + w];
  }
  return lanes[0];
}

// One row against one query. Four chains hide the add latency, so a scan stays memory-bound.
[[gnu::always_inline]] inline float DotRow1(const float* __restrict row,
                                            const float* __restrict q, int d) {
  V8 a0{}, a1{}, a2{}, a3{};
  int i = 0;
  for (; i + kLanes <= d; i += kLanes) {
    V8 r0, r1, r2, r3, q0, q1, q2, q3;
    std::memcpy(&r0, row + i, sizeof(V8));
    std::memcpy(&r1, row + i + 8, sizeof(V8));
    std::memcpy(&r2, row + i + 16, sizeof(V8));
    std::memcpy(&r3, row + i + 24, sizeof(V8));
    std::memcpy(&q0, q + i, sizeof(V8));
    std::memcpy(&q1, q + i + 8, sizeof(V8));
    std::memcpy(&q2, q + i + 16, sizeof(V8));
    std::memcpy(&q3, q + i + 24, sizeof(V8));
    a0 += r0 * q0;
    a1 += r1 * q1;
    a2 += r2 * q2;
    a3 += r3 * q3;
  }
  float lanes[kLanes];
  std::memcpy(lanes, &a0, sizeof(V8));
  std::memcpy(lanes + 8, &a1, sizeof(V8));
  std::memcpy(lanes + 16, &a2, sizeof(V8));
  std::memcpy(lanes + 24, &a3, sizeof(V8));
  return FinishLanes(lanes, row, q, i, d);
}

// One row against two queries: the row is loaded once for both (8 accumulators).
[[gnu::always_inline]] inline void DotRow2(const float* __restrict row,
                                           const float* __restrict qa,
                                           const float* __restrict qb, int d, float* out) {
  V8 a0{}, a1{}, a2{}, a3{}, b0{}, b1{}, b2{}, b3{};
  int i = 0;
  for (; i + kLanes <= d; i += kLanes) {
    V8 r0, r1, r2, r3, q0, q1, q2, q3;
    std::memcpy(&r0, row + i, sizeof(V8));
    std::memcpy(&r1, row + i + 8, sizeof(V8));
    std::memcpy(&r2, row + i + 16, sizeof(V8));
    std::memcpy(&r3, row + i + 24, sizeof(V8));
    std::memcpy(&q0, qa + i, sizeof(V8));
    std::memcpy(&q1, qa + i + 8, sizeof(V8));
    std::memcpy(&q2, qa + i + 16, sizeof(V8));
    std::memcpy(&q3, qa + i + 24, sizeof(V8));
    a0 += r0 * q0;
    a1 += r1 * q1;
    a2 += r2 * q2;
    a3 += r3 * q3;
    std::memcpy(&q0, qb + i, sizeof(V8));
    std::memcpy(&q1, qb + i + 8, sizeof(V8));
    std::memcpy(&q2, qb + i + 16, sizeof(V8));
    std::memcpy(&q3, qb + i + 24, sizeof(V8));
    b0 += r0 * q0;
    b1 += r1 * q1;
    b2 += r2 * q2;
    b3 += r3 * q3;
  }
  float lanes[kLanes];
  std::memcpy(lanes, &a0, sizeof(V8));
  std::memcpy(lanes + 8, &a1, sizeof(V8));
  std::memcpy(lanes + 16, &a2, sizeof(V8));
  std::memcpy(lanes + 24, &a3, sizeof(V8));
  out[0] = FinishLanes(lanes, row, qa, i, d);
  std::memcpy(lanes, &b0, sizeof(V8));
  std::memcpy(lanes + 8, &b1, sizeof(V8));
  std::memcpy(lanes + 16, &b2, sizeof(V8));
  std::memcpy(lanes + 24, &b3, sizeof(V8));
  out[1] = FinishLanes(lanes, row, qb, i, d);
}

// Scores m rows against nq queries into out (m × nq). Rows are keys + r·d where r is
// idx[t], or base + t when idx is null (a dense block). Rows go in tiles of kTileRows: each
// pair of queries (8 KB at D = 1024, L1-resident) runs over the tile while the tile's rows
// stay in L1/L2, so a batch reads every row from memory once. Pairs, not quads: two
// queries × four chains already use 8 of the 16 vector registers.
#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && \
    !defined(TRACEFLOW_NO_MULTIVERSION)
#define TF_GATE_WIDE 1
// AVX-512 without FMA (this file is built with -ffp-contract=off, so no multiply-add is
// ever fused): the same per-lane arithmetic as DotRow1, with the 32 lanes of a (row,
// query) pair in two 16-lane registers instead of four 8-lane ones, and 4 rows × 2 queries
// per tile (16 of the 32 registers): every chunk of a row is loaded once for both queries
// and every chunk of a query once for the 4 rows. Scores are bitwise those of DotRow1.
typedef float V16w __attribute__((vector_size(64)));

#define TF_GATE_WIDE_TARGET __attribute__((target("avx512f,avx512vl,avx512dq,avx512bw")))

// pf (or null): the next tile's rows, prefetched in the iterations ≡ phase (mod period),
// so that the query pairs of a tile spread the next tile's loads over its whole compute
// (as the blocked screen does, gate_screen.cc).
template <int R>
TF_GATE_WIDE_TARGET [[gnu::always_inline]] inline void DotTileWide(const float* const* rows,
                                                                   const float* qa,
                                                                   const float* qb,
                                                                   const float* const* pf,
                                                                   int phase, int period,
                                                                   int d, float* out) {
  V16w lo[R][2];
  V16w hi[R][2];
  for (int r = 0; r < R; ++r) {
    for (int j = 0; j < 2; ++j) {
      lo[r][j] = V16w{};
      hi[r][j] = V16w{};
    }
  }
  const float* qs[2] = {qa, qb};
  int i = 0;
  int line = pf == nullptr ? -1 : (period - phase) % period;
  for (; i + kLanes <= d; i += kLanes) {
    if (line == 0) {
      for (int r = 0; r < R; ++r) {
        __builtin_prefetch(pf[r] + i);
        __builtin_prefetch(pf[r] + i + 16);
      }
    }
    if (line >= 0 && ++line == period) line = 0;
    V16w r0[R];
    V16w r1[R];
    for (int r = 0; r < R; ++r) {
      std::memcpy(&r0[r], rows[r] + i, sizeof(V16w));
      std::memcpy(&r1[r], rows[r] + i + 16, sizeof(V16w));
    }
    for (int j = 0; j < 2; ++j) {
      V16w q0;
      V16w q1;
      std::memcpy(&q0, qs[j] + i, sizeof(V16w));
      std::memcpy(&q1, qs[j] + i + 16, sizeof(V16w));
      for (int r = 0; r < R; ++r) {
        lo[r][j] += r0[r] * q0;
        hi[r][j] += r1[r] * q1;
      }
    }
  }
  for (int r = 0; r < R; ++r) {
    for (int j = 0; j < 2; ++j) {
      float lanes[kLanes];
      std::memcpy(lanes, &lo[r][j], sizeof(V16w));
      std::memcpy(lanes + 16, &hi[r][j], sizeof(V16w));
      out[r * 2 + j] = FinishLanes(lanes, rows[r], qs[j], i, d);
    }
  }
}

TF_GATE_WIDE_TARGET void ScoreBlockWide(const float* keys, int d, const std::int32_t* idx,
                                        std::int64_t base, int m, const float* const* q,
                                        int nq, float* out) {
  constexpr int kR = 4;
  const float* rows[kR];
  const float* next[kR];
  float part[kR * 2];
  auto row_ptrs = [&](int t0, const float** p) {
    const int tr = std::min(kR, m - t0);
    for (int r = 0; r < kR; ++r) {
      const int t = t0 + std::min(r, tr - 1);
      const std::int64_t row = idx != nullptr ? base + idx[t] : base + t;
      p[r] = keys + row * d;
    }
  };
  if (m > 0) row_ptrs(0, next);
  const int pairs = nq / 2;
  for (int t0 = 0; t0 < m; t0 += kR) {
    const int tr = std::min(kR, m - t0);
    for (int r = 0; r < kR; ++r) rows[r] = next[r];
    const bool has_next = t0 + kR < m;
    if (has_next) row_ptrs(t0 + kR, next);
    int j = 0;
    for (; j + 2 <= nq; j += 2) {
      DotTileWide<kR>(rows, q[j], q[j + 1], has_next ? next : nullptr, j / 2, pairs, d, part);
      for (int r = 0; r < tr; ++r) {
        out[static_cast<std::ptrdiff_t>(t0 + r) * nq + j] = part[r * 2];
        out[static_cast<std::ptrdiff_t>(t0 + r) * nq + j + 1] = part[r * 2 + 1];
      }
    }
    for (; j < nq; ++j) {
      for (int r = 0; r < tr; ++r) {
        out[static_cast<std::ptrdiff_t>(t0 + r) * nq + j] = DotRow1(rows[r], q[j], d);
      }
    }
  }
}

bool CpuHasWide() {
  static const bool has = [] {
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
           __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512bw");
  }();
  return has;
}
#endif

TF_GATE_MULTIVERSION
void ScoreBlockNarrow(const float* keys, int d, const std::int32_t* idx, std::int64_t base,
                      int m, const float* const* q, int nq, float* out) {
  constexpr int kTileRows = 16;
  for (int t0 = 0; t0 < m; t0 += kTileRows) {
    const int t1 = std::min(m, t0 + kTileRows);
    auto row_of = [&](int t) {
      const std::int64_t r = idx != nullptr ? base + idx[t] : base + t;
      return keys + r * d;
    };
    int j = 0;
    for (; j + 2 <= nq; j += 2) {
      for (int t = t0; t < t1; ++t) {
        DotRow2(row_of(t), q[j], q[j + 1], d, out + static_cast<std::ptrdiff_t>(t) * nq + j);
      }
    }
    for (; j < nq; ++j) {
      for (int t = t0; t < t1; ++t) {
        out[static_cast<std::ptrdiff_t>(t) * nq + j] = DotRow1(row_of(t), q[j], d);
      }
    }
  }
}

}  // namespace

// Batches of two or more queries take the AVX-512 tiles where the CPU has them (and the
// blocked kernel is selected: the legacy one keeps the narrow kernel, for the bench).
void ScoreBlock(const float* keys, int d, const std::int32_t* idx, std::int64_t base, int m,
                const float* const* q, int nq, float* out, bool wide) {
#if defined(TF_GATE_WIDE)
  if (wide && nq >= 2 && CpuHasWide()) {
    ScoreBlockWide(keys, d, idx, base, m, q, nq, out);
    return;
  }
#else
  (void)wide;
#endif
  ScoreBlockNarrow(keys, d, idx, base, m, q, nq, out);
}

// One row against one query, exact (DotRow1 in its own clone).
TF_GATE_MULTIVERSION
float ScoreRow(const float* row, const float* q, int d) { return DotRow1(row, q, d); }

}  // namespace traceflow::bank::exact
