// The sidecar against a fake bank whose replies do not fit what was sent (docs/sidecar.md,
// "Reply checks"): RecordSteps lengths that are negative, too large or too short keep every
// buffered step and are counted; Retrieve replies of the wrong shape, ids or round run the
// query unguided as bad_reply without re-sending n_exec; OpenSession and FinishEpisode
// replies that name the wrong session, episode or round fail as bank errors. Loopback only.
#include <atomic>
#include <functional>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "guidance/sidecar/sidecar.h"
#include "proto/tensor_codec.h"
#include "tests/client/fake_server.h"
#include "tests/sidecar/sidecar_test_util.h"

namespace traceflow::sidecar {
namespace {

using std::chrono::milliseconds;
using sidecar_test::kShape;
using sidecar_test::MakeSidecar;
using sidecar_test::Noise;
using sidecar_test::RawWindow;
using sidecar_test::WindowsReply;
using testing::Answer;
using testing::ErrorReply;
using testing::FakeAction;
using testing::FakeServer;

constexpr std::int64_t kEpisode = 9;
constexpr std::int64_t kRound = 2;

// How the fake bank answers; each hook may spoil one reply.
struct Script {
  std::function<std::int64_t(std::int64_t first, std::int64_t n)> length = [](std::int64_t f, std::int64_t n) {
    return f + n;
  };
  std::function<void(v1::RetrieveReply*)> retrieve = [](v1::RetrieveReply*) {};
  std::function<void(const v1::OpenSessionRequest&, v1::OpenSessionReply*)> open =
      [](const v1::OpenSessionRequest&, v1::OpenSessionReply*) {};
  std::function<void(v1::Episode*)> finish = [](v1::Episode*) {};
  bool lose_session = false;  // Retrieve answers NOT_FOUND (the session expired)
};

// A recording bank: session 42 at round 2, episode 9, windows that fit kShape.
FakeAction Bank(const Script& script, const v1::RequestEnvelope& req) {
  const std::string& m = req.method();
  if (m.ends_with("/OpenSession")) {
    v1::OpenSessionRequest q;
    q.ParseFromString(req.payload());
    v1::OpenSessionReply r;
    r.set_session_id(42);
    r.set_as_of_round(kRound);
    r.set_episode_id(q.resume_episode_id() != 0 ? q.resume_episode_id() : q.record() ? kEpisode : 0);
    r.set_head_fingerprint("head-a");
    script.open(q, &r);
    return Answer(req, r);
  }
  if (m.ends_with("/Retrieve")) {
    if (script.lose_session) return ErrorReply(req, v1::NOT_FOUND, "no session 42");
    v1::RetrieveReply r = WindowsReply({RawWindow(1.2f), RawWindow(1.1f)}, {0.9f, 0.8f}, {RawWindow(-1.2f)});
    r.set_round(kRound);
    script.retrieve(&r);
    return Answer(req, r);
  }
  if (m.ends_with("/RecordSteps")) {
    v1::RecordStepsRequest q;
    q.ParseFromString(req.payload());
    v1::RecordStepsReply r;
    r.set_length(script.length(q.first_step(), q.actions().shape(0)));
    return Answer(req, r);
  }
  if (m.ends_with("/FinishEpisode")) {
    v1::FinishEpisodeRequest q;
    q.ParseFromString(req.payload());
    v1::FinishEpisodeReply r;
    r.mutable_episode()->set_episode_id(q.episode_id());
    r.mutable_episode()->set_success(q.success());
    r.mutable_episode()->set_state(v1::EPISODE_STATE_LABELED);
    script.finish(r.mutable_episode());
    return Answer(req, r);
  }
  if (m.ends_with("/CloseSession")) return Answer(req, v1::CloseSessionReply());
  return ErrorReply(req, v1::UNIMPLEMENTED, "fake: no such method");
}

SidecarConfig Config(const std::string& endpoint) {
  SidecarConfig c;
  c.client.endpoint = endpoint;
  c.bank = "bank";
  c.task = "pick";
  c.deadline = milliseconds(500);  // behaviour, not timing
  c.session_deadline = milliseconds(1000);
  c.shape = kShape;
  c.guidance.k_pos = 2;
  c.guidance.k_neg = 1;
  c.token_fingerprint = "head-a";  // the bank's head (OpenSession): its tokens must name it (SPEC §8)
  return c;
}

const std::vector<float> kToken = {0.6f, 0.8f, 0.0f};

// One query with `n_exec`; the base policy lands on 0.25 everywhere.
QueryDiagnostics QueryOnce(Sidecar& sidecar, int n_exec) {
  QueryInput in;
  in.token = kToken.data();
  in.token_size = kToken.size();
  in.n_exec = n_exec;
  const std::vector<float> target(kShape.size(), 0.25f), noise = Noise(static_cast<unsigned>(n_exec));
  std::vector<float> chunk(kShape.size());
  QueryDiagnostics diag;
  const Status s = sidecar.Query(
      in,
      [&target](const float* a, float t, float* v) {
        for (std::size_t i = 0; i < target.size(); ++i) v[i] = (a[i] - target[i]) / t;
        return Status::Ok();
      },
      noise.data(), chunk.data(), &diag);
  EXPECT_TRUE(s.ok()) << s.ToString();
  if (!diag.guided) {
    for (std::size_t i = 0; i < chunk.size(); ++i) EXPECT_NEAR(chunk[i], target[i], 1e-5) << "unguided: the base chunk";
  }
  return diag;
}

// The RecordSteps requests the fake bank saw: (first_step, steps).
std::vector<std::pair<std::int64_t, std::int64_t>> RecordCalls(const FakeServer& server) {
  std::vector<std::pair<std::int64_t, std::int64_t>> out;
  for (const auto& r : server.requests()) {
    if (!r.envelope.method().ends_with("/RecordSteps")) continue;
    v1::RecordStepsRequest q;
    q.ParseFromString(r.envelope.payload());
    out.emplace_back(q.first_step(), q.actions().shape(0));
  }
  return out;
}

TEST(SidecarReplyChecks, ARecordStepsLengthThatDoesNotFitKeepsEveryStepBuffered) {
  struct Case {
    const char* name;
    std::function<std::int64_t(std::int64_t, std::int64_t)> length;
  };
  const std::vector<Case> cases = {
      {"negative", [](std::int64_t, std::int64_t) { return std::int64_t{-5}; }},
      {"too large", [](std::int64_t f, std::int64_t n) { return f + n + 1495; }},
      {"too short", [](std::int64_t f, std::int64_t n) { return f + n - 1; }},
      {"zero", [](std::int64_t, std::int64_t) { return std::int64_t{0}; }},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.name);
    std::atomic<bool> spoil{true};
    Script bad, good;
    bad.length = c.length;
    FakeServer server([&](const v1::RequestEnvelope& r, int) { return Bank(spoil ? bad : good, r); });
    Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
    ASSERT_TRUE(sidecar.BeginEpisode().ok());
    ASSERT_EQ(sidecar.episode_id(), kEpisode);
    EXPECT_TRUE(QueryOnce(sidecar, 0).guided);
    EXPECT_TRUE(QueryOnce(sidecar, 4).guided) << "recording's failure never touches retrieval";
    EXPECT_EQ(sidecar.buffered_steps(), 4u);
    EXPECT_EQ(sidecar.recorded_steps(), 0);
    EXPECT_EQ(sidecar.counters().record_failures, 1u);
    EXPECT_EQ(sidecar.counters().bad_replies, 1u);
    EXPECT_EQ(sidecar.counters().steps_recorded, 0u);
    EXPECT_TRUE(QueryOnce(sidecar, 3).guided);
    EXPECT_EQ(sidecar.buffered_steps(), 7u);
    EXPECT_EQ(sidecar.counters().record_failures, 2u);
    // EndEpisode's flush meets the same bank: an error, and the steps are still there.
    const Status ended = sidecar.EndEpisode(2);
    EXPECT_EQ(ended.code(), StatusCode::kInternal) << ended.ToString();
    EXPECT_EQ(sidecar.buffered_steps(), 9u);
    EXPECT_EQ(sidecar.recorded_steps(), 0);
    EXPECT_EQ(sidecar.counters().record_failures, 3u);
    EXPECT_EQ(sidecar.counters().bad_replies, 3u);
    EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u) << "a bank error is not a refusal of the steps";
    // Every call re-sent all steps from step 0.
    const auto calls = RecordCalls(server);
    ASSERT_EQ(calls.size(), 3u);
    EXPECT_EQ(calls[0], std::make_pair(std::int64_t{0}, std::int64_t{4}));
    EXPECT_EQ(calls[1], std::make_pair(std::int64_t{0}, std::int64_t{7}));
    EXPECT_EQ(calls[2], std::make_pair(std::int64_t{0}, std::int64_t{9}));
  }
}

