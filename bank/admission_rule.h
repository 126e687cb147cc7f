// AdmissionRule: which labeled rollouts of round r enter round r+1 when a bank is stacked
// (paper Sec. 3.4, SPEC §6): `success` admits successes only, `failure` failures only,
// `joint` both. The rule only filters; it never changes an outcome bit or a weight.
// Plain values and pure functions: safe to call from any thread.
#pragma once

#include <cstdint>
#include <string_view>

#include "bank/types.h"
#include "common/status.h"

namespace traceflow::bank {

enum class AdmissionRule : std::uint8_t { kSuccess = 0, kFailure = 1, kJoint = 2 };

// True when `rule` admits an episode with `outcome`: success → y = 1 only, failure → y = 0
// only, joint → both. An out-of-range rule value admits nothing.
bool Admits(AdmissionRule rule, Outcome outcome);

// Returns "success", "failure" or "joint" ("unknown" for an out-of-range value).
const char* AdmissionRuleName(AdmissionRule rule);

// Parses "success" / "failure" / "joint" (exact, lower case); INVALID_ARGUMENT listing the
// valid names otherwise.
Result<AdmissionRule> ParseAdmissionRule(std::string_view name);

}  // namespace traceflow::bank
