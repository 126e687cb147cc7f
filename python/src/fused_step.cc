// traceflow._core._FusedStep: traceflow.torch's fused guidance step on host memory, the CPU
// backend of TorchGuidance ("native"; docs/python.md, "Guidance on the policy's tensors").
//
// The same formulation as python/traceflow/torch.py's _fused_step, from the same constants
// TorchGuidance precomputes once per query (centred windows W, logit offsets b, 1/σ², the
// coefficients and caps, the centre c), in the same working dtype (float64 by default, so
// its precision is the torch path's, not the float32 GuidanceField's):
//
//   a = A_t[:, :d_robot] − c;  r = softmax(b + (W·a)/σ²);  u = r W − a   (per outcome)
//   bounded: f = coef · min(λ, cap·‖v‖/‖u‖);  g = Σ f u, then g · min(1, c_total‖v‖/‖g‖)
//   direct:  g = Σ coef · λ · u
//
// A step is one call for the whole batch: A_t and v are read in place through their
// strides (torch CPU tensors, float32 or float64, no copy), g is written into a new
// contiguous B × H × d array of A_t's dtype (padded columns 0). The value checks (finite,
// within ±1e9) run over all of A_t, then all of v, before anything is computed. λ is the C++
// Lambda; λ = 0 (t <= t_cut) or no outcome gives exactly zero with no kernel math.
//
// Written for the memory layout as guidance/score_kernel.h is (its passes are bound by
// loads): the windows are stored blocked, chunk b of every window together, so the logits'
// pass and the weighted sum each read them as one stream in address order; an x86-64-v3
// (AVX2+FMA) clone of the passes is chosen at load time where the CPU has it.
//
// Thread safety: immutable after construction; the per-step scratch is thread-local, so
// one object may serve several threads at once (Run releases the GIL).
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <memory>
#include <vector>

#include <pybind11/stl.h>

#include "python/src/bindings.h"

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && !defined(TRACEFLOW_NO_MULTIVERSION)
// x86-64-v3 (AVX2+FMA) clones chosen at load time on CPUs that have them (as
// guidance/kernel_density.cc; FMA contraction needs -ffp-contract=fast, python/CMakeLists.txt).
#define TF_FUSED_MULTIVERSION __attribute__((target_clones("arch=x86-64-v3", "default")))
#else
#define TF_FUSED_MULTIVERSION
#endif