TEST(SidecarReplyChecks, StepsKeptThroughBadRepliesReachAFittingBank) {
  std::atomic<bool> spoil{true};
  Script bad, good;
  bad.length = [](std::int64_t, std::int64_t) { return std::int64_t{-5}; };
  FakeServer server([&](const v1::RequestEnvelope& r, int) { return Bank(spoil ? bad : good, r); });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  QueryOnce(sidecar, 0);
  QueryOnce(sidecar, 5);
  QueryOnce(sidecar, 6);
  EXPECT_EQ(sidecar.buffered_steps(), 11u);
  spoil = false;
  QueryOnce(sidecar, 2);
  EXPECT_EQ(sidecar.buffered_steps(), 0u);
  EXPECT_EQ(sidecar.recorded_steps(), 13);
  EXPECT_EQ(sidecar.counters().steps_recorded, 13u);
  ASSERT_TRUE(sidecar.EndEpisode(1).ok());
  EXPECT_EQ(sidecar.recorded_steps(), 14);
  ASSERT_TRUE(sidecar.LabelEpisode(true).ok());
  EXPECT_EQ(sidecar.counters().record_failures, 2u);
  EXPECT_EQ(sidecar.counters().bad_replies, 2u);
}

struct RetrieveCase {
  const char* name;
  std::function<void(v1::RetrieveReply*)> spoil;
};

