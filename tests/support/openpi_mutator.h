// Byte-level mutations of openpi wire frames for the decoder fuzz tests (tests/openpi_wire,
// tests/serving_mock; python/tests/test_wire.py does the same in Python): bit flips, msgpack
// type markers, huge 32-bit length prefixes, truncations, splices, deletions, random bytes.
// Deterministic for a seed. The frame count is FuzzFrames(default): TRACEFLOW_FUZZ_FRAMES=N
// in the environment runs N instead (a bench run).
#pragma once

#include <cstdint>
#include <cstdlib>
#include <random>
#include <string>

namespace traceflow::testing {

// The fuzz tests' bound on peak RSS growth, MB. AddressSanitizer keeps freed memory in its
// quarantine (256 MB by default) and pads every allocation, so the sanitizer build allows for
// that: there the fuzz tests check crashes and undefined behaviour, the plain build the memory.
#if defined(__SANITIZE_ADDRESS__)
inline constexpr double kFuzzRssGrowthLimitMb = 64.0 + 256.0;
#else
inline constexpr double kFuzzRssGrowthLimitMb = 64.0;
#endif

inline std::int64_t FuzzFrames(std::int64_t default_frames) {
  if (const char* env = std::getenv("TRACEFLOW_FUZZ_FRAMES"); env != nullptr && *env != '\0') {
    const long long n = std::strtoll(env, nullptr, 10);
    if (n > 0) return n;
  }
  return default_frames;
}

inline std::string MutateFrame(const std::string& seed, std::mt19937_64& rng) {
  static constexpr unsigned char kMarkers[] = {0x00, 0x7f, 0x80, 0x8f, 0x90, 0x9f, 0xa0, 0xbf, 0xc0, 0xc1, 0xc2,
                                               0xc3, 0xc4, 0xc5, 0xc6, 0xc7, 0xca, 0xcb, 0xcc, 0xcf, 0xd0, 0xd3,
                                               0xd4, 0xd9, 0xdb, 0xdc, 0xdd, 0xde, 0xdf, 0xe0, 0xff};
  static constexpr unsigned char kLong[] = {0xc6, 0xdb, 0xdd, 0xdf};
  std::string data = seed;
  auto below = [&rng](std::size_t n) { return n == 0 ? 0 : static_cast<std::size_t>(rng() % n); };
  const int mutations = 1 + static_cast<int>(rng() % 4);
  for (int m = 0; m < mutations; ++m) {
    const std::size_t i = below(data.size());
    switch (rng() % 7) {
      case 0:
        if (!data.empty()) data[i] = static_cast<char>(data[i] ^ (1 << (rng() % 8)));
        break;
      case 1:
        if (!data.empty()) data[i] = static_cast<char>(kMarkers[below(sizeof(kMarkers))]);
        break;
      case 2: {
        std::string prefix(1, static_cast<char>(kLong[below(sizeof(kLong))]));
        prefix += "\xff\xff\xff";
        prefix += static_cast<char>(rng() % 256);
        data.insert(i, prefix);
        break;
      }
      case 3: data.resize(below(data.size() + 1)); break;
      case 4:
        if (!data.empty()) {
          const std::size_t j = below(data.size());
          data.insert(i, data.substr(j, 1 + below(32)));
        }
        break;
      case 5:
        if (!data.empty()) data.erase(i, 1 + below(16));
        break;
      default: {
        std::string noise(1 + below(8), '\0');
        for (char& c : noise) c = static_cast<char>(rng() % 256);
        data.insert(i, noise);
      }
    }
  }
  return data;
}

}  // namespace traceflow::testing