namespace traceflow::python {
namespace {

constexpr double kMaxMagnitude = 1e9;  // kMaxGuidanceMagnitude, guidance/guidance_field.h

// 32 bytes of lanes (GCC vector extension): one AVX register, or two SSE ones in the
// baseline clone; loads and stores go through memcpy (no alignment assumed).
using D4 = double __attribute__((vector_size(32)));
using F8 = float __attribute__((vector_size(32)));
template <typename T>
struct Lanes;
template <>
struct Lanes<double> {
  using V = D4;
  static constexpr std::size_t kCount = 4;
};
template <>
struct Lanes<float> {
  using V = F8;
  static constexpr std::size_t kCount = 8;
};

// Σ x_i y_i
template <typename T>
[[gnu::always_inline]] inline T DotBody(const T* x, const T* y, std::size_t n) {
  using V = typename Lanes<T>::V;
  constexpr std::size_t kL = Lanes<T>::kCount;
  V s0 = {}, s1 = {}, s2 = {}, s3 = {};  // four independent sums: the adds' latencies overlap
  std::size_t i = 0;
  for (; i + 4 * kL <= n; i += 4 * kL) {
    V x0, y0, x1, y1, x2, y2, x3, y3;
    std::memcpy(&x0, x + i, sizeof x0);
    std::memcpy(&y0, y + i, sizeof y0);
    std::memcpy(&x1, x + i + kL, sizeof x1);
    std::memcpy(&y1, y + i + kL, sizeof y1);
    std::memcpy(&x2, x + i + 2 * kL, sizeof x2);
    std::memcpy(&y2, y + i + 2 * kL, sizeof y2);
    std::memcpy(&x3, x + i + 3 * kL, sizeof x3);
    std::memcpy(&y3, y + i + 3 * kL, sizeof y3);
    s0 += x0 * y0;
    s1 += x1 * y1;
    s2 += x2 * y2;
    s3 += x3 * y3;
  }
  for (; i + kL <= n; i += kL) {
    V xv, yv;
    std::memcpy(&xv, x + i, sizeof xv);
    std::memcpy(&yv, y + i, sizeof yv);
    s0 += xv * yv;
  }
  const V total = (s0 + s1) + (s2 + s3);
  T sum = 0;
  for (std::size_t j = 0; j < kL; ++j) sum += total[j];
  for (; i < n; ++i) sum += x[i] * y[i];
  return sum;
}

// The blocked layout of the windows (as guidance/score_kernel.h's, for the same reason: the
// passes are bound by loads, and one stream in address order reads fastest): rows padded to
// a multiple of kChunk<T> entries (four vectors), and chunk b of every row stored together,
// so wb[(b·k + i)·chunk + j] is entry b·chunk + j of row i.
template <typename T>
inline constexpr std::size_t kChunk = 4 * Lanes<T>::kCount;

// dots[i] = Σ_j W_ij a_j for the k rows of the blocked windows wb (nb chunks; a padded).
template <typename T>
[[gnu::always_inline]] inline void BlockedDotsBody(const T* wb, std::size_t k, std::size_t nb, const T* a,
                                                   T* acc, T* dots) {
  using V = typename Lanes<T>::V;
  constexpr std::size_t kL = Lanes<T>::kCount;
  std::fill(acc, acc + k * kL, T(0));
  for (std::size_t b = 0; b < nb; ++b) {
    V a0, a1, a2, a3;
    const T* ab = a + b * kChunk<T>;
    std::memcpy(&a0, ab, sizeof a0);
    std::memcpy(&a1, ab + kL, sizeof a1);
    std::memcpy(&a2, ab + 2 * kL, sizeof a2);
    std::memcpy(&a3, ab + 3 * kL, sizeof a3);
    const T* row = wb + b * k * kChunk<T>;
    for (std::size_t i = 0; i < k; ++i, row += kChunk<T>) {
      V w0, w1, w2, w3;
      std::memcpy(&w0, row, sizeof w0);
      std::memcpy(&w1, row + kL, sizeof w1);
      std::memcpy(&w2, row + 2 * kL, sizeof w2);
      std::memcpy(&w3, row + 3 * kL, sizeof w3);
      V s;
      std::memcpy(&s, acc + i * kL, sizeof s);
      s += (w0 * a0 + w1 * a1) + (w2 * a2 + w3 * a3);
      std::memcpy(acc + i * kL, &s, sizeof s);
    }
  }
  for (std::size_t i = 0; i < k; ++i) {
    T sum = 0;
    for (std::size_t j = 0; j < kL; ++j) sum += acc[i * kL + j];
    dots[i] = sum;
  }
}

// u = Σ_i r_i W_i − base over the blocked windows (u and base padded to nb chunks).
template <typename T>
[[gnu::always_inline]] inline void BlockedWeightedSumBody(const T* wb, const T* r, std::size_t k,
                                                          std::size_t nb, const T* base, T* u) {
  using V = typename Lanes<T>::V;
  constexpr std::size_t kL = Lanes<T>::kCount;
  for (std::size_t b = 0; b < nb; ++b) {
    V u0, u1, u2, u3;
    const std::size_t j = b * kChunk<T>;
    std::memcpy(&u0, base + j, sizeof u0);
    std::memcpy(&u1, base + j + kL, sizeof u1);
    std::memcpy(&u2, base + j + 2 * kL, sizeof u2);
    std::memcpy(&u3, base + j + 3 * kL, sizeof u3);
    u0 = -u0;
    u1 = -u1;
    u2 = -u2;
    u3 = -u3;
    const T* row = wb + b * k * kChunk<T>;
    for (std::size_t i = 0; i < k; ++i, row += kChunk<T>) {
      const T ri = r[i];
      V w0, w1, w2, w3;
      std::memcpy(&w0, row, sizeof w0);
      std::memcpy(&w1, row + kL, sizeof w1);
      std::memcpy(&w2, row + 2 * kL, sizeof w2);
      std::memcpy(&w3, row + 3 * kL, sizeof w3);
      u0 += ri * w0;
      u1 += ri * w1;
      u2 += ri * w2;
      u3 += ri * w3;
    }
    std::memcpy(u + j, &u0, sizeof u0);
    std::memcpy(u + j + kL, &u1, sizeof u1);
    std::memcpy(u + j + 2 * kL, &u2, sizeof u2);
    std::memcpy(u + j + 3 * kL, &u3, sizeof u3);
  }
}

// y += alpha · x
template <typename T>
[[gnu::always_inline]] inline void AxpyBody(T alpha, const T* x, T* y, std::size_t n) {
  using V = typename Lanes<T>::V;
  constexpr std::size_t kL = Lanes<T>::kCount;
  std::size_t i = 0;
  for (; i + kL <= n; i += kL) {
    V xv, yv;
    std::memcpy(&xv, x + i, sizeof xv);
    std::memcpy(&yv, y + i, sizeof yv);
    yv += alpha * xv;
    std::memcpy(y + i, &yv, sizeof yv);
  }
  for (; i < n; ++i) y[i] += alpha * x[i];
}

TF_FUSED_MULTIVERSION double Dot(const double* x, const double* y, std::size_t n) { return DotBody(x, y, n); }
TF_FUSED_MULTIVERSION float Dot(const float* x, const float* y, std::size_t n) { return DotBody(x, y, n); }
TF_FUSED_MULTIVERSION void Axpy(double a, const double* x, double* y, std::size_t n) { AxpyBody(a, x, y, n); }
TF_FUSED_MULTIVERSION void Axpy(float a, const float* x, float* y, std::size_t n) { AxpyBody(a, x, y, n); }
// (acc: scratch of k vectors' worth of entries.)
TF_FUSED_MULTIVERSION void BlockedDots(const double* wb, std::size_t k, std::size_t nb, const double* a,
                                       double* acc, double* dots) {
  BlockedDotsBody(wb, k, nb, a, acc, dots);
}
TF_FUSED_MULTIVERSION void BlockedDots(const float* wb, std::size_t k, std::size_t nb, const float* a,
                                       float* acc, float* dots) {
  BlockedDotsBody(wb, k, nb, a, acc, dots);
}
TF_FUSED_MULTIVERSION void BlockedWeightedSum(const double* wb, const double* r, std::size_t k,
                                              std::size_t nb, const double* base, double* u) {
  BlockedWeightedSumBody(wb, r, k, nb, base, u);
}
TF_FUSED_MULTIVERSION void BlockedWeightedSum(const float* wb, const float* r, std::size_t k, std::size_t nb,
                                              const float* base, float* u) {
  BlockedWeightedSumBody(wb, r, k, nb, base, u);
}

// A strided B × H × d view of a caller's float32 or float64 buffer (element strides).
struct View {
  std::uintptr_t data = 0;
  bool f64 = false;
  std::array<py::ssize_t, 3> strides{};
};

// Whether every one of n contiguous entries is within ±1e9 (NaN is not).
template <typename S>
[[gnu::always_inline]] inline bool InRangeBody(const S* p, std::size_t n) {
  using V = typename Lanes<S>::V;
  constexpr std::size_t kL = Lanes<S>::kCount;
  constexpr S kLimit = static_cast<S>(kMaxMagnitude);
  auto ok = (V{} == V{});  // all lanes true
  std::size_t i = 0;
  for (; i + kL <= n; i += kL) {
    V x;
    std::memcpy(&x, p + i, sizeof x);
    ok &= (x <= kLimit) & (x >= -kLimit);
  }
  for (std::size_t j = 0; j < kL; ++j) {
    if (!ok[j]) return false;
  }
  for (; i < n; ++i) {
    if (!(std::abs(p[i]) <= kLimit)) return false;
  }
  return true;
}

TF_FUSED_MULTIVERSION bool InRange(const double* p, std::size_t n) { return InRangeBody(p, n); }
TF_FUSED_MULTIVERSION bool InRange(const float* p, std::size_t n) { return InRangeBody(p, n); }

// 0: every entry finite and within ±1e9; 1: some entry non-finite; 2: some finite entry
// beyond ±1e9 (and none non-finite), as TorchGuidance's CPU check names them.
template <typename S>
int CheckValues(const S* p, const std::array<py::ssize_t, 3>& st, py::ssize_t batch, int h, int d) {
  bool all_in_range = true;
  for (py::ssize_t b = 0; b < batch && all_in_range; ++b) {
    for (int j = 0; j < h && all_in_range; ++j) {
      const S* row = p + b * st[0] + j * st[1];
      if (st[2] == 1) {
        all_in_range = InRange(row, static_cast<std::size_t>(d));
      } else {
        for (int c = 0; c < d && all_in_range; ++c)
          all_in_range = std::abs(row[c * st[2]]) <= static_cast<S>(kMaxMagnitude);
      }
    }
  }
  if (all_in_range) return 0;
  for (py::ssize_t b = 0; b < batch; ++b) {  // the slow pass: is any entry non-finite?
    for (int j = 0; j < h; ++j) {
      for (int c = 0; c < d; ++c) {
        if (!std::isfinite(p[b * st[0] + j * st[1] + c * st[2]])) return 1;
      }
    }
  }
  return 2;
}

int CheckView(const View& v, py::ssize_t batch, int h, int d) {
  return v.f64 ? CheckValues(reinterpret_cast<const double*>(v.data), v.strides, batch, h, d)
               : CheckValues(reinterpret_cast<const float*>(v.data), v.strides, batch, h, d);
}

// T: the working dtype (the torch path's: float64 by default, or float32).
template <typename T>
class FusedStep {
 public:
  struct Outcome {
    std::vector<T> windows;  // K × N, centred on c, in the blocked layout (kChunk)
    std::vector<T> offsets;  // K logit offsets b_i
    T inv_var = 0;           // 1/σ²
    std::size_t count = 0;
  };

