// The sidecar's action transforms (SidecarConfig::action_transforms, docs/sidecar.md "Action
// transforms") against the in-test FakeServer: the config section parses (a family preset,
// explicit fields, clear errors; an old config is unchanged), the bank's absolute windows are
// mapped relative to the query's state, a query without the state the chain needs is refused
// with nothing sent, and recorded rows go back to absolute robot units with the state of the
// query that produced their chunk.
#include <chrono>
#include <cmath>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "guidance/action_transform.h"
#include "guidance/sidecar/sidecar.h"
#include "guidance/sidecar/sidecar_config.h"
#include "proto/tensor_codec.h"
#include "tests/client/fake_server.h"
#include "tests/sidecar/sidecar_test_util.h"

namespace traceflow::sidecar {
namespace {

using sidecar_test::kShape;
using sidecar_test::MakeSidecar;
using sidecar_test::RawWindow;
using sidecar_test::WindowsReply;
using std::chrono::milliseconds;
using testing::Answer;
using testing::ErrorReply;
using testing::FakeAction;
using testing::FakeServer;

const std::vector<float> kToken = {0.6f, 0.8f, 0.0f};

FakeAction Bank(const v1::RequestEnvelope& req) {
  if (req.method().ends_with("/OpenSession")) {
    v1::OpenSessionReply r;
    r.set_session_id(42);
    r.set_episode_id(5);
    r.set_as_of_round(3);
    return Answer(req, r);
  }
  if (req.method().ends_with("/CloseSession")) return Answer(req, v1::CloseSessionReply());
  if (req.method().ends_with("/RecordSteps")) {
    v1::RecordStepsRequest in;
    in.ParseFromString(req.payload());
    v1::RecordStepsReply r;
    r.set_length(in.first_step() + in.actions().shape(0));
    return Answer(req, r);
  }
  if (req.method().ends_with("/Retrieve")) {
    v1::RetrieveReply r = WindowsReply({RawWindow(1.2f)}, {0.9f}, {RawWindow(-1.2f)});
    r.set_round(3);
    return Answer(req, r);
  }
  return ErrorReply(req, v1::UNIMPLEMENTED, "fake: no such method");
}

// d_robot 4: column 1 flipped, columns 0, 1 and 3 relative to the state.
SidecarConfig Config(const std::string& endpoint) {
  SidecarConfig c;
  c.client.endpoint = endpoint;
  c.bank = "bank";
  c.task = "pick";
  c.deadline = milliseconds(500);
  c.shape = kShape;
  c.normalization = guidance::NormalizationKind::kZScore;
  c.norm_stats.mean = {0.5f, -1.0f, 2.0f, 0.0f};
  c.norm_stats.std = {2.0f, 0.5f, 1.0f, 3.0f};
  c.action_transforms.sign_flip = {1, -1, 1, 1};
  c.action_transforms.delta_mask = {true, true, false, true};
  return c;
}

QueryInput Token(int n_exec, const std::vector<float>* state) {
  QueryInput in;
  in.token = kToken.data();
  in.token_size = kToken.size();
  in.n_exec = n_exec;
  if (state != nullptr) {
    in.state = state->data();
    in.state_size = state->size();
  }
  return in;
}

std::string Json(const std::string& action_transforms) {
  return R"({"bank": "b", "chunk": {"horizon": 4, "dim": 16, "robot_dim": 14})" +
         (action_transforms.empty() ? std::string() : ", \"action_transforms\": " + action_transforms) + "}";
}

TEST(SidecarActionTransforms, TheConfigSectionParsesPresetsFieldsAndErrors) {
  auto old = ParseSidecarConfig(Json(""));
  ASSERT_TRUE(old.ok()) << old.status().ToString();
  EXPECT_TRUE(old->action_transforms.empty()) << "a config without the section keeps today's map";

  auto aloha = ParseSidecarConfig(Json(R"({"openpi_config_family": "aloha"})"));
  ASSERT_TRUE(aloha.ok()) << aloha.status().ToString();
  EXPECT_EQ(aloha->action_transforms.sign_flip,
            (std::vector<float>{1, -1, -1, 1, 1, 1, 1, 1, -1, -1, 1, 1, 1, 1}));
  EXPECT_EQ(aloha->action_transforms.aloha_gripper, (std::vector<int>{6, 13}));
  EXPECT_EQ(aloha->action_transforms.delta_mask, guidance::MakeBoolMask({6, -1, 6, -1}));

  // The fields beside a preset replace its fields; make_bool_mask is openpi's.
  auto mixed = ParseSidecarConfig(Json(R"({"openpi_config_family": "aloha", "make_bool_mask": [3, -11]})"));
  ASSERT_TRUE(mixed.ok()) << mixed.status().ToString();
  EXPECT_EQ(mixed->action_transforms.delta_mask, guidance::MakeBoolMask({3, -11}));
  EXPECT_EQ(mixed->action_transforms.aloha_gripper, (std::vector<int>{6, 13}));
  auto explicit_mask = ParseSidecarConfig(Json(R"({"delta_mask": [true, false, true]})"));
  ASSERT_TRUE(explicit_mask.ok()) << explicit_mask.status().ToString();
  EXPECT_EQ(explicit_mask->action_transforms.delta_mask, (std::vector<bool>{true, false, true}));

  auto refused = [](const std::string& section, const std::string& words) {
    auto c = ParseSidecarConfig(Json(section));
    ASSERT_FALSE(c.ok()) << section;
    EXPECT_EQ(c.status().code(), StatusCode::kInvalidArgument);
    EXPECT_NE(c.status().message().find(words), std::string::npos) << c.status().message();
  };
  refused(R"({"openpi_config_family": "droid_velocity"})", "openpi config family");
  refused(R"({"delta_mask": [true], "make_bool_mask": [1]})", "not both");
  refused(R"({"delta_mask": [1, 0]})", "booleans");
  refused(R"({"sign_flip": [1, -1]})", "sign_flip");
  refused(R"({"sign_flip": [1, 2, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]})", "1 or -1");
  refused(R"({"aloha_gripper": [14]})", "aloha_gripper");
  refused(R"({"make_bool_mask": [15]})", "delta mask");
  refused(R"({"delta": [true]})", "unknown key 'action_transforms.delta'");
  refused(R"([1])", "must be an object");
}

TEST(SidecarActionTransforms, WindowsAreMappedRelativeToTheQueryState) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return Bank(r); });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::vector<float> state = {0.5f, -0.25f, 9.0f, 1.0f};
  RetrievalResult r;
  ASSERT_TRUE(sidecar.Retrieve(Token(0, &state), &r).ok());
  ASSERT_TRUE(r.diagnostics.guided) << r.diagnostics.retrieval_status.ToString();
  const std::vector<float> raw = RawWindow(1.2f);
  const auto& mean = sidecar.config().norm_stats.mean;
  const auto& stdev = sidecar.config().norm_stats.std;
  const float flip[4] = {1, -1, 1, 1};
  const float delta[4] = {1, 1, 0, 1};
  for (int h = 0; h < kShape.horizon; ++h) {
    for (int j = 0; j < kShape.dim; ++j) {
      const float got = r.success_windows[static_cast<std::size_t>(h * kShape.dim + j)];
      if (j >= kShape.robot_dim) {
        EXPECT_EQ(got, 0.0f);
        continue;
      }
      // openpi's order: flip (action and state alike), delta, then normalize.
      const double x = flip[j] * raw[static_cast<std::size_t>(h * kShape.robot_dim + j)] -
                       delta[j] * flip[j] * state[static_cast<std::size_t>(j)];
      EXPECT_NEAR(got, (x - mean[j]) / (stdev[j] + 1e-6), 1e-5) << h << "," << j;
    }
  }
}

