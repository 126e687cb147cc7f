// The packing mock as a ServedPolicy (its observation keys, refusals, determinism) and the
// traceflow-policy-server config file.
#include "guidance/serving/packing_mock_policy.h"

#include <cmath>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "guidance/serving/policy_server_config.h"
#include "tests/support/temp_dir.h"

namespace traceflow::serving {
namespace {

using openpi::Value;

mock::Observation SampleObservation() {
  const mock::PackingTaskConfig task;
  const mock::Layout layout = mock::MakeLayout(task, 5);
  mock::PackingEnv env(task, layout);
  const float step[] = {0.03f, 0.02f, 0.0f};
  EXPECT_TRUE(env.Step(step).ok());
  return env.Observe();
}

TEST(PackingMockPolicy, ObservationRoundTripsThroughTheWire) {
  const mock::Observation o = SampleObservation();
  Result<Value> wire = openpi::DecodeValue(openpi::EncodeValue(PackingMockPolicy::ObservationToValue(o)));
  ASSERT_TRUE(wire.ok());
  Result<mock::Observation> back = PackingMockPolicy::ParseObservation(*wire);
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_NEAR(back->ee.x, o.ee.x, 1e-6);
  EXPECT_NEAR(back->ee.y, o.ee.y, 1e-6);
  EXPECT_NEAR(back->last_move.x, 0.03, 1e-6);
  EXPECT_EQ(back->held, o.held);
  EXPECT_EQ(back->step, 1);
  for (int i = 0; i < mock::kFruitCount; ++i) {
    EXPECT_NEAR(back->fruit[static_cast<std::size_t>(i)].y, o.fruit[static_cast<std::size_t>(i)].y, 1e-6);
    EXPECT_EQ(back->in_box[static_cast<std::size_t>(i)], o.in_box[static_cast<std::size_t>(i)]);
  }
}

TEST(PackingMockPolicy, RefusesMissingAndNonFiniteKeys) {
  const Value good = PackingMockPolicy::ObservationToValue(SampleObservation());
  for (const char* key : kPackingObservationKeys) {
    Value v = good;
    ASSERT_TRUE(v.Erase(key));
    Result<mock::Observation> r = PackingMockPolicy::ParseObservation(v);
    ASSERT_FALSE(r.ok()) << key;
    EXPECT_NE(r.status().message().find(key), std::string::npos) << r.status().message();
  }
  Value nan = good;
  const float bad[] = {std::nanf(""), 0.0f};
  nan.Set("observation/ee", Value::Array(openpi::NdArray::Float32({2}, bad)));
  EXPECT_EQ(PackingMockPolicy::ParseObservation(nan).status().code(), StatusCode::kInvalidArgument);
  Value held = good;
  held.Set("observation/held", Value::Int(3));
  EXPECT_FALSE(PackingMockPolicy::ParseObservation(held).ok());
  Value fruit = good;
  const float two[] = {0.0f, 0.0f};
  fruit.Set("observation/fruit", Value::Array(openpi::NdArray::Float32({2}, two)));
  EXPECT_FALSE(PackingMockPolicy::ParseObservation(fruit).ok());
}

TEST(PackingMockPolicy, PreparesDeterministicQueries) {
  Result<std::unique_ptr<PackingMockPolicy>> p = PackingMockPolicy::Create(PackingMockOptions{});
  ASSERT_TRUE(p.ok());
  const PolicyInfo& info = (*p)->info();
  EXPECT_EQ(info.shape.horizon, 10);
  EXPECT_EQ(info.shape.robot_dim, 3);
  EXPECT_EQ(info.replan_interval, 5);
  EXPECT_EQ(info.normalization, guidance::NormalizationKind::kZScore);
  const Value obs = PackingMockPolicy::ObservationToValue(SampleObservation());
  const EpisodeContext ctx{"e", "packing", 4, 2};
  Result<PreparedQuery> a = (*p)->Prepare(obs, ctx);
  Result<PreparedQuery> b = (*p)->Prepare(obs, ctx);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->head_input.size(), 256u);
  EXPECT_EQ(a->noise.size(), info.shape.size());
  EXPECT_EQ(a->head_input, b->head_input);
  EXPECT_EQ(a->noise, b->noise);
  Result<PreparedQuery> other = (*p)->Prepare(obs, EpisodeContext{"e", "packing", 4, 3});
  ASSERT_TRUE(other.ok());
  EXPECT_NE(a->noise, other->noise);  // another query draws other noise
  std::vector<float> v(info.shape.size());
  ASSERT_TRUE(a->velocity(a->noise.data(), 1.0f, v.data()).ok());
  for (float x : v) EXPECT_TRUE(std::isfinite(x));
}

TEST(PackingMockPolicy, HoldsWhenEverythingIsPacked) {
  Result<std::unique_ptr<PackingMockPolicy>> p = PackingMockPolicy::Create(PackingMockOptions{});
  ASSERT_TRUE(p.ok());
  mock::Observation o = SampleObservation();
  o.in_box = {true, true, true};
  Result<PreparedQuery> q = (*p)->Prepare(PackingMockPolicy::ObservationToValue(o), EpisodeContext{});
  ASSERT_TRUE(q.ok()) << q.status().ToString();
  // Integrating the velocity lands on the hold chunk: dx = dy = 0, gripper open (normalized −1).
  std::vector<float> a = q->noise, v(a.size());
  for (int k = 10; k > 0; --k) {
    ASSERT_TRUE(q->velocity(a.data(), static_cast<float>(k) / 10.0f, v.data()).ok());
    for (std::size_t i = 0; i < a.size(); ++i) a[i] -= 0.1f * v[i];
  }
  EXPECT_NEAR(a[0], 0.0f, 1e-4);
  EXPECT_NEAR(a[2], -1.0f, 1e-3);
}

TEST(PolicyServerConfig, ParsesDefaultsOverridesAndRefusals) {
  Result<PolicyServerConfig> c = ParsePolicyServerConfig(
      R"({"_note": "x", "bank": "pack", "port": 0, "seed": 9, "sidecar_config": "sc.json",
          "mock": {"horizon": 8, "n_exec": 4, "task": "pack2"}})",
      "/etc/tf");
  ASSERT_TRUE(c.ok()) << c.status().ToString();
  EXPECT_EQ(c->bank, "pack");
  EXPECT_EQ(c->port, 0);
  EXPECT_EQ(c->seed, 9u);
  EXPECT_EQ(c->sidecar_config, "/etc/tf/sc.json");
  EXPECT_EQ(c->mock.task.horizon, 8);
  EXPECT_EQ(c->mock.task_name, "pack2");
  EXPECT_EQ(c->host, "127.0.0.1");
  EXPECT_EQ(c->deadline_ms, 20);
  EXPECT_TRUE(c->Validate().ok());

  EXPECT_EQ(ParsePolicyServerConfig(R"({"bank": "b", "prot": 1})").status().code(), StatusCode::kInvalidArgument);
  EXPECT_FALSE(ParsePolicyServerConfig(R"({"bank": 3})").ok());
  EXPECT_FALSE(ParsePolicyServerConfig("not json").ok());
  EXPECT_FALSE(ParsePolicyServerConfig(R"({"mock": {"horizon": 1.5}})").ok());
  Result<PolicyServerConfig> empty = ParsePolicyServerConfig("{}");
  ASSERT_TRUE(empty.ok());
  EXPECT_FALSE(empty->Validate().ok());  // no bank
  PolicyServerConfig bad_policy;
  bad_policy.bank = "b";
  bad_policy.policy = "pi0";
  EXPECT_FALSE(bad_policy.Validate().ok());
}

