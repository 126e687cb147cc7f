// A small random S-input retrieval head (SPEC §8) written with the project's safetensors
// writer, for the bank, server and sidecar tests. Deterministic for a given seed.
#pragma once

#include <cstddef>
#include <cstdint>
#include <filesystem>
#include <map>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "bank/retrieval_head.h"
#include "bank/safetensors.h"

namespace traceflow::testing_support {

// Writes an `in` → `hidden` → `out` head with N(0, 0.5) weights to `path`; returns the path.
inline std::string WriteHead(const std::filesystem::path& path, int in, int hidden, int out, unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> n(0.0f, 0.5f);
  auto tensor = [&](std::vector<std::int64_t> shape) {
    bank::FloatTensor t;
    t.shape = shape;
    std::size_t count = 1;
    for (auto s : shape) count *= static_cast<std::size_t>(s);
    t.values.resize(count);
    for (float& v : t.values) v = n(rng);
    return t;
  };
  std::map<std::string, bank::FloatTensor> tensors = {
      {"fc1.weight", tensor({hidden, in})},     {"fc1.bias", tensor({hidden})},
      {"fc2.weight", tensor({hidden, hidden})}, {"fc2.bias", tensor({hidden})},
      {"fc3.weight", tensor({out, hidden})},    {"fc3.bias", tensor({out})}};
  bank::HeadArch arch;
  arch.input = bank::HeadInputKind::kS;
  arch.state_dim = in;
  arch.in_dim = in;
  arch.hidden_dim = hidden;
  arch.out_dim = out;
  EXPECT_TRUE(bank::WriteSafetensors(path.string(), tensors, bank::HeadMetadata(arch)).ok());
  return path.string();
}

}  // namespace traceflow::testing_support