  FusedStep(const guidance::GuidanceConfig& config, std::vector<Outcome> sets, std::vector<T> coef,
            std::vector<T> cap_scale, std::vector<T> centre, int h, int d, int dr, bool bounded)
      : config_(config),
        sets_(std::move(sets)),
        coef_(std::move(coef)),
        cap_scale_(std::move(cap_scale)),
        centre_(std::move(centre)),
        h_(h),
        d_(d),
        dr_(dr),
        bounded_(bounded) {
    for (const Outcome& o : sets_) max_count_ = std::max(max_count_, o.count);
  }

  // g for every row into `out` (contiguous B × H × d of x's dtype) at solver time t, or at
  // t_rows[b] (B float32 times) when t_rows is non-null; λ is the C++ Lambda (the field's).
  // Returns CheckView's code for A_t (1, 2) or v (3, 4), 0 when g was written.
  int Run(const View& x, const View& v, py::ssize_t batch, float t, const float* t_rows, void* out) const {
    if (int bad = CheckView(x, batch, h_, d_)) return bad;
    if (int bad = CheckView(v, batch, h_, d_)) return 2 + bad;
    if (x.f64) return RunAs<double>(x, v, batch, t, t_rows, static_cast<double*>(out));
    return RunAs<float>(x, v, batch, t, t_rows, static_cast<float*>(out));
  }