TEST(SidecarReplyChecks, RetrieveRepliesThatDoNotFitAreBadRepliesAndMoveNoCursorTwice) {
  const auto d = kShape.robot_dim, h = kShape.horizon;
  const std::vector<RetrieveCase> cases = {
      {"three successes for k_pos 2",
       [](v1::RetrieveReply* r) {
         *r = WindowsReply({RawWindow(1.0f), RawWindow(1.1f), RawWindow(1.2f)}, {0.9f, 0.8f, 0.7f}, {});
         r->set_round(kRound);
       }},
      {"H one short",
       [=](v1::RetrieveReply* r) {
         proto::EncodeTensor(std::vector<float>(static_cast<std::size_t>(2 * (h - 1) * d), 0.5f), {2, h - 1, d},
                             r->mutable_success()->mutable_windows());
       }},
      {"action_dim one more",
       [=](v1::RetrieveReply* r) {
         proto::EncodeTensor(std::vector<float>(static_cast<std::size_t>(h * (d + 1)), 0.5f), {1, h, d + 1},
                             r->mutable_failure()->mutable_windows());
       }},
      {"NaN similarity", [](v1::RetrieveReply* r) { r->mutable_success()->set_similarity(0, NAN); }},
      {"similarity 40", [](v1::RetrieveReply* r) { r->mutable_success()->set_similarity(1, 40.0f); }},
      {"a similarity missing", [](v1::RetrieveReply* r) { r->mutable_failure()->clear_similarity(); }},
      {"trace id 0", [](v1::RetrieveReply* r) { r->mutable_success()->set_trace_id(1, 0); }},
      {"one success trace twice", [](v1::RetrieveReply* r) { r->mutable_success()->set_trace_id(1, 1); }},
      {"negative start step", [](v1::RetrieveReply* r) { r->mutable_failure()->set_start_step(0, -2); }},
      {"progress -1", [](v1::RetrieveReply* r) { r->mutable_success()->set_progress(0, -1.0f); }},
      {"negative round", [](v1::RetrieveReply* r) { r->set_round(-1); }},
      {"a round newer than the session's", [](v1::RetrieveReply* r) { r->set_round(kRound + 3); }},
      {"a token of another size",
       [](v1::RetrieveReply* r) { proto::EncodeTensor(std::vector<float>{1.0f, 0.0f}, {2}, r->mutable_token()); }},
      {"a token that is not a unit vector",
       [](v1::RetrieveReply* r) { proto::EncodeTensor(std::vector<float>{2.0f, 0.0f, 0.0f}, {3}, r->mutable_token()); }},
  };
  for (const RetrieveCase& c : cases) {
    SCOPED_TRACE(c.name);
    std::atomic<bool> spoil{true};
    Script bad, good;
    bad.retrieve = c.spoil;
    FakeServer server([&](const v1::RequestEnvelope& r, int) { return Bank(spoil ? bad : good, r); });
    Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
    ASSERT_TRUE(sidecar.BeginEpisode().ok());
    const QueryDiagnostics first = QueryOnce(sidecar, 3);
    EXPECT_EQ(first.reason, UnguidedReason::kBadReply) << UnguidedReasonName(first.reason);
    EXPECT_FALSE(first.retrieval_status.ok());
    EXPECT_TRUE(sidecar.last_success_windows().empty());
    EXPECT_EQ(sidecar.counters().count(UnguidedReason::kBadReply), 1u);
    EXPECT_EQ(sidecar.counters().bad_replies, 1u);
    spoil = false;
    const QueryDiagnostics second = QueryOnce(sidecar, 2);
    EXPECT_TRUE(second.guided) << UnguidedReasonName(second.reason) << " " << second.retrieval_status.ToString();
    EXPECT_EQ(second.n_exec_sent, 2) << "the bank answered the bad query: its n_exec was counted there";
  }
}

