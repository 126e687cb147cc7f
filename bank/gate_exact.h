// The exact float32 kernel of the SimilarityGate (similarity_gate.h): the dot products that
// every result carries, for one query or a batch. Bitwise reproducible: a batched score
// equals the single-query score of the same pair, in every clone (SSE2, AVX2, and AVX-512
// tiles for batches), because gate_exact.cc is built with -ffp-contract=off (no fused
// multiply-add) and every path sums the same lanes in the same order. The screens
// (gate_screen.h) may round; this kernel may not.
//
// Thread safety: pure functions of their arguments.
#pragma once

#include <cstdint>

namespace traceflow::bank::exact {

// Scores m rows against nq queries into out (m × nq, row-major). Row t is keys + r·d with
// r = base + idx[t], or base + t when idx is null (a dense block). With `wide`, batches of
// two or more queries take the AVX-512 tiles where the CPU has them (the legacy kernel
// passes false, for the bench); the bits are the same either way.
void ScoreBlock(const float* keys, int d, const std::int32_t* idx, std::int64_t base, int m,
                const float* const* q, int nq, float* out, bool wide);

// One row against one query: bitwise equal to the score ScoreBlock gives the same pair.
// Used to confirm the rows a screen lets through.
float ScoreRow(const float* row, const float* q, int d);

}  // namespace traceflow::bank::exact
