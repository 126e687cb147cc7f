// The bodies of the fused score kernels. guidance/score_kernel.cc includes this file once
// per instruction set, each time in its own namespace and under its own
// `#pragma GCC target`: TF_KERNEL_BYTES is the vector width (32: eight floats),
// TF_KERNEL_FMA is defined where the build has the 256-bit fused multiply-add (otherwise a
// separate multiply and add). Not a header: no include guard and no includes, on purpose.

// kLanes float lanes (GCC vector extension): one AVX register, or two SSE registers in the
// baseline build. Loads go through memcpy, so no alignment is assumed.
// Vectors pass by pointer and reference, never by value, so that no ABI depends on the ISA.
using V = float __attribute__((vector_size(TF_KERNEL_BYTES)));
using VI = int __attribute__((vector_size(TF_KERNEL_BYTES)));  // comparison results
constexpr std::size_t kLanes = TF_KERNEL_BYTES / sizeof(float);

[[gnu::always_inline]] inline void Load(V* v, const float* p) { std::memcpy(v, p, sizeof *v); }
[[gnu::always_inline]] inline void Store(float* p, const V& v) { std::memcpy(p, &v, sizeof v); }

// *acc += a · b: one fused multiply-add (a single rounding) where the build has FMA.
[[gnu::always_inline]] inline void MulAdd(V* acc, const V& a, const V& b) {
#if defined(TF_KERNEL_FMA)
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

// The blocked layout (score_kernel.h) is walked chunk by chunk with a pointer: chunk c of
// a block of B rows holds kChunk columns of row 0, then of row 1, ... (B · kChunk floats),
// kPer vectors per row.
constexpr std::size_t kPer = kChunk / kLanes;
static_assert(kChunk % kLanes == 0);

// dots[b] = C_b · a for the B <= 4 rows C_b of a (partial) block, stride columns each,
// zero-padded. One load of `a` serves B rows, 2·B independent chains hide the multiply-add
// latency, and the loads walk the block in address order (one stream for the prefetcher).
// The accumulators are named, not an array: GCC zeroes an array of vectors through memory.
template <int B>
[[gnu::always_inline]] inline void BlockDots(const float* block, std::size_t stride, const float* a,
                                             float* dots) {
  static_assert(B >= 1 && B <= 4);
  V s00{}, s01{}, s10{}, s11{}, s20{}, s21{}, s30{}, s31{}, x, r;
  auto chunk = [&](const float* q, const float* x_at, V* t0, V* t1, V* t2, V* t3) {
    for (std::size_t v = 0; v < kPer; ++v, q += kLanes, x_at += kLanes) {
      Load(&x, x_at);
      Load(&r, q), MulAdd(t0, r, x);
      if constexpr (B > 1) Load(&r, q + kChunk), MulAdd(t1, r, x);
      if constexpr (B > 2) Load(&r, q + 2 * kChunk), MulAdd(t2, r, x);
      if constexpr (B > 3) Load(&r, q + 3 * kChunk), MulAdd(t3, r, x);
    }
  };
  const std::size_t chunks = stride / kChunk;
  const float* q = block;
  std::size_t c = 0;
  for (; c + 2 <= chunks; c += 2, q += 2 * B * kChunk) {
    chunk(q, a + c * kChunk, &s00, &s10, &s20, &s30);
    chunk(q + B * kChunk, a + (c + 1) * kChunk, &s01, &s11, &s21, &s31);
  }
  if (c < chunks) chunk(q, a + c * kChunk, &s00, &s10, &s20, &s30);
  dots[0] = SumLanes(s00 + s01);
  if constexpr (B > 1) dots[1] = SumLanes(s10 + s11);
  if constexpr (B > 2) dots[2] = SumLanes(s20 + s21);
  if constexpr (B > 3) dots[3] = SumLanes(s30 + s31);
}

// The same for 4 < B <= 8 rows: one slice of columns per step and one chain per row.
template <int B>
[[gnu::always_inline]] inline void WideBlockDots(const float* block, std::size_t stride, const float* a,
                                                 float* dots) {
  static_assert(B > 4 && B <= 8);
  V s0{}, s1{}, s2{}, s3{}, s4{}, s5{}, s6{}, s7{}, x, r;
  const float* q = block;
  for (std::size_t c = 0; c < stride; c += kChunk, q += B * kChunk) {
    for (std::size_t v = 0; v < kPer; ++v) {
      const float* p = q + v * kLanes;
      Load(&x, a + c + v * kLanes);
      Load(&r, p), MulAdd(&s0, r, x);
      Load(&r, p + kChunk), MulAdd(&s1, r, x);
      Load(&r, p + 2 * kChunk), MulAdd(&s2, r, x);
      Load(&r, p + 3 * kChunk), MulAdd(&s3, r, x);
      Load(&r, p + 4 * kChunk), MulAdd(&s4, r, x);
      if constexpr (B > 5) Load(&r, p + 5 * kChunk), MulAdd(&s5, r, x);
      if constexpr (B > 6) Load(&r, p + 6 * kChunk), MulAdd(&s6, r, x);
      if constexpr (B > 7) Load(&r, p + 7 * kChunk), MulAdd(&s7, r, x);
    }
  }
  dots[0] = SumLanes(s0), dots[1] = SumLanes(s1), dots[2] = SumLanes(s2), dots[3] = SumLanes(s3);
  dots[4] = SumLanes(s4);
  if constexpr (B > 5) dots[5] = SumLanes(s5);
  if constexpr (B > 6) dots[6] = SumLanes(s6);
  if constexpr (B > 7) dots[7] = SumLanes(s7);
}

// How a block's weighted rows join the accumulator: the first block starts it, later ones
// add to it, rescaled by alpha = exp(m_old − m_new) when the block raised the running max.
enum AccMode { kStart, kAdd, kRescaleAdd };

// t = (acc[j..j+kLanes) scaled as `Mode` says) + Σ_b w_b C_b[j..j+kLanes), the rows' slices
// at q, q + kChunk, ...
template <int B, AccMode Mode>
[[gnu::always_inline]] inline void BlockSlice(const float* q, const V* w, const V& alpha, const float* acc_at,
                                              V* t) {
  V r;
  if constexpr (Mode == kStart) {
    *t = V{};
  } else {
    Load(t, acc_at);
    if constexpr (Mode == kRescaleAdd) *t *= alpha;
  }
  for (int b = 0; b < B; ++b) Load(&r, q + static_cast<std::size_t>(b) * kChunk), MulAdd(t, w[b], r);
}

// acc = (acc scaled as `Mode` says) + Σ_b w_b C_b over the stride columns, while the block's
// rows are still in L1.
template <int B, AccMode Mode>
[[gnu::always_inline]] inline void BlockAccumulate(const float* block, std::size_t stride, const float* wf,
                                                   float alpha_f, float* acc) {
  V w[B], t;
  for (int b = 0; b < B; ++b) w[b] = V{} + wf[b];
  const V alpha = V{} + alpha_f;
  const float* q = block;
  for (std::size_t c = 0; c < stride; c += kChunk, q += B * kChunk) {
    for (std::size_t v = 0; v < kPer; ++v) {
      BlockSlice<B, Mode>(q + v * kLanes, w, alpha, acc + c + v * kLanes, &t);
      Store(acc + c + v * kLanes, t);
    }
  }
}

// The last block: out = factor · ((acc scaled) + Σ_b w_b C_b) · inv_sum − A') for the n
// true columns (out may be acc itself); returns Σ out². The padded columns of a partial
// last vector come out exactly 0 (zero rows, zero A') and are not stored.
template <int B, AccMode Mode>
[[gnu::always_inline]] inline float BlockFinish(const float* block, std::size_t n, const float* wf,
                                                float alpha_f, const float* acc, const float* a,
                                                float inv_sum, float factor, float* out) {
  V w[B], t, x, q0{}, q1{};
  for (int b = 0; b < B; ++b) w[b] = V{} + wf[b];
  const V alpha = V{} + alpha_f;
  const float* q = block;
  std::size_t j = 0;
  for (; j + kChunk <= n; j += kChunk, q += B * kChunk) {
    for (std::size_t v = 0; v < kPer; ++v) {
      BlockSlice<B, Mode>(q + v * kLanes, w, alpha, acc + j + v * kLanes, &t);
      Load(&x, a + j + v * kLanes);
      t = factor * (t * inv_sum - x);
      Store(out + j + v * kLanes, t);
      MulAdd(v % 2 == 0 ? &q0 : &q1, t, t);
    }
  }
  // The last, partial chunk.
  for (std::size_t v = 0; j + v * kLanes < n; ++v) {
    BlockSlice<B, Mode>(q + v * kLanes, w, alpha, acc + j + v * kLanes, &t);
    Load(&x, a + j + v * kLanes);
    t = factor * (t * inv_sum - x);
    std::memcpy(out + j + v * kLanes, &t, std::min(kLanes, n - j - v * kLanes) * sizeof(float));
    MulAdd(&q0, t, t);
  }
  q0 += q1;
  return SumLanes(q0);
}

template <int B>
[[gnu::always_inline]] inline float BlockStep(const float* block, std::size_t stride, std::size_t n,
                                              const float* wf, float alpha, AccMode mode, bool last,
                                              float* acc, const float* a, float inv_sum, float factor,
                                              float* out) {
  switch (mode) {
    case kStart:
      if (last) return BlockFinish<B, kStart>(block, n, wf, alpha, acc, a, inv_sum, factor, out);
      BlockAccumulate<B, kStart>(block, stride, wf, alpha, acc);
      return 0.0f;
    case kAdd:
      if (last) return BlockFinish<B, kAdd>(block, n, wf, alpha, acc, a, inv_sum, factor, out);
      BlockAccumulate<B, kAdd>(block, stride, wf, alpha, acc);
      return 0.0f;
    case kRescaleAdd:
      if (last) return BlockFinish<B, kRescaleAdd>(block, n, wf, alpha, acc, a, inv_sum, factor, out);
      BlockAccumulate<B, kRescaleAdd>(block, stride, wf, alpha, acc);
      return 0.0f;
  }
  return 0.0f;
}

// The fused pass (see score_kernel.h): windows in blocks of kBlock rows; per block the dot
// products, the block's logits (double) and weights exp(l − m) against the running max m,
// then the block's weighted rows into the accumulator while they are still near. The last
// block writes the score itself.
float FusedScore(const FusedScoreInput& in, float* acc, float* out) {
  double running_max = -std::numeric_limits<double>::infinity();
  double sum = 0.0;
  float sq = 0.0f;
  for (std::size_t i0 = 0; i0 < in.count; i0 += kBlock) {
    const int nb = static_cast<int>(std::min<std::size_t>(kBlock, in.count - i0));
    const float* block = in.windows + i0 * in.stride;
    float dots[kBlock];
    switch (nb) {
      case 1:
        BlockDots<1>(block, in.stride, in.a_centred, dots);
        break;
      case 2:
        BlockDots<2>(block, in.stride, in.a_centred, dots);
        break;
      case 3:
        BlockDots<3>(block, in.stride, in.a_centred, dots);
        break;
      case 4:
        BlockDots<4>(block, in.stride, in.a_centred, dots);
        break;
      case 5:
        WideBlockDots<5>(block, in.stride, in.a_centred, dots);
        break;
      case 6:
        WideBlockDots<6>(block, in.stride, in.a_centred, dots);
        break;
      case 7:
        WideBlockDots<7>(block, in.stride, in.a_centred, dots);
        break;
      default:
        WideBlockDots<8>(block, in.stride, in.a_centred, dots);
        break;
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
    // exp(l − m) <= 1 in float, summed in double. The weight is rounded to float anyway,
    // and expf errs by an ulp or so as that rounding does; rounding l − m to float moves a
    // weight by at most 6e-8 · |l − m| relative, so the score by at most
    // 6e-8 · max_x x·e^−x ≈ 2e-8 relative. A window whose prior is 0 (log w = −inf,
    // after a similarity of 1e38 took all the prior) has weight 0, also while every window
    // so far had one and m is still −inf (−inf − −inf would be NaN).
    float wf[kBlock];
    for (int b = 0; b < nb; ++b) {
      const float e = logits[b] == -std::numeric_limits<double>::infinity()
                          ? 0.0f
                          : std::exp(static_cast<float>(logits[b] - running_max));
      sum += e;
      wf[b] = e;
    }
    const bool last = i0 + static_cast<std::size_t>(nb) == in.count;
    // The largest term is exp(0) = 1, so sum >= 1.
    const float inv_sum = last ? static_cast<float>(1.0 / sum) : 0.0f;
#define TF_STEP(B) \
  BlockStep<B>(block, in.stride, in.n, wf, alpha, mode, last, acc, in.a_centred, inv_sum, in.factor, out)
    switch (nb) {
      case 1:
        sq = TF_STEP(1);
        break;
      case 2:
        sq = TF_STEP(2);
        break;
      case 3:
        sq = TF_STEP(3);
        break;
      case 4:
        sq = TF_STEP(4);
        break;
      case 5:
        sq = TF_STEP(5);
        break;
      case 6:
        sq = TF_STEP(6);
        break;
      case 7:
        sq = TF_STEP(7);
        break;
      default:
        sq = TF_STEP(8);
        break;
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
  for (; j + kLanes <= n; j += kLanes)
    Load(&x, a + j), Load(&y, b + j), within(&ok0, x, y), MulAdd(&q0, y, y);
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
    Load(&x, a + j + kLanes), Load(&y, b + j + kLanes), t = vb * y, MulAdd(&t, va, x),
                                                        Store(out + j + kLanes, t), MulAdd(&q1, t, t);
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
