// The reply checks of client/reply_checks.h, alone and inside the typed calls: a reply that
// fits its request passes; each field that does not (negative, too large, wrong shape,
// wrong ids) is rejected, and through the client the call fails as INTERNAL with
// CallInfo::reply_rejected set. Loopback fake server only.
#include "client/reply_checks.h"

#include <atomic>
#include <cmath>
#include <functional>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "client/trace_bank_client.h"
#include "proto/tensor_codec.h"
#include "tests/client/fake_server.h"

namespace traceflow::client {
namespace {

using std::chrono::milliseconds;

constexpr int kH = 3, kA = 2;

// A session query for 2 successes and 2 failures of 3 steps, with a 2-float token.
v1::RetrieveRequest Query() {
  v1::RetrieveRequest q;
  q.set_session_id(7);
  q.set_k_pos(2);
  q.set_k_neg(2);
  q.set_horizon(kH);
  proto::EncodeTensor(std::vector<float>{0.6f, 0.8f}, {2}, q.mutable_token());
  return q;
}

void FillSet(int k, v1::WindowSet* set, std::int64_t first_trace) {
  std::vector<float> data(static_cast<std::size_t>(k * kH * kA), 0.25f);
  proto::EncodeTensor(data, {k, kH, kA}, set->mutable_windows());
  for (int i = 0; i < k; ++i) {
    set->add_trace_id(first_trace + i);
    set->add_anchor_step(5 * i);
    set->add_start_step(5 * i + 1);
    set->add_similarity(0.9f - 0.1f * static_cast<float>(i));
    set->add_progress(0.3f);
  }
}

// What the real server sends for Query(): 2 successes, 1 failure, round 4.
v1::RetrieveReply Fitting() {
  v1::RetrieveReply r;
  FillSet(2, r.mutable_success(), 11);
  FillSet(1, r.mutable_failure(), 20);
  r.set_progress_estimate(0.3f);
  r.set_round(4);
  proto::EncodeTensor(std::vector<float>{0.6f, 0.8f}, {2}, r.mutable_token());
  return r;
}

TEST(ReplyChecks, AFittingRetrieveReplyPasses) {
  EXPECT_TRUE(CheckRetrieveReply(Query(), Fitting()).ok()) << CheckRetrieveReply(Query(), Fitting()).ToString();
  // No windows at all (an empty bank), no token: fits too.
  v1::RetrieveReply empty;
  empty.set_round(0);
  EXPECT_TRUE(CheckRetrieveReply(Query(), empty).ok());
  // Unset K and H take the server's defaults (16, 8, 10).
  v1::RetrieveRequest defaults;
  v1::RetrieveReply ten;
  std::vector<float> data(16 * 10 * kA, 0.0f);
  proto::EncodeTensor(data, {16, 10, kA}, ten.mutable_success()->mutable_windows());
  for (int i = 0; i < 16; ++i) {
    ten.mutable_success()->add_trace_id(i + 1);
    ten.mutable_success()->add_anchor_step(0);
    ten.mutable_success()->add_start_step(0);
    ten.mutable_success()->add_similarity(0.5f);
    ten.mutable_success()->add_progress(0.5f);
  }
  EXPECT_TRUE(CheckRetrieveReply(defaults, ten).ok()) << CheckRetrieveReply(defaults, ten).ToString();
}

struct Mutation {
  const char* name;
  std::function<void(v1::RetrieveReply*)> apply;
  const char* names;  // a word the error message must hold
};

TEST(ReplyChecks, EveryRetrieveFieldThatDoesNotFitIsRejected) {
  const std::vector<Mutation> mutations = {
      {"three successes for k_pos 2", [](v1::RetrieveReply* r) { r->clear_success(); FillSet(3, r->mutable_success(), 11); },
       "more than"},
      {"three failures for k_neg 2", [](v1::RetrieveReply* r) { r->clear_failure(); FillSet(3, r->mutable_failure(), 20); },
       "more than"},
      {"H 4 for horizon 3",
       [](v1::RetrieveReply* r) {
         proto::EncodeTensor(std::vector<float>(2 * 4 * kA, 0.0f), {2, 4, kA}, r->mutable_success()->mutable_windows());
       },
       "success windows"},
      {"rank-2 windows",
       [](v1::RetrieveReply* r) {
         proto::EncodeTensor(std::vector<float>(2 * kH, 0.0f), {2, kH}, r->mutable_success()->mutable_windows());
       },
       "success windows"},
      {"data shorter than the shape",
       [](v1::RetrieveReply* r) { r->mutable_failure()->mutable_windows()->mutable_data()->resize(4); },
       "failure windows"},
      {"NaN in a window",
       [](v1::RetrieveReply* r) {
         std::vector<float> d(2 * kH * kA, 0.0f);
         d[3] = NAN;
         proto::EncodeTensor(d, {2, kH, kA}, r->mutable_success()->mutable_windows());
       },
       "success windows"},
      {"action dims that differ",
       [](v1::RetrieveReply* r) {
         proto::EncodeTensor(std::vector<float>(kH * 3, 0.0f), {1, kH, 3}, r->mutable_failure()->mutable_windows());
       },
       "action dims"},
      {"a similarity missing", [](v1::RetrieveReply* r) { r->mutable_success()->mutable_similarity()->RemoveLast(); },
       "similarity"},
      {"a trace id too many", [](v1::RetrieveReply* r) { r->mutable_failure()->add_trace_id(3); }, "trace_id"},
      {"NaN similarity", [](v1::RetrieveReply* r) { r->mutable_success()->set_similarity(1, NAN); }, "similarity"},
      {"similarity 3", [](v1::RetrieveReply* r) { r->mutable_failure()->set_similarity(0, 3.0f); }, "similarity"},
      {"trace id 0", [](v1::RetrieveReply* r) { r->mutable_success()->set_trace_id(0, 0); }, "trace_id"},
      {"negative trace id", [](v1::RetrieveReply* r) { r->mutable_failure()->set_trace_id(0, -4); }, "trace_id"},
      {"one success trace twice", [](v1::RetrieveReply* r) { r->mutable_success()->set_trace_id(1, 11); }, "twice"},
      {"negative anchor step", [](v1::RetrieveReply* r) { r->mutable_success()->set_anchor_step(0, -1); }, "step"},
      {"negative start step", [](v1::RetrieveReply* r) { r->mutable_failure()->set_start_step(0, -9); }, "step"},
      {"progress 1.5", [](v1::RetrieveReply* r) { r->mutable_success()->set_progress(0, 1.5f); }, "progress"},
      {"NaN progress estimate", [](v1::RetrieveReply* r) { r->set_progress_estimate(NAN); }, "progress_estimate"},
      {"negative progress estimate", [](v1::RetrieveReply* r) { r->set_progress_estimate(-0.1f); }, "progress_estimate"},
      {"negative round", [](v1::RetrieveReply* r) { r->set_round(-5); }, "round"},
      {"a token of another size",
       [](v1::RetrieveReply* r) { proto::EncodeTensor(std::vector<float>{1.0f, 0.0f, 0.0f}, {3}, r->mutable_token()); },
       "token"},
      {"a token that is not a unit vector",
       [](v1::RetrieveReply* r) { proto::EncodeTensor(std::vector<float>{3.0f, 4.0f}, {2}, r->mutable_token()); },
       "norm"},
      {"a NaN token",
       [](v1::RetrieveReply* r) { proto::EncodeTensor(std::vector<float>{NAN, 1.0f}, {2}, r->mutable_token()); },
       "token"},
  };
  for (const Mutation& m : mutations) {
    v1::RetrieveReply r = Fitting();
    m.apply(&r);
    const Status s = CheckRetrieveReply(Query(), r);
    EXPECT_EQ(s.code(), StatusCode::kInvalidArgument) << m.name << ": " << s.ToString();
    EXPECT_NE(s.message().find(m.names), std::string::npos) << m.name << ": " << s.message();
  }
  // A stateless query pinned to round 2 sees no newer round.
  v1::RetrieveRequest pinned = Query();
  pinned.set_session_id(0);
  pinned.set_as_of_round(2);
  EXPECT_EQ(CheckRetrieveReply(pinned, Fitting()).code(), StatusCode::kInvalidArgument);
  pinned.set_as_of_round(4);
  EXPECT_TRUE(CheckRetrieveReply(pinned, Fitting()).ok());
}

v1::RecordStepsRequest Steps(std::int64_t first, int n) {
  v1::RecordStepsRequest q;
  q.set_episode_id(9);
  q.set_first_step(first);
  proto::EncodeTensor(std::vector<float>(static_cast<std::size_t>(n * kA), 0.1f), {n, kA}, q.mutable_actions());
  return q;
}

TEST(ReplyChecks, RecordStepsLengthMustCoverTheStepsSent) {
  v1::RecordStepsReply r;
  for (std::int64_t length : {-5, 0, 12, 14}) {
    r.set_length(length);
    EXPECT_EQ(CheckRecordStepsReply(Steps(10, 5), r).code(), StatusCode::kInvalidArgument) << length;
  }
  r.set_length(15);
  EXPECT_TRUE(CheckRecordStepsReply(Steps(10, 5), r).ok());
  r.set_length(40);  // another writer's steps after ours: the client cannot tell (the sidecar can)
  EXPECT_TRUE(CheckRecordStepsReply(Steps(10, 5), r).ok());
}

TEST(ReplyChecks, OpenSessionIdsAndRoundsMustFitTheRequest) {
  v1::OpenSessionRequest record;
  record.set_record(true);
  v1::OpenSessionReply r;
  r.set_session_id(42);
  r.set_as_of_round(3);
  r.set_episode_id(9);
  EXPECT_TRUE(CheckOpenSessionReply(record, r).ok());
  v1::OpenSessionReply bad = r;
  bad.set_session_id(0);
  EXPECT_EQ(CheckOpenSessionReply(record, bad).code(), StatusCode::kInvalidArgument);
  bad = r;
  bad.set_episode_id(0);
  EXPECT_EQ(CheckOpenSessionReply(record, bad).code(), StatusCode::kInvalidArgument) << "recording without an episode";
  bad.set_episode_id(-3);
  EXPECT_EQ(CheckOpenSessionReply(record, bad).code(), StatusCode::kInvalidArgument);
  bad = r;
  bad.set_as_of_round(-1);
  EXPECT_EQ(CheckOpenSessionReply(record, bad).code(), StatusCode::kInvalidArgument);
  v1::OpenSessionRequest pinned;
  pinned.set_as_of_round(2);
  r.set_episode_id(0);
  EXPECT_EQ(CheckOpenSessionReply(pinned, r).code(), StatusCode::kInvalidArgument) << "round 3 for 2";
  r.set_as_of_round(2);
  EXPECT_TRUE(CheckOpenSessionReply(pinned, r).ok());
  r.set_episode_id(5);
  EXPECT_EQ(CheckOpenSessionReply(pinned, r).code(), StatusCode::kInvalidArgument) << "an episode nobody asked for";
  v1::OpenSessionRequest resume;
  resume.set_resume_episode_id(9);
  r.set_as_of_round(7);  // a resumed session sees its episode's round, whatever the request says
  EXPECT_EQ(CheckOpenSessionReply(resume, r).code(), StatusCode::kInvalidArgument) << "episode 5 for 9";
  r.set_episode_id(9);
  EXPECT_TRUE(CheckOpenSessionReply(resume, r).ok());
}

TEST(ReplyChecks, FinishEpisodeMustReturnTheEpisodeLabeledWithTheBitSent) {
  v1::FinishEpisodeRequest q;
  q.set_episode_id(9);
  q.set_success(true);
  v1::FinishEpisodeReply r;
  r.mutable_episode()->set_episode_id(9);
  r.mutable_episode()->set_success(true);
  r.mutable_episode()->set_state(v1::EPISODE_STATE_LABELED);
  r.mutable_episode()->set_length(30);
  EXPECT_TRUE(CheckFinishEpisodeReply(q, r).ok());
  auto expect_bad = [&](std::function<void(v1::Episode*)> f, const char* what) {
    v1::FinishEpisodeReply b = r;
    f(b.mutable_episode());
    EXPECT_EQ(CheckFinishEpisodeReply(q, b).code(), StatusCode::kInvalidArgument) << what;
  };
  expect_bad([](v1::Episode* e) { e->set_episode_id(10); }, "another episode");
  expect_bad([](v1::Episode* e) { e->set_success(false); }, "the other bit");
  expect_bad([](v1::Episode* e) { e->clear_success(); }, "no bit");
  expect_bad([](v1::Episode* e) { e->set_state(v1::EPISODE_STATE_RECORDING); }, "still recording");
  expect_bad([](v1::Episode* e) { e->set_length(-1); }, "negative length");
}

TEST(ReplyChecks, ImportTracesNeedsOneFreshIdPerTrace) {
  v1::ImportTracesRequest q;
  q.add_traces();
  q.add_traces();
  v1::ImportTracesReply r;
  r.add_trace_ids(4);
  r.add_trace_ids(5);
  EXPECT_TRUE(CheckImportTracesReply(q, r).ok());
  r.set_trace_ids(1, 4);
  EXPECT_EQ(CheckImportTracesReply(q, r).code(), StatusCode::kInvalidArgument);
  r.set_trace_ids(1, 0);
  EXPECT_EQ(CheckImportTracesReply(q, r).code(), StatusCode::kInvalidArgument);
  r.mutable_trace_ids()->RemoveLast();
  EXPECT_EQ(CheckImportTracesReply(q, r).code(), StatusCode::kInvalidArgument);
}

// Through the client: the typed call runs the check and reports a bank error.
TEST(ReplyChecks, TypedCallsRejectRepliesThatDoNotFit) {
  std::atomic<std::int64_t> length{-5};
  testing::FakeServer server([&](const v1::RequestEnvelope& req, int) {
    if (req.method().ends_with("/Retrieve")) {
      v1::RetrieveReply r = Fitting();
      r.mutable_success()->set_trace_id(0, -1);
      return testing::Answer(req, r);
    }
    v1::RecordStepsReply r;
    r.set_length(length.load());
    return testing::Answer(req, r);
  });
  ClientOptions o;
  o.endpoint = server.endpoint();
  o.deadline = milliseconds(2000);
  auto client = TraceBankClient::Create(o);
  ASSERT_TRUE(client.ok());
  auto got = client->RecordSteps(Steps(0, 3));
  EXPECT_EQ(got.status().code(), StatusCode::kInternal) << got.status().ToString();
  EXPECT_NE(got.status().message().find("does not fit"), std::string::npos) << got.status().message();
  EXPECT_NE(got.status().message().find("length -5"), std::string::npos) << got.status().message();
  EXPECT_TRUE(client->last_call().reply_rejected);
  EXPECT_EQ(client->last_call().attempts, 1) << "an answer that does not fit is not retried";
  length = 3;
  got = client->RecordSteps(Steps(0, 3));
  ASSERT_TRUE(got.ok()) << got.status().ToString();
  EXPECT_EQ(got->length(), 3);
  EXPECT_FALSE(client->last_call().reply_rejected);
  auto windows = client->Retrieve(Query());
  EXPECT_EQ(windows.status().code(), StatusCode::kInternal) << windows.status().ToString();
  EXPECT_NE(windows.status().message().find("trace_id -1"), std::string::npos) << windows.status().message();
  EXPECT_TRUE(client->last_call().reply_rejected);
}

}  // namespace
}  // namespace traceflow::client
