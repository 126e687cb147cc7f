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

}  // namespace traceflow::bank::screen
