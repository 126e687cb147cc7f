// Tests of the action map's openpi transforms (guidance/action_transform.h) against numbers
// produced by openpi's own transform definitions: tests/guidance/data/openpi_action_transforms.json,
// written by python/tests/openpi_transforms_reference.py (openpi 15a9616, transcribed), one
// case per stock config family (ALOHA, DROID joint position, LIBERO with the extra delta).
#include "guidance/action_transform.h"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "guidance/normalizer.h"

namespace traceflow::guidance {
namespace {

using nlohmann::json;

struct Case {
  std::string family;
  NormalizationKind kind = NormalizationKind::kIdentity;
  int dim = 0, robot_dim = 0;
  NormStats stats;
  std::vector<float> state, robot, model, chunk, back;  // rows flattened
  std::size_t rows = 0;
};

std::vector<float> Flat(const json& rows) {
  std::vector<float> out;
  for (const auto& r : rows) {
    if (r.is_array()) {
      for (const auto& x : r) out.push_back(x.get<float>());
    } else {
      out.push_back(r.get<float>());
    }
  }
  return out;
}

std::vector<Case> LoadCases() {
  std::ifstream in(std::string(TRACEFLOW_SOURCE_DIR) + "/tests/guidance/data/openpi_action_transforms.json");
  std::stringstream text;
  text << in.rdbuf();
  const json doc = json::parse(text.str(), nullptr, false);
  EXPECT_FALSE(doc.is_discarded()) << "the fixture is missing or not JSON";
  std::vector<Case> cases;
  if (doc.is_discarded()) return cases;
  for (const json& c : doc["cases"]) {
    Case k;
    k.family = c["family"].get<std::string>();
    k.kind = ParseNormalizationKind(c["normalization"].get<std::string>()).value();
    k.dim = c["dim"].get<int>();
    k.robot_dim = c["robot_dim"].get<int>();
    k.stats = ParseOpenpiNormStats(c["norm_stats"].dump()).value();
    k.state = Flat(c["state"]);
    k.robot = Flat(c["robot_actions"]);
    k.model = Flat(c["model_actions"]);
    k.chunk = Flat(c["model_chunk"]);
    k.back = Flat(c["robot_from_chunk"]);
    k.rows = c["robot_actions"].size();
    cases.push_back(std::move(k));
  }
  return cases;
}

struct Map {
  ActionTransform transform = ActionTransform::Identity(1);
  Normalizer normalizer = Normalizer::Identity(1);
};

Map MapOf(const Case& c) {
  Map m;
  auto t = ActionTransform::Create(OpenpiFamilyTransforms(c.family).value(), c.robot_dim);
  EXPECT_TRUE(t.ok()) << t.status().ToString();
  m.transform = std::move(t).value();
  auto n = Normalizer::FromStats(c.kind, c.stats, c.robot_dim);
  EXPECT_TRUE(n.ok()) << n.status().ToString();
  m.normalizer = std::move(n).value();
  return m;
}

double Tolerance(double want) { return 2e-5 * std::max(1.0, std::fabs(want)); }

TEST(ActionTransform, MakeBoolMaskIsOpenpis) {
  // openpi's docstring examples, and ALOHA's mask.
  EXPECT_EQ(MakeBoolMask({2, -2, 2}), (std::vector<bool>{true, true, false, false, true, true}));
  EXPECT_EQ(MakeBoolMask({2, 0, 2}), (std::vector<bool>{true, true, true, true}));
  const std::vector<bool> aloha = MakeBoolMask({6, -1, 6, -1});
  ASSERT_EQ(aloha.size(), 14u);
  EXPECT_FALSE(aloha[6]);
  EXPECT_FALSE(aloha[13]);
  EXPECT_EQ(std::count(aloha.begin(), aloha.end(), true), 12);
  EXPECT_FALSE(OpenpiFamilyTransforms("droid_velocity").ok());
  EXPECT_TRUE(OpenpiFamilyTransforms("none")->empty());
}

TEST(ActionTransform, EachStockFamilyMatchesOpenpisInputPipeline) {
  const std::vector<Case> cases = LoadCases();
  ASSERT_EQ(cases.size(), 3u);
  for (const Case& c : cases) {
    SCOPED_TRACE(c.family);
    const Map m = MapOf(c);
    EXPECT_TRUE(m.transform.needs_state());
    const auto d = static_cast<std::size_t>(c.dim), dr = static_cast<std::size_t>(c.robot_dim);
    std::vector<float> out(c.rows * d, -7.0f);
    ASSERT_TRUE(MapToModel(m.transform, m.normalizer, c.robot.data(), c.rows, out.data(), c.state.data(),
                           c.state.size(), dr, d)
                    .ok());
    double off_with_normalizer_alone = 0.0;
    std::vector<float> plain(c.rows * d, 0.0f);
    ASSERT_TRUE(m.normalizer.Normalize(c.robot.data(), c.rows, plain.data(), dr, d).ok());
    for (std::size_t r = 0; r < c.rows; ++r) {
      for (std::size_t j = 0; j < d; ++j) {
        const float got = out[r * d + j];
        if (j >= dr) {
          EXPECT_EQ(got, -7.0f) << "padded columns are not written";
          continue;
        }
        const double want = c.model[r * d + j];
        EXPECT_NEAR(got, want, Tolerance(want)) << "row " << r << " column " << j;
        off_with_normalizer_alone = std::max(off_with_normalizer_alone, std::fabs(plain[r * d + j] - want));
      }
    }
    // Today's map (the normalizer alone) puts these windows elsewhere.
    EXPECT_GT(off_with_normalizer_alone, 0.1);
  }
}

TEST(ActionTransform, EachStockFamilyMatchesOpenpisOutputPipeline) {
  for (const Case& c : LoadCases()) {
    SCOPED_TRACE(c.family);
    const Map m = MapOf(c);
    const auto d = static_cast<std::size_t>(c.dim), dr = static_cast<std::size_t>(c.robot_dim);
    std::vector<float> out(c.rows * dr);
    ASSERT_TRUE(MapToRobot(m.transform, m.normalizer, c.chunk.data(), c.rows, out.data(), c.state.data(),
                           c.state.size(), d, dr)
                    .ok());
    std::vector<float> plain(c.rows * dr);
    ASSERT_TRUE(m.normalizer.Unnormalize(c.chunk.data(), c.rows, plain.data(), d, dr).ok());
    double off = 0.0;
    for (std::size_t i = 0; i < out.size(); ++i) {
      EXPECT_NEAR(out[i], c.back[i], Tolerance(c.back[i])) << "flat index " << i;
      off = std::max(off, std::fabs(plain[i] - static_cast<double>(c.back[i])));
    }
    EXPECT_GT(off, 0.1) << "a recorded row unnormalized alone is not what openpi sent the robot";
  }
}

TEST(ActionTransform, RobotToModelToRobotIsTheIdentityToFloat32Tolerance) {
  for (const Case& c : LoadCases()) {
    SCOPED_TRACE(c.family);
    const Map m = MapOf(c);
    const auto d = static_cast<std::size_t>(c.dim), dr = static_cast<std::size_t>(c.robot_dim);
    std::vector<float> model(c.rows * d, 0.0f), back(c.rows * dr);
    ASSERT_TRUE(MapToModel(m.transform, m.normalizer, c.robot.data(), c.rows, model.data(), c.state.data(),
                           c.state.size(), dr, d)
                    .ok());
    ASSERT_TRUE(MapToRobot(m.transform, m.normalizer, model.data(), c.rows, back.data(), c.state.data(),
                           c.state.size(), d, dr)
                    .ok());
    for (std::size_t i = 0; i < back.size(); ++i) {
      EXPECT_NEAR(back[i], c.robot[i], 4e-6 * std::max(1.0f, std::fabs(c.robot[i]))) << i;
    }
  }
  // The ALOHA gripper maps alone invert each other.
  for (double x : {-0.3, 0.0, 0.25, 0.5, 1.0, 1.7}) {
    EXPECT_NEAR(AlohaGripperFromAngular(AlohaGripperFromAngularInv(x)), x, 1e-12);
  }
}

TEST(ActionTransform, AlohaGripperMapsAreOpenpisFormulas) {
  std::ifstream in(std::string(TRACEFLOW_SOURCE_DIR) + "/tests/guidance/data/openpi_action_transforms.json");
  std::stringstream text;
  text << in.rdbuf();
  const json g = json::parse(text.str(), nullptr, false)["aloha_gripper"];
  ASSERT_TRUE(g.is_object());
  const std::vector<double> x = g["x"].get<std::vector<double>>();
  const auto to = g["to_angular"].get<std::vector<double>>();
  const auto from = g["from_angular"].get<std::vector<double>>();
  const auto inv = g["from_angular_inv"].get<std::vector<double>>();
  ASSERT_EQ(to.size(), x.size());
  for (std::size_t i = 0; i < x.size(); ++i) {
    EXPECT_NEAR(AlohaGripperToAngular(x[i]), to[i], 1e-12) << x[i];
    EXPECT_NEAR(AlohaGripperFromAngular(x[i]), from[i], 1e-12) << x[i];
    EXPECT_NEAR(AlohaGripperFromAngularInv(x[i]), inv[i], 1e-12) << x[i];
  }
  // A custom chain whose delta covers a gripper column: the state goes through
  // _gripper_to_angular (AlohaInputs' _decode_state), the action through the inverse map.
  ActionTransformConfig c;
  c.aloha_gripper = {0};
  c.delta_mask = {true};
  auto t = ActionTransform::Create(c, 1);
  ASSERT_TRUE(t.ok());
  const float state = 0.5f, action = 0.75f;
  float model = 0.0f, back = 0.0f;
  ASSERT_TRUE(t->ToModel(&action, 1, &model, &state, 1).ok());
  EXPECT_NEAR(model, AlohaGripperFromAngularInv(0.75) - AlohaGripperToAngular(0.5), 1e-6);
  ASSERT_TRUE(t->ToRobot(&model, 1, &back, &state, 1).ok());
  EXPECT_NEAR(back, action, 1e-6);
}

TEST(ActionTransform, ADeltaChainRefusesAMissingShortOrNonFiniteState) {
  auto t = ActionTransform::Create(OpenpiFamilyTransforms("droid_joint").value(), 8);
  ASSERT_TRUE(t.ok());
  EXPECT_EQ(t->state_size(), 8u);
  const std::vector<float> rows(2 * 8, 0.5f);
  std::vector<float> out(rows.size(), -1.0f);
  const Status missing = t->ToModel(rows.data(), 2, out.data(), nullptr, 0);
  EXPECT_EQ(missing.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(missing.message().find("state is required"), std::string::npos) << missing.message();
  const std::vector<float> short_state(7, 0.1f);
  EXPECT_EQ(t->ToRobot(rows.data(), 2, out.data(), short_state.data(), short_state.size()).code(),
            StatusCode::kInvalidArgument);
  std::vector<float> nan_state(8, 0.1f);
  nan_state[3] = NAN;
  const Status nan = t->ToModel(rows.data(), 2, out.data(), nan_state.data(), nan_state.size());
  EXPECT_EQ(nan.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(nan.message().find("state"), std::string::npos) << nan.message();
  EXPECT_EQ(out, std::vector<float>(rows.size(), -1.0f)) << "a refused call writes nothing";
  const Normalizer n = Normalizer::Identity(8);
  EXPECT_EQ(MapToRobot(*t, n, rows.data(), 2, out.data(), nullptr, 0).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(out, std::vector<float>(rows.size(), -1.0f));
  std::vector<float> nan_rows = rows;
  nan_rows[4] = INFINITY;
  const std::vector<float> state(8, 0.1f);
  EXPECT_EQ(t->ToModel(nan_rows.data(), 2, out.data(), state.data(), state.size()).code(),
            StatusCode::kInvalidArgument);
  // A chain without a delta step reads no state.
  auto flip_only = ActionTransform::Create(OpenpiFamilyTransforms("aloha_absolute").value(), 14);
  ASSERT_TRUE(flip_only.ok());
  EXPECT_FALSE(flip_only->needs_state());
  std::vector<float> a(14, 0.5f), b(14);
  EXPECT_TRUE(flip_only->ToModel(a.data(), 1, b.data(), nullptr, 0).ok());
  EXPECT_EQ(b[1], -0.5f);
}

TEST(ActionTransform, BadConfigsAreRefusedNamingTheField) {
  auto expect_refused = [](const ActionTransformConfig& c, int dim, const std::string& field) {
    auto t = ActionTransform::Create(c, dim);
    ASSERT_FALSE(t.ok()) << field;
    EXPECT_EQ(t.status().code(), StatusCode::kInvalidArgument);
    EXPECT_NE(t.status().message().find(field), std::string::npos) << t.status().message();
  };
  ActionTransformConfig c;
  c.sign_flip = {1, -1};
  expect_refused(c, 3, "sign_flip");
  c.sign_flip = {1, 0.5f, 1};
  expect_refused(c, 3, "sign_flip");
  c = {};
  c.aloha_gripper = {3};
  expect_refused(c, 3, "aloha_gripper");
  c.aloha_gripper = {1, 1};
  expect_refused(c, 3, "aloha_gripper");
  c = {};
  c.delta_mask = MakeBoolMask({6, -1});
  expect_refused(c, 6, "delta mask");
  // ALOHA's chain needs 14 robot columns.
  expect_refused(OpenpiFamilyTransforms("aloha").value(), 7, "sign_flip");
}

TEST(ActionTransform, TheEmptyChainIsTheNormalizerBitForBit) {
  auto t = ActionTransform::Create({}, 3);
  ASSERT_TRUE(t.ok());
  EXPECT_TRUE(t->is_identity());
  auto n = Normalizer::ZScore({0.1f, -0.2f, 0.3f}, {0.7f, 1.3f, 0.05f}, 3);
  ASSERT_TRUE(n.ok());
  const std::vector<float> x = {0.123f, -4.5f, 7.25f, 1e-3f, 2.0f, -0.3f};
  std::vector<float> a(10, 0.0f), b(10, 0.0f), ra(6), rb(6);
  ASSERT_TRUE(MapToModel(*t, *n, x.data(), 2, a.data(), nullptr, 0, 3, 5).ok());
  ASSERT_TRUE(n->Normalize(x.data(), 2, b.data(), 3, 5).ok());
  EXPECT_EQ(a, b);
  ASSERT_TRUE(MapToRobot(*t, *n, a.data(), 2, ra.data(), nullptr, 0, 5, 3).ok());
  ASSERT_TRUE(n->Unnormalize(b.data(), 2, rb.data(), 5, 3).ok());
  EXPECT_EQ(ra, rb);
  // An all-false mask is openpi's no-op DeltaActions.
  ActionTransformConfig none;
  none.delta_mask = MakeBoolMask({-3});
  auto noop = ActionTransform::Create(none, 3);
  ASSERT_TRUE(noop.ok());
  EXPECT_TRUE(noop->is_identity());
}

}  // namespace
}  // namespace traceflow::guidance
