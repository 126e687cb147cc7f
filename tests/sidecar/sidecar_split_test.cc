// The query split in two (Sidecar::Retrieve + CommitChunk, for runtimes with their own Euler
// loop) against the in-test FakeServer: the windows it returns are the ones Query guides
// with (a field built from them and the same sampler give Query's chunk bit for bit), the
// prior log-weights follow SPEC §2, unusable input is refused with nothing sent, counted or
// recorded, and a committed chunk's first n_exec rows are recorded exactly as Query's own.
#include <atomic>
#include <chrono>
#include <memory>
#include <cmath>
#include <string>
#include <string_view>
#include <vector>

#include <gtest/gtest.h>

#include "guidance/euler_sampler.h"
#include "guidance/guidance_field.h"
#include "guidance/sidecar/sidecar.h"
#include "proto/tensor_codec.h"
#include "tests/client/fake_server.h"
#include "tests/sidecar/sidecar_test_util.h"

namespace traceflow::sidecar {
namespace {

using std::chrono::milliseconds;
using testing::Answer;
using testing::ErrorReply;
using testing::FakeAction;
using testing::FakeServer;
using sidecar_test::kShape;
using sidecar_test::MakeSidecar;
using sidecar_test::Noise;
using sidecar_test::RawWindow;
using sidecar_test::WindowsReply;

const std::vector<float> kToken = {0.6f, 0.8f, 0.0f};
const std::vector<float> kSimilarity = {0.9f, 0.7f};

// A bank with a recorded session (episode 5): two success windows, one failure window;
// RecordSteps answers with the episode's new length.
FakeAction Bank(const v1::RequestEnvelope& req) {
  if (req.method().ends_with("/OpenSession")) {
    v1::OpenSessionReply r;
    r.set_session_id(42);
    r.set_episode_id(5);
    r.set_as_of_round(3);  // the round its Retrieve replies name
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
    v1::RetrieveReply r = WindowsReply({RawWindow(1.2f), RawWindow(0.8f)}, kSimilarity, {RawWindow(-1.2f)});
    r.set_progress_estimate(0.25f);
    r.set_round(3);
    return Answer(req, r);
  }
  return ErrorReply(req, v1::UNIMPLEMENTED, "fake: no such method");
}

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
  return c;
}

QueryInput Token(int n_exec) {
  QueryInput in;
  in.token = kToken.data();
  in.token_size = kToken.size();
  in.n_exec = n_exec;
  return in;
}

// A linear pull toward a per-entry target (unlike the exact point-mass flow it does not land
// on the target whatever happened before, so early guidance shows in the chunk).
guidance::VelocityFn Pull(float value) {
  return [value](const float* a, float, float* v) {
    for (std::size_t i = 0; i < kShape.size(); ++i) v[i] = a[i] - (value + 0.01f * static_cast<float>(i));
    return Status::Ok();
  };
}

TEST(SidecarSplit, RetrieveGivesTheWindowsQueryGuidesWith) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return Bank(r); });
  Sidecar split = MakeSidecar(Config(server.endpoint()));
  Sidecar whole = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(split.BeginEpisode().ok());
  ASSERT_TRUE(whole.BeginEpisode().ok());

  RetrievalResult r;
  ASSERT_TRUE(split.Retrieve(Token(0), &r).ok());
  const QueryDiagnostics& d = r.diagnostics;
  ASSERT_TRUE(d.guided) << d.retrieval_status.ToString();
  EXPECT_EQ(d.reason, UnguidedReason::kNone);
  EXPECT_EQ(d.success_count, 2);
  EXPECT_EQ(d.failure_count, 1);
  ASSERT_TRUE(d.progress_estimate.has_value());
  EXPECT_FLOAT_EQ(*d.progress_estimate, 0.25f);
  EXPECT_EQ(d.round, 3);
  ASSERT_EQ(r.success_windows.size(), 2 * kShape.size());
  ASSERT_EQ(r.failure_windows.size(), kShape.size());
  // Normalized (z-score of the robot units) and padded with zeros.
  const std::vector<float> raw = RawWindow(1.2f);
  for (int h = 0; h < kShape.horizon; ++h) {
    for (int j = 0; j < kShape.dim; ++j) {
      const float got = r.success_windows[static_cast<std::size_t>(h * kShape.dim + j)];
      if (j >= kShape.robot_dim) {
        EXPECT_EQ(got, 0.0f);
      } else {
        const float want = (raw[static_cast<std::size_t>(h * kShape.robot_dim + j)] -
                            split.config().norm_stats.mean[static_cast<std::size_t>(j)]) /
                           split.config().norm_stats.std[static_cast<std::size_t>(j)];
        EXPECT_NEAR(got, want, 1e-5f);
      }
    }
  }
  // Priors: log softmax(10 a) over the successes, log(1/1) = 0 for the one failure.
  const double z = std::exp(10.0 * 0.9) + std::exp(10.0 * 0.7);
  ASSERT_EQ(r.success_log_weights.size(), 2u);
  EXPECT_NEAR(r.success_log_weights[0], 10.0 * 0.9 - std::log(z), 1e-5);
  EXPECT_NEAR(r.success_log_weights[1], 10.0 * 0.7 - std::log(z), 1e-5);
  ASSERT_EQ(r.failure_log_weights.size(), 1u);
  EXPECT_EQ(r.failure_log_weights[0], 0.0f);
  EXPECT_EQ(r.success_similarities, kSimilarity);

  // The caller's own loop over these windows lands where Query lands.
  auto field = guidance::GuidanceField::Create(split.config().guidance, kShape,
                                               {r.success_windows.data(), r.success_similarities.data(), 2},
                                               {r.failure_windows.data(), nullptr, 1});
  ASSERT_TRUE(field.ok()) << field.status().ToString();
  auto sampler = guidance::EulerSampler::Create(split.config().guidance, kShape);
  ASSERT_TRUE(sampler.ok());
  const std::vector<float> noise = Noise(3);
  std::vector<float> mine(kShape.size()), theirs(kShape.size()), plain(kShape.size());
  ASSERT_TRUE(sampler->Sample(Pull(0.3f), noise.data(), &*field, mine.data(), nullptr).ok());
  ASSERT_TRUE(sampler->Sample(Pull(0.3f), noise.data(), nullptr, plain.data(), nullptr).ok());
  ASSERT_TRUE(whole.Query(Token(0), Pull(0.3f), noise.data(), theirs.data()).ok());
  EXPECT_EQ(mine, theirs);
  EXPECT_NE(mine, plain) << "the guidance must have moved the chunk for the comparison to mean anything";
  EXPECT_EQ(split.counters().queries, 1u);
  EXPECT_EQ(split.counters().guided, 1u);
}

