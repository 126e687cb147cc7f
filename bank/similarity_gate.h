// SimilarityGate: exact retrieval over the anchors of the visible rounds (paper Sec. 3.3,
// SPEC §4). Anchors live in one contiguous row-major n×D float32 matrix per outcome; a
// query scores every candidate row by dot product in one blocked pass and selects
//   success: per trace its best anchor, then the K+ traces with the highest best score;
//   failure: the K− highest anchors overall (several may share a trace).
// Results equal a brute-force scan exactly, with the total order
//   higher similarity, then lower trace id, then lower step, then lower row index.
//
// Screening (on by default): beside the float32 matrix the gate keeps a bfloat16 copy of
// every key. A search first scores a block of rows from the copy (half the bytes), and
// computes the exact float32 score only of rows whose screened score, plus a proven bound
// on its error, can still enter the query's top-K. The bound covers the bf16 rounding of
// the key and the float rounding of both dot products, so a skipped row could never have
// entered: results stay bitwise equal to the unscreened scan (docs/bank.md derives it).
// Cost: 2 bytes per key value more memory; in the worst case (every score within the
// bound of the K-th) a row is read twice, 1.5x the bytes of the unscreened scan. Where the
// CPU has AVX512_VNNI the copy is int8 instead (ScreenFormat, below): 1 byte per value,
// a wider bound from each row's and query's quantization residue, the same results.
//
// Batched scans (GateKernel::kBlocked, the default): the screen of a group of up to
// kBatchGroup queries runs like a small GEMM over the bf16 keys (gate_screen.h, "blocked
// screen"): every row is read once for the group, with AVX512_BF16 dot instructions where
// the CPU has them (the query then rounded to bf16 too, under a wider proven bound) and
// portable clones elsewhere, chosen at run time. Pruning is online: each query's lower
// bound of its K-th score rises during the scan, so only the few rows that can still
// enter are kept for the exact pass. Results stay bitwise equal to the unscreened scan.
//
// Failure screen in progress buckets (on by default): a failure search keeps only anchors
// within a progress band of the session (about a third of them at the default ±0.15), and
// a trace's anchors are stored together, so in row order its candidates are runs of ~20
// rows with gaps between, which the development VM read at about a third of the speed of
// the same bytes in a row (the hardware prefetcher restarts at every run; docs/bank.md). The bf16 copy of the
// failure keys is therefore kept in kProgressBuckets buckets by progress, each contiguous,
// and a banded search screens only the buckets that meet its band (every row still checked
// against the band exactly). Rows, float keys and results are unchanged; SetFailureBuckets
// (false) keeps the copy in row order instead (for the bench's side-by-side runs).
//
// Thread safety: const methods (searches, accessors) may run concurrently with each other;
// mutation (Reserve, Append*, Clear, ShrinkToFit) needs exclusive access. Searches keep
// their scratch in a GateScratch: pass one per thread, or pass none and a thread_local one
// is used.
//
// Non-finite input: keys and queries are checked on entry; a NaN or infinite value, or a
// vector whose squared L2 norm exceeds kMaxSquaredNorm, is INVALID_ARGUMENT, so no score is
// ever NaN and nothing silently vanishes from results. Unit norm is the caller's contract
// (the store checks it); the gate ranks raw dot products.
#pragma once

#include <cstddef>
#include <cstdint>
#include <limits>
#include <memory>
#include <new>
#include <optional>
#include <span>
#include <string>
#include <vector>

#include "bank/types.h"
#include "common/status.h"

namespace traceflow::bank {

// One retrieved anchor.
struct GateHit {
  std::int64_t trace_id = 0;
  std::int32_t step = 0;       // the anchor's step in its trace
  float similarity = 0.0f;     // dot(z_q, key)
  float progress = 0.0f;       // the anchor's stored progress p
  std::int64_t row = 0;        // row index in the outcome's key matrix

