// The bodies of the fused score kernels. guidance/score_kernel.cc includes this file once
// per instruction set, each time in its own namespace and under its own
// `#pragma GCC target`: TF_KERNEL_BYTES is the vector width (32: eight floats; 64:
// sixteen), TF_KERNEL_FMA says which fused multiply-add to use (256, 512, or undefined for
// a separate multiply and add). Not a header: no include guard and no includes, on purpose.

// kLanes float lanes (GCC vector extension): one AVX or AVX-512 register, or several SSE
// registers in the baseline build. Loads go through memcpy, so no alignment is assumed.
// Vectors pass by pointer and reference, never by value, so that no ABI depends on the ISA.
using V = float __attribute__((vector_size(TF_KERNEL_BYTES)));
using VI = int __attribute__((vector_size(TF_KERNEL_BYTES)));  // comparison results
constexpr std::size_t kLanes = TF_KERNEL_BYTES / sizeof(float);

[[gnu::always_inline]] inline void Load(V* v, const float* p) { std::memcpy(v, p, sizeof *v); }
[[gnu::always_inline]] inline void Store(float* p, const V& v) { std::memcpy(p, &v, sizeof v); }

// *acc += a · b: one fused multiply-add (a single rounding) where the build has FMA.
[[gnu::always_inline]] inline void MulAdd(V* acc, const V& a, const V& b) {
#if defined(TF_KERNEL_FMA) && TF_KERNEL_FMA == 512
  *acc = _mm512_fmadd_ps(a, b, *acc);
#elif defined(TF_KERNEL_FMA) && TF_KERNEL_FMA == 256
  *acc = _mm256_fmadd_ps(a, b, *acc);
#else
  *acc += a * b;
#endif
}

// Σ of the lanes, pairwise.
[[gnu::always_inline]] inline float SumLanes(const V& v) {
  float lanes[kLanes];
  std::memcpy(lanes, &v, sizeof v);
  for (std::size_t width = kLanes / 2; width > 0; width /= 2) {
    for (std::size_t i = 0; i < width; ++i) lanes[i] += lanes[i + width];
  }
  return lanes[0];
}

// dots[b] = C_b · a for the B <= 4 rows C_b (n floats each, consecutive) of one block. One
// load of `a` serves B rows, and 2·B independent chains hide the multiply-add latency. (The
// accumulators are named, not an array: GCC zeroes an array of vectors through memory.)
template <int B>
[[gnu::always_inline]] inline void BlockDots(const float* rows, std::size_t n, const float* a, float* dots) {
  static_assert(B >= 1 && B <= 4);
  V s00{}, s01{}, s10{}, s11{}, s20{}, s21{}, s30{}, s31{}, x0, x1, r;
  const float* r0 = rows;
  const float* r1 = rows + (B > 1 ? n : 0);
  const float* r2 = rows + (B > 2 ? 2 * n : 0);
  const float* r3 = rows + (B > 3 ? 3 * n : 0);
  std::size_t j = 0;
  for (; j + 2 * kLanes <= n; j += 2 * kLanes) {
    Load(&x0, a + j);
    Load(&x1, a + j + kLanes);
    Load(&r, r0 + j), MulAdd(&s00, r, x0), Load(&r, r0 + j + kLanes), MulAdd(&s01, r, x1);
    if constexpr (B > 1) Load(&r, r1 + j), MulAdd(&s10, r, x0), Load(&r, r1 + j + kLanes), MulAdd(&s11, r, x1);
    if constexpr (B > 2) Load(&r, r2 + j), MulAdd(&s20, r, x0), Load(&r, r2 + j + kLanes), MulAdd(&s21, r, x1);
    if constexpr (B > 3) Load(&r, r3 + j), MulAdd(&s30, r, x0), Load(&r, r3 + j + kLanes), MulAdd(&s31, r, x1);
  }
  if (j + kLanes <= n) {
    Load(&x0, a + j);
    Load(&r, r0 + j), MulAdd(&s00, r, x0);
    if constexpr (B > 1) Load(&r, r1 + j), MulAdd(&s10, r, x0);
    if constexpr (B > 2) Load(&r, r2 + j), MulAdd(&s20, r, x0);
    if constexpr (B > 3) Load(&r, r3 + j), MulAdd(&s30, r, x0);
    j += kLanes;
  }
  auto finish = [&](V* lo, const V& hi, const float* row) {
    *lo += hi;
    float sum = SumLanes(*lo);
    for (std::size_t k = j; k < n; ++k) sum += row[k] * a[k];
    return sum;
  };
  dots[0] = finish(&s00, s01, r0);
  if constexpr (B > 1) dots[1] = finish(&s10, s11, r1);
  if constexpr (B > 2) dots[2] = finish(&s20, s21, r2);
  if constexpr (B > 3) dots[3] = finish(&s30, s31, r3);
}