TEST(SidecarSplit, UnusableInputIsRefusedAndChangesNothing) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return Bank(r); });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  RetrievalResult r;
  ASSERT_TRUE(sidecar.Retrieve(Token(0), &r).ok());
  std::vector<float> chunk(kShape.size(), 0.5f);
  ASSERT_TRUE(sidecar.CommitChunk(chunk.data()).ok());
  const std::size_t sent = server.requests().size();

  const std::vector<float> nan_token = {NAN, 0.0f, 0.0f};
  QueryInput nan_in = Token(2);
  nan_in.token = nan_token.data();
  EXPECT_EQ(sidecar.Retrieve(nan_in, &r).code(), StatusCode::kInvalidArgument);
  QueryInput none;
  none.n_exec = 2;
  EXPECT_EQ(sidecar.Retrieve(none, &r).code(), StatusCode::kInvalidArgument);
  QueryInput both = Token(2);
  both.head_input = kToken.data();
  both.head_input_size = kToken.size();
  EXPECT_EQ(sidecar.Retrieve(both, &r).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(sidecar.Retrieve(Token(-1), &r).code(), StatusCode::kInvalidArgument);
  std::vector<float> executed(2 * static_cast<std::size_t>(kShape.robot_dim), 0.1f);
  executed[5] = INFINITY;
  QueryInput bad_exec = Token(2);
  bad_exec.executed_actions = executed.data();
  EXPECT_EQ(sidecar.Retrieve(bad_exec, &r).code(), StatusCode::kInvalidArgument);

  EXPECT_EQ(server.requests().size(), sent) << "nothing is sent for unusable input";
  EXPECT_EQ(sidecar.counters().queries, 1u);
  EXPECT_EQ(sidecar.buffered_steps(), 0u);
  EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u);
  // The recording is intact: the next usable query records the committed chunk's rows.
  ASSERT_TRUE(sidecar.Retrieve(Token(2), &r).ok());
  EXPECT_TRUE(r.diagnostics.guided);
  EXPECT_EQ(sidecar.recorded_steps(), 2);
  EXPECT_EQ(r.diagnostics.n_exec_sent, 2);
}

