// KernelDensity: the trace density p_y of one outcome and its score (paper Eq. 3, SPEC §2.2).
//
//   p_y(A) = Σ_i w_i N(A; A_i, σ² I)    over the active H×d_robot block of the chunk
//   r_i    ∝ w_i exp(−‖A − A_i‖² / (2σ²))     (normalized over i, in log space)
//   s^y    = (Σ_i r_i A_i − A) / σ²          (the gradient of log p_y at A)
//
// Responsibilities use log-sum-exp: with ‖·‖² over 1 600 dimensions in the hundreds, a
// naive exp underflows to 0/0.
//
// Layout for speed: on construction (once per query) the active blocks of the windows are
// packed (in the blocked layout of guidance/score_kernel.h) and centred on their mean μ,
// with ‖A_i − μ‖² precomputed. A step then needs one dot product and one multiply-add per
// window element:
//   ‖A − A_i‖² = ‖A'‖² − 2 A'·C_i + ‖C_i‖²,   A' = A − μ,  C_i = A_i − μ,
// where ‖A'‖² is common to every window and cancels in r_i, so it is never formed: the
// responsibilities stay exact however far A is from the windows (a window 1e5 away is
// still told apart from its neighbours), and the centring keeps the rounding at the scale
// of the windows' spread. Logits and their normalization run in double.
//
// Score runs one fused pass over the windows (guidance/score_kernel.h): per block of eight
// windows the dot products, an online log-sum-exp of the logits and the weighted sum, in
// AVX2 with FMA where the CPU has them. The earlier two-pass kernel stays selectable
// (ScoreKernel), so that the benchmark and the tests can set the two side by side.
//
// Thread safety: the density owns scratch buffers; one thread uses it at a time.
// Inputs are not re-checked here for NaN: GuidanceField checks them once per query.
#pragma once

#include <cstddef>
#include <new>
#include <vector>

#include "guidance/guidance_config.h"

namespace traceflow::guidance {

// Allocates on 64-byte (cache-line) boundaries: the kernels' 32-byte loads and stores then
// never straddle two lines, as half of them do from malloc's 16-byte alignment.
template <class T>
struct CacheLineAllocator {
  using value_type = T;
  static constexpr std::align_val_t kAlignment{64};
  CacheLineAllocator() = default;
  template <class U>
  CacheLineAllocator(const CacheLineAllocator<U>&) {}  // NOLINT: allocators convert implicitly
  T* allocate(std::size_t n) { return static_cast<T*>(::operator new(n * sizeof(T), kAlignment)); }
  void deallocate(T* p, std::size_t) { ::operator delete(p, kAlignment); }
  template <class U>
  bool operator==(const CacheLineAllocator<U>&) const { return true; }
};
using AlignedFloats = std::vector<float, CacheLineAllocator<float>>;

// Which implementation KernelDensity::Score (and GuidanceField::Compute) runs. Production
// uses the default; benchmarks and tests compare the others against it.
enum class ScoreKernel {
  kFused,          // one pass over the windows, online log-sum-exp; AVX2+FMA where the CPU has both
  kFusedPortable,  // the same pass built for the baseline ISA (what a CPU without AVX2/FMA runs)
  kTwoPass,        // the kernel before issue 14: all dot products, then the weighted sum
};

class KernelDensity {
 public:
  // An empty density (no windows): its score is zero.
  KernelDensity() = default;
  // Copies the active blocks of `count` windows (count × H × d floats, each window in the
  // chunk's layout) and their log-weights log w_i (need not be normalized).
  KernelDensity(ChunkShape shape, const float* windows, const float* log_prior, std::size_t count,
                float sigma);

  std::size_t count() const { return count_; }
  bool empty() const { return count_ == 0; }

  // Writes the count responsibilities r_i at chunk `a` (H×d); they sum to 1 and are finite
  // for any finite input, however far `a` is from the windows. No-op when empty.
  void Responsibilities(const float* a, float* r);

  // Writes scale · s^y at `a` into `score` (H×d; padded columns 0) and returns its norm
  // over the active block. An empty density writes zeros and returns 0.
  float Score(const float* a, float scale, float* score);

  // Returns log p_y(a) up to the additive constant −(H·d_robot/2) log(2πσ²), computed
  // directly in double (for tests and diagnostics). −inf when empty.
  double LogDensity(const float* a) const;

  // Selects the implementation of Score (default kFused); results agree to rounding.
  void set_score_kernel(ScoreKernel kernel) { kernel_ = kernel; }
  ScoreKernel score_kernel() const { return kernel_; }

 private:
  // Centres the active block of `a` into a_centred_ and fills r_ with the logits.
  void Logits(const float* a);
  // Fills r_ with the responsibilities at `a` (count_ > 0).
  void ComputeResponsibilities(const float* a);
  float ScoreTwoPass(const float* a, float scale, float* score);
  // Fills centred_rows_ from centred_ (once; only the two-pass kernel and Responsibilities
  // read it).
  void EnsureRows();
  float ScoreFused(const float* a, float scale, float* score);

  ChunkShape shape_;
  std::size_t count_ = 0;
  std::size_t active_ = 0;        // H · d_robot
  std::size_t stride_ = 0;        // active_ rounded up to the blocked layout's chunk
  float sigma_ = 1.0f;
  ScoreKernel kernel_ = ScoreKernel::kFused;
  std::vector<float> log_prior_;  // count
  AlignedFloats mean_;               // μ, active
  AlignedFloats centred_;            // C_i = A_i − μ, count × stride, blocked (score_kernel.h)
  std::vector<float> centred_rows_;  // the same, count × active row by row, built on demand
  std::vector<float> sq_norm_;       // ‖C_i‖², count
  AlignedFloats a_centred_;          // scratch: A − μ, stride (zero-padded)
  AlignedFloats acc_;                // scratch: Σ r_i C_i (Σ e_i C_i in the fused pass), stride
  std::vector<float> r_;          // scratch: dot products A'·C_i, then responsibilities
  std::vector<double> logits_;    // scratch: logits, count
};

// Returns the Frobenius norm of a chunk's active H×d_robot block (SPEC §1).
float ActiveBlockNorm(const ChunkShape& shape, const float* chunk);

// Hot-path helpers over n contiguous floats (vectorized, AVX2 where the CPU has it).
// Σ x².
float SquaredNorm(const float* x, std::size_t n);
// out = a + b; returns Σ out².
float AddSquaredNorm(const float* a, const float* b, float* out, std::size_t n);
// True when every value is finite.
bool AllFinite(const float* x, std::size_t n);
// True when every value is finite and within ±bound.
bool AllWithin(const float* x, std::size_t n, float bound);

// Writes log w_i = log softmax_i(temperature · a_i) for n similarities (stable form).
void LogSoftmaxPrior(const float* similarities, std::size_t n, float temperature, float* log_w);

// Writes log w_j = log(1/n) for n windows: the failure bank's uniform prior.
void LogUniformPrior(std::size_t n, float* log_w);

}  // namespace traceflow::guidance