  friend bool operator==(const GateHit&, const GateHit&) = default;
};

// as_of_round value that makes every round visible.
inline constexpr std::int64_t kAllRounds = std::numeric_limits<std::int64_t>::max();

// Squared-norm bound for keys and queries: with both under it no score can overflow.
inline constexpr double kMaxSquaredNorm = 1e12;

// Which anchors are candidates. Views only: the caller keeps the arrays alive for the call.
struct GateFilter {
  std::span<const std::int64_t> task_ids;           // empty = whole bank, else these tasks
  std::int64_t as_of_round = kAllRounds;            // visible: anchor round <= as_of_round
  std::span<const std::int64_t> exclude_trace_ids;  // never returned (e.g. the session's own)
};

// Failure-only progress filter: keep anchors with |p_anchor − centre| <= band.
struct ProgressBand {
  float centre = 0.0f;  // the session's progress estimate, in [0,1] by convention
  float band = 0.15f;   // half-width, >= 0 (SPEC §5 default)
};

// Per-thread working memory of the searches; reused across calls so that a search
// allocates nothing once warm. Not shareable between concurrent calls.
class GateScratch {
 public:
  // Empty scratch; it grows on first use and is kept for the next search.
  GateScratch();
  ~GateScratch();
  GateScratch(const GateScratch&) = delete;
  GateScratch& operator=(const GateScratch&) = delete;

 private:
  friend class SimilarityGate;
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// The screen copy's format. Results are the same with either; speed and memory differ.
enum class ScreenFormat {
  // The default: kInt8 where the CPU has the int8 dot instructions (AVX512_VNNI), else
  // kBf16 (the portable int8 loop is slower than the bf16 kernels for batches).
  kAuto,
  // bfloat16 keys (2 bytes per value), the bound ~2^-8 relative (ScreenErrorFactor).
  kBf16,
  // int8 keys quantized per row (1 byte per value and 12 bytes per row; gate_screen.h,
  // "int8 screen"): half the bf16 copy's bytes per scan, under a wider bound built from
  // each row's and each query's exact quantization residue (Int8ScreenBound). Only the
  // blocked kernel reads it: the legacy kernel runs unscreened on such a gate. Above
  // screen::kInt8MaxDim the gate keeps a bf16 copy instead.
  kInt8,
};

// Which scan a gate runs. Results are bitwise the same with either; only speed differs.
enum class GateKernel {
  // The default (issue 14): the screen scores a block of rows × the group's queries like a
  // small GEMM (gate_screen.h, "blocked screen"; bf16 dot instructions where the CPU has
  // them), and prunes online: each query's lower bound of its K-th score rises during the
  // scan, and only rows whose screened ceiling reaches it are kept for exact rescoring.
  kBlocked,
  // The scans as they were before: the screen runs pairs of float queries, buffers every
  // screened score of the whole scan, then computes the lower bound and the exact pass;
  // unscreened batches use the narrow (AVX2/SSE2) exact kernel only, where kBlocked takes
  // AVX-512 tiles of 4 rows × 2 queries (same bits). Kept so that the bench can run old and
  // new side by side.
  kLegacy,
};

class SimilarityGate {
 public:
  // Queries and rows must have exactly key_dim (> 0) floats. Screening starts on.
  explicit SimilarityGate(std::int32_t key_dim);

  // Turns the bf16 screen on (building the copy of every row held) or off (releasing it).
  // Results are the same either way; only speed and memory differ. Mutation.
  void SetScreening(bool on);
  bool screening() const { return screening_; }
  // Selects the scan (default kBlocked). Mutation: not while a search runs.
  void SetKernel(GateKernel kernel) { kernel_ = kernel; }
  GateKernel kernel() const { return kernel_; }
  // Failure screen in progress buckets (default) or in row order; same results. Mutation.
  void SetFailureBuckets(bool on);
  bool failure_buckets() const { return failure_.bucketed; }
  // Selects the screen copy's format (default kAuto) and rebuilds the copy. Mutation.
  void SetScreenFormat(ScreenFormat format);
  ScreenFormat screen_format() const { return format_; }
  // Whether the screen in use is the int8 one (kInt8, or kAuto on a CPU with VNNI, and
  // key_dim within reach).
  bool int8_screen() const;

