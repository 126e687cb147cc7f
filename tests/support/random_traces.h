// Random test data shared by the bank, server and client tests: unit keys and whole traces.
// Deterministic for a given generator state.
#pragma once

#include <cmath>
#include <random>
#include <string>
#include <vector>

#include "bank/types.h"

namespace traceflow::testing_support {

// A random unit vector of `dim` floats (Gaussian direction, normalized in double).
template <typename Rng>
std::vector<float> UnitVector(Rng& rng, int dim) {
  std::normal_distribution<float> n(0.0f, 1.0f);
  std::vector<float> v(static_cast<std::size_t>(dim));
  double sq = 0.0;
  for (float& x : v) {
    x = n(rng);
    sq += static_cast<double>(x) * x;
  }
  for (float& x : v) x = static_cast<float>(x / std::sqrt(sq));
  return v;
}

// A trace of `length` steps with random unit keys and actions uniform in [-1, 1].
template <typename Rng>
bank::TraceData RandomTrace(Rng& rng, const std::string& task, bank::Outcome outcome, int length, int key_dim,
                            int action_dim) {
  bank::TraceData t;
  t.task = task;
  t.outcome = outcome;
  t.length = length;
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  for (int s = 0; s < length; ++s) {
    const std::vector<float> key = UnitVector(rng, key_dim);
    t.keys.insert(t.keys.end(), key.begin(), key.end());
    for (int c = 0; c < action_dim; ++c) t.actions.push_back(u(rng));
  }
  return t;
}

}  // namespace traceflow::testing_support
