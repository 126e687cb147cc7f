#include "bank/similarity_gate.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <string>

#include "bank/gate_screen.h"
#include "common/finite.h"

// The scan: rows are taken kBlockRows at a time; a cheap metadata pass lists the block's
// candidate rows (the filter is checked before any key is read, so filtered rows cost no
// key bandwidth), their scores go into an on-stack buffer, and a selection pass over that
// buffer feeds one bounded top-K per query. Only a score that beats the current K-th entry
// touches the top-K, so the selection is a compare per row once the top-K is full.

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && \
    !defined(TRACEFLOW_NO_MULTIVERSION)
// AVX2 clone chosen at load time on CPUs that have it; SSE2 baseline elsewhere. No FMA in
// either, so both clones produce bitwise identical scores.
#define TF_GATE_MULTIVERSION __attribute__((target_clones("avx2", "default")))
#else
#define TF_GATE_MULTIVERSION
#endif

namespace traceflow::bank {
namespace {

// One candidate in selection order.
struct Cand {
  float sim;
  std::int32_t step;
  std::int64_t trace;
  std::int64_t row;
  float progress;
};

// The total order of results: higher similarity, lower trace id, lower step, lower row.
inline bool Better(const Cand& a, const Cand& b) {
  if (a.sim != b.sim) return a.sim > b.sim;
  if (a.trace != b.trace) return a.trace < b.trace;
  if (a.step != b.step) return a.step < b.step;
  return a.row < b.row;
}

// The best k candidates seen so far, sorted best first. In per-trace mode at most one entry
// per trace is kept (the trace's best), which is the success rule.
class TopK {
 public:
  void Reset(std::int32_t k, bool per_trace) {
    k_ = static_cast<std::size_t>(k);
    per_trace_ = per_trace;
    e_.clear();
    if (e_.capacity() < k_) e_.reserve(k_);
  }
  bool full() const { return e_.size() == k_; }
  // False when a candidate with this score cannot enter (cheap pre-check).
  bool MayEnter(float sim) const { return e_.size() < k_ || sim >= e_.back().sim; }

  void Offer(const Cand& c) {
    const bool full = e_.size() == k_;
    if (full && !Better(c, e_.back())) return;
    std::size_t pos = e_.size();  // slot c goes into before re-sorting
    if (per_trace_) {
      for (std::size_t i = 0; i < e_.size(); ++i) {
        if (e_[i].trace == c.trace) {
          if (!Better(c, e_[i])) return;
          pos = i;  // replace the trace's entry in place, then move it up
          break;
        }
      }
    }
    if (pos == e_.size()) {
      if (full) {
        pos = e_.size() - 1;  // evict the worst
      } else {
        e_.push_back(c);
      }
    }
    e_[pos] = c;
    while (pos > 0 && Better(c, e_[pos - 1])) {
      e_[pos] = e_[pos - 1];
      --pos;
    }
    e_[pos] = c;
  }

  const std::vector<Cand>& entries() const { return e_; }

