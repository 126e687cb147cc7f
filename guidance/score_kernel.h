// The fused score kernel of KernelDensity (issue 14, item 4) and the small per-step kernels
// of GuidanceField, each built twice from one source (score_kernel.inc): for AVX2 with FMA
// (x86-64-v3), and for the baseline ISA (SSE2 on x86-64, whatever the compiler targets
// elsewhere). Internal to guidance/: callers name the build they want, and get the baseline
// one where the CPU lacks AVX2 or FMA. (An AVX-512 build of the same source, sixteen
// lanes, was no faster at pi0 shape on the Zen 5 VM and 15 % slower at H=10, d=7: the pass
// is bound by loads, not arithmetic.)
//
// The fused pass reads every window from L2 once. Windows go in blocks of kBlock rows (8
// rows of a pi0 window are 51 kB, about the L1 data cache of the development VM): per block
// the dot products A'·C_i, the block's logits in double and their exp against a running
// maximum m (an online log-sum-exp; the weights e^(l−m) <= 1 in float, their sum in
// double), and then the weighted rows into the accumulator while they are still in L1 (or
// at least the near end of L2). One load of A' serves eight rows
// in the dot products and one load and store of the accumulator eight rows in the sum: the
// pass is bound by loads, so blocks of 8 beat blocks of 4 (equal at pi0 shape, 20 % faster
// at H=10, d=7, where fewer blocks also mean less per-block work). When a block
// raises m, the accumulated sum is rescaled by exp(m_old − m_new) in the same pass over the
// accumulator, so every weight stays <= 1 and nothing overflows. The last block writes the
// score itself: factor · (Σ_i e_i C_i / Σ_i e_i − A').
//
// Layout ("blocked"): each row is zero-padded to a multiple of kChunk floats (the stride),
// and within a block the rows are interleaved chunk by chunk: chunk 0 of rows 0..nb−1, then
// chunk 1 of each, ... So a block is read in address order (one stream from L2, which the
// hardware prefetcher follows; four streams 6.4 kB apart were ~1.5x slower to read here),
// and no loop has a scalar tail.
#pragma once

#include <cstddef>

#include "guidance/kernel_density.h"

namespace traceflow::guidance::detail {

inline constexpr std::size_t kBlock = 8;   // windows per block of the fused pass
inline constexpr std::size_t kChunk = 16;  // floats per chunk of the blocked layout (one cache line)

// n rounded up to a multiple of kChunk: the row stride of the blocked layout.
inline std::size_t PaddedLength(std::size_t n) { return (n + kChunk - 1) / kChunk * kChunk; }

// The offset of element j of row i in the blocked layout of `count` rows of `stride` floats.
inline std::size_t BlockedOffset(std::size_t count, std::size_t stride, std::size_t i, std::size_t j) {
  const std::size_t i0 = i / kBlock * kBlock;
  const std::size_t nb = count - i0 < kBlock ? count - i0 : kBlock;
  return i0 * stride + j / kChunk * kChunk * nb + (i - i0) * kChunk + j % kChunk;
}

// The instruction sets the kernels are built for, narrowest first.
enum class Isa { kBaseline, kAvx2Fma };

// The build a ScoreKernel asks for (kTwoPass: kBaseline, unused).
Isa KernelIsa(ScoreKernel kernel);

// The widest build this CPU runs (kBaseline off x86-64 or with TRACEFLOW_NO_MULTIVERSION).
Isa BestIsa();
// Returns "AVX2+FMA" or "baseline".
const char* IsaName(Isa isa);

struct FusedScoreInput {
  const float* windows = nullptr;    // count × stride, blocked: the centred rows C_i = A_i − μ
  const float* sq_norm = nullptr;    // count: ‖C_i‖²
  const float* log_prior = nullptr;  // count: log w_i
  std::size_t count = 0;             // >= 1
  std::size_t n = 0;                 // H · d_robot
  std::size_t stride = 0;            // PaddedLength(n)
  const float* a_centred = nullptr;  // stride: A' = A − μ, zero-padded
  double inv_two_var = 0.0;          // 1 / (2σ²)
  float factor = 0.0f;               // scale / σ²
};

// Writes out = factor · (Σ_i r_i C_i − A') (n floats; out may be acc) and returns Σ out²
// (may overflow to inf: the caller then recomputes in double). `acc` is stride floats of
// scratch.
float FusedScore(Isa isa, const FusedScoreInput& in, float* acc, float* out);

// out = x − mu over n floats.
void Subtract(Isa isa, const float* x, const float* mu, float* out, std::size_t n);

// True when every entry of a and b is finite and within ±bound; writes Σ b² to *b_sq.
bool BothWithinSquaredNorm(Isa isa, const float* a, const float* b, std::size_t n, float bound, float* b_sq);

// out = sa · a + sb · b over n floats; returns Σ out² (may overflow to inf).
float AddScaledSquaredNorm(Isa isa, const float* a, float sa, const float* b, float sb, float* out,
                           std::size_t n);

}  // namespace traceflow::guidance::detail
