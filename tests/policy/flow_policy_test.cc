// FlowPolicy: agreement with torch (fixtures written by sim/training/policy_fixture.py from
// the weights beside them), strict loading, input checks, and the sampler hookup.
#include "sim/policy/flow_policy.h"

#include <cmath>
#include <fstream>
#include <limits>
#include <numbers>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "bank/safetensors.h"
#include "guidance/euler_sampler.h"
#include "tests/support/temp_dir.h"

namespace traceflow::sim {
namespace {

const std::string kData = std::string(TRACEFLOW_SOURCE_DIR) + "/tests/policy/data/";
const std::string kTinyPolicy = kData + "tiny_policy.safetensors";
const std::string kTinyFixture = kData + "tiny_policy_fixture.safetensors";
// flow_objects (the object-centric net), trained a few steps on demos.synthetic.
const std::string kTinyObjects = kData + "tiny_objects_policy.safetensors";
const std::string kTinyObjectsFixture = kData + "tiny_objects_policy_fixture.safetensors";

bank::SafetensorsFile ReadOrDie(const std::string& path) {
  Result<bank::SafetensorsFile> f = bank::ReadSafetensors(path);
  EXPECT_TRUE(f.ok()) << f.status().ToString();
  return f.ok() ? *f : bank::SafetensorsFile{};
}

// Largest |C++ − torch| over the fixture's rows, through Velocity and through VelocityAt.
double MaxFixtureError(const FlowPolicy& policy, const bank::SafetensorsFile& fx, bool bound) {
  const auto& obs = fx.tensors.at("obs").values;
  const auto& a_t = fx.tensors.at("a_t").values;
  const auto& t = fx.tensors.at("t").values;
  const auto& v = fx.tensors.at("v").values;
  const auto od = static_cast<std::size_t>(policy.arch().obs_dim);
  const auto chunk = static_cast<std::size_t>(policy.arch().chunk_size());
  EXPECT_EQ(obs.size(), t.size() * od);
  EXPECT_EQ(v.size(), t.size() * chunk);
  double max_err = 0.0;
  std::vector<float> got(chunk);
  for (std::size_t i = 0; i < t.size(); ++i) {
    if (bound) {
      Result<guidance::VelocityFn> fn = policy.VelocityAt(obs.data() + i * od);
      EXPECT_TRUE(fn.ok()) << fn.status().ToString();
      EXPECT_TRUE((*fn)(a_t.data() + i * chunk, t[i], got.data()).ok());
    } else {
      EXPECT_TRUE(policy.Velocity(obs.data() + i * od, a_t.data() + i * chunk, t[i], got.data()).ok());
    }
    for (std::size_t j = 0; j < chunk; ++j) {
      max_err = std::max(max_err, std::abs(static_cast<double>(got[j]) - v[i * chunk + j]));
    }
  }
  return max_err;
}

// The policy equals torch on the fixture written from it, through Velocity and VelocityAt.
void ExpectMatchesTorch(const FlowPolicy& policy, const std::string& fixture) {
  const bank::SafetensorsFile fx = ReadOrDie(fixture);
  ASSERT_EQ(fx.metadata.at("fixture.weights_sha256"), policy.fingerprint());
  ASSERT_GE(fx.tensors.at("t").values.size(), 8u);
  // The fixture's velocities are far from zero, so agreement is not trivial.
  double v_norm = 0.0;
  for (float x : fx.tensors.at("v").values) v_norm = std::max(v_norm, std::abs(static_cast<double>(x)));
  EXPECT_GT(v_norm, 0.1);
  EXPECT_LE(MaxFixtureError(policy, fx, false), 1e-5);
  EXPECT_LE(MaxFixtureError(policy, fx, true), 1e-5);
}

TEST(FlowPolicy, MatchesTorchOnRandomInputs) {
  Result<FlowPolicy> policy = FlowPolicy::Load(kTinyPolicy);
  ASSERT_TRUE(policy.ok()) << policy.status().ToString();
  ExpectMatchesTorch(*policy, kTinyFixture);
}

TEST(FlowPolicy, ReadsArchitectureAndNormalizer) {
  Result<FlowPolicy> policy = FlowPolicy::Load(kTinyPolicy);
  ASSERT_TRUE(policy.ok()) << policy.status().ToString();
  const FlowPolicyArch& a = policy->arch();
  EXPECT_EQ(a.obs_dim, 32);
  EXPECT_EQ(a.horizon, 10);
  EXPECT_EQ(a.action_dim, 4);
  EXPECT_EQ(a.hidden_dim, 32);
  EXPECT_EQ(a.depth, 3);
  EXPECT_EQ(a.time_dim, 16);
  // (32 + 40 + 16)·32 + 32 + 32·32 + 32 + 32·40 + 40
  EXPECT_EQ(policy->parameter_count(), 88 * 32 + 32 + 32 * 32 + 32 + 32 * 40 + 40);
  EXPECT_EQ(policy->action_normalizer().kind(), guidance::NormalizationKind::kQuantile);
  EXPECT_EQ(policy->action_normalizer().dim(), 4);
  Result<std::string> sha = bank::Sha256File(kTinyPolicy);
  ASSERT_TRUE(sha.ok());
  EXPECT_EQ(policy->fingerprint(), *sha);
}

TEST(FlowPolicy, ObjectCentricNetMatchesTorchOnRandomInputs) {
  Result<FlowPolicy> policy = FlowPolicy::Load(kTinyObjects);
  ASSERT_TRUE(policy.ok()) << policy.status().ToString();
  const FlowPolicyArch& a = policy->arch();
  EXPECT_EQ(a.kind, FlowArchKind::kObjects);
  EXPECT_EQ(a.obs_dim, 32);
  EXPECT_EQ(a.hidden_dim, 16);
  EXPECT_EQ(a.depth, 0);
  // ctx (16 + 40 + 16 -> 16, 16 -> 16), tok (15 + 16 -> 16, 16 -> 16), attn (16 -> 1),
  // out (3·16 + 15 -> 16, 16 -> 40): the parameter count torch reports.
  EXPECT_EQ(policy->parameter_count(),
            72 * 16 + 16 + 16 * 16 + 16 + 31 * 16 + 16 + 16 * 16 + 16 + 16 + 1 + 63 * 16 + 16 + 16 * 40 + 40);
  ExpectMatchesTorch(*policy, kTinyObjectsFixture);
}

// The object-centric net reads its objects from the packing32 slots: moving one object
// changes the velocity, moving a float outside the layout's slots (index 31, the bias
// feature) does not.
TEST(FlowPolicy, ObjectCentricNetReadsTheObjectSlots) {
  Result<FlowPolicy> policy = FlowPolicy::Load(kTinyObjects);
  ASSERT_TRUE(policy.ok()) << policy.status().ToString();
  const bank::SafetensorsFile fx = ReadOrDie(kTinyObjectsFixture);
  std::vector<float> obs(fx.tensors.at("obs").values.begin(), fx.tensors.at("obs").values.begin() + 32);
  const std::vector<float> a(fx.tensors.at("a_t").values.begin(), fx.tensors.at("a_t").values.begin() + 40);
  std::vector<float> v0(40), v1(40);
  ASSERT_TRUE(policy->Velocity(obs.data(), a.data(), 0.5f, v0.data()).ok());
  obs[31] += 5.0f;
  ASSERT_TRUE(policy->Velocity(obs.data(), a.data(), 0.5f, v1.data()).ok());
  EXPECT_EQ(v0, v1);
  obs[10 + 5 * 2] += 0.1f;  // object 2's x
  ASSERT_TRUE(policy->Velocity(obs.data(), a.data(), 0.5f, v1.data()).ok());
  EXPECT_NE(v0, v1);
}

TEST(FlowPolicy, TimeEmbeddingIsOpenpiSinCos) {
  std::vector<float> e(8);
  TimeEmbedding(0.0, 8, 4e-3, 4.0, e.data());
  for (int i = 0; i < 4; ++i) {
    EXPECT_EQ(e[static_cast<std::size_t>(i)], 0.0f);
    EXPECT_EQ(e[static_cast<std::size_t>(4 + i)], 1.0f);
  }
  TimeEmbedding(0.3, 8, 4e-3, 4.0, e.data());
  // The slowest frequency has period max_period: sin(2π·0.3/4).
  EXPECT_NEAR(e[3], std::sin(2.0 * std::numbers::pi * 0.3 / 4.0), 1e-7);
  // The fastest has period min_period.
  EXPECT_NEAR(e[4], std::cos(2.0 * std::numbers::pi * 0.3 / 4e-3), 1e-6);
}

class FlowPolicyRejects : public ::testing::Test {
 protected:
  void SetUp() override { file_ = ReadOrDie(kTinyPolicy); }
  // FromFile of the mutated file fails with INVALID_ARGUMENT whose message holds `needle`.
  void ExpectRejected(const std::string& needle) {
    Result<FlowPolicy> p = FlowPolicy::FromFile(file_);
    ASSERT_FALSE(p.ok());
    EXPECT_EQ(p.status().code(), StatusCode::kInvalidArgument) << p.status().ToString();
    EXPECT_NE(p.status().message().find(needle), std::string::npos) << p.status().ToString();
  }
  bank::SafetensorsFile file_;
};

TEST_F(FlowPolicyRejects, TheUnmodifiedFileLoads) { EXPECT_TRUE(FlowPolicy::FromFile(file_).ok()); }

TEST_F(FlowPolicyRejects, MissingTensor) {
  file_.tensors.erase("layers.1.bias");
  ExpectRejected("layers.1.bias");
}

TEST_F(FlowPolicyRejects, ExtraTensor) {
  file_.tensors["layers.3.weight"] = file_.tensors.at("layers.1.weight");
  ExpectRejected("layers.3.weight");
}

TEST_F(FlowPolicyRejects, WrongShape) {
  bank::FloatTensor& w = file_.tensors.at("layers.1.weight");
  w.shape = {16, 64};  // same element count, wrong shape
  ExpectRejected("layers.1.weight");
}

TEST_F(FlowPolicyRejects, ShapeThatDisagreesWithMetadata) {
  file_.metadata["traceflow.obs_dim"] = "31";
  ExpectRejected("layers.0.weight");
}

TEST_F(FlowPolicyRejects, NanWeight) {
  file_.tensors.at("layers.2.weight").values[5] = std::numeric_limits<float>::quiet_NaN();
  ExpectRejected("layers.2.weight");
}

TEST_F(FlowPolicyRejects, InfBias) {
  file_.tensors.at("layers.0.bias").values[0] = std::numeric_limits<float>::infinity();
  ExpectRejected("layers.0.bias");
}

TEST_F(FlowPolicyRejects, UnknownTraceflowKey) {
  file_.metadata["traceflow.residual"] = "1";
  ExpectRejected("traceflow.residual");
}

TEST_F(FlowPolicyRejects, ForeignKeysAreIgnored) {
  file_.metadata["format"] = "pt";
  EXPECT_TRUE(FlowPolicy::FromFile(file_).ok());
}

TEST_F(FlowPolicyRejects, MissingKey) {
  file_.metadata.erase("traceflow.horizon");
  ExpectRejected("traceflow.horizon");
}

TEST_F(FlowPolicyRejects, OtherArch) {
  file_.metadata["traceflow.arch"] = "mlp3";
  ExpectRejected("flow_mlp");
  ExpectRejected("flow_objects");
}

TEST_F(FlowPolicyRejects, MalformedInteger) {
  file_.metadata["traceflow.depth"] = "3x";
  ExpectRejected("traceflow.depth");
}

TEST_F(FlowPolicyRejects, OddTimeDim) {
  file_.metadata["traceflow.time_dim"] = "15";
  ExpectRejected("even");
}

TEST_F(FlowPolicyRejects, TanhGelu) {
  file_.metadata["traceflow.gelu"] = "tanh";
  ExpectRejected("traceflow.gelu");
}

TEST_F(FlowPolicyRejects, IdentityNormalization) {
  file_.metadata["traceflow.action_norm"] = "identity";
  ExpectRejected("identity");
}

TEST_F(FlowPolicyRejects, NormStatsTooShort) {
  file_.metadata["traceflow.norm_stats"] =
      R"({"norm_stats":{"actions":{"mean":[0,0],"std":[1,1],"q01":[0,0],"q99":[1,1]},)"
      R"("state":{"mean":[0],"std":[1]}}})";
  ExpectRejected("norm_stats");
}

TEST_F(FlowPolicyRejects, NormStatsWithoutState) {
  file_.metadata["traceflow.norm_stats"] =
      R"({"norm_stats":{"actions":{"mean":[0,0,0,0],"std":[1,1,1,1],"q01":[0,0,0,0],"q99":[1,1,1,1]}}})";
  ExpectRejected("state");
}

class ObjectsPolicyRejects : public FlowPolicyRejects {
 protected:
  void SetUp() override { file_ = ReadOrDie(kTinyObjects); }
};

TEST_F(ObjectsPolicyRejects, TheUnmodifiedFileLoads) { EXPECT_TRUE(FlowPolicy::FromFile(file_).ok()); }

TEST_F(ObjectsPolicyRejects, AnMlpKey) {
  file_.metadata["traceflow.depth"] = "4";
  ExpectRejected("traceflow.depth");
}

TEST_F(ObjectsPolicyRejects, AnotherObservationLayout) {
  file_.metadata["traceflow.obs_layout"] = "packing48";
  ExpectRejected("packing32");
  file_.metadata.erase("traceflow.obs_layout");
  ExpectRejected("traceflow.obs_layout");
}

TEST_F(ObjectsPolicyRejects, ObservationDimOtherThan32) {
  file_.metadata["traceflow.obs_dim"] = "36";
  ExpectRejected("32 floats");
}

TEST_F(ObjectsPolicyRejects, MissingExtraOrMisshapenTensor) {
  file_.tensors.erase("attn.bias");
  ExpectRejected("attn.bias");
  file_ = ReadOrDie(kTinyObjects);
  file_.tensors["layers.0.weight"] = file_.tensors.at("ctx.1.weight");
  ExpectRejected("layers.0.weight");
  file_ = ReadOrDie(kTinyObjects);
  file_.tensors.at("tok.0.weight").shape = {31, 16};
  ExpectRejected("tok.0.weight");
}

TEST_F(ObjectsPolicyRejects, NonFiniteOrNonPositiveFeatureStats) {
  file_.tensors.at("features.token_std").values[2] = std::numeric_limits<float>::quiet_NaN();
  ExpectRejected("features.token_std");
  file_ = ReadOrDie(kTinyObjects);
  file_.tensors.at("features.global_std").values[0] = 0.0f;
  ExpectRejected("positive");
}

TEST_F(FlowPolicyRejects, AnObjectsKeyOnAnMlp) {
  file_.metadata["traceflow.obs_layout"] = "packing32";
  ExpectRejected("traceflow.obs_layout");
}

TEST(FlowPolicy, TruncatedFileIsDataLoss) {
  testing::TempDir dir;
  std::ifstream in(kTinyPolicy, std::ios::binary);
  std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  const std::string path = (dir.path() / "cut.safetensors").string();
  std::ofstream(path, std::ios::binary).write(bytes.data(), static_cast<std::streamsize>(bytes.size() / 2));
  Result<FlowPolicy> p = FlowPolicy::Load(path);
  ASSERT_FALSE(p.ok());
  EXPECT_EQ(p.status().code(), StatusCode::kDataLoss) << p.status().ToString();
  EXPECT_EQ(FlowPolicy::Load((dir.path() / "absent").string()).status().code(), StatusCode::kNotFound);
}

TEST(FlowPolicy, RejectsNonFiniteInputsAndTimeOutOfRange) {
  Result<FlowPolicy> policy = FlowPolicy::Load(kTinyPolicy);
  ASSERT_TRUE(policy.ok());
  std::vector<float> obs(32, 0.1f), a(40, 0.2f), v(40, 7.0f);
  ASSERT_TRUE(policy->Velocity(obs.data(), a.data(), 0.5f, v.data()).ok());
  obs[3] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ(policy->Velocity(obs.data(), a.data(), 0.5f, v.data()).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(policy->VelocityAt(obs.data()).status().code(), StatusCode::kInvalidArgument);
  obs[3] = 0.1f;
  a[39] = std::numeric_limits<float>::infinity();
  EXPECT_EQ(policy->Velocity(obs.data(), a.data(), 0.5f, v.data()).code(), StatusCode::kInvalidArgument);
  a[39] = 0.2f;
  EXPECT_EQ(policy->Velocity(obs.data(), a.data(), 1.5f, v.data()).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(policy->Velocity(obs.data(), a.data(), -0.1f, v.data()).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(policy->Velocity(obs.data(), a.data(), std::numeric_limits<float>::quiet_NaN(), v.data()).code(),
            StatusCode::kInvalidArgument);
}

// The bound velocity drives EulerSampler, and the sample equals a hand-written Euler loop
// over Velocity (A ← A − Δt·v from t = 1 to 0).
TEST(FlowPolicy, DrivesTheEulerSampler) {
  Result<FlowPolicy> policy = FlowPolicy::Load(kTinyPolicy);
  ASSERT_TRUE(policy.ok());
  std::mt19937 rng(3);
  std::normal_distribution<float> normal;
  std::vector<float> obs(32), noise(40);
  for (float& x : obs) x = normal(rng);
  for (float& x : noise) x = normal(rng);
  guidance::GuidanceConfig config;
  Result<guidance::EulerSampler> sampler = guidance::EulerSampler::Create(config, {10, 4, 4});
  ASSERT_TRUE(sampler.ok()) << sampler.status().ToString();
  Result<guidance::VelocityFn> fn = policy->VelocityAt(obs.data());
  ASSERT_TRUE(fn.ok());
  std::vector<float> out(40);
  ASSERT_TRUE(sampler->Sample(*fn, noise.data(), nullptr, out.data(), nullptr).ok());

  std::vector<float> a = noise, v(40);
  for (int k = 0; k < config.steps; ++k) {
    const float t = static_cast<float>(config.steps - k) / static_cast<float>(config.steps);
    ASSERT_TRUE(policy->Velocity(obs.data(), a.data(), t, v.data()).ok());
    for (std::size_t j = 0; j < a.size(); ++j) a[j] -= v[j] / static_cast<float>(config.steps);
  }
  double diff = 0.0, moved = 0.0;
  for (std::size_t j = 0; j < a.size(); ++j) {
    diff = std::max(diff, std::abs(static_cast<double>(a[j]) - out[j]));
    moved = std::max(moved, std::abs(static_cast<double>(out[j]) - noise[j]));
  }
  EXPECT_LE(diff, 1e-5);
  EXPECT_GT(moved, 0.1);  // the flow did move the noise
}

}  // namespace
}  // namespace traceflow::sim