TEST(SidecarActionTransforms, AQueryWithoutTheStateTheChainNeedsIsRefused) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return Bank(r); });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::size_t sent = server.requests().size();
  RetrievalResult r;
  const Status missing = sidecar.Retrieve(Token(0, nullptr), &r);
  EXPECT_EQ(missing.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(missing.message().find("state is required"), std::string::npos) << missing.message();
  const std::vector<float> nan_state = {0.5f, NAN, 9.0f, 1.0f};
  EXPECT_EQ(sidecar.Retrieve(Token(0, &nan_state), &r).code(), StatusCode::kInvalidArgument);
  const std::vector<float> short_state = {0.5f, 0.1f};
  EXPECT_EQ(sidecar.CheckInput(Token(0, &short_state)).code(), StatusCode::kInvalidArgument);
  // The C++ loop refuses it too, before anything is counted.
  std::vector<float> noise(kShape.size(), 0.1f), chunk(kShape.size());
  const guidance::VelocityFn zero = [](const float*, float, float* v) {
    std::fill(v, v + kShape.size(), 0.0f);
    return Status::Ok();
  };
  EXPECT_EQ(sidecar.Query(Token(0, nullptr), zero, noise.data(), chunk.data()).code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(server.requests().size(), sent) << "nothing is sent without the state";
  EXPECT_EQ(sidecar.counters().queries, 0u);
}

TEST(SidecarActionTransforms, RecordedRowsAreAbsoluteWithTheirChunksState) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return Bank(r); });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  const std::vector<float> first = {0.5f, -0.25f, 9.0f, 1.0f};
  const std::vector<float> second = {-3.0f, 2.0f, 0.0f, 4.0f};
  RetrievalResult r;
  ASSERT_TRUE(sidecar.Retrieve(Token(0, &first), &r).ok());
  std::vector<float> chunk(kShape.size());
  for (std::size_t i = 0; i < chunk.size(); ++i) chunk[i] = 0.05f * static_cast<float>(i) - 1.0f;
  ASSERT_TRUE(sidecar.CommitChunk(chunk.data()).ok());
  ASSERT_TRUE(sidecar.Retrieve(Token(3, &second), &r).ok());
  ASSERT_EQ(sidecar.recorded_steps(), 3);

  std::vector<float> recorded;
  for (const auto& req : server.requests()) {
    if (req.envelope.method() != "traceflow.v1.TraceBank/RecordSteps") continue;
    v1::RecordStepsRequest in;
    ASSERT_TRUE(in.ParseFromString(req.envelope.payload()));
    auto t = proto::DecodeTensor(in.actions(), "recorded actions");
    ASSERT_TRUE(t.ok());
    recorded.insert(recorded.end(), t->values.begin(), t->values.end());
  }
  ASSERT_EQ(recorded.size(), 3u * static_cast<std::size_t>(kShape.robot_dim));
  // Unnormalize, add the FIRST query's (flipped) state on the masked columns, flip back.
  const auto& mean = sidecar.config().norm_stats.mean;
  const auto& stdev = sidecar.config().norm_stats.std;
  const float flip[4] = {1, -1, 1, 1};
  const float delta[4] = {1, 1, 0, 1};
  for (int h = 0; h < 3; ++h) {
    for (int j = 0; j < kShape.robot_dim; ++j) {
      const double x = chunk[static_cast<std::size_t>(h * kShape.dim + j)] * (stdev[j] + 1e-6) + mean[j];
      const double want = flip[j] * (x + delta[j] * flip[j] * first[static_cast<std::size_t>(j)]);
      EXPECT_NEAR(recorded[static_cast<std::size_t>(h * kShape.robot_dim + j)], want, 1e-5) << h << "," << j;
    }
  }
  // The robot's own report is recorded as it is (absolute robot units already).
  std::vector<float> executed(2 * static_cast<std::size_t>(kShape.robot_dim), 0.75f);
  ASSERT_TRUE(sidecar.CommitChunk(chunk.data()).ok());
  QueryInput reported = Token(2, &second);
  reported.executed_actions = executed.data();
  ASSERT_TRUE(sidecar.Retrieve(reported, &r).ok());
  v1::RecordStepsRequest last;
  for (const auto& req : server.requests()) {
    if (req.envelope.method() == "traceflow.v1.TraceBank/RecordSteps")
      last.ParseFromString(req.envelope.payload());
  }
  auto t = proto::DecodeTensor(last.actions(), "recorded actions");
  ASSERT_TRUE(t.ok());
  EXPECT_EQ(t->values, executed);
}

}  // namespace
}  // namespace traceflow::sidecar