TEST(SidecarSplit, CommittedChunksAreRecordedLikeQueryChunks) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return Bank(r); });
  Sidecar split = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(split.BeginEpisode().ok());
  std::vector<float> chunk(kShape.size());
  for (std::size_t i = 0; i < chunk.size(); ++i) chunk[i] = 0.01f * static_cast<float>(i);
  RetrievalResult r;
  EXPECT_EQ(split.CommitChunk(chunk.data()).code(), StatusCode::kFailedPrecondition) << "no Retrieve yet";
  ASSERT_TRUE(split.Retrieve(Token(0), &r).ok());
  std::vector<float> nan_chunk = chunk;
  nan_chunk[7] = NAN;
  EXPECT_EQ(split.CommitChunk(nan_chunk.data()).code(), StatusCode::kInvalidArgument);
  ASSERT_TRUE(split.CommitChunk(chunk.data()).ok());
  EXPECT_EQ(split.CommitChunk(chunk.data()).code(), StatusCode::kFailedPrecondition) << "one chunk per Retrieve";
  ASSERT_TRUE(split.Retrieve(Token(3), &r).ok());
  ASSERT_EQ(split.recorded_steps(), 3);

  // The recorded steps are the committed chunk's first 3 rows in robot units, keyed by the token.
  v1::RecordStepsRequest recorded;
  for (const auto& req : server.requests()) {
    if (req.envelope.method().ends_with("/RecordSteps")) {
      ASSERT_TRUE(recorded.ParseFromString(req.envelope.payload()));
    }
  }
  EXPECT_EQ(recorded.episode_id(), 5);
  EXPECT_EQ(recorded.first_step(), 0);
  auto actions = proto::DecodeTensor(recorded.actions(), "actions");
  ASSERT_TRUE(actions.ok());
  ASSERT_EQ(actions->values.size(), 3u * static_cast<std::size_t>(kShape.robot_dim));
  for (int h = 0; h < 3; ++h) {
    for (int j = 0; j < kShape.robot_dim; ++j) {
      const auto ju = static_cast<std::size_t>(j);
      const float want = chunk[static_cast<std::size_t>(h * kShape.dim + j)] * split.config().norm_stats.std[ju] +
                         split.config().norm_stats.mean[ju];
      EXPECT_NEAR(actions->values[static_cast<std::size_t>(h * kShape.robot_dim + j)], want, 1e-5f);
    }
  }
  auto keys = proto::DecodeTensor(recorded.keys(), "keys");
  ASSERT_TRUE(keys.ok());
  ASSERT_EQ(keys->values.size(), 3u * kToken.size());
  EXPECT_EQ(keys->values[3], kToken[0]);

  // Without a commit, executed steps have no chunk: the recording is abandoned.
  ASSERT_TRUE(split.Retrieve(Token(2), &r).ok());
  EXPECT_EQ(split.counters().episodes_abandoned, 1u);
  EXPECT_EQ(split.recorded_steps(), 3);
}

}  // namespace
}  // namespace traceflow::sidecar

namespace traceflow::sidecar {
namespace {

// A bank whose OpenSession tells its sizes and head (key_dim 3, a loaded S-input head of 6
// inputs), as the real server does: the sidecar's key check refuses what the bank would.
const std::string kHeadFingerprint(64, 'a');

FakeAction BankWithHead(const v1::RequestEnvelope& req) {
  if (req.method().ends_with("/OpenSession")) {
    v1::OpenSessionReply r;
    r.set_session_id(42);
    r.set_episode_id(5);
    r.set_as_of_round(3);
    r.set_head_fingerprint(kHeadFingerprint);
    r.set_head_input_dim(6);
    r.set_key_dim(3);
    return Answer(req, r);
  }
  return Bank(req);
}

TEST(SidecarKeyCheck, KeysTheBankWouldRefuseAreRefusedBeforeAnythingIsSent) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return BankWithHead(r); });
  SidecarConfig c = Config(server.endpoint());
  c.token_fingerprint = kHeadFingerprint;
  Sidecar sidecar = MakeSidecar(c);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  RetrievalResult r;
  ASSERT_TRUE(sidecar.Retrieve(Token(0), &r).ok());
  ASSERT_TRUE(r.diagnostics.guided);
  std::vector<float> chunk(kShape.size(), 0.5f);
  ASSERT_TRUE(sidecar.CommitChunk(chunk.data()).ok());
  const std::size_t sent = server.requests().size();

  auto refused = [&](std::vector<float> key, bool token, const std::string& what) {
    QueryInput in;
    (token ? in.token : in.head_input) = key.data();
    (token ? in.token_size : in.head_input_size) = key.size();
    in.n_exec = 2;
    const Status s = sidecar.Retrieve(in, &r);
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << what << ": " << s.ToString();
  };
  refused({0.606f, 0.808f, 0.0f}, true, "norm 1.01");
  refused({1.2f, 1.6f, 0.0f}, true, "norm 2");
  refused({0.0f, 0.0f, 0.0f}, true, "zero token");
  refused({0.6f, 0.8f}, true, "token of 2 floats, key_dim 3");
  refused({0.6f, 0.0f, 0.8f, 0.0f}, true, "unit token of 4 floats");
  refused({1, 2, 3, 4, 5}, false, "head input of 5 floats, the head takes 6");
  refused({0, 0, 0, 0, 0, 0}, false, "zero head input");
  refused(std::vector<float>(std::size_t{1} << 20, 1e-3f), true, "1M floats");
  refused(std::vector<float>(kMaxKeyFloats + 1, 1.0f), false, "above kMaxKeyFloats");
  EXPECT_EQ(server.requests().size(), sent) << "nothing is sent for a refused key";
  EXPECT_EQ(sidecar.counters().queries, 1u) << "nothing is counted";
  EXPECT_EQ(sidecar.counters().misses(), 0u);

  // A token that names no head (or another) is refused by a bank with a head (SPEC §8).
  c.token_fingerprint.clear();
  Sidecar unnamed = MakeSidecar(c);
  ASSERT_TRUE(unnamed.BeginEpisode().ok());
  EXPECT_EQ(unnamed.Retrieve(Token(0), &r).code(), StatusCode::kInvalidArgument);
  // ... which takes the head input it applies itself.
  const std::vector<float> head = {1, 2, 3, 4, 5, 6};
  QueryInput h;
  h.head_input = head.data();
  h.head_input_size = head.size();
  ASSERT_TRUE(unnamed.Retrieve(h, &r).ok());
  EXPECT_TRUE(r.diagnostics.guided);

  // The recording went on: the committed chunk's rows are recorded by the next good query.
  ASSERT_TRUE(sidecar.Retrieve(Token(2), &r).ok());
  EXPECT_EQ(sidecar.recorded_steps(), 2);
  EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u);
}