// How a block's weighted rows join the accumulator: the first block starts it, later ones
// add to it, rescaled by alpha = exp(m_old − m_new) when the block raised the running max.
enum AccMode { kStart, kAdd, kRescaleAdd };

// t = (acc scaled as `Mode` says) + Σ_b w_b C_b[j..j+kLanes) for one slice of columns.
template <int B, AccMode Mode>
[[gnu::always_inline]] inline void BlockSlice(const float* rows, std::size_t n, std::size_t j, const V* w,
                                              const V& alpha, const float* acc, V* t) {
  V r;
  if constexpr (Mode == kStart) {
    *t = V{};
  } else {
    Load(t, acc + j);
    if constexpr (Mode == kRescaleAdd) *t *= alpha;
  }
  for (int b = 0; b < B; ++b) Load(&r, rows + b * n + j), MulAdd(t, w[b], r);
}

template <int B, AccMode Mode>
[[gnu::always_inline]] inline float BlockScalar(const float* rows, std::size_t n, std::size_t j, const float* w,
                                                float alpha, const float* acc) {
  float t = 0.0f;
  if constexpr (Mode != kStart) t = acc[j];
  if constexpr (Mode == kRescaleAdd) t *= alpha;
  for (int b = 0; b < B; ++b) t += w[b] * rows[b * n + j];
  return t;
}

// acc = (acc scaled as `Mode` says) + Σ_b w_b C_b, while the block's rows are still in L1.
template <int B, AccMode Mode>
[[gnu::always_inline]] inline void BlockAccumulate(const float* rows, std::size_t n, const float* wf, float alpha_f,
                                                   float* acc) {
  V w[B], t0, t1;
  for (int b = 0; b < B; ++b) w[b] = V{} + wf[b];
  const V alpha = V{} + alpha_f;
  std::size_t j = 0;
  for (; j + 2 * kLanes <= n; j += 2 * kLanes) {
    BlockSlice<B, Mode>(rows, n, j, w, alpha, acc, &t0);
    BlockSlice<B, Mode>(rows, n, j + kLanes, w, alpha, acc, &t1);
    Store(acc + j, t0);
    Store(acc + j + kLanes, t1);
  }
  if (j + kLanes <= n) {
    BlockSlice<B, Mode>(rows, n, j, w, alpha, acc, &t0);
    Store(acc + j, t0);
    j += kLanes;
  }
  for (; j < n; ++j) acc[j] = BlockScalar<B, Mode>(rows, n, j, wf, alpha_f, acc);
}

// The last block: out = factor · ((acc scaled) + Σ_b w_b C_b) · inv_sum − A') written
// directly (out may be acc itself); returns Σ out².
template <int B, AccMode Mode>
[[gnu::always_inline]] inline float BlockFinish(const float* rows, std::size_t n, const float* wf, float alpha_f,
                                                const float* acc, const float* a, float inv_sum, float factor,
                                                float* out) {
  V w[B], t0, t1, x0, x1, q0{}, q1{};
  for (int b = 0; b < B; ++b) w[b] = V{} + wf[b];
  const V alpha = V{} + alpha_f;
  std::size_t j = 0;
  for (; j + 2 * kLanes <= n; j += 2 * kLanes) {
    BlockSlice<B, Mode>(rows, n, j, w, alpha, acc, &t0);
    BlockSlice<B, Mode>(rows, n, j + kLanes, w, alpha, acc, &t1);
    Load(&x0, a + j);
    Load(&x1, a + j + kLanes);
    t0 = factor * (t0 * inv_sum - x0);
    t1 = factor * (t1 * inv_sum - x1);
    Store(out + j, t0);
    Store(out + j + kLanes, t1);
    MulAdd(&q0, t0, t0);
    MulAdd(&q1, t1, t1);
  }
  if (j + kLanes <= n) {
    BlockSlice<B, Mode>(rows, n, j, w, alpha, acc, &t0);
    Load(&x0, a + j);
    t0 = factor * (t0 * inv_sum - x0);
    Store(out + j, t0);
    MulAdd(&q0, t0, t0);
    j += kLanes;
  }
  q0 += q1;
  float sq = SumLanes(q0);
  for (; j < n; ++j) {
    const float t = factor * (BlockScalar<B, Mode>(rows, n, j, wf, alpha_f, acc) * inv_sum - a[j]);
    out[j] = t;
    sq += t * t;
  }
  return sq;
}

