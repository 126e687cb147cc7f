// The shipped weights (sim/policy/weights/): their SHA-256 matches the recorded one, they load
// through the C++ loaders (FlowPolicy, the bank's RetrievalHead), and the C++ networks equal
// torch on the fixtures written from them (sim/training/make_weights.sh).
#include <cmath>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "bank/retrieval_head.h"
#include "bank/safetensors.h"
#include "sim/policy/flow_policy.h"

namespace traceflow::sim {
namespace {

const std::string kWeights = std::string(TRACEFLOW_SOURCE_DIR) + "/sim/policy/weights/";

// The hex digest of a sha256sum-format file ("<hex>  <name>").
std::string RecordedSha(const std::string& path) {
  std::ifstream in(path);
  std::string hex;
  in >> hex;
  return hex;
}

bank::SafetensorsFile ReadOrDie(const std::string& path) {
  Result<bank::SafetensorsFile> f = bank::ReadSafetensors(path);
  EXPECT_TRUE(f.ok()) << f.status().ToString();
  return f.ok() ? *f : bank::SafetensorsFile{};
}

// The policy file `name` and its fixture `<stem>_fixture.safetensors`.
void ExpectPolicyMatchesItsRecordAndTorch(const std::string& name) {
  const std::string path = kWeights + name;
  const std::string stem = name.substr(0, name.size() - std::string(".safetensors").size());
  const std::string recorded = RecordedSha(path + ".sha256");
  ASSERT_EQ(recorded.size(), 64u);
  Result<std::string> sha = bank::Sha256File(path);
  ASSERT_TRUE(sha.ok()) << sha.status().ToString();
  EXPECT_EQ(*sha, recorded);

  Result<FlowPolicy> policy = FlowPolicy::Load(path);
  ASSERT_TRUE(policy.ok()) << policy.status().ToString();
  EXPECT_EQ(policy->arch().obs_dim, 32);
  EXPECT_EQ(policy->arch().horizon, 10);
  EXPECT_EQ(policy->arch().action_dim, 4);

  const bank::SafetensorsFile fx = ReadOrDie(kWeights + stem + "_fixture.safetensors");
  ASSERT_EQ(fx.metadata.at("fixture.weights_sha256"), recorded);
  const auto& obs = fx.tensors.at("obs").values;
  const auto& a_t = fx.tensors.at("a_t").values;
  const auto& t = fx.tensors.at("t").values;
  const auto& v = fx.tensors.at("v").values;
  const std::size_t chunk = 40, od = 32;
  ASSERT_EQ(v.size(), t.size() * chunk);
  double max_err = 0.0;
  std::vector<float> got(chunk);
  for (std::size_t i = 0; i < t.size(); ++i) {
    Result<guidance::VelocityFn> fn = policy->VelocityAt(obs.data() + i * od);
    ASSERT_TRUE(fn.ok());
    ASSERT_TRUE((*fn)(a_t.data() + i * chunk, t[i], got.data()).ok());
    for (std::size_t j = 0; j < chunk; ++j) {
      max_err = std::max(max_err, std::abs(static_cast<double>(got[j]) - v[i * chunk + j]));
    }
  }
  EXPECT_LE(max_err, 1e-5);
}

TEST(ShippedWeights, PolicySha256MatchesAndAgreesWithTorch) {
  ExpectPolicyMatchesItsRecordAndTorch("base_policy.safetensors");
}

TEST(ShippedWeights, OrderedPolicySha256MatchesAndAgreesWithTorch) {
  ExpectPolicyMatchesItsRecordAndTorch("ordered_policy.safetensors");
}

// The head file `name` (S input: `states` = 1; T: 3 causal states) and its fixture.
void ExpectHeadMatchesItsRecordAndTorch(const std::string& name, int states) {
  const std::string path = kWeights + name;
  const std::string stem = name.substr(0, name.size() - std::string(".safetensors").size());
  const std::string recorded = RecordedSha(path + ".sha256");
  Result<bank::RetrievalHead> head = bank::RetrievalHead::Load(path);
  ASSERT_TRUE(head.ok()) << head.status().ToString();
  EXPECT_EQ(head->fingerprint(), recorded);
  EXPECT_EQ(head->arch().state_dim, 128);
  EXPECT_EQ(head->input_dim(), 128 * states);

  const bank::SafetensorsFile fx = ReadOrDie(kWeights + stem + "_fixture.safetensors");
  const auto& x = fx.tensors.at("input").values;
  const auto& z = fx.tensors.at("z").values;
  const auto in = static_cast<std::size_t>(head->input_dim()), out = static_cast<std::size_t>(head->output_dim());
  const std::size_t n = x.size() / in;
  ASSERT_EQ(z.size(), n * out);
  std::vector<float> got(n * out);
  ASSERT_TRUE(head->ApplyBatch(x.data(), n, got.data()).ok());
  double max_err = 0.0;
  for (std::size_t i = 0; i < got.size(); ++i) max_err = std::max(max_err, std::abs(static_cast<double>(got[i]) - z[i]));
  EXPECT_LE(max_err, 1e-5);
}

TEST(ShippedWeights, HeadSha256MatchesAndTheBankLoadsIt) { ExpectHeadMatchesItsRecordAndTorch("retrieval_head.safetensors", 1); }

TEST(ShippedWeights, TDense5HeadSha256MatchesAndTheBankLoadsIt) {
  ExpectHeadMatchesItsRecordAndTorch("retrieval_head_t5.safetensors", 3);
}

}  // namespace
}  // namespace traceflow::sim