TEST(SidecarKeyCheck, AnOversizedKeyIsRefusedInMicroseconds) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return BankWithHead(r); });
  SidecarConfig c = Config(server.endpoint());
  c.token_fingerprint = kHeadFingerprint;
  Sidecar sidecar = MakeSidecar(c);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  std::vector<float> big(2 * kMaxKeyFloats, 1e-3f);
  RetrievalResult r;
  for (std::size_t size : {std::size_t{1} << 20, big.size()}) {
    QueryInput in;
    in.token = big.data();
    in.token_size = size;
    const auto t0 = std::chrono::steady_clock::now();
    EXPECT_EQ(sidecar.Retrieve(in, &r).code(), StatusCode::kInvalidArgument);
    const auto us = std::chrono::duration_cast<std::chrono::microseconds>(std::chrono::steady_clock::now() - t0);
    EXPECT_LT(us.count(), 1000) << size << " floats: checked before any conversion or I/O";
  }
}

// A bank that refuses the key {0.8, 0.6, 0} for a reason the sidecar cannot see (its
// Retrieve and RecordSteps answer INVALID_ARGUMENT for it), and records what it is sent.
FakeAction PickyBank(const v1::RequestEnvelope& req) {
  auto holds_refused = [](const v1::Tensor& t) {
    auto v = proto::DecodeTensor(t, "keys");
    if (!v.ok()) return false;
    for (std::size_t i = 0; i + 2 < v->values.size(); i += 3) {
      if (v->values[i] == 0.8f && v->values[i + 1] == 0.6f) return true;
    }
    return false;
  };
  if (req.method().ends_with("/Retrieve")) {
    v1::RetrieveRequest in;
    in.ParseFromString(req.payload());
    if (holds_refused(in.token())) return ErrorReply(req, v1::INVALID_ARGUMENT, "fake: this key is refused");
  }
  if (req.method().ends_with("/RecordSteps")) {
    v1::RecordStepsRequest in;
    in.ParseFromString(req.payload());
    if (holds_refused(in.keys())) return ErrorReply(req, v1::INVALID_ARGUMENT, "fake: this key is refused");
  }
  return Bank(req);
}

// The keys of every step the fake bank was sent, in order (one key per row).
std::vector<std::vector<float>> RecordedKeys(const FakeServer& server) {
  std::vector<std::vector<float>> out;
  for (const auto& req : server.requests()) {
    if (!req.envelope.method().ends_with("/RecordSteps")) continue;
    v1::RecordStepsRequest in;
    if (!in.ParseFromString(req.envelope.payload())) continue;
    auto keys = proto::DecodeTensor(in.keys(), "keys");
    if (!keys.ok()) continue;
    const std::size_t n = static_cast<std::size_t>(in.actions().shape(0));
    if (static_cast<std::int64_t>(out.size()) != in.first_step()) continue;  // a retry
    for (std::size_t i = 0; i < n; ++i) {
      out.emplace_back(keys->values.begin() + static_cast<std::ptrdiff_t>(i * 3),
                       keys->values.begin() + static_cast<std::ptrdiff_t>(i * 3 + 3));
    }
  }
  return out;
}