template <int B>
[[gnu::always_inline]] inline float BlockStep(const float* rows, std::size_t n, const float* wf, float alpha,
                                              AccMode mode, bool last, float* acc, const float* a, float inv_sum,
                                              float factor, float* out) {
  switch (mode) {
    case kStart:
      if (last) return BlockFinish<B, kStart>(rows, n, wf, alpha, acc, a, inv_sum, factor, out);
      BlockAccumulate<B, kStart>(rows, n, wf, alpha, acc);
      return 0.0f;
    case kAdd:
      if (last) return BlockFinish<B, kAdd>(rows, n, wf, alpha, acc, a, inv_sum, factor, out);
      BlockAccumulate<B, kAdd>(rows, n, wf, alpha, acc);
      return 0.0f;
    case kRescaleAdd:
      if (last) return BlockFinish<B, kRescaleAdd>(rows, n, wf, alpha, acc, a, inv_sum, factor, out);
      BlockAccumulate<B, kRescaleAdd>(rows, n, wf, alpha, acc);
      return 0.0f;
  }
  return 0.0f;
}

// The fused pass (see score_kernel.h): windows in blocks of kBlock rows; per block the dot
// products, the block's logits and exp(l − m) in double against the running max m, then
// the block's weighted rows into the accumulator while they are in L1. The last block
// writes the score itself.
float FusedScore(const FusedScoreInput& in, float* acc, float* out) {
  double running_max = -std::numeric_limits<double>::infinity();
  double sum = 0.0;
  float sq = 0.0f;
  for (std::size_t i0 = 0; i0 < in.count; i0 += kBlock) {
    const int nb = static_cast<int>(std::min<std::size_t>(kBlock, in.count - i0));
    const float* rows = in.windows + i0 * in.n;
    float dots[kBlock];
    switch (nb) {
      case 1: BlockDots<1>(rows, in.n, in.a_centred, dots); break;
      case 2: BlockDots<2>(rows, in.n, in.a_centred, dots); break;
      case 3: BlockDots<3>(rows, in.n, in.a_centred, dots); break;
      default: BlockDots<4>(rows, in.n, in.a_centred, dots); break;
    }
    // The logits of KernelDensity::Logits, in double: log w_i − (‖C_i‖² − 2 A'·C_i)/(2σ²).
    double logits[kBlock];
    double block_max = -std::numeric_limits<double>::infinity();
    for (int b = 0; b < nb; ++b) {
      const std::size_t i = i0 + static_cast<std::size_t>(b);
      logits[b] = static_cast<double>(in.log_prior[i]) -
                  (static_cast<double>(in.sq_norm[i]) - 2.0 * static_cast<double>(dots[b])) * in.inv_two_var;
      block_max = std::max(block_max, logits[b]);
    }
    AccMode mode = i0 == 0 ? kStart : kAdd;
    float alpha = 1.0f;
    if (block_max > running_max) {
      // Every weight stays <= 1: what was accumulated against the old max shrinks by
      // exp(m_old − m_new) (folded into this block's pass over the accumulator).
      if (i0 != 0) {
        const double rescale = std::exp(running_max - block_max);
        sum *= rescale;
        alpha = static_cast<float>(rescale);
        mode = kRescaleAdd;
      }
      running_max = block_max;
    }
    float wf[kBlock];
    for (int b = 0; b < nb; ++b) {
      const double e = std::exp(logits[b] - running_max);
      sum += e;
      wf[b] = static_cast<float>(e);
    }
    const bool last = i0 + static_cast<std::size_t>(nb) == in.count;
    // The largest term is exp(0) = 1, so sum >= 1.
    const float inv_sum = last ? static_cast<float>(1.0 / sum) : 0.0f;
#define TF_STEP(B) BlockStep<B>(rows, in.n, wf, alpha, mode, last, acc, in.a_centred, inv_sum, in.factor, out)
    switch (nb) {
      case 1: sq = TF_STEP(1); break;
      case 2: sq = TF_STEP(2); break;
      case 3: sq = TF_STEP(3); break;
      default: sq = TF_STEP(4); break;
    }
#undef TF_STEP
  }
  return sq;
}

