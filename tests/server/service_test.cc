// Service-level tests (no sockets): every method round-trips through envelopes and matches
// the engine called directly; bad payloads, unknown methods, roles, NaN and shapes get
// their documented codes; deadlines never let a late payload out; stats are counted.
#include "server/service.h"

#include <chrono>
#include <limits>

#include <gtest/gtest.h>

#include "server/version.h"
#include "tests/server/server_test_util.h"

namespace traceflow::server {
namespace {

using namespace traceflow::server::testing;  // NOLINT

class ServiceTest : public ::testing::Test {
 protected:
  void SetUp() override {
    auto bank = bank::TraceBank::Open(dir_.File("served.db"));
    ASSERT_TRUE(bank.ok()) << bank.status().ToString();
    bank_ = std::move(bank).value();
    service_ = std::make_unique<Service>(bank_.get());
  }

  v1::ReplyEnvelope Call(const std::string& method, const google::protobuf::MessageLite& payload,
                         Role role = Role::kAdmin) {
    return service_->Handle(Envelope(method, payload, ++next_id_), role);
  }

  // Calls `method` and parses the OK reply into `reply`.
  template <typename Reply>
  void CallOk(const std::string& method, const google::protobuf::MessageLite& payload, Reply* reply,
              Role role = Role::kAdmin) {
    const v1::ReplyEnvelope r = Call(method, payload, role);
    ASSERT_EQ(r.code(), v1::OK) << method << ": " << r.message();
    EXPECT_TRUE(r.message().empty());
    EXPECT_EQ(r.request_id(), next_id_);
    ASSERT_TRUE(reply->ParseFromString(r.payload()));
  }

  void CreateAndImport(const std::vector<bank::TraceData>& traces) {
    v1::CreateBankReply created;
    CallOk("CreateBank", CreateBankRequest(), &created);
    v1::ImportTracesReply imported;
    CallOk("ImportTraces", ImportRequest(traces), &imported);
    ASSERT_EQ(imported.trace_ids_size(), static_cast<int>(traces.size()));
  }