 private:
  template <typename TX>
  int RunAs(const View& x, const View& v, py::ssize_t batch, float t, const float* t_rows, TX* out) const {
    const auto* xp = reinterpret_cast<const TX*>(x.data);
    const float lam = config_.Lambda(t);
    for (py::ssize_t b = 0; b < batch; ++b) {
      const T row_lam = static_cast<T>(t_rows ? config_.Lambda(t_rows[b]) : lam);
      TX* g_out = out + b * h_ * d_;
      if (row_lam == T(0) || sets_.empty()) {
        std::fill(g_out, g_out + h_ * d_, TX(0));
        continue;
      }
      if (v.f64) {
        Row(xp + b * x.strides[0], x.strides, reinterpret_cast<const double*>(v.data) + b * v.strides[0],
            v.strides, row_lam, g_out);
      } else {
        Row(xp + b * x.strides[0], x.strides, reinterpret_cast<const float*>(v.data) + b * v.strides[0],
            v.strides, row_lam, g_out);
      }
    }
    return 0;
  }

  // One row: x and v its H × d blocks (element strides st[1], st[2]), out its contiguous g.
  template <typename TX, typename TV>
  void Row(const TX* x, const std::array<py::ssize_t, 3>& xst, const TV* v,
           const std::array<py::ssize_t, 3>& vst, T lam, TX* out) const {
    const std::size_t n = static_cast<std::size_t>(h_) * static_cast<std::size_t>(dr_);
    const std::size_t ny = sets_.size();
    const std::size_t nb = (n + kChunk<T> - 1) / kChunk<T>, np = nb * kChunk<T>;
    thread_local std::vector<T> scratch;
    scratch.resize(np * (ny + 2) + max_count_ * (1 + Lanes<T>::kCount));
    T* a = scratch.data();  // A_t's active block − c, zero-padded to np
    T* g = a + np;
    T* u = g + np;            // ny × np
    T* r = u + ny * np;       // logits, then responsibilities, of one outcome
    T* acc = r + max_count_;  // the dot products' partial sums
    std::fill(a + n, a + np, T(0));
    // In the promoted dtype, then cast (torch: sub(x, c) then .to(T)).
    using P = decltype(TX{} + T{});
    for (int j = 0; j < h_; ++j) {
      for (int c = 0; c < dr_; ++c) {
        const std::size_t k = static_cast<std::size_t>(j * dr_ + c);
        a[k] = static_cast<T>(static_cast<P>(x[j * xst[1] + c * xst[2]]) - static_cast<P>(centre_[k]));
      }
    }
    T v_norm = 0;  // ‖v's active block‖ in T (torch: vector_norm(v, dtype=T)); bounded mode only
    if (bounded_) {
      for (int j = 0; j < h_; ++j) {
        for (int c = 0; c < dr_; ++c) g[j * dr_ + c] = static_cast<T>(v[j * vst[1] + c * vst[2]]);
      }
      v_norm = std::sqrt(Dot(g, g, n));
    }
    const T tiny = std::numeric_limits<T>::min();
    std::fill(g, g + n, T(0));
    std::array<T, 2> f{};
    for (std::size_t y = 0; y < ny; ++y) {
      const Outcome& o = sets_[y];
      T top = -std::numeric_limits<T>::infinity();
      BlockedDots(o.windows.data(), o.count, nb, a, acc, r);
      for (std::size_t i = 0; i < o.count; ++i) {
        r[i] = o.offsets[i] + o.inv_var * r[i];
        top = std::max(top, r[i]);
      }
      T sum = 0;
      for (std::size_t i = 0; i < o.count; ++i) sum += (r[i] = std::exp(r[i] - top));
      for (std::size_t i = 0; i < o.count; ++i) r[i] /= sum;
      T* uy = u + y * np;
      BlockedWeightedSum(o.windows.data(), r, o.count, nb, a, uy);  // Σ r_i (A_i − c) − a
      if (bounded_) {
        const T ratio = v_norm * cap_scale_[y] / std::max(std::sqrt(Dot(uy, uy, n)), tiny);
        f[y] = std::min(ratio, lam) * coef_[y];
      } else {
        f[y] = coef_[y] * lam;
      }
      Axpy(f[y], uy, g, n);
    }
    const T total =
        bounded_ ? std::min(T(1), v_norm * cap_scale_[ny] / std::max(std::sqrt(Dot(g, g, n)), tiny)) : T(1);
    for (int j = 0; j < h_; ++j) {
      TX* row = out + j * d_;
      const T* gj = g + j * dr_;
      for (int c = 0; c < dr_; ++c) row[c] = static_cast<TX>(bounded_ ? gj[c] * total : gj[c]);
      std::fill(row + dr_, row + d_, TX(0));
    }
  }

