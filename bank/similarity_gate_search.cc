// SimilarityGate: the search (SearchSuccess, SearchFailure and their batched forms). The
// gate's rows and screen copies are kept by similarity_gate.cc; the exact float32 kernel is
// gate_exact.cc, the bf16 and int8 screen kernels gate_screen*.cc.
#include "bank/similarity_gate.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <iterator>
#include <limits>
#include <string>

#include "bank/gate_exact.h"
#include "bank/gate_screen.h"

// The scan: rows are taken kBlockRows at a time; a cheap metadata pass lists the block's
// candidate rows (the filter is checked before any key is read, so filtered rows cost no
// key bandwidth), their scores go into an on-stack buffer, and a selection pass over that
// buffer feeds one bounded top-K per query. Only a score that beats the current K-th entry
// touches the top-K, so the selection is a compare per row once the top-K is full.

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
          exact::ScoreBlock(keys + b0 * dim, dim, dense ? nullptr : idx, 0, m, qp, gn, scores, !legacy);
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
          const float sim = exact::ScoreRow(keys + c.row * dim, qp[j], dim);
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
          const float sim = exact::ScoreRow(keys + r * dim, qp[j], dim);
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