  TempDir dir_;
  std::unique_ptr<bank::TraceBank> bank_;
  std::unique_ptr<Service> service_;
  std::uint64_t next_id_ = 0;
};

TEST_F(ServiceTest, HealthAnswersWithTheVersion) {
  v1::HealthReply h;
  CallOk("Health", v1::HealthRequest(), &h, Role::kReader);
  EXPECT_EQ(h.status(), "SERVING");
  EXPECT_EQ(h.server_version(), std::string(kServerVersion));
  EXPECT_EQ(h.server_version(), "0.1.0");
}

TEST_F(ServiceTest, CreateBankAndGetInfo) {
  v1::CreateBankReply created;
  CallOk("CreateBank", CreateBankRequest("b"), &created);
  EXPECT_EQ(created.bank().name(), "b");
  EXPECT_EQ(created.bank().key_dim(), static_cast<std::uint32_t>(kKeyDim));
  EXPECT_EQ(created.bank().action_dim(), static_cast<std::uint32_t>(kActionDim));
  EXPECT_EQ(created.bank().anchor_stride(), 5u);  // 0 = the default D5
  EXPECT_FALSE(created.bank().head_loaded());
  EXPECT_EQ(Call("CreateBank", CreateBankRequest("b")).code(), v1::ALREADY_EXISTS);
  v1::CreateBankRequest bad = CreateBankRequest("c");
  bad.set_action_dim(0);
  EXPECT_EQ(Call("CreateBank", bad).code(), v1::INVALID_ARGUMENT);
  bad = CreateBankRequest("bad name!");
  EXPECT_EQ(Call("CreateBank", bad).code(), v1::INVALID_ARGUMENT);

  const std::vector<bank::TraceData> traces = MixedTraces(1, 8);
  v1::ImportTracesReply imported;
  CallOk("ImportTraces", ImportRequest(traces), &imported);
  v1::GetInfoRequest all;
  v1::GetInfoReply info;
  CallOk("GetInfo", all, &info, Role::kReader);
  EXPECT_EQ(info.server_version(), "0.1.0");
  ASSERT_EQ(info.banks_size(), 1);
  const v1::BankInfo& b = info.banks(0);
  std::int64_t success = 0, anchors = 0;
  for (const auto& t : traces) {
    success += t.outcome == bank::Outcome::kSuccess;
    anchors += (t.length + 4) / 5;
  }
  EXPECT_EQ(b.traces().success(), success);
  EXPECT_EQ(b.traces().failure(), 8 - success);
  EXPECT_EQ(b.anchors().success() + b.anchors().failure(), anchors);
  EXPECT_EQ(b.latest_round(), 0);
  ASSERT_EQ(b.rounds_size(), 1);
  EXPECT_EQ(b.rounds(0).traces().success(), success);

  v1::GetInfoRequest one;
  one.set_bank("nope");
  EXPECT_EQ(Call("GetInfo", one).code(), v1::NOT_FOUND);
}

TEST_F(ServiceTest, RetrieveMatchesTheEngineCalledDirectly) {
  const std::vector<bank::TraceData> traces = MixedTraces(7, 30);
  CreateAndImport(traces);
  // The same data in a second, in-process engine.
  auto direct = OpenDirectEngine(dir_.File("direct.db"), traces);
  ASSERT_NE(direct, nullptr);

  std::mt19937 rng(99);
  // Stateless.
  for (int q = 0; q < 3; ++q) {
    const std::vector<float> token = UnitVector(rng, kKeyDim);
    v1::RetrieveReply got;
    CallOk("Retrieve", RetrieveRequest(token), &got, Role::kReader);
    bank::RetrieveRequest want_req;
    want_req.bank = "b";
    want_req.token = token;
    want_req.k_pos = 4;
    want_req.k_neg = 3;
    want_req.horizon = 6;
    want_req.scope = bank::TaskScope::kWholeBank;
    auto want = direct->Retrieve(want_req);
    ASSERT_TRUE(want.ok()) << want.status().ToString();
    ExpectSameWindows(got.success(), want->windows.success, 6, "stateless success");
    ExpectSameWindows(got.failure(), want->windows.failure, 6, "stateless failure");
    EXPECT_EQ(got.has_progress_estimate(), want->windows.progress.has_value());
    EXPECT_EQ(got.round(), want->round);
    auto used = proto::DecodeTensorShaped(got.token(), "token", {kKeyDim});
    ASSERT_TRUE(used.ok());
    EXPECT_EQ(used->values, token);
  }
  // A session: the cursors advance identically on both sides.
  v1::OpenSessionRequest open;
  open.set_bank("b");
  open.set_task("pick");
  v1::OpenSessionReply session;
  CallOk("OpenSession", open, &session, Role::kReader);
  EXPECT_NE(session.session_id(), 0u);
  EXPECT_EQ(session.as_of_round(), 0);
  auto direct_session = direct->OpenSession("b", "pick");
  ASSERT_TRUE(direct_session.ok());
  for (int q = 0; q < 4; ++q) {
    const std::vector<float> token = UnitVector(rng, kKeyDim);
    v1::RetrieveReply got;
    CallOk("Retrieve", RetrieveRequest(token, session.session_id(), q == 0 ? 0 : 3), &got, Role::kReader);
    bank::RetrieveRequest want_req;
    want_req.bank = "b";
    want_req.session_id = direct_session->session_id;
    want_req.token = token;
    want_req.n_exec = q == 0 ? 0 : 3;
    want_req.k_pos = 4;
    want_req.k_neg = 3;
    want_req.horizon = 6;
    auto want = direct->Retrieve(want_req);
    ASSERT_TRUE(want.ok()) << want.status().ToString();
    ExpectSameWindows(got.success(), want->windows.success, 6, "session success");
    ExpectSameWindows(got.failure(), want->windows.failure, 6, "session failure");
    ASSERT_EQ(got.has_progress_estimate(), want->windows.progress.has_value());
    if (got.has_progress_estimate()) {
      EXPECT_EQ(got.progress_estimate(), *want->windows.progress);
    }
  }
  v1::GetStatsReply stats;
  CallOk("GetStats", v1::GetStatsRequest(), &stats, Role::kReader);
  EXPECT_EQ(stats.open_sessions(), 1);
  v1::CloseSessionRequest close;
  close.set_session_id(session.session_id());
  v1::CloseSessionReply closed;
  CallOk("CloseSession", close, &closed, Role::kReader);
  EXPECT_EQ(Call("CloseSession", close).code(), v1::NOT_FOUND);
  // A closed session cannot be retrieved with.
  EXPECT_EQ(Call("Retrieve", RetrieveRequest(UnitVector(rng, kKeyDim), session.session_id())).code(),
            v1::NOT_FOUND);
}

TEST_F(ServiceTest, HeadInputsAreKeyedByTheBanksHead) {
  const std::string head = WriteHead(dir_.path() / "head.safetensors", 8, 12, kKeyDim, 5);
  v1::CreateBankRequest create;
  create.set_name("b");
  create.set_action_dim(kActionDim);
  create.set_head_path(head);  // key_dim 0: from the head
  v1::CreateBankReply created;
  CallOk("CreateBank", create, &created);
  EXPECT_EQ(created.bank().key_dim(), static_cast<std::uint32_t>(kKeyDim));
  EXPECT_EQ(created.bank().head_input_dim(), 8u);
  EXPECT_TRUE(created.bank().head_loaded());
  EXPECT_EQ(created.bank().head_fingerprint().size(), 64u);

  std::mt19937 rng(3);
  std::normal_distribution<float> n(0.0f, 1.0f);
  bank::TraceData t;
  t.task = "pick";
  t.length = 12;
  for (int s = 0; s < 12; ++s) {
    for (int c = 0; c < 8; ++c) t.head_inputs.push_back(n(rng));
    for (int c = 0; c < kActionDim; ++c) t.actions.push_back(n(rng));
  }
  v1::ImportTracesReply imported;
  CallOk("ImportTraces", ImportRequest({t}), &imported);
  v1::RetrieveRequest r;
  r.set_bank("b");
  proto::EncodeTensor(std::vector<float>(t.head_inputs.begin(), t.head_inputs.begin() + 8), {8}, r.mutable_head_input());
  r.set_scope(v1::SCOPE_WHOLE_BANK);
  v1::RetrieveReply got;
  CallOk("Retrieve", r, &got);
  ASSERT_EQ(got.success().trace_id_size(), 1);
  EXPECT_NEAR(got.success().similarity(0), 1.0f, 1e-5f);  // the query is step 0's own input
  EXPECT_EQ(got.success().anchor_step(0), 0);
  // A token that names another head is refused.
  v1::RetrieveRequest other = RetrieveRequest(UnitVector(rng, kKeyDim));
  other.set_token_fingerprint(std::string(64, 'a'));
  EXPECT_EQ(Call("Retrieve", other).code(), v1::FAILED_PRECONDITION);
}

TEST_F(ServiceTest, BadPayloadBytesAreInvalidArgument) {
  CreateAndImport(MixedTraces(2, 4));
  const std::string garbage("\xff\xff\xff\xff\x0f\x01\x02", 7);
  for (const std::string& m : Service::MethodNames()) {
    v1::RequestEnvelope e;
    e.set_method(m);
    e.set_request_id(5);
    e.set_payload(garbage);
    const v1::ReplyEnvelope r = service_->Handle(e, Role::kAdmin);
    EXPECT_EQ(r.code(), v1::INVALID_ARGUMENT) << m;
    EXPECT_EQ(r.request_id(), 5u);
    EXPECT_TRUE(r.payload().empty());
    EXPECT_NE(r.message().find("payload is not a valid"), std::string::npos) << r.message();
  }
}

TEST_F(ServiceTest, UnknownMethodIsUnimplemented) {
  v1::RequestEnvelope e;
  e.set_method("traceflow.v1.TraceBank/Frobnicate");
  const v1::ReplyEnvelope r = service_->Handle(e, Role::kAdmin);
  EXPECT_EQ(r.code(), v1::UNIMPLEMENTED);
  EXPECT_NE(r.message().find("Frobnicate"), std::string::npos);
  EXPECT_NE(r.message().find("Retrieve"), std::string::npos);  // lists what exists
  e.set_method("");
  EXPECT_EQ(service_->Handle(e, Role::kAdmin).code(), v1::INVALID_ARGUMENT);
  e = Envelope("Health", v1::HealthRequest());
  e.set_protocol_version(2);
  EXPECT_EQ(service_->Handle(e, Role::kAdmin).code(), v1::UNIMPLEMENTED);
  e.set_protocol_version(0);  // 0 reads as 1
  EXPECT_EQ(service_->Handle(e, Role::kAdmin).code(), v1::OK);
}

TEST_F(ServiceTest, ReadersCannotCallAdminMethods) {
  EXPECT_EQ(Call("CreateBank", CreateBankRequest(), Role::kReader).code(), v1::PERMISSION_DENIED);
  CreateAndImport(MixedTraces(3, 4));
  const v1::ReplyEnvelope r = Call("ImportTraces", ImportRequest(MixedTraces(4, 2)), Role::kReader);
  EXPECT_EQ(r.code(), v1::PERMISSION_DENIED);
  EXPECT_NE(r.message().find("admin"), std::string::npos);
  v1::GetInfoReply info;
  CallOk("GetInfo", v1::GetInfoRequest(), &info, Role::kReader);
  EXPECT_EQ(info.banks(0).traces().success() + info.banks(0).traces().failure(), 4);  // nothing imported
  for (const std::string& m : Service::MethodNames()) {
    // Readers retrieve and record; admins also import, stack, fork, pin and maintain (SPEC §9).
    const bool admin = m.ends_with("/CreateBank") || m.ends_with("/ImportTraces") || m.ends_with("/StackRound") ||
                       m.ends_with("/PinRound") || m.ends_with("/ForkBank") || m.ends_with("/Backup") ||
                       m.ends_with("/Verify");
    EXPECT_EQ(Service::RequiredRole(m), admin ? Role::kAdmin : Role::kReader) << m;
  }
  EXPECT_FALSE(Service::RequiredRole("traceflow.v1.TraceBank/Nope").has_value());
}

TEST_F(ServiceTest, NanAndInfAreInvalidArgument) {
  CreateAndImport(MixedTraces(5, 6));
  std::mt19937 rng(1);
  std::vector<float> token = UnitVector(rng, kKeyDim);
  token[3] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ(Call("Retrieve", RetrieveRequest(token)).code(), v1::INVALID_ARGUMENT);
  token[3] = std::numeric_limits<float>::infinity();
  EXPECT_EQ(Call("Retrieve", RetrieveRequest(token)).code(), v1::INVALID_ARGUMENT);

  std::vector<bank::TraceData> traces = MixedTraces(6, 3);
  traces[2].keys[5] = std::numeric_limits<float>::quiet_NaN();
  const v1::ReplyEnvelope r = Call("ImportTraces", ImportRequest(traces));
  EXPECT_EQ(r.code(), v1::INVALID_ARGUMENT);
  EXPECT_NE(r.message().find("traces[2].keys"), std::string::npos) << r.message();
  traces = MixedTraces(6, 3);
  traces[0].actions[0] = -std::numeric_limits<float>::infinity();
  EXPECT_EQ(Call("ImportTraces", ImportRequest(traces)).code(), v1::INVALID_ARGUMENT);
  v1::GetInfoReply info;
  CallOk("GetInfo", v1::GetInfoRequest(), &info);
  EXPECT_EQ(info.banks(0).traces().success() + info.banks(0).traces().failure(), 6);  // nothing added
}

TEST_F(ServiceTest, WrongTensorShapesAreInvalidArgument) {
  CreateAndImport(MixedTraces(8, 4));
  std::mt19937 rng(2);
  const std::vector<float> token = UnitVector(rng, kKeyDim);
  auto code = [&](auto mutate) {
    v1::RetrieveRequest r = RetrieveRequest(token);
    mutate(r);
    return Call("Retrieve", r).code();
  };
  EXPECT_EQ(code([](v1::RetrieveRequest&) {}), v1::OK);
  EXPECT_EQ(code([&](v1::RetrieveRequest& r) { proto::EncodeTensor(token, {4, 4}, r.mutable_token()); }),
            v1::INVALID_ARGUMENT);  // 2-D
  EXPECT_EQ(code([&](v1::RetrieveRequest& r) { r.mutable_token()->add_shape(1); }), v1::INVALID_ARGUMENT);
  EXPECT_EQ(code([&](v1::RetrieveRequest& r) { r.mutable_token()->mutable_data()->resize(10); }),
            v1::INVALID_ARGUMENT);  // bytes != shape
  EXPECT_EQ(code([&](v1::RetrieveRequest& r) {
              proto::EncodeTensor(std::vector<float>(token.begin(), token.begin() + 8), {8}, r.mutable_token());
            }),
            v1::INVALID_ARGUMENT);  // wrong key_dim
  EXPECT_EQ(code([&](v1::RetrieveRequest& r) { r.mutable_token()->set_dtype(static_cast<v1::DType>(7)); }),
            v1::INVALID_ARGUMENT);
  EXPECT_EQ(code([&](v1::RetrieveRequest& r) { r.set_scope(static_cast<v1::Scope>(9)); }), v1::INVALID_ARGUMENT);
  EXPECT_EQ(code([&](v1::RetrieveRequest& r) { r.set_k_pos(5000); }), v1::INVALID_ARGUMENT);
  EXPECT_EQ(code([&](v1::RetrieveRequest& r) { r.set_horizon(0); }), v1::INVALID_ARGUMENT);
  EXPECT_EQ(code([&](v1::RetrieveRequest& r) { r.set_k_pos(0xffffffffu); }), v1::INVALID_ARGUMENT);
  EXPECT_EQ(code([&](v1::RetrieveRequest& r) { r.set_bank("nope"); }), v1::NOT_FOUND);

  auto import_code = [&](auto mutate) {
    v1::ImportTracesRequest r = ImportRequest(MixedTraces(9, 2));
    mutate(*r.mutable_traces(1));
    return Call("ImportTraces", r);
  };
  const std::int64_t L = MixedTraces(9, 2)[1].length;
  std::vector<v1::ReplyEnvelope> replies = {
      import_code([&](v1::Trace& t) {  // keys one column too wide
        proto::EncodeTensor(std::vector<float>(static_cast<std::size_t>(L * (kKeyDim + 1)), 0.1f),
                            {L, kKeyDim + 1}, t.mutable_keys());
      }),
      import_code([&](v1::Trace& t) {  // keys one row short
        proto::EncodeTensor(std::vector<float>(static_cast<std::size_t>((L - 1) * kKeyDim), 0.25f), {L - 1, kKeyDim},
                            t.mutable_keys());
      }),
      import_code([&](v1::Trace& t) { t.clear_actions(); }),
      import_code([&](v1::Trace& t) {
        proto::EncodeTensor(std::vector<float>(static_cast<std::size_t>(L + 1), 0.5f), {L + 1}, t.mutable_progress());
      }),
      import_code([&](v1::Trace& t) { t.mutable_actions()->mutable_data()->pop_back(); }),
      import_code([&](v1::Trace& t) { t.mutable_actions()->set_shape(0, -L); }),
      import_code([&](v1::Trace& t) { t.set_metadata_json("[1, 2]"); }),
      import_code([&](v1::Trace& t) { t.set_task(""); }),
  };
  for (std::size_t i = 0; i < replies.size(); ++i) {
    EXPECT_EQ(replies[i].code(), v1::INVALID_ARGUMENT) << i << ": " << replies[i].message();
  }
  v1::ImportTracesRequest wrong_bank = ImportRequest(MixedTraces(9, 1), "nope");
  EXPECT_EQ(Call("ImportTraces", wrong_bank).code(), v1::NOT_FOUND);
  EXPECT_EQ(Call("ImportTraces", v1::ImportTracesRequest()).code(), v1::NOT_FOUND);  // bank ""
  v1::GetInfoReply info;
  CallOk("GetInfo", v1::GetInfoRequest(), &info);
  EXPECT_EQ(info.banks(0).traces().success() + info.banks(0).traces().failure(), 4);  // nothing added
}

TEST_F(ServiceTest, ExpiredDeadlinesNeverReturnAPayload) {
  v1::CreateBankReply created;
  CallOk("CreateBank", CreateBankRequest(), &created);
  // Received long ago: the deadline passed before the handler started.
  CallContext late;
  late.received = std::chrono::steady_clock::now() - std::chrono::seconds(5);
  v1::RequestEnvelope e = Envelope("Health", v1::HealthRequest(), 77, 1000);
  v1::ReplyEnvelope r = service_->Handle(e, late);
  EXPECT_EQ(r.code(), v1::DEADLINE_EXCEEDED);
  EXPECT_EQ(r.request_id(), 77u);
  EXPECT_TRUE(r.payload().empty());
  EXPECT_NE(r.message().find("before the request started"), std::string::npos) << r.message();
  // deadline_ms = 0 takes the server default (30 s): the same request is then in time.
  e.set_deadline_ms(0);
  EXPECT_EQ(service_->Handle(e, late).code(), v1::OK);
  // A slow request (many committed transactions) with a 1 ms budget: over when it finishes.
  e = Envelope("ImportTraces", ImportRequest(MixedTraces(11, 60)), 78, 1);
  r = service_->Handle(e, Role::kAdmin);
  EXPECT_EQ(r.code(), v1::DEADLINE_EXCEEDED);
  EXPECT_TRUE(r.payload().empty());
  EXPECT_NE(r.message().find("while the request ran"), std::string::npos) << r.message();
  v1::GetStatsReply stats;
  CallOk("GetStats", v1::GetStatsRequest(), &stats);
  bool seen = false;
  for (const auto& m : stats.methods()) {
    if (m.method() == kPrefix + "ImportTraces") {
      seen = true;
      EXPECT_EQ(m.errors_by_code().at("DEADLINE_EXCEEDED"), 1u);
    }
  }
  EXPECT_TRUE(seen);
}

TEST_F(ServiceTest, HandleBytesCountsMalformedAndOversizedRequests) {
  ServiceOptions options;
  options.max_request_bytes = 4096;
  Service small(bank_.get(), options);
  CallContext ctx;
  const std::string random("\x0a\xff\xff\xff\xff\xff\x01garbage", 14);
  v1::ReplyEnvelope r = small.HandleBytes(random.data(), random.size(), ctx);
  EXPECT_EQ(r.code(), v1::INVALID_ARGUMENT);
  // Truncated: a valid envelope cut short.
  const std::string valid = Envelope("Health", v1::HealthRequest(), 41).SerializeAsString();
  r = small.HandleBytes(valid.data(), valid.size() - 3, ctx);
  EXPECT_EQ(r.code(), v1::INVALID_ARGUMENT);
  r = small.HandleBytes(valid.data(), valid.size(), ctx);
  EXPECT_EQ(r.code(), v1::OK);
  EXPECT_EQ(r.request_id(), 41u);
  // Empty bytes parse as an envelope without a method.
  r = small.HandleBytes("", 0, ctx);
  EXPECT_EQ(r.code(), v1::INVALID_ARGUMENT);
  // Over the limit: refused unparsed, with the request id peeked from the bytes.
  v1::RequestEnvelope big = Envelope("Health", v1::HealthRequest(), 42);
  big.set_payload(std::string(5000, 'x'));
  const std::string big_bytes = big.SerializeAsString();
  r = small.HandleBytes(big_bytes.data(), big_bytes.size(), ctx);
  EXPECT_EQ(r.code(), v1::RESOURCE_EXHAUSTED);
  EXPECT_EQ(r.request_id(), 42u);
  v1::GetStatsReply stats;
  r = small.Handle(Envelope("GetStats", v1::GetStatsRequest()), Role::kReader);
  ASSERT_EQ(r.code(), v1::OK);
  ASSERT_TRUE(stats.ParseFromString(r.payload()));
  EXPECT_EQ(stats.malformed_requests(), 2u);
  std::map<std::string, v1::MethodStats> by_name;
  for (const auto& m : stats.methods()) by_name[m.method()] = m;
  EXPECT_EQ(by_name[kPrefix + "Health"].requests(), 2u);
  EXPECT_EQ(by_name[kPrefix + "Health"].errors_by_code().at("RESOURCE_EXHAUSTED"), 1u);
  EXPECT_EQ(by_name[std::string(kUnknownMethod)].errors_by_code().at("INVALID_ARGUMENT"), 1u);  // no method
  EXPECT_GE(by_name[kPrefix + "Health"].max_ms(), by_name[kPrefix + "Health"].p50_ms());
}

// An empty bank forked at round 0 (a study starting from `--demos 0`): a rollout recorded
// in the fork is admitted by the fork's first stack as recorded (progress step/(L−1)) and
// retrieved from the fork alone (docs/stacking.md, "Empty banks").
TEST_F(ServiceTest, AForkOfAnEmptyBankIsStackedThroughTheService) {
  v1::CreateBankReply created;
  CallOk("CreateBank", CreateBankRequest("e"), &created);
  v1::ForkBankRequest fork;
  fork.set_bank("e");
  fork.set_round(0);
  fork.set_new_name("f");
  v1::ForkBankReply forked;
  CallOk("ForkBank", fork, &forked);
  EXPECT_EQ(forked.bank().parent(), "e");

  v1::OpenSessionRequest open;
  open.set_bank("f");
  open.set_task("pick");
  open.set_record(true);
  v1::OpenSessionReply session;
  CallOk("OpenSession", open, &session, Role::kReader);
  ASSERT_NE(session.episode_id(), 0);
  std::mt19937 rng(5);
  const bank::TraceData rollout = RandomTrace(rng, "pick", true, 12);
  v1::RecordStepsRequest record;
  record.set_episode_id(session.episode_id());
  proto::EncodeTensor(rollout.keys, {12, kKeyDim}, record.mutable_keys());
  proto::EncodeTensor(rollout.actions, {12, kActionDim}, record.mutable_actions());
  v1::RecordStepsReply recorded;
  CallOk("RecordSteps", record, &recorded, Role::kReader);
  EXPECT_EQ(recorded.length(), 12);
  v1::FinishEpisodeRequest finish;
  finish.set_episode_id(session.episode_id());
  finish.set_success(true);
  v1::FinishEpisodeReply finished;
  CallOk("FinishEpisode", finish, &finished, Role::kReader);

  v1::StackRoundRequest stack;
  stack.set_bank("f");
  stack.set_rule(v1::ADMISSION_RULE_JOINT);
  stack.set_expected_round(0);
  v1::StackRoundReply stacked;
  CallOk("StackRound", stack, &stacked);
  EXPECT_TRUE(stacked.committed());
  EXPECT_EQ(stacked.round(), 1);
  ASSERT_EQ(stacked.episodes_size(), 1);
  const v1::StackedEpisode& e = stacked.episodes(0);
  ASSERT_TRUE(e.admitted()) << e.reason();
  EXPECT_EQ(e.normalized_length(), 12);
  EXPECT_EQ(e.final_progress(), 1.0f);
  EXPECT_NE(e.trace_id(), 0);

  const std::vector<float> first(rollout.keys.begin(), rollout.keys.begin() + kKeyDim);
  v1::RetrieveRequest in_fork = RetrieveRequest(first);
  in_fork.set_bank("f");
  v1::RetrieveReply got;
  CallOk("Retrieve", in_fork, &got, Role::kReader);
  EXPECT_EQ(got.round(), 1);
  ASSERT_EQ(got.success().trace_id_size(), 1);
  EXPECT_EQ(got.success().trace_id(0), e.trace_id());
  EXPECT_EQ(got.success().progress(0), 0.0f) << "the first step, on the round-0 rule";
  v1::RetrieveRequest in_parent = RetrieveRequest(first);
  in_parent.set_bank("e");
  CallOk("Retrieve", in_parent, &got, Role::kReader);
  EXPECT_EQ(got.success().trace_id_size(), 0) << "the parent stays empty";
}

TEST(PeekEnvelopeHeaderTest, ReadsIdAndMethodWithoutParsingThePayload) {
  v1::RequestEnvelope e = Envelope("Retrieve", v1::HealthRequest(), 0x1234567890ull, 10);
  e.set_payload(std::string(100000, '\xff'));  // not a valid payload: never parsed
  const std::string bytes = e.SerializeAsString();
  EnvelopeHeader h = PeekEnvelopeHeader(bytes.data(), bytes.size());
  EXPECT_EQ(h.request_id, 0x1234567890ull);
  EXPECT_EQ(h.method, kPrefix + "Retrieve");
  // Any prefix of it is safe to read.
  for (std::size_t n : {0ul, 1ul, 2ul, 5ul, 30ul, 100ul, bytes.size() - 1}) (void)PeekEnvelopeHeader(bytes.data(), n);
  std::mt19937 rng(4);
  std::string noise(256, '\0');
  for (int i = 0; i < 200; ++i) {
    for (char& c : noise) c = static_cast<char>(rng());
    (void)PeekEnvelopeHeader(noise.data(), noise.size());
  }
}

}  // namespace
}  // namespace traceflow::server
