// Finiteness checks shared by every module that accepts float input from outside.
// A NaN never wins a comparison and silently vanishes from results, so every entry point
// that takes floats from a caller checks them with these before any math runs.
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <string>

#include "common/status.h"

namespace traceflow {

// Returns the index of the first NaN or infinite value, or n when all are finite.
// The common all-finite case runs as a branch-free integer reduction that the compiler
// vectorizes (a float is NaN or infinite exactly when its exponent bits are all ones);
// only a failure pays for the search.
inline std::size_t FirstNonFinite(const float* x, std::size_t n) {
  std::uint32_t any_bad = 0;
  for (std::size_t i = 0; i < n; ++i) {
    std::uint32_t bits;
    std::memcpy(&bits, x + i, sizeof bits);
    any_bad |= static_cast<std::uint32_t>((bits & 0x7f800000u) == 0x7f800000u);
  }
  if (any_bad == 0) return n;
  for (std::size_t i = 0; i < n; ++i) {
    if (!std::isfinite(x[i])) return i;
  }
  return n;
}

// OK when all n values are finite; otherwise INVALID_ARGUMENT naming `what` and the index.
inline Status CheckFinite(const float* x, std::size_t n, const std::string& what) {
  const std::size_t i = FirstNonFinite(x, n);
  if (i == n) return Status::Ok();
  return Status::InvalidArgument(what + " holds a non-finite value (" + std::to_string(x[i]) +
                                 ") at flat index " + std::to_string(i));
}

}  // namespace traceflow