TEST(SidecarKeyCheck, AKeyTheBankRefusesCostsNoExecutedStep) {
  const std::vector<float> refused = {0.8f, 0.6f, 0.0f};
  QueryInput bad = Token(2);
  bad.token = refused.data();
  for (bool refused_first : {false, true}) {
    SCOPED_TRACE(refused_first ? "the episode's first key is refused" : "a key mid-episode is refused");
    FakeServer server([](const v1::RequestEnvelope& r, int) { return PickyBank(r); });
    Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
    ASSERT_TRUE(sidecar.BeginEpisode().ok());
    std::vector<float> chunk(kShape.size(), 0.5f);
    RetrievalResult r;
    // Queries: good, refused, good, good (or refused, good, good, good); 2 rows executed each.
    for (int q = 0; q < 4; ++q) {
      QueryInput in = (q == (refused_first ? 0 : 1)) ? bad : Token(q == 0 ? 0 : 2);
      in.n_exec = q == 0 ? 0 : 2;
      ASSERT_TRUE(sidecar.Retrieve(in, &r).ok());
      EXPECT_EQ(r.diagnostics.guided, q != (refused_first ? 0 : 1)) << "query " << q;
      ASSERT_TRUE(sidecar.CommitChunk(chunk.data()).ok());
    }
    ASSERT_TRUE(sidecar.EndEpisode(2).ok());
    EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u);
    EXPECT_EQ(sidecar.recorded_steps(), 8) << "every executed row is recorded";
    const auto keys = RecordedKeys(server);
    ASSERT_EQ(keys.size(), 8u);
    for (const auto& k : keys) EXPECT_EQ(k, kToken) << "no row is keyed by the refused key";
  }
}

// Keys buffered while no session had told the bank's sizes (the bank unreachable from the
// start) are judged when one does: rows under a key the bank would refuse (here a unit
// token of 2 floats for key_dim 3) are recorded under the episode's good key instead of
// costing the recording (the bank refused them and the recording was abandoned).
TEST(SidecarKeyCheck, KeysBufferedBeforeTheBankWasKnownAreJudgedWhenItIs) {
  auto up = std::make_shared<std::atomic<bool>>(false);
  FakeServer server([up](const v1::RequestEnvelope& r, int) {
    if (!up->load()) return testing::Drop();
    if (r.method().ends_with("/RecordSteps")) {
      v1::RecordStepsRequest in;
      in.ParseFromString(r.payload());
      if (in.keys().shape_size() != 2 || in.keys().shape(1) != 3) {
        return ErrorReply(r, v1::INVALID_ARGUMENT, "fake: keys must be [n, 3]");
      }
    }
    return BankWithHead(r);
  });
  SidecarConfig c = Config(server.endpoint());
  c.deadline = milliseconds(60);
  c.breaker = false;
  c.token_fingerprint = kHeadFingerprint;
  Sidecar sidecar = MakeSidecar(c);
  ASSERT_TRUE(sidecar.BeginEpisode("pick", /*open_session=*/false).ok());
  const std::vector<float> short_unit = {0.6f, 0.8f};
  std::vector<float> chunk(kShape.size(), 0.5f);
  RetrievalResult r;
  for (int q = 0; q < 3; ++q) {
    if (q == 2) up->store(true);
    QueryInput in = Token(q == 0 ? 0 : 2);
    if (q == 1) {
      in.token = short_unit.data();  // not refusable yet: the sizes are unknown
      in.token_size = short_unit.size();
    }
    ASSERT_TRUE(sidecar.Retrieve(in, &r).ok()) << "query " << q;
    EXPECT_EQ(r.diagnostics.guided, q == 2) << "query " << q << ": " << r.diagnostics.retrieval_status.ToString();
    ASSERT_TRUE(sidecar.CommitChunk(chunk.data()).ok());
  }
  ASSERT_TRUE(sidecar.EndEpisode(2).ok());
  EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u);
  EXPECT_EQ(sidecar.recorded_steps(), 6);
  const auto keys = RecordedKeys(server);
  ASSERT_EQ(keys.size(), 6u);
  for (const auto& k : keys) EXPECT_EQ(k, kToken);
}

}  // namespace
}  // namespace traceflow::sidecar
