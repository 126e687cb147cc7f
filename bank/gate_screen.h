// The bf16 screen of the SimilarityGate (similarity_gate.h, "Screening"): conversion of keys
// to bfloat16 and the kernel that scores a block of bf16 rows against float queries.
// Screened scores need not match the exact ones bit for bit: the gate adds a proven error
// bound (SimilarityGate::ScreenErrorFactor) that holds for any summation order and with or
// without fused multiply-add, so this file is built with -ffp-contract=fast and has an
// AVX-512 clone. The exact kernel lives in gate_exact.cc, which never fuses.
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

// ---------------------------------------------------------------- int8 screen (issue 14)
//
// A narrower screen copy (SimilarityGate::ScreenFormat::kInt8): one byte per key value,
// half the bf16 copy's bytes, so a scan bound by memory reads half as much. Each row is
// quantized on its own, symmetrically: s = max|k_i| / 127, q_i = round(k_i / s), clamped to
// [-127, 127]; the query likewise (into unsigned bytes q_i + 128, the form the AVX-512 VNNI
// `vpdpbusd` takes). The integer dot product is exact (int32, d <= kInt8MaxDim), and the
// screened score is (s_query · s_row) · float(dot). Its error is bounded from two
// quantization residues that are computed exactly at conversion time (docs/bank.md derives
// the bound, SimilarityGate::Int8ScreenBound applies it):
//   |z·k − s_z s_k (q_z·q_k)| <= ‖z − s_z q_z‖·‖k‖ + s_z‖q_z‖·‖k − s_k q_k‖.
// Two paths, bitwise the same (integer sums, then the same float products): AVX-512 VNNI
// where the CPU has it, and a portable loop elsewhere (or when forced).

// Rows and queries are padded with zeros (keys) or 128 (queries) to a multiple of 64 values.
inline int Int8Stride(int d) { return (d + 63) / 64 * 64; }
// Largest key_dim for which the int32 dot product cannot overflow (255 · 127 · d < 2^31).
inline constexpr int kInt8MaxDim = 65536;

// One quantized row: its scale s, the sum of its q_i (the kernels subtract 128·sum to undo
// the query's offset) and ‖k − s·q‖ (computed in double, rounded up).
struct Int8Row {
  float scale = 0.0f;
  std::int32_t sum = 0;
  float residue = 0.0f;
};
// Quantizes d finite floats into out (Int8Stride(d) values, the padding zero).
Int8Row ToInt8Row(const float* x, int d, std::int8_t* out);

// One quantized query: scale s_z, ‖q_z‖ of the integers and ‖z − s_z q_z‖ (both rounded up).
struct Int8Query {
  float scale = 0.0f;
  float qnorm = 0.0f;
  float residue = 0.0f;
};
// Quantizes d finite floats into out (Int8Stride(d) bytes q_i + 128, the padding 128).
Int8Query ToInt8Query(const float* z, int d, std::uint8_t* out);
struct Int8Queries {
  const std::uint8_t* const* q = nullptr;  // ToInt8Query output per query
  const float* scale = nullptr;            // s_z per query
  int nq = 0;
  int ld = 0;  // row stride of the output (>= nq); 0 = nq
};

struct Int8Kernel {
  const char* name = "";
  // Screened scores of m int8 rows against the queries into out (m × ld, row-major; columns
  // nq..ld-1 are left as they are). Row t is keys + r·Int8Stride(d) with scale scales[r] and
  // sum sums[r], where r = idx[t], or r = t when idx is null.
  void (*block)(const std::int8_t* keys, int d, const float* scales, const std::int32_t* sums,
                const std::int32_t* idx, int m, const Int8Queries& q, float* out) = nullptr;
};

// Whether this CPU (and OS) has the VNNI kernel's instructions (AVX512_VNNI, AVX512BW).
bool CpuHasInt8Dot();
// The int8 kernel the dispatch selects: VNNI where the CPU has it and the path is kAuto or
// kBf16 (the "fastest" paths); the portable loop for kPortable and kBaseline.
Int8Kernel ActiveInt8Kernel();

}  // namespace traceflow::bank::screen