TEST(PolicyServerConfig, MakeServiceChecksTheSidecarFileAgainstThePolicy) {
  testing::TempDir dir("policy-server-config");
  PolicyServerConfig c;
  c.bank = "pack";
  Result<std::unique_ptr<PolicyService>> plain = MakeService(c);
  ASSERT_TRUE(plain.ok()) << plain.status().ToString();
  EXPECT_EQ((*plain)->replan_interval(), 5);
  c.sidecar_config = dir.Write("sc.json", R"({"bank": "other", "chunk": {"horizon": 10, "dim": 3, "robot_dim": 3},
                                              "guidance": {"k_pos": 4}})");
  Result<std::unique_ptr<PolicyService>> with_file = MakeService(c);
  ASSERT_TRUE(with_file.ok()) << with_file.status().ToString();
  const Value* tf = (*with_file)->metadata().Find("traceflow");
  EXPECT_EQ(tf->Find("bank")->as_string(), "pack");  // the config's bank overrides the file's
  EXPECT_EQ(tf->Find("guidance")->Find("k_pos")->as_int(), 4);
  c.sidecar_config = dir.Write("bad.json", R"({"bank": "b", "chunk": {"horizon": 12, "dim": 3, "robot_dim": 3}})");
  EXPECT_EQ(MakeService(c).status().code(), StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace traceflow::serving