TEST(SidecarReplyChecks, OpenSessionRepliesThatDoNotFitOpenNoSession) {
  struct Case {
    const char* name;
    std::function<void(const v1::OpenSessionRequest&, v1::OpenSessionReply*)> spoil;
  };
  const std::vector<Case> cases = {
      {"session id 0", [](const v1::OpenSessionRequest&, v1::OpenSessionReply* r) { r->set_session_id(0); }},
      {"no episode for a recording session",
       [](const v1::OpenSessionRequest&, v1::OpenSessionReply* r) { r->set_episode_id(0); }},
      {"a negative episode", [](const v1::OpenSessionRequest&, v1::OpenSessionReply* r) { r->set_episode_id(-9); }},
      {"a negative round", [](const v1::OpenSessionRequest&, v1::OpenSessionReply* r) { r->set_as_of_round(-1); }},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.name);
    std::atomic<bool> spoil{true};
    Script bad, good;
    bad.open = c.spoil;
    FakeServer server([&](const v1::RequestEnvelope& r, int) { return Bank(spoil ? bad : good, r); });
    Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
    const Status begun = sidecar.BeginEpisode();
    EXPECT_EQ(begun.code(), StatusCode::kInternal) << begun.ToString();
    EXPECT_EQ(sidecar.session_id(), 0u);
    EXPECT_EQ(sidecar.episode_id(), 0);
    EXPECT_EQ(sidecar.counters().sessions_opened, 0u);
    // The first query opens the session inside its own budget: the same reply is a bad reply.
    const QueryDiagnostics q = QueryOnce(sidecar, 0);
    EXPECT_EQ(q.reason, UnguidedReason::kBadReply) << UnguidedReasonName(q.reason);
    EXPECT_EQ(sidecar.counters().bad_replies, 2u);
    spoil = false;
    EXPECT_TRUE(QueryOnce(sidecar, 1).guided);
    EXPECT_EQ(sidecar.session_id(), 42u);
    EXPECT_EQ(sidecar.episode_id(), kEpisode);
  }
}

