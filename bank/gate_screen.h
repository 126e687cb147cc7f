// The bf16 screen of the SimilarityGate (similarity_gate.h, "Screening"): conversion of keys
// to bfloat16 and the kernel that scores a block of bf16 rows against float queries.
// Screened scores need not match the exact ones bit for bit: the gate adds a proven error
// bound (SimilarityGate::ScreenErrorFactor) that holds for any summation order and with or
// without fused multiply-add, so this file is built with -ffp-contract=fast and has an
// AVX-512 clone. The exact kernel lives in similarity_gate.cc, which never fuses.
#pragma once

#include <cstddef>
#include <cstdint>

namespace traceflow::bank::screen {

// Round to nearest, ties to even; x must be finite. |bf16(x) − x| <= 2^-8·|x| for normal x
// and <= 2^-134 below FLT_MIN.
std::uint16_t ToBf16(float x);
// n floats to n bf16 values.
void ToBf16Row(const float* x, std::size_t n, std::uint16_t* out);
// The L2 norm of x (computed in double), rounded up to a float.
float NormUp(const float* x, int d);

// Screened scores of m bf16 rows against nq float queries into out (m × nq, row-major).
// Row t is keys + r·d with r = idx[t], or r = t when idx is null.
void ScreenBlock(const std::uint16_t* keys, int d, const std::int32_t* idx, int m,
                 const float* const* q, int nq, float* out);

// ---------------------------------------------------------------- blocked screen (issue 14)
//
// The kernels behind the gate's default scan (GateKernel::kBlocked): m rows × nq queries
// scored like a small GEMM. A micro-tile of a few rows × a few queries keeps one
// accumulator per (row, query) pair in registers, so every chunk of a row is loaded once
// for the whole tile and every chunk of a query once per tile; the tile's rows are read
// from memory once for all nq queries (the queries, 2–4 KB each, stay in L1/L2).
//
// Two arithmetic paths, chosen at run time:
//  - bf16 dot (AVX512_BF16 `vdpbf16ps`, where the CPU has it): the queries are rounded to
//    bfloat16 too, and each instruction multiplies 32 bf16 pairs and accumulates them into
//    16 float lanes. Its error bound is SimilarityGate::ScreenErrorFactorBf16Dot (both
//    operands rounded, denormals flushed);
//  - portable: float queries against widened bf16 keys, in clones for x86-64-v4 (16 lanes,
//    FMA), x86-64-v3 (8 lanes, FMA) and a baseline (4 lanes); bound ScreenErrorFactor,
//    the same as the legacy screen's.

// Which kernel runs. kAuto: for groups of at least kBf16MinQueries queries the bf16 dot
// where the CPU has AVX512_BF16, else the best portable clone; for one or two queries the
// legacy screen's row-at-a-time kernel (ScreenBlock: bound by memory there, where it is the
// fastest, and its bound, the query unrounded, is half the bf16 dot's). kPortable: the
// same without the bf16 dot. kBf16: the bf16 dot for every group size (where the CPU lacks
// it, as kPortable). kBaseline: the baseline blocked clone for every group size.
enum class ScreenPath : int { kAuto = 0, kPortable = 1, kBaseline = 2, kBf16 = 3 };

// Overrides the dispatch for the whole process (tests and benchmarks; thread-safe, takes
// effect at the next search). Without a call, the environment variable
// TRACEFLOW_GATE_SCREEN=auto|bf16|portable|baseline decides (read once), default kAuto.
void SetScreenPath(ScreenPath path);
ScreenPath screen_path();

// Queries of one group, as the blocked kernels take them: q[j] (d floats); for the
// portable kernels qsplit[j], SplitPairs of q[j]; when the kernel rounds queries
// (bf16_queries), q16[j] with Bf16QueryStride(d) bf16 values each, the d rounded values
// followed by zeros.
struct BlockQueries {
  const float* const* q = nullptr;
  const float* const* qsplit = nullptr;  // portable kernels: SplitPairs(q[j])
  const std::uint16_t* const* q16 = nullptr;
  int nq = 0;
  int ld = 0;  // row stride of the output (>= nq); 0 = nq
};

struct BlockedKernel {
  const char* name = "";       // "avx512_bf16", "portable x86-64-v4", ...
  bool bf16_queries = false;   // queries rounded to bf16 (use the bf16-dot bound)
  // Screened scores of m bf16 rows against the queries into out (m × ld, row-major;
  // columns nq..ld-1 are left as they are);
  // row t is keys + r·d with r = idx[t], or r = t when idx is null.
  void (*block)(const std::uint16_t* keys, int d, const std::int32_t* idx, int m,
                const BlockQueries& q, float* out) = nullptr;
};

// Whether this CPU (and OS) has the bf16 dot kernel's instructions.
bool CpuHasBf16Dot();
// The kernel the current dispatch (CPU, override, group size) selects for nq queries.
inline constexpr int kBf16MinQueries = 3;
BlockedKernel ActiveBlockedKernel(int nq);

// The portable kernels' query layout: per full 32 values of q, the 16 of even index then
// the 16 of odd index (d / 32 · 32 floats written; the rest of q is read from q itself).
void SplitPairs(const float* q, int d, float* out);

// Values per bf16 query copy for the bf16 kernel: d rounded up to a multiple of 32.
inline int Bf16QueryStride(int d) { return (d + 31) / 32 * 32; }

}  // namespace traceflow::bank::screen