// out = x − mu over n floats.
void Subtract(const float* x, const float* mu, float* out, std::size_t n) {
  V v, m;
  std::size_t j = 0;
  for (; j + kLanes <= n; j += kLanes) Load(&v, x + j), Load(&m, mu + j), v -= m, Store(out + j, v);
  for (; j < n; ++j) out[j] = x[j] - mu[j];
}

// True when every value of a and of b is finite and within ±bound; writes Σ b² into *b_sq.
// One comparison per value does both tests: |x| <= bound is false for ±Inf and for NaN (a
// NaN never wins a comparison). Two independent chains of each kind per loop.
bool BothWithinSquaredNorm(const float* a, const float* b, std::size_t n, float bound, float* b_sq) {
  const V limit = V{} + bound;
  VI ok0 = VI{} - 1, ok1 = VI{} - 1;
  V q0{}, q1{}, x, y;
  auto within = [&limit](VI* ok, const V& u, const V& v) {
    const V au = u < 0 ? -u : u;
    const V av = v < 0 ? -v : v;
    *ok &= (au <= limit) & (av <= limit);
  };
  std::size_t j = 0;
  for (; j + 2 * kLanes <= n; j += 2 * kLanes) {
    Load(&x, a + j), Load(&y, b + j), within(&ok0, x, y), MulAdd(&q0, y, y);
    Load(&x, a + j + kLanes), Load(&y, b + j + kLanes), within(&ok1, x, y), MulAdd(&q1, y, y);
  }
  for (; j + kLanes <= n; j += kLanes) Load(&x, a + j), Load(&y, b + j), within(&ok0, x, y), MulAdd(&q0, y, y);
  q0 += q1;
  ok0 &= ok1;
  float sq = SumLanes(q0);
  int lanes[kLanes];
  std::memcpy(lanes, &ok0, sizeof ok0);
  bool all = true;
  for (int l : lanes) all = all && l != 0;
  for (; j < n; ++j) {
    all = all && std::fabs(a[j]) <= bound && std::fabs(b[j]) <= bound;
    sq += b[j] * b[j];
  }
  *b_sq = sq;
  return all;
}

// out = sa · a + sb · b over n floats; returns Σ out².
float AddScaledSquaredNorm(const float* a, float sa, const float* b, float sb, float* out, std::size_t n) {
  const V va = V{} + sa, vb = V{} + sb;
  V q0{}, q1{}, x, y, t;
  std::size_t j = 0;
  for (; j + 2 * kLanes <= n; j += 2 * kLanes) {
    Load(&x, a + j), Load(&y, b + j), t = vb * y, MulAdd(&t, va, x), Store(out + j, t), MulAdd(&q0, t, t);
    Load(&x, a + j + kLanes), Load(&y, b + j + kLanes), t = vb * y, MulAdd(&t, va, x), Store(out + j + kLanes, t),
        MulAdd(&q1, t, t);
  }
  for (; j + kLanes <= n; j += kLanes) {
    Load(&x, a + j), Load(&y, b + j), t = vb * y, MulAdd(&t, va, x), Store(out + j, t), MulAdd(&q0, t, t);
  }
  q0 += q1;
  float sq = SumLanes(q0);
  for (; j < n; ++j) {
    out[j] = sa * a[j] + sb * b[j];
    sq += out[j] * out[j];
  }
  return sq;
}