TEST(SidecarReplyChecks, AResumedSessionMustNameTheEpisodeAndItsRound) {
  for (int variant = 0; variant < 2; ++variant) {
    SCOPED_TRACE(variant == 0 ? "another episode" : "another round");
    std::atomic<int> phase{0};  // 0: fine, 1: the session is lost, 2: the reopened session does not fit
    Script fine, lost, bad;
    lost.lose_session = true;
    bad.open = [variant](const v1::OpenSessionRequest& q, v1::OpenSessionReply* r) {
      if (q.resume_episode_id() == 0) return;
      if (variant == 0) r->set_episode_id(q.resume_episode_id() + 1);
      if (variant == 1) r->set_as_of_round(kRound + 1);
    };
    FakeServer server([&](const v1::RequestEnvelope& r, int) {
      return Bank(phase == 0 ? fine : phase == 1 ? lost : bad, r);
    });
    Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
    ASSERT_TRUE(sidecar.BeginEpisode().ok());
    QueryOnce(sidecar, 0);
    QueryOnce(sidecar, 3);
    ASSERT_EQ(sidecar.recorded_steps(), 3);
    phase = 1;
    EXPECT_EQ(QueryOnce(sidecar, 4).reason, UnguidedReason::kSessionLost);
    EXPECT_EQ(sidecar.recorded_steps(), 7) << "the episode outlives its session";
    phase = 2;
    const QueryDiagnostics q = QueryOnce(sidecar, 2);
    EXPECT_EQ(q.reason, UnguidedReason::kBadReply) << UnguidedReasonName(q.reason) << " " << q.retrieval_status.ToString();
    EXPECT_EQ(sidecar.session_id(), 0u) << "a session that does not fit is not used";
    EXPECT_EQ(sidecar.episode_id(), kEpisode);
    EXPECT_EQ(sidecar.counters().bad_replies, 1u);
    EXPECT_EQ(sidecar.counters().episodes_abandoned, 0u);
    EXPECT_EQ(sidecar.recorded_steps(), 9) << "recording goes on into the same episode";
    EXPECT_EQ(sidecar.buffered_steps(), 0u);
    phase = 0;
    const QueryDiagnostics again = QueryOnce(sidecar, 1);
    EXPECT_TRUE(again.guided) << UnguidedReasonName(again.reason);
    EXPECT_EQ(again.n_exec_sent, 4 + 2 + 1) << "no Retrieve reached the bank since the session was lost";
    EXPECT_EQ(sidecar.session_id(), 42u);
    EXPECT_EQ(sidecar.recorded_steps(), 10);
    v1::OpenSessionRequest reopen;
    for (const auto& r : server.requests()) {
      if (r.envelope.method().ends_with("/OpenSession")) reopen.ParseFromString(r.envelope.payload());
    }
    EXPECT_EQ(reopen.resume_episode_id(), kEpisode);
  }
}

TEST(SidecarReplyChecks, AFinishEpisodeReplyForAnotherEpisodeOrBitIsABankError) {
  struct Case {
    const char* name;
    std::function<void(v1::Episode*)> spoil;
  };
  const std::vector<Case> cases = {
      {"another episode", [](v1::Episode* e) { e->set_episode_id(e->episode_id() + 1); }},
      {"the other bit", [](v1::Episode* e) { e->set_success(!e->success()); }},
      {"still recording", [](v1::Episode* e) { e->set_state(v1::EPISODE_STATE_RECORDING); }},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(c.name);
    Script bad;
    bad.finish = c.spoil;
    FakeServer server([&](const v1::RequestEnvelope& r, int) { return Bank(bad, r); });
    Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
    ASSERT_TRUE(sidecar.BeginEpisode().ok());
    QueryOnce(sidecar, 0);
    ASSERT_TRUE(sidecar.EndEpisode(3).ok());
    const Status labeled = sidecar.LabelEpisode(true);
    EXPECT_EQ(labeled.code(), StatusCode::kInternal) << labeled.ToString();
    EXPECT_EQ(sidecar.counters().bad_replies, 1u);
  }
}

}  // namespace
}  // namespace traceflow::sidecar
