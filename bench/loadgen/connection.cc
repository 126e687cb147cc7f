#include "bench/loadgen/connection.h"

namespace traceflow::loadgen {

std::string CodeName(int code) {
  if (code < 0) return "NO_REPLY";
  return v1::StatusCode_IsValid(code) ? v1::StatusCode_Name(static_cast<v1::StatusCode>(code))
                                      : "CODE_" + std::to_string(code);
}

// Calls and parses; prints and returns false unless OK.

}  // namespace traceflow::loadgen
