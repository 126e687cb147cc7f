// AdmissionRule: the truth table of SPEC §6 and the name round trip.

#include "bank/admission_rule.h"

#include <string>

#include <gtest/gtest.h>

namespace traceflow::bank {
namespace {

TEST(AdmissionRuleTest, TruthTable) {
  EXPECT_TRUE(Admits(AdmissionRule::kSuccess, Outcome::kSuccess));
  EXPECT_FALSE(Admits(AdmissionRule::kSuccess, Outcome::kFailure));
  EXPECT_FALSE(Admits(AdmissionRule::kFailure, Outcome::kSuccess));
  EXPECT_TRUE(Admits(AdmissionRule::kFailure, Outcome::kFailure));
  EXPECT_TRUE(Admits(AdmissionRule::kJoint, Outcome::kSuccess));
  EXPECT_TRUE(Admits(AdmissionRule::kJoint, Outcome::kFailure));
}

TEST(AdmissionRuleTest, OutOfRangeRuleAdmitsNothing) {
  const auto bogus = static_cast<AdmissionRule>(7);
  EXPECT_FALSE(Admits(bogus, Outcome::kSuccess));
  EXPECT_FALSE(Admits(bogus, Outcome::kFailure));
  EXPECT_STREQ(AdmissionRuleName(bogus), "unknown");
}

TEST(AdmissionRuleTest, NamesRoundTrip) {
  EXPECT_STREQ(AdmissionRuleName(AdmissionRule::kSuccess), "success");
  EXPECT_STREQ(AdmissionRuleName(AdmissionRule::kFailure), "failure");
  EXPECT_STREQ(AdmissionRuleName(AdmissionRule::kJoint), "joint");
  for (AdmissionRule rule : {AdmissionRule::kSuccess, AdmissionRule::kFailure, AdmissionRule::kJoint}) {
    Result<AdmissionRule> parsed = ParseAdmissionRule(AdmissionRuleName(rule));
    ASSERT_TRUE(parsed.ok()) << parsed.status().ToString();
    EXPECT_EQ(*parsed, rule);
  }
}

TEST(AdmissionRuleTest, BadNameListsValidNames) {
  for (const char* bad : {"", "Success", "both", "joint ", "succ"}) {
    Result<AdmissionRule> parsed = ParseAdmissionRule(bad);
    ASSERT_FALSE(parsed.ok()) << bad;
    EXPECT_EQ(parsed.status().code(), StatusCode::kInvalidArgument);
    const std::string& msg = parsed.status().message();
    EXPECT_NE(msg.find("success"), std::string::npos) << msg;
    EXPECT_NE(msg.find("failure"), std::string::npos) << msg;
    EXPECT_NE(msg.find("joint"), std::string::npos) << msg;
  }
}

}  // namespace
}  // namespace traceflow::bank