  // Relative error bound of a screened score: |exact − screened| <= factor·‖k‖·‖q‖
  // (plus kScreenAbsSlack), for key_dim terms. Exposed for the tests.
  static float ScreenErrorFactor(std::int32_t key_dim);
  static constexpr float kScreenAbsSlack = 1e-30f;
  // The same for the bf16 dot kernel (AVX512_BF16), which rounds the query to bf16 as well
  // and flushes denormals: |exact − screened| <= factor·‖k‖·‖q‖ + ScreenAbsSlackBf16Dot
  // (docs/bank.md derives both). About twice ScreenErrorFactor.
  static float ScreenErrorFactorBf16Dot(std::int32_t key_dim);
  static float ScreenAbsSlackBf16Dot(std::int32_t key_dim);

  // The int8 screen's bound for one query: |exact − screened| <= a·‖k‖ + b·r_k +
  // kScreenAbsSlack for a row of norm ‖k‖ and quantization residue r_k (both rounded up),
  // given the query's norm (rounded up) and its screen::Int8Query values (docs/bank.md
  // derives it). Infinite a for a key_dim the int8 screen does not take.
  struct Int8Bound {
    float a = 0.0f;
    float b = 0.0f;
  };
  static Int8Bound Int8ScreenBound(std::int32_t key_dim, float query_norm, float query_scale,
                                   float query_qnorm, float query_residue);

  // Floats per key and per query.
  std::int32_t key_dim() const { return key_dim_; }
  // Rows held for an outcome.
  std::int64_t size(Outcome outcome) const {
    return static_cast<std::int64_t>(part(outcome).refs.size());
  }

  // Pre-allocates room for `rows` rows of an outcome (the facade knows n from the store).
  void Reserve(Outcome outcome, std::int64_t rows);
  // Appends one row. INVALID_ARGUMENT on a wrong dim, a non-finite or over-long key, a
  // negative step or a non-finite progress; nothing is appended then.
  Status Append(Outcome outcome, const float* key, std::int32_t dim, const AnchorRef& ref);
  // Appends n rows (keys n×dim row-major, refs n); all rows are checked before any is added.
  Status AppendRows(Outcome outcome, const float* keys, std::int64_t n, std::int32_t dim,
                    const AnchorRef* refs);
  // Drops every row of both outcomes (capacity is kept; ShrinkToFit releases it).
  void Clear();
  // Releases spare capacity left by geometric growth.
  void ShrinkToFit();

  // The outcome's key matrix (size(outcome) × key_dim, row-major, 64-byte aligned).
  const float* keys(Outcome outcome) const { return part(outcome).keys.data(); }
  // The AnchorRef of a row; precondition 0 <= row < size(outcome).
  const AnchorRef& anchor(Outcome outcome, std::int64_t row) const {
    return part(outcome).refs[static_cast<std::size_t>(row)];
  }
  // Bytes the gate holds on the heap (capacity, keys and per-row metadata).
  std::size_t MemoryBytes() const;

  // Success search: the min(k, #candidate traces) best traces, best first, each with its
  // best anchor. INVALID_ARGUMENT on a bad query (dim, NaN/Inf, norm) or k < 0.
  Result<std::vector<GateHit>> SearchSuccess(const float* z, std::int32_t dim, std::int32_t k,
                                             const GateFilter& filter,
                                             GateScratch* scratch = nullptr) const;
  // Failure search: the min(k, #candidates) best anchors, best first; with a band, only
  // anchors within it are candidates (no band = no progress filter).
  Result<std::vector<GateHit>> SearchFailure(const float* z, std::int32_t dim, std::int32_t k,
                                             const GateFilter& filter,
                                             const std::optional<ProgressBand>& band,
                                             GateScratch* scratch = nullptr) const;

  // Batched forms: nq queries (z is nq×dim row-major) sharing k and filter, scored together
  // in one pass over the keys per group of kBatchGroup queries. Result i is bitwise equal to
  // the single call on query i. `bands` is empty (no band for any query) or has nq entries.
  Result<std::vector<std::vector<GateHit>>> SearchSuccessBatch(
      const float* z, std::int32_t nq, std::int32_t dim, std::int32_t k,
      const GateFilter& filter, GateScratch* scratch = nullptr) const;
  Result<std::vector<std::vector<GateHit>>> SearchFailureBatch(
      const float* z, std::int32_t nq, std::int32_t dim, std::int32_t k,
      const GateFilter& filter, std::span<const std::optional<ProgressBand>> bands,
      GateScratch* scratch = nullptr) const;