 private:
  std::size_t k_ = 0;
  bool per_trace_ = false;
  std::vector<Cand> e_;
};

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

// One row against one query, exact: the score every result carries (bitwise equal to the
// score ScoreBlock gives the same pair). Used to confirm the rows the screen lets through.
TF_GATE_MULTIVERSION
float ExactScore(const float* row, const float* q, int d) { return DotRow1(row, q, d); }

typedef float F4 __attribute__((vector_size(16)));
typedef std::int32_t I4 __attribute__((vector_size(16)));

// Blocked screen: whether any query j of a row (screened scores sc[j], bound factors qb[j]
// and qb8[j], running lower bounds low[j], over `cols` columns, a multiple of 4; unused
// columns have qb = qb8 = 0 and low = +inf) has its ceiling
// sc[j] + qb[j]·norm + qb8[j]·residue + slack at or above low[j] (qb8 and residue are 0 for
// the bf16 screen). Most rows of a scan fail this for every query, so they cost one vector
// pass and no per-query work.
inline bool AnyCeilingReaches(const float* sc, const float* qb, const float* qb8, const float* low,
                              float norm, float residue, float slack, int cols) {
  I4 ge{};
  for (int c = 0; c < cols; c += 4) {
    F4 s, q, q8, l;
    std::memcpy(&s, sc + c, sizeof s);
    std::memcpy(&q, qb + c, sizeof q);
    std::memcpy(&q8, qb8 + c, sizeof q8);
    std::memcpy(&l, low + c, sizeof l);
    ge |= (s + (q * norm + q8 * residue + slack)) >= l;
  }
  return (ge[0] | ge[1] | ge[2] | ge[3]) != 0;
}

Status CheckVector(const float* x, std::int32_t d, const std::string& what) {
  TF_RETURN_IF_ERROR(CheckFinite(x, static_cast<std::size_t>(d), what));
  double sq = 0.0;
  for (std::int32_t i = 0; i < d; ++i) sq += static_cast<double>(x[i]) * x[i];
  if (sq > kMaxSquaredNorm) {
    return Status::InvalidArgument(what + " has squared norm " + std::to_string(sq) +
                                   " above the gate's bound (keys and queries are unit vectors)");
  }
  return Status::Ok();
}

bool SortedContains(const std::vector<std::int64_t>& v, std::int64_t x) {
  return std::binary_search(v.begin(), v.end(), x);
}

void SortedCopy(std::span<const std::int64_t> in, std::vector<std::int64_t>* out) {
  out->assign(in.begin(), in.end());
  std::sort(out->begin(), out->end());
  out->erase(std::unique(out->begin(), out->end()), out->end());
}

}  // namespace

struct GateScratch::Impl {
  std::vector<std::int64_t> tasks;
  std::vector<std::int64_t> excluded;
  std::vector<TopK> tops;
  // Screened searches: the candidates of the current group of queries, in scan order.
  std::vector<std::int64_t> cand_rows;
  std::vector<std::uint32_t> cand_masks;
  std::vector<float> cand_scores;  // candidates × group size, screened
  TopK floor_top;                  // K-th best lower bound, per query in turn
  // Blocked kernel: the group's queries as the kernel takes them (bf16 copies for the bf16
  // dot, SplitPairs for the portable kernels); per query the
  // top-K of the floors seen so far, its K-th (the running lower bound) and the rows kept
  // for exact rescoring with their screened ceilings.
  struct Kept {
    std::int64_t row;
    float ceiling;
  };
  std::vector<std::uint16_t> q16;
  std::vector<float> qsplit;
  std::vector<std::uint8_t> q8;  // int8 screen: the group's quantized queries
  std::vector<TopK> floor_tops;
  std::vector<std::vector<Kept>> kept;
};

GateScratch::GateScratch() : impl_(std::make_unique<Impl>()) {}
GateScratch::~GateScratch() = default;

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

Result<std::vector<GateHit>> SimilarityGate::SearchSuccess(const float* z, std::int32_t dim,
                                                           std::int32_t k,
                                                           const GateFilter& filter,
                                                           GateScratch* scratch) const {
  TF_ASSIGN_OR_RETURN(auto all, Search(Outcome::kSuccess, z, 1, dim, k, filter, {}, scratch));
  return std::move(all[0]);
}

Result<std::vector<GateHit>> SimilarityGate::SearchFailure(
    const float* z, std::int32_t dim, std::int32_t k, const GateFilter& filter,
    const std::optional<ProgressBand>& band, GateScratch* scratch) const {
  TF_ASSIGN_OR_RETURN(auto all, Search(Outcome::kFailure, z, 1, dim, k, filter,
                                       std::span<const std::optional<ProgressBand>>(&band, 1),
                                       scratch));
  return std::move(all[0]);
}

Result<std::vector<std::vector<GateHit>>> SimilarityGate::SearchSuccessBatch(
    const float* z, std::int32_t nq, std::int32_t dim, std::int32_t k, const GateFilter& filter,
    GateScratch* scratch) const {
  return Search(Outcome::kSuccess, z, nq, dim, k, filter, {}, scratch);
}

Result<std::vector<std::vector<GateHit>>> SimilarityGate::SearchFailureBatch(
    const float* z, std::int32_t nq, std::int32_t dim, std::int32_t k, const GateFilter& filter,
    std::span<const std::optional<ProgressBand>> bands, GateScratch* scratch) const {
  return Search(Outcome::kFailure, z, nq, dim, k, filter, bands, scratch);
}

Result<std::vector<std::vector<GateHit>>> SimilarityGate::Search(
    Outcome outcome, const float* z, std::int32_t nq, std::int32_t dim, std::int32_t k,
    const GateFilter& filter, std::span<const std::optional<ProgressBand>> bands,
    GateScratch* scratch) const {
  // ---- validation: nothing is scanned unless every input is sound
  if (key_dim_ <= 0) return Status::InvalidArgument("gate has a non-positive key_dim");
  if (dim != key_dim_) {
    return Status::InvalidArgument("query dim " + std::to_string(dim) + " != key_dim " +
                                   std::to_string(key_dim_));
  }
  if (nq < 0) return Status::InvalidArgument("negative query count");
  if (k < 0) return Status::InvalidArgument("negative k " + std::to_string(k));
  if (nq > 0 && z == nullptr) return Status::InvalidArgument("null query");
  if (!bands.empty() && bands.size() != static_cast<std::size_t>(nq)) {
    return Status::InvalidArgument("bands must be empty or one per query");
  }
  for (std::int32_t q = 0; q < nq; ++q) {
    TF_RETURN_IF_ERROR(CheckVector(z + static_cast<std::ptrdiff_t>(q) * dim, dim,
                                   nq == 1 ? "query" : "query " + std::to_string(q)));
  }
  bool any_band = false;
  for (const auto& b : bands) {
    if (!b) continue;
    if (!std::isfinite(b->centre) || !std::isfinite(b->band) || b->band < 0.0f) {
      return Status::InvalidArgument("progress band needs a finite centre and a finite band >= 0");
    }
    any_band = true;
  }

  std::vector<std::vector<GateHit>> results(static_cast<std::size_t>(nq));
  const Part& p = part(outcome);
  const std::int64_t n = static_cast<std::int64_t>(p.refs.size());
  if (nq == 0 || k == 0 || n == 0) return results;

  thread_local GateScratch tls_scratch;
  GateScratch::Impl& s = scratch != nullptr ? *scratch->impl_ : *tls_scratch.impl_;
  SortedCopy(filter.task_ids, &s.tasks);
  SortedCopy(filter.exclude_trace_ids, &s.excluded);
  const bool by_task = !s.tasks.empty();
  const bool by_trace = !s.excluded.empty();
  const bool by_round = filter.as_of_round < p.max_round;
  const bool per_trace = outcome == Outcome::kSuccess;
  // A dense pass (no metadata checks) when no filter can drop a row.
  const bool dense = !by_task && !by_trace && !by_round && !any_band;

  const float* keys = p.keys.data();
  const AnchorRef* refs = p.refs.data();
  const bool legacy = kernel_ == GateKernel::kLegacy;
  // Screened when the copy is there and the bound is finite (it is for any real dim; both
  // kernels' bounds are finite for the same dims).
  // The legacy kernel reads only the bf16 copy: on an int8 gate it runs unscreened.
  const bool screened =
      screening_ && p.screen_rows == n && std::isfinite(ScreenErrorFactor(dim)) && !(legacy && int8_screen());
  const bool int8 = screened && !legacy && int8_screen();
  const int stride8 = screen::Int8Stride(dim);
  const float* norms = p.norms.data();
  const float* residues8 = p.residues8.data();
  if (s.tops.size() < static_cast<std::size_t>(kBatchGroup)) s.tops.resize(kBatchGroup);
  if (screened && !legacy) {
    if (s.floor_tops.size() < static_cast<std::size_t>(kBatchGroup)) s.floor_tops.resize(kBatchGroup);
    if (s.kept.size() < static_cast<std::size_t>(kBatchGroup)) s.kept.resize(kBatchGroup);
  }
  const int q16_stride = screen::Bf16QueryStride(dim);

  alignas(64) float scores[kBlockRows * kBatchGroup];
  // The blocked kernel writes kBatchGroup columns per row, of which the unused stay 0.
  if (screened && !legacy) std::fill(std::begin(scores), std::end(scores), 0.0f);
  static_assert(kBatchGroup % 4 == 0, "AnyCeilingReaches takes 4 columns at a time");
  std::int32_t idx[kBlockRows];
  std::uint32_t qmask[kBlockRows];
  static_assert(kBatchGroup <= 32, "qmask holds one bit per query of a group");

  for (std::int32_t g0 = 0; g0 < nq; g0 += kBatchGroup) {
    const int gn = std::min<std::int32_t>(kBatchGroup, nq - g0);
    // The blocked screen's kernel for this CPU, override and group size; the bf16 dot
    // kernel rounds the queries too, so its bound is the wider one.
    // The int8 screen has its own kernel and a per-query bound in two terms (qb_cols on the
    // row's norm, qb8_cols on its quantization residue).
    const screen::BlockedKernel bk =
        screened && !legacy && !int8 ? screen::ActiveBlockedKernel(gn) : screen::BlockedKernel{};
    const screen::Int8Kernel ik = int8 ? screen::ActiveInt8Kernel() : screen::Int8Kernel{};
    const bool bf16_dot = bk.bf16_queries;
    const float screen_factor = bf16_dot ? ScreenErrorFactorBf16Dot(dim) : ScreenErrorFactor(dim);
    const float screen_slack = bf16_dot ? ScreenAbsSlackBf16Dot(dim) : kScreenAbsSlack;
    const float* qp[kBatchGroup];
    float centre[kBatchGroup];
    float halfw[kBatchGroup];
    bool banded[kBatchGroup];
    float qbound[kBatchGroup];
    // Blocked: running lower bound of query j's K-th score, and qbound padded for the
    // kBatchGroup columns (unused columns can never pass).
    alignas(16) float low_bound[kBatchGroup];
    alignas(16) float qb_cols[kBatchGroup];
    alignas(16) float qb8_cols[kBatchGroup];
    const std::uint16_t* q16p[kBatchGroup];
    const float* qsplitp[kBatchGroup];
    const std::uint8_t* q8p[kBatchGroup];
    float q8scale[kBatchGroup];
    if (int8) {
      s.q8.resize(static_cast<std::size_t>(gn) * static_cast<std::size_t>(stride8));
    } else if (bf16_dot && screened) {
      s.q16.assign(static_cast<std::size_t>(gn) * static_cast<std::size_t>(q16_stride), 0);
    } else if (screened && !legacy) {
      s.qsplit.resize(static_cast<std::size_t>(gn) * static_cast<std::size_t>(dim));
    }
    for (int j = 0; j < gn; ++j) {
      qp[j] = z + static_cast<std::ptrdiff_t>(g0 + j) * dim;
      const std::optional<ProgressBand>* b = bands.empty() ? nullptr : &bands[g0 + j];
      banded[j] = b != nullptr && b->has_value();
      centre[j] = banded[j] ? (*b)->centre : 0.0f;
      halfw[j] = banded[j] ? (*b)->band : 0.0f;
      s.tops[j].Reset(k, per_trace);
      // bound of query j's screened scores = qbound[j]·‖k_row‖ (+ slack)
      qbound[j] = screened ? screen_factor * screen::NormUp(qp[j], dim) : 0.0f;
      low_bound[j] = -std::numeric_limits<float>::infinity();
      qb_cols[j] = qbound[j];
      qb8_cols[j] = 0.0f;
      q16p[j] = nullptr;
      qsplitp[j] = nullptr;
      q8p[j] = nullptr;
      q8scale[j] = 0.0f;
      if (screened && !legacy) {
        s.floor_tops[j].Reset(k, per_trace);
        s.kept[j].clear();
        if (int8) {
          std::uint8_t* u = s.q8.data() + static_cast<std::ptrdiff_t>(j) * stride8;
          const screen::Int8Query iq = screen::ToInt8Query(qp[j], dim, u);
          q8p[j] = u;
          const Int8Bound ib =
              Int8ScreenBound(dim, screen::NormUp(qp[j], dim), iq.scale, iq.qnorm, iq.residue);
          q8scale[j] = iq.scale;
          qb_cols[j] = ib.a;
          qb8_cols[j] = ib.b;
        } else if (bf16_dot) {
          std::uint16_t* h = s.q16.data() + static_cast<std::ptrdiff_t>(j) * q16_stride;
          screen::ToBf16Row(qp[j], static_cast<std::size_t>(dim), h);
          q16p[j] = h;
        } else {
          float* f = s.qsplit.data() + static_cast<std::ptrdiff_t>(j) * dim;
          screen::SplitPairs(qp[j], dim, f);
          qsplitp[j] = f;
        }
      }
    }
    for (int j = gn; j < kBatchGroup; ++j) {
      low_bound[j] = std::numeric_limits<float>::infinity();
      qb_cols[j] = 0.0f;
      qb8_cols[j] = 0.0f;
    }
    const screen::BlockQueries bq{qp, qsplitp, q16p, gn, kBatchGroup};
    const screen::Int8Queries iq8{q8p, q8scale, gn, kBatchGroup};
    const int check_cols = (gn + 3) / 4 * 4;
    const std::uint32_t all_mask = gn == 32 ? ~0u : ((1u << gn) - 1u);

    // Per-trace verdict cache: rows of a trace are contiguous in practice, so the task and
    // exclusion lookups run once per trace, not once per row.
    std::int64_t last_trace = 0;
    std::int64_t last_task = 0;
    bool last_valid = false;
    bool last_ok = false;
    if (screened && legacy) {
      s.cand_rows.clear();
      s.cand_masks.clear();
      s.cand_scores.clear();
    }

    // What the scan reads: the rows in order (one segment), or with the bucketed screen
    // the buckets that meet the union of the group's bands (every bucket if a query has
    // none), each a segment whose position t is gate row rows[t].
    struct Segment {
      const std::uint16_t* keys16;  // the segment's bf16 rows (bf16 screen), else null
      const std::int64_t* rows;     // gate row of each position; null = position is the row
      std::int64_t n;
      // int8 screen: rows, scales and sums by position
      const std::int8_t* keys8 = nullptr;
      const float* scales8 = nullptr;
      const std::int32_t* sums8 = nullptr;
    };
    Segment segs[kProgressBuckets];
    int nseg = 0;
    if (screened && p.bucketed) {
      int lo = 0;
      int hi = kProgressBuckets - 1;
      bool all_banded = true;
      float band_lo = std::numeric_limits<float>::infinity();
      float band_hi = -std::numeric_limits<float>::infinity();
      for (int j = 0; j < gn; ++j) {
        all_banded = all_banded && banded[j];
        band_lo = std::min(band_lo, centre[j] - halfw[j]);
        band_hi = std::max(band_hi, centre[j] + halfw[j]);
      }
      if (all_banded) {
        // One bucket more on each side: the band's ends are rounded floats, and a row whose
        // progress passes the exact check could lie just across a bucket edge from them.
        lo = std::max(0, BucketOf(band_lo) - 1);
        hi = std::min(kProgressBuckets - 1, BucketOf(band_hi) + 1);
      }
      for (int b = lo; b <= hi; ++b) {
        const Part::Bucket& bk_rows = p.buckets[static_cast<std::size_t>(b)];
        if (bk_rows.rows.empty()) continue;
        segs[nseg++] = Segment{
            bk_rows.keys16.data(), bk_rows.rows.data(),    static_cast<std::int64_t>(bk_rows.rows.size()),
            bk_rows.keys8.data(),  bk_rows.scales8.data(), bk_rows.sums8.data()};
      }
    } else {
      segs[nseg++] = Segment{
          screened ? p.keys16.data() : nullptr, nullptr, n, p.keys8.data(), p.scales8.data(), p.sums8.data()};
    }

    for (int sg = 0; sg < nseg; ++sg) {
      const Segment& seg = segs[sg];
      const std::uint16_t* keys16 = seg.keys16;
      auto row_at = [&seg](std::int64_t pos) { return seg.rows != nullptr ? seg.rows[pos] : pos; };
      for (std::int64_t b0 = 0; b0 < seg.n; b0 += kBlockRows) {
        const int bn = static_cast<int>(std::min<std::int64_t>(kBlockRows, seg.n - b0));
        int m = 0;
        if (dense) {
          m = bn;
        } else {
          for (int t = 0; t < bn; ++t) {
            const AnchorRef& a = refs[row_at(b0 + t)];
            if (a.round > filter.as_of_round) continue;
            if (by_task || by_trace) {
              if (!last_valid || a.trace_id != last_trace || a.task_id != last_task) {
                last_ok = (!by_task || SortedContains(s.tasks, a.task_id)) &&
                          (!by_trace || !SortedContains(s.excluded, a.trace_id));
                last_trace = a.trace_id;
                last_task = a.task_id;
                last_valid = true;
              }
              if (!last_ok) continue;
            }
            std::uint32_t mask = all_mask;
            if (any_band) {
              for (int j = 0; j < gn; ++j) {
                if (banded[j] && !(std::fabs(a.progress - centre[j]) <= halfw[j])) {
                  mask &= ~(1u << j);
                }
              }
              if (mask == 0) continue;
            }
            idx[m] = t;
            qmask[m] = mask;
            ++m;
          }
          if (m == 0) continue;
        }
        if (!screened) {
          ScoreBlock(keys + b0 * dim, dim, dense ? nullptr : idx, 0, m, qp, gn, scores, !legacy);
          for (int j = 0; j < gn; ++j) {
            TopK& top = s.tops[j];
            const std::uint32_t bit = 1u << j;
            for (int t = 0; t < m; ++t) {
              const float sim = scores[t * gn + j];
              if (!top.MayEnter(sim)) continue;
              if (!dense && (qmask[t] & bit) == 0) continue;
              const std::int64_t r = row_at(b0 + (dense ? t : idx[t]));
              const AnchorRef& a = refs[r];
              top.Offer(Cand{sim, a.step, a.trace_id, r, a.progress});
            }
          }
          continue;
        }
        if (!legacy) {
          // Blocked: the block's screened scores for all the group's queries in one pass over
          // its rows, then per query: a row whose ceiling (screened + bound) is below the
          // running lower bound cannot enter the top-K and is dropped; any other row offers
          // its floor (screened − bound) to the floors' top-K, whose K-th is that lower bound
          // (K rows, or K traces for success, score at least their floors, so the final K-th
          // is at least it, and it only rises), and is kept for the exact pass.
          if (int8) {
            ik.block(seg.keys8 + b0 * stride8, dim, seg.scales8 + b0, seg.sums8 + b0, dense ? nullptr : idx,
                     m, iq8, scores);
          } else {
            bk.block(keys16 + b0 * dim, dim, dense ? nullptr : idx, m, bq, scores);
          }
          for (int t = 0; t < m; ++t) {
            const std::int64_t r = row_at(b0 + (dense ? t : idx[t]));
            const float* sc = scores + static_cast<std::ptrdiff_t>(t) * kBatchGroup;
            const float norm = norms[r];
            const float residue = int8 ? residues8[r] : 0.0f;
            if (!AnyCeilingReaches(sc, qb_cols, qb8_cols, low_bound, norm, residue, screen_slack,
                                   check_cols)) {
              continue;
            }
            const std::uint32_t mask = dense ? all_mask : qmask[t];
            for (int j = 0; j < gn; ++j) {
              if ((mask & (1u << j)) == 0) continue;
              const float bound = qb_cols[j] * norm + qb8_cols[j] * residue + screen_slack;
              const float ceiling = sc[j] + bound;
              if (ceiling < low_bound[j]) continue;
              const float floor = sc[j] - bound;
              TopK& floors = s.floor_tops[j];
              if (floors.MayEnter(floor)) {
                const AnchorRef& a = refs[r];
                floors.Offer(Cand{floor, a.step, a.trace_id, r, a.progress});
                if (floors.full()) low_bound[j] = floors.entries().back().sim;
              }
              s.kept[j].push_back({r, ceiling});
            }
          }
          continue;
        }
        // Screened, pass 1: screened scores of every candidate (half the bytes of the keys).
        screen::ScreenBlock(keys16 + b0 * dim, dim, dense ? nullptr : idx, m, qp, gn, scores);
        for (int t = 0; t < m; ++t) {
          s.cand_rows.push_back(row_at(b0 + (dense ? t : idx[t])));
          s.cand_masks.push_back(dense ? all_mask : qmask[t]);
        }
        s.cand_scores.insert(s.cand_scores.end(), scores, scores + static_cast<std::ptrdiff_t>(m) * gn);
      }
    }  // segments

    if (screened && !legacy) {
      // Blocked, exact pass: the kept rows whose ceiling reaches the final lower bound, best
      // ceiling first, so that once the top-K is full the first ceiling below its K-th
      // ends the pass (every later one is lower). The result does not depend on the order
      // of offers (the order of results is total), so it equals the unscreened scan's.
      for (int j = 0; j < gn; ++j) {
        std::vector<GateScratch::Impl::Kept>& kept = s.kept[j];
        const float low = low_bound[j];
        kept.erase(std::remove_if(kept.begin(), kept.end(),
                                  [low](const GateScratch::Impl::Kept& c) { return c.ceiling < low; }),
                   kept.end());
        std::sort(kept.begin(), kept.end(),
                  [](const GateScratch::Impl::Kept& a, const GateScratch::Impl::Kept& b) {
                    return a.ceiling > b.ceiling;
                  });
        TopK& top = s.tops[j];
        for (const GateScratch::Impl::Kept& c : kept) {
          if (!top.MayEnter(c.ceiling)) break;
          const float sim = ExactScore(keys + c.row * dim, qp[j], dim);
          const AnchorRef& a = refs[c.row];
          top.Offer(Cand{sim, a.step, a.trace_id, c.row, a.progress});
        }
      }
    }
    if (screened && legacy) {
      // Pass 2: a lower bound of each query's final K-th score, from the screened scores
      // minus their bounds (every row's exact score is at least that, so the K-th best of
      // these floors, per trace for success, is at most the final K-th). Pass 3: only rows
      // whose screened score plus bound reaches it, and can still enter the top-K as it
      // fills, are scored exactly; no other row could be in the result.
      const std::size_t nc = s.cand_rows.size();
      for (int j = 0; j < gn; ++j) {
        const std::uint32_t bit = 1u << j;
        TopK& floors = s.floor_top;
        floors.Reset(k, per_trace);
        for (std::size_t c = 0; c < nc; ++c) {
          if ((s.cand_masks[c] & bit) == 0) continue;
          const std::int64_t r = s.cand_rows[c];
          const float floor = s.cand_scores[c * gn + j] - (qbound[j] * norms[r] + kScreenAbsSlack);
          if (!floors.MayEnter(floor)) continue;
          const AnchorRef& a = refs[r];
          floors.Offer(Cand{floor, a.step, a.trace_id, r, a.progress});
        }
        const float lower = floors.entries().size() == static_cast<std::size_t>(k)
                                ? floors.entries().back().sim
                                : -std::numeric_limits<float>::infinity();
        TopK& top = s.tops[j];
        for (std::size_t c = 0; c < nc; ++c) {
          if ((s.cand_masks[c] & bit) == 0) continue;
          const std::int64_t r = s.cand_rows[c];
          const float ceiling = s.cand_scores[c * gn + j] + (qbound[j] * norms[r] + kScreenAbsSlack);
          if (ceiling < lower || !top.MayEnter(ceiling)) continue;
          const float sim = ExactScore(keys + r * dim, qp[j], dim);
          const AnchorRef& a = refs[r];
          top.Offer(Cand{sim, a.step, a.trace_id, r, a.progress});
        }
      }
    }

    for (int j = 0; j < gn; ++j) {
      std::vector<GateHit>& out = results[static_cast<std::size_t>(g0 + j)];
      const auto& e = s.tops[j].entries();
      out.reserve(e.size());
      for (const Cand& c : e) out.push_back(GateHit{c.trace, c.step, c.sim, c.progress, c.row});
    }
  }
  return results;
}

}  // namespace traceflow::bank