  guidance::GuidanceConfig config_;
  std::vector<Outcome> sets_;
  std::vector<T> coef_;
  std::vector<T> cap_scale_;  // per outcome, then c_total
  std::vector<T> centre_;
  int h_, d_, dr_;
  bool bounded_;
  std::size_t max_count_ = 0;
};

using DoubleArray = py::array_t<double, py::array::c_style | py::array::forcecast>;

template <typename T>
std::vector<T> Copy(const DoubleArray& a) {
  return std::vector<T>(a.data(), a.data() + a.size());
}

// K × N windows in the blocked layout (kChunk<T>), zero-padded.
template <typename T>
std::vector<T> Blocked(const DoubleArray& w) {
  const auto k = static_cast<std::size_t>(w.shape(0)), n = static_cast<std::size_t>(w.shape(1));
  const std::size_t c = kChunk<T>, nb = (n + c - 1) / c;
  std::vector<T> out(nb * k * c, T(0));
  for (std::size_t i = 0; i < k; ++i) {
    for (std::size_t j = 0; j < n; ++j)
      out[(j / c * k + i) * c + j % c] = static_cast<T>(w.data()[i * n + j]);
  }
  return out;
}

// The binding's object: the step in the working dtype TorchGuidance chose.
class PyFusedStep {
 public:
  PyFusedStep(py::handle config, const py::list& sets, const DoubleArray& coef, const DoubleArray& cap_scale,
              const DoubleArray& centre, int h, int d, int dr, bool bounded, bool f64)
      : h_(h), d_(d) {
    const guidance::GuidanceConfig cfg = GuidanceConfigFrom(config);
    ThrowIfError(cfg.Validate());
    if (h < 1 || d < 1 || dr < 1 || dr > d) ThrowInvalid("_FusedStep: bad shape");
    const auto n = static_cast<py::ssize_t>(h) * dr;
    if (centre.size() != n) ThrowInvalid("_FusedStep: centre must hold H·d_robot values");
    if (sets.size() > 2 || coef.size() != static_cast<py::ssize_t>(sets.size()) ||
        cap_scale.size() != coef.size() + 1) {
      ThrowInvalid("_FusedStep: one coefficient per outcome (at most two), one cap more");
    }
    if (f64) {
      f64_ = Make<double>(cfg, sets, coef, cap_scale, centre, n, dr, bounded);
    } else {
      f32_ = Make<float>(cfg, sets, coef, cap_scale, centre, n, dr, bounded);
    }
  }