  // Queries scored together per pass of a batched search.
  static constexpr std::int32_t kBatchGroup = 16;
  // Rows scored into the on-stack score buffer before selection runs over them.
  static constexpr std::int32_t kBlockRows = 256;
  // Progress buckets of the failure screen: [i/k, (i+1)/k), progress below 0 in the first,
  // at or above 1 in the last.
  static constexpr std::int32_t kProgressBuckets = 32;

 private:
  template <typename T>
  struct AlignedAllocator {
    using value_type = T;
    AlignedAllocator() = default;
    template <typename U>
    AlignedAllocator(const AlignedAllocator<U>&) {}  // NOLINT: allocator rebinding
    T* allocate(std::size_t n) {
      return static_cast<T*>(::operator new(n * sizeof(T), std::align_val_t{64}));
    }
    void deallocate(T* p, std::size_t) { ::operator delete(p, std::align_val_t{64}); }
    template <typename U>
    bool operator==(const AlignedAllocator<U>&) const { return true; }
  };

  struct Part {
    std::vector<float, AlignedAllocator<float>> keys;  // n × key_dim
    std::vector<AnchorRef> refs;                       // n
    // Screen (empty when screening is off): bf16 keys (n × key_dim, round to nearest even)
    // and each row's L2 norm, rounded up.
    std::vector<std::uint16_t, AlignedAllocator<std::uint16_t>> keys16;
    std::vector<float> norms;
    // int8 screen (instead of keys16 when int8_screen()): n × Int8Stride rows, each row's
    // scale and sum of levels by position, and its quantization residue by row (as norms).
    std::vector<std::int8_t, AlignedAllocator<std::int8_t>> keys8;
    std::vector<float> scales8;
    std::vector<std::int32_t> sums8;
    std::vector<float> residues8;
    std::int64_t max_round = std::numeric_limits<std::int64_t>::min();
    // Bucketed screen (failure part, when on): keys16 stays empty and each bucket holds the
    // bf16 keys of its rows (in row order) and their row indices.
    struct Bucket {
      std::vector<std::uint16_t, AlignedAllocator<std::uint16_t>> keys16;
      std::vector<std::int8_t, AlignedAllocator<std::int8_t>> keys8;  // int8 screen
      std::vector<float> scales8;
      std::vector<std::int32_t> sums8;
      std::vector<std::int64_t> rows;
    };
    bool bucketed = false;
    std::vector<Bucket> buckets;   // kProgressBuckets while bucketed and screening
    std::int64_t screen_rows = 0;  // rows in the screen (either layout)
  };

  const Part& part(Outcome o) const { return o == Outcome::kSuccess ? success_ : failure_; }
  Part& part(Outcome o) { return o == Outcome::kSuccess ? success_ : failure_; }

  // INVALID_ARGUMENT naming `what` for a NaN/Inf value or a squared norm above kMaxSquaredNorm.
  static Status CheckVector(const float* x, std::int32_t d, const std::string& what);
  Status CheckRow(const float* key, const AnchorRef& ref) const;
  // Appends rows [from, size) of a part to its screen.
  void ExtendScreen(Part* p, std::size_t from) const;
  // Drops a part's screen (both layouts); release = also free the memory.
  static void ClearScreen(Part* p, bool release);
  // Releases the spare capacity of a part's screen (both layouts, both formats).
  static void ShrinkScreen(Part* p);
  static int BucketOf(float progress);
  Result<std::vector<std::vector<GateHit>>> Search(
      Outcome outcome, const float* z, std::int32_t nq, std::int32_t dim, std::int32_t k,
      const GateFilter& filter, std::span<const std::optional<ProgressBand>> bands,
      GateScratch* scratch) const;

  std::int32_t key_dim_;
  bool screening_ = true;
  GateKernel kernel_ = GateKernel::kBlocked;
  ScreenFormat format_ = ScreenFormat::kAuto;
  Part success_;
  Part failure_;
};

}  // namespace traceflow::bank
