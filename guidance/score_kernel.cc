#include "guidance/score_kernel.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>

#if defined(__GNUC__) && defined(__x86_64__)
#include <immintrin.h>
#endif

// The AVX2+FMA build exists on x86-64 with GCC (as the target_clones of kernel_density.cc);
// TRACEFLOW_NO_MULTIVERSION leaves the baseline build alone.
#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && !defined(TRACEFLOW_NO_MULTIVERSION)
#define TF_HAVE_FAST_KERNELS 1
#endif

namespace traceflow::guidance::detail {
namespace {

#ifdef TF_HAVE_FAST_KERNELS
// AVX2 with FMA (x86-64-v3): eight lanes.
namespace fast {
#pragma GCC push_options
#pragma GCC target("avx2,fma,bmi,bmi2")
#define TF_KERNEL_BYTES 32
#define TF_KERNEL_FMA 1
#include "guidance/score_kernel.inc"
#undef TF_KERNEL_FMA
#undef TF_KERNEL_BYTES
#pragma GCC pop_options
}  // namespace fast
#endif

// The baseline ISA: four lanes (one SSE register: the eight accumulators of the dot
// products stay in registers), a multiply and an add.
namespace portable {
#define TF_KERNEL_BYTES 16
#include "guidance/score_kernel.inc"
#undef TF_KERNEL_BYTES
}  // namespace portable

}  // namespace

Isa BestIsa() {
#ifdef TF_HAVE_FAST_KERNELS
  static const Isa best = [] {
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") && __builtin_cpu_supports("bmi2")) {
      return Isa::kAvx2Fma;
    }
    return Isa::kBaseline;
  }();
  return best;
#else
  return Isa::kBaseline;
#endif
}

const char* IsaName(Isa isa) {
  switch (isa) {
    case Isa::kAvx2Fma:
      return "AVX2+FMA";
    case Isa::kBaseline:
      break;
  }
  return "baseline";
}

// Runs `call` from the build `isa` names, or the baseline one where the CPU lacks AVX2/FMA.
#ifdef TF_HAVE_FAST_KERNELS
#define TF_DISPATCH(isa, call)        \
  switch (std::min(isa, BestIsa())) { \
    case Isa::kAvx2Fma:               \
      return fast::call;              \
    case Isa::kBaseline:              \
      break;                          \
  }                                   \
  return portable::call
#else
#define TF_DISPATCH(isa, call) \
  static_cast<void>(isa);      \
  return portable::call
#endif

float FusedScore(Isa isa, const FusedScoreInput& in, float* acc, float* out) {
  TF_DISPATCH(isa, FusedScore(in, acc, out));
}

void Subtract(Isa isa, const float* x, const float* mu, float* out, std::size_t n) {
  TF_DISPATCH(isa, Subtract(x, mu, out, n));
}

bool BothWithinSquaredNorm(Isa isa, const float* a, const float* b, std::size_t n, float bound, float* b_sq) {
  TF_DISPATCH(isa, BothWithinSquaredNorm(a, b, n, bound, b_sq));
}

float AddScaledSquaredNorm(Isa isa, const float* a, float sa, const float* b, float sb, float* out,
                           std::size_t n) {
  TF_DISPATCH(isa, AddScaledSquaredNorm(a, sa, b, sb, out, n));
}

#undef TF_DISPATCH

}  // namespace traceflow::guidance::detail