  // A new (H, d) or (B, H, d) array of x's dtype holding g, or the check's code (int).
  py::object Run(std::uintptr_t x, bool x_f64, py::ssize_t xs0, py::ssize_t xs1, py::ssize_t xs2,
                 std::uintptr_t v, bool v_f64, py::ssize_t vs0, py::ssize_t vs1, py::ssize_t vs2,
                 py::ssize_t batch, float t, std::uintptr_t t_rows, bool unbatched) const {
    const View xv{x, x_f64, {xs0, xs1, xs2}}, vv{v, v_f64, {vs0, vs1, vs2}};
    std::vector<py::ssize_t> shape{batch, h_, d_};
    if (unbatched) shape.erase(shape.begin());
    py::array out = x_f64 ? py::array(py::array_t<double>(shape)) : py::array(py::array_t<float>(shape));
    void* data = out.mutable_data();
    const auto* rows = reinterpret_cast<const float*>(t_rows);
    int bad;
    {
      py::gil_scoped_release release;
      bad = f64_ ? f64_->Run(xv, vv, batch, t, rows, data) : f32_->Run(xv, vv, batch, t, rows, data);
    }
    if (bad) return py::int_(bad);
    return out;
  }

 private:
  template <typename T>
  std::unique_ptr<FusedStep<T>> Make(const guidance::GuidanceConfig& cfg, const py::list& sets,
                                     const DoubleArray& coef, const DoubleArray& cap_scale,
                                     const DoubleArray& centre, py::ssize_t n, int dr, bool bounded) {
    std::vector<typename FusedStep<T>::Outcome> outcomes;
    for (py::handle s : sets) {
      auto t = s.cast<py::tuple>();
      if (t.size() != 3) ThrowInvalid("_FusedStep: an outcome is (windows, offsets, inv_var)");
      DoubleArray w = t[0].cast<DoubleArray>(), b = t[1].cast<DoubleArray>();
      if (w.ndim() != 2 || w.shape(1) != n || b.size() != w.shape(0) || w.shape(0) == 0) {
        ThrowInvalid("_FusedStep: windows must be K × H·d_robot (K >= 1) with K offsets");
      }
      outcomes.push_back({Blocked<T>(w), Copy<T>(b), static_cast<T>(t[2].cast<double>()),
                          static_cast<std::size_t>(w.shape(0))});
    }
    return std::make_unique<FusedStep<T>>(cfg, std::move(outcomes), Copy<T>(coef), Copy<T>(cap_scale),
                                          Copy<T>(centre), h_, d_, dr, bounded);
  }

  py::ssize_t h_, d_;
  std::unique_ptr<FusedStep<float>> f32_;
  std::unique_ptr<FusedStep<double>> f64_;
};

}  // namespace

void BindFusedStep(py::module_& m) {
  py::class_<PyFusedStep>(m, "_FusedStep",
                          "traceflow.torch's fused guidance step on host memory (TorchGuidance's native "
                          "CPU backend); built by TorchGuidance, not meant to be called directly.")
      .def(py::init<py::handle, const py::list&, const DoubleArray&, const DoubleArray&, const DoubleArray&,
                    int, int, int, bool, bool>(),
           py::arg("config"), py::arg("sets"), py::arg("coef"), py::arg("cap_scale"), py::arg("centre"),
           py::arg("horizon"), py::arg("dim"), py::arg("robot_dim"), py::arg("bounded"), py::arg("float64"))
      .def("run", &PyFusedStep::Run,
           "run(x_ptr, x_f64, 3 x strides, v_ptr, v_f64, 3 v strides, batch, t, t_rows_ptr, unbatched) -> g, "
           "a new array of x's dtype, or an int: 1/2 A_t non-finite / beyond ±1e9, 3/4 the same of v. "
           "Pointers are "
           "raw addresses of live buffers of the stated dtypes and (element) strides; t_rows_ptr (0: none) B "
           "float32 times.");
}

}  // namespace traceflow::python
