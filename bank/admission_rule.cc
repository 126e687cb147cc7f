#include "bank/admission_rule.h"

#include <string>

namespace traceflow::bank {

bool Admits(AdmissionRule rule, Outcome outcome) {
  switch (rule) {
    case AdmissionRule::kSuccess:
      return outcome == Outcome::kSuccess;
    case AdmissionRule::kFailure:
      return outcome == Outcome::kFailure;
    case AdmissionRule::kJoint:
      return outcome == Outcome::kSuccess || outcome == Outcome::kFailure;
  }
  return false;
}

const char* AdmissionRuleName(AdmissionRule rule) {
  switch (rule) {
    case AdmissionRule::kSuccess:
      return "success";
    case AdmissionRule::kFailure:
      return "failure";
    case AdmissionRule::kJoint:
      return "joint";
  }
  return "unknown";
}

Result<AdmissionRule> ParseAdmissionRule(std::string_view name) {
  for (AdmissionRule rule : {AdmissionRule::kSuccess, AdmissionRule::kFailure, AdmissionRule::kJoint}) {
    if (name == AdmissionRuleName(rule)) return rule;
  }
  return Status::InvalidArgument("unknown admission rule \"" + std::string(name) +
                                 "\": valid rules are success, failure, joint");
}

}  // namespace traceflow::bank
