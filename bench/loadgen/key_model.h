// The synthetic demonstrations' retrieval keys (KeyModel) and the deterministic random numbers
// behind them: shared by the load generator, which imports them over the wire, and the gate's
// bench, which searches them in memory (similarity_gate_bench --paper-layout).
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

#include "sim/packing_mock/random.h"

namespace traceflow::loadgen {

// splitmix64 (the mock's Mix64): deterministic, so that a session can regenerate any
// trace's keys.
class Rng {
 public:
  explicit Rng(std::uint64_t seed) : state_(mock::Mix64(seed)) {}
  std::uint64_t Next() { return state_ = mock::Mix64(state_); }
  float Uniform() {  // [-1, 1)
    return static_cast<float>(Next() >> 40) * (2.0f / 16777216.0f) - 1.0f;
  }

 private:
  std::uint64_t state_;
};

// Trace t's key at step s before normalization: base_t + a(s)·dir_task + noise(t, s), with
// a(s) running from -1 to 1 over the trace (progress), and
//   base_t = base_task + 0.5·(cos θ1 B1 + sin θ1 B2 + cos θ2 B3 + sin θ2 B4),
// where θ ∈ [0, 2π)² is the trace's latent variation (say, where the object stood) and B
// random directions of the task. So demonstrations of one task at the same progress are
// alike, a trace's nearest neighbours are those with nearby θ (a stable set from one query
// to the next, as with real demonstrations), and steps of one trace change smoothly
// (progress tracking has something to follow).

struct KeyModel {
  std::uint64_t seed;
  int dim;
  int steps;
  int tasks;

  void Base(int trace, std::vector<float>* base, std::vector<float>* dir) const {
    const auto d = static_cast<std::size_t>(dim);
    base->assign(d, 0.0f);
    dir->resize(d);
    const int task = trace % tasks;
    Rng rt(seed ^ (0x7A5Cull + static_cast<std::uint64_t>(task) * 7919ull));
    Rng rb(seed ^ (0xA5A5ull + static_cast<std::uint64_t>(trace) * 1000003ull));
    constexpr float kTwoPi = 6.2831853f;
    const float t1 = kTwoPi * 0.5f * (rb.Uniform() + 1.0f);
    const float t2 = kTwoPi * 0.5f * (rb.Uniform() + 1.0f);
    const std::array<float, 5> w = {1.0f, 0.5f * std::cos(t1), 0.5f * std::sin(t1), 0.5f * std::cos(t2),
                                    0.5f * std::sin(t2)};
    for (float wi : w) {  // base_task, then B1..B4, drawn in this order from the task's stream
      for (std::size_t j = 0; j < d; ++j) (*base)[j] += wi * rt.Uniform();
    }
    for (auto& v : *dir) v = rt.Uniform();
  }

  // Writes the unit key (noise drawn from `noise_seed`) into out[0..dim).
  void Key(const std::vector<float>& base, const std::vector<float>& dir, int step, std::uint64_t noise_seed,
           float noise, float* out) const {
    const float a = steps > 1 ? 2.0f * static_cast<float>(step) / static_cast<float>(steps - 1) - 1.0f : 0.0f;
    Rng rn(noise_seed);
    double sq = 0;
    for (int j = 0; j < dim; ++j) {
      const float v = base[static_cast<std::size_t>(j)] + a * dir[static_cast<std::size_t>(j)] + noise * rn.Uniform();
      out[j] = v;
      sq += static_cast<double>(v) * v;
    }
    const float inv = static_cast<float>(1.0 / std::sqrt(sq));
    for (int j = 0; j < dim; ++j) out[j] *= inv;
  }

  std::uint64_t StepSeed(int trace, int step) const {
    return seed ^ (static_cast<std::uint64_t>(trace) << 32) ^ static_cast<std::uint64_t>(step) ^ 0x5EEDull;
  }
};

}  // namespace traceflow::loadgen
