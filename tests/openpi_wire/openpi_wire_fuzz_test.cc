// The openpi wire decoder under 10^5 mutated frames (TRACEFLOW_FUZZ_FRAMES=N for a bench
// run): every frame decodes or is refused with INVALID_ARGUMENT (never a crash, never
// another code), a decoded ndarray always holds exactly prod(shape) × itemsize bytes with
// non-negative dimensions, and the peak RSS grows by less than 64 MB.
#include <sys/resource.h>

#include <chrono>
#include <cstdio>
#include <functional>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "proto/openpi/openpi_wire.h"
#include "tests/support/openpi_mutator.h"

namespace traceflow::openpi {
namespace {

long PeakRssKb() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_maxrss;
}

std::string SeedRequest(float x) {
  std::vector<float> state(16, x);
  const unsigned char image[12] = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11};
  NdArray img;
  img.dtype = DType::kUInt8;
  img.shape = {2, 2, 3};
  img.data.assign(reinterpret_cast<const char*>(image), sizeof(image));
  Value nested = Value::Map();
  nested.Set("k", Value::List({Value::Bytes(std::string(1, '\0')), Value::String("x")}));
  Value m = Value::Map();
  m.Set("observation/state", Value::Array(NdArray::Float32({16}, state.data())))
      .Set("observation/image", Value::Array(img))
      .Set("prompt", Value::String("pack the box"))
      .Set("traceflow/episode", Value::String("fuzz-1"))
      .Set("traceflow/n_exec", Value::Int(0))
      .Set("traceflow/executed_actions", Value::Array(NdArray::Float32({0, 3}, nullptr)))
      .Set("nested", Value::List({Value::Int(1), Value::Int(-2), Value::Float(2.5), Value::Nil(), Value::Bool(true),
                                  std::move(nested)}));
  return EncodeValue(m);
}

// Walks a decoded value: every ndarray is consistent with its shape.
void CheckArrays(const Value& v) {
  if (v.kind() == Value::Kind::kArray) {
    const NdArray& a = v.as_array();
    std::uint64_t n = 1;
    for (std::int64_t d : a.shape) {
      ASSERT_GE(d, 0);
      n *= static_cast<std::uint64_t>(d);
    }
    ASSERT_EQ(n * DTypeSize(a.dtype), a.data.size());
  }
  for (const Value& item : v.items()) CheckArrays(item);
}

TEST(OpenpiWireFuzz, MutatedFramesDecodeOrAreRefused) {
  const std::int64_t frames = testing::FuzzFrames(100000);
  std::vector<std::string> seeds = {SeedRequest(0.5f), SeedRequest(-1.0f)};
  std::mt19937_64 rng(25);
  std::int64_t decoded = 0, refused = 0;
  const long rss_before = PeakRssKb();
  const auto t0 = std::chrono::steady_clock::now();
  for (std::int64_t n = 0; n < frames; ++n) {
    const std::string frame = testing::MutateFrame(seeds[static_cast<std::size_t>(n) % seeds.size()], rng);
    Result<Value> v = DecodeValue(frame);
    if (v.ok()) {
      ++decoded;
      CheckArrays(*v);
      if (::testing::Test::HasFatalFailure()) return;
    } else {
      ++refused;
      ASSERT_EQ(v.status().code(), StatusCode::kInvalidArgument) << v.status().ToString();
    }
  }
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const double growth_mb = static_cast<double>(PeakRssKb() - rss_before) / 1024.0;
  std::printf("%lld frames in %.2f s: %lld decoded, %lld refused, peak RSS +%.1f MB\n",
              static_cast<long long>(frames), s, static_cast<long long>(decoded), static_cast<long long>(refused),
              growth_mb);
  EXPECT_GT(refused, frames / 10);
  EXPECT_GT(decoded, 0);
  EXPECT_LT(growth_mb, testing::kFuzzRssGrowthLimitMb);
}

}  // namespace
}  // namespace traceflow::openpi
