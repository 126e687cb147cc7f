// Tests of TraceBankClient against the in-test FakeServer: deadlines, Lazy-Pirate retries
// for idempotent calls only, socket rebuild after a timeout, stale replies, status
// propagation, CurveZMQ keys. Loopback only; every wait is bounded.
#include "client/trace_bank_client.h"

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <set>

#include <gtest/gtest.h>
#include <unistd.h>

#include "tests/client/fake_server.h"
#include "tests/client/timing.h"
#include "tests/support/temp_dir.h"

namespace traceflow::client {
namespace {

using std::chrono::milliseconds;
using testing::Answer;
using testing::Delayed;
using testing::Drop;
using testing::ErrorReply;
using testing::FakeAction;
using testing::FakeServer;
using testing::TestClock;
using testing::TimeCall;

// Coarse slack past a deadline for the behaviour tests, compared with the time charged to
// the call: wall time minus the time its thread waited for a CPU (timing.h). The documented
// bound itself (testing::kDeadlineOvershoot) is pinned by CallsReturnWithinTheDocumentedBound.
constexpr milliseconds kSlack{5};

v1::HealthReply Serving() {
  v1::HealthReply r;
  r.set_status("SERVING");
  r.set_server_version("fake");
  return r;
}

// Answers Health, GetInfo, GetStats, CloseSession, OpenSession and Retrieve with fixed replies.
FakeAction AnswerAll(const v1::RequestEnvelope& req) {
  const std::string& m = req.method();
  if (m.ends_with("/Health")) return Answer(req, Serving());
  if (m.ends_with("/OpenSession")) {
    v1::OpenSessionReply r;
    r.set_session_id(77);
    return Answer(req, r);
  }
  if (m.ends_with("/Retrieve")) {
    v1::RetrieveReply r;
    r.set_round(3);
    return Answer(req, r);
  }
  if (m.ends_with("/GetInfo")) return Answer(req, v1::GetInfoReply());
  if (m.ends_with("/GetStats")) return Answer(req, v1::GetStatsReply());
  if (m.ends_with("/CloseSession")) return Answer(req, v1::CloseSessionReply());
  if (m.ends_with("/CreateBank")) return Answer(req, v1::CreateBankReply());
  if (m.ends_with("/ImportTraces")) return Answer(req, v1::ImportTracesReply());
  return ErrorReply(req, v1::UNIMPLEMENTED, "no such method");
}

TraceBankClient MakeClient(const std::string& endpoint, milliseconds deadline = milliseconds(200),
                           int retries = 2) {
  ClientOptions o;
  o.endpoint = endpoint;
  o.deadline = deadline;
  o.retries = retries;
  auto c = TraceBankClient::Create(o);
  EXPECT_TRUE(c.ok()) << c.status().ToString();
  return std::move(c).value();
}

milliseconds Since(TestClock::time_point t0) {
  return std::chrono::duration_cast<milliseconds>(TestClock::now() - t0);
}

TEST(TraceBankClient, HealthRoundTripSendsAWellFormedEnvelope) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return AnswerAll(r); });
  auto client = MakeClient(server.endpoint(), milliseconds(500));
  auto reply = client.Health();
  ASSERT_TRUE(reply.ok()) << reply.status().ToString();
  EXPECT_EQ(reply->status(), "SERVING");
  EXPECT_EQ(client.last_call().attempts, 1);
  EXPECT_EQ(client.last_call().server_time_us, 7u);
  const auto reqs = server.requests();
  ASSERT_EQ(reqs.size(), 1u);
  EXPECT_EQ(reqs[0].envelope.method(), "traceflow.v1.TraceBank/Health");
  EXPECT_EQ(reqs[0].envelope.protocol_version(), 1u);
  EXPECT_EQ(reqs[0].envelope.request_id(), client.last_call().request_id);
  // The envelope carries the attempt's budget: a third of 500 ms with 2 retries.
  EXPECT_GE(reqs[0].envelope.deadline_ms(), 160u);
  EXPECT_LE(reqs[0].envelope.deadline_ms(), 167u);
}

TEST(TraceBankClient, TypedCallsCarryTheirRequests) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return AnswerAll(r); });
  auto client = MakeClient(server.endpoint());
  v1::OpenSessionRequest open;
  open.set_bank("b");
  open.set_task("pick");
  auto session = client.OpenSession(open);
  ASSERT_TRUE(session.ok()) << session.status().ToString();
  EXPECT_EQ(session->session_id(), 77u);
  v1::RetrieveRequest ret;
  ret.set_session_id(77);
  ret.set_n_exec(5);
  ret.set_k_pos(4);
  auto r = client.Retrieve(ret);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_EQ(r->round(), 3);
  ASSERT_TRUE(client.CloseSession(77).ok());
  const auto reqs = server.requests();
  ASSERT_EQ(reqs.size(), 3u);
  v1::OpenSessionRequest got_open;
  ASSERT_TRUE(got_open.ParseFromString(reqs[0].envelope.payload()));
  EXPECT_EQ(got_open.task(), "pick");
  v1::RetrieveRequest got_ret;
  ASSERT_TRUE(got_ret.ParseFromString(reqs[1].envelope.payload()));
  EXPECT_EQ(got_ret.session_id(), 77u);
  EXPECT_EQ(got_ret.n_exec(), 5u);
  EXPECT_EQ(got_ret.k_pos(), 4u);
  EXPECT_EQ(reqs[2].envelope.method(), "traceflow.v1.TraceBank/CloseSession");
  // Distinct request ids.
  std::set<std::uint64_t> ids;
  for (const auto& q : reqs) ids.insert(q.envelope.request_id());
  EXPECT_EQ(ids.size(), 3u);
}

TEST(TraceBankClient, DeadlineIsHonouredWhenTheServerNeverAnswers) {
  FakeServer server([](const v1::RequestEnvelope&, int) { return Drop(); });
  auto client = MakeClient(server.endpoint());
  v1::RetrieveRequest req;
  req.set_session_id(5);  // a session's Retrieve: one attempt only
  testing::WorstOver worst{milliseconds(40)};
  for (int i = 0; i < 5; ++i) {
    Result<v1::RetrieveReply> r = Status::Internal("not run");
    const auto t = TimeCall([&] { r = client.Retrieve(req, CallOptions{milliseconds(40), std::nullopt}); });
    worst.Add(t);
    ASSERT_FALSE(r.ok());
    // Connected but silent: DEADLINE_EXCEEDED (the socket is kept); a first handshake not
    // done within 40 ms (a loaded machine) is UNAVAILABLE.
    EXPECT_TRUE(r.status().code() == StatusCode::kDeadlineExceeded ||
                r.status().code() == StatusCode::kUnavailable)
        << r.status().ToString();
    EXPECT_NE(r.status().message().find(server.endpoint()), std::string::npos) << r.status().message();
    EXPECT_NE(r.status().message().find("40 ms"), std::string::npos) << r.status().message();
    EXPECT_GE(t.wall, milliseconds(39));
    EXPECT_LE(t.charged(), milliseconds(40) + kSlack) << "call " << i << ": " << t.ToString();
  }
  worst.Print("Retrieve to a silent server");
  EXPECT_EQ(server.count("Retrieve"), 5);
}

// Runs `n` calls of `call` (each with `deadline`) and holds them to the documented bound:
// every call back within deadline + kDeadlineOvershoot of charged time, except one
// scheduling hiccup (a hypervisor's steal time is invisible to the starvation measure),
// and none later than a second deadline. Returns the codes seen.
template <typename F>
std::multiset<StatusCode> ExpectWithinTheBound(const char* phase, int n, milliseconds deadline, F call) {
  testing::WorstOver worst{deadline};
  std::multiset<StatusCode> codes;
  int late = 0;
  for (int i = 0; i < n; ++i) {
    Status s;
    const auto t = TimeCall([&] { s = call(); });
    worst.Add(t);
    codes.insert(s.code());
    EXPECT_GE(t.wall, deadline - milliseconds(1)) << phase << " call " << i << " gave up early: " << s.ToString();
    if (t.charged() > deadline + testing::kDeadlineOvershoot) {
      ++late;
      std::printf("%s: late call %d: %s\n", phase, i, t.ToString().c_str());
    }
    EXPECT_LE(t.charged(), 2 * deadline) << phase << " call " << i << ": " << t.ToString();
  }
  worst.Print(phase);
  EXPECT_LE(late, 1) << phase << ": " << late << " of " << n << " calls later than the deadline + "
                     << testing::kDeadlineOvershoot.count() << " us";
  return codes;
}

TEST(TraceBankClient, CallsReturnWithinTheDocumentedBound) {
  constexpr milliseconds kDeadline{20};
  {  // connected, silent
    FakeServer server([](const v1::RequestEnvelope&, int) { return Drop(); });
    auto client = MakeClient(server.endpoint());
    ASSERT_FALSE(client.Health(CallOptions{milliseconds(300), 0}).ok());  // connected by now
    v1::RetrieveRequest req;
    req.set_session_id(5);
    const auto codes = ExpectWithinTheBound("silent server", 20, kDeadline, [&] {
      return client.Retrieve(req, CallOptions{kDeadline, std::nullopt}).status();
    });
    EXPECT_EQ(codes.count(StatusCode::kDeadlineExceeded), 20u);
  }
  {  // nothing listening; three attempts share the deadline
    auto client = MakeClient(testing::UnusedEndpoint(), kDeadline, 2);
    const auto codes = ExpectWithinTheBound("nothing listening", 10, kDeadline, [&] { return client.Health().status(); });
    EXPECT_EQ(codes.count(StatusCode::kUnavailable), 10u);
  }
}

// A server that answers every request, 30 ms late, to a client with a 20 ms deadline: each
// call misses as DEADLINE_EXCEEDED on the connection that stands, never UNAVAILABLE (a
// rebuilt socket's handshake could outlast the next deadline), and the late replies are
// dropped by their request ids.
TEST(TraceBankClient, ALateServerKeepsItsConnectionAndReadsAsDeadline) {
  constexpr milliseconds kDeadline{20};
  FakeServer server([](const v1::RequestEnvelope& r, int) { return Delayed(AnswerAll(r), milliseconds(30)); });
  auto client = MakeClient(server.endpoint());
  ASSERT_TRUE(client.Health(CallOptions{milliseconds(1000), 0}).ok());
  v1::RetrieveRequest req;
  req.set_session_id(5);
  int rebuilt = 0, stale = 0;
  const auto codes = ExpectWithinTheBound("late server", 25, kDeadline, [&] {
    const Status s = client.Retrieve(req, CallOptions{kDeadline, std::nullopt}).status();
    rebuilt += client.last_call().sockets_rebuilt;
    stale += client.last_call().stale_replies;
    return s;
  });
  EXPECT_EQ(codes.count(StatusCode::kDeadlineExceeded), 25u);
  EXPECT_EQ(codes.count(StatusCode::kUnavailable), 0u);
  EXPECT_EQ(rebuilt, 0);
  EXPECT_GT(stale, 0) << "late replies arrive on the kept socket and are dropped by id";
  std::set<std::string> peers;
  for (const auto& r : server.requests()) peers.insert(r.identity);
  EXPECT_EQ(peers.size(), 1u) << "one connection all along";
}

TEST(TraceBankClient, ConnectedButSilentServerIsDeadlineExceeded) {
  FakeServer server([](const v1::RequestEnvelope&, int) { return Drop(); });
  auto client = MakeClient(server.endpoint());
  auto r = client.OpenSession(v1::OpenSessionRequest(), CallOptions{milliseconds(300), std::nullopt});
  ASSERT_EQ(r.status().code(), StatusCode::kDeadlineExceeded) << r.status().ToString();
  EXPECT_NE(r.status().message().find("traceflow.v1.TraceBank/OpenSession"), std::string::npos);
  EXPECT_NE(r.status().message().find("300 ms"), std::string::npos);
  EXPECT_NE(r.status().message().find("connected"), std::string::npos) << r.status().message();
}

TEST(TraceBankClient, RetriesOnlyIdempotentCalls) {
  FakeServer server([](const v1::RequestEnvelope&, int) { return Drop(); });
  auto client = MakeClient(server.endpoint(), milliseconds(90), 2);

  EXPECT_FALSE(client.Health().ok());
  EXPECT_EQ(client.last_call().attempts, 3);
  EXPECT_FALSE(client.GetInfo(v1::GetInfoRequest()).ok());
  EXPECT_EQ(client.last_call().attempts, 3);
  EXPECT_FALSE(client.GetStats().ok());
  EXPECT_EQ(client.last_call().attempts, 3);
  v1::RetrieveRequest stateless;
  EXPECT_FALSE(client.Retrieve(stateless).ok());
  EXPECT_EQ(client.last_call().attempts, 3);

  v1::RetrieveRequest session;
  session.set_session_id(9);
  EXPECT_FALSE(client.Retrieve(session).ok());
  EXPECT_EQ(client.last_call().attempts, 1);
  EXPECT_FALSE(client.OpenSession(v1::OpenSessionRequest()).ok());
  EXPECT_EQ(client.last_call().attempts, 1);
  EXPECT_FALSE(client.CreateBank(v1::CreateBankRequest()).ok());
  EXPECT_EQ(client.last_call().attempts, 1);
  EXPECT_FALSE(client.ImportTraces(v1::ImportTracesRequest()).ok());
  EXPECT_EQ(client.last_call().attempts, 1);

  // What the server saw: 3 per idempotent call, 1 per other call.
  EXPECT_EQ(server.count("Health"), 3);
  EXPECT_EQ(server.count("GetInfo"), 3);
  EXPECT_EQ(server.count("GetStats"), 3);
  EXPECT_EQ(server.count("Retrieve"), 4);
  EXPECT_EQ(server.count("OpenSession"), 1);
  EXPECT_EQ(server.count("CreateBank"), 1);
  EXPECT_EQ(server.count("ImportTraces"), 1);
  // Retries send fresh ids and each attempt gets a share of the deadline.
  const auto reqs = server.requests();
  ASSERT_GE(reqs.size(), 3u);
  EXPECT_NE(reqs[0].envelope.request_id(), reqs[1].envelope.request_id());
  EXPECT_LE(reqs[0].envelope.deadline_ms(), 31u);
}

TEST(TraceBankClient, RetryAfterADroppedRequestSucceedsOnTheSameConnection) {
  FakeServer server(
      [](const v1::RequestEnvelope& r, int index) { return index == 0 ? Drop() : AnswerAll(r); });
  auto client = MakeClient(server.endpoint(), milliseconds(600), 2);
  Result<v1::HealthReply> reply = Status::Internal("not run");
  const auto t = TimeCall([&] { reply = client.Health(); });
  ASSERT_TRUE(reply.ok()) << reply.status().ToString();
  EXPECT_LE(t.charged(), milliseconds(600) + kSlack) << t.ToString();
  EXPECT_EQ(client.last_call().attempts, 2);
  EXPECT_EQ(client.last_call().sockets_rebuilt, 0) << "the server stayed connected: merely late, not gone";
  const auto reqs = server.requests();
  ASSERT_EQ(reqs.size(), 2u);
  EXPECT_EQ(reqs[0].identity, reqs[1].identity) << "the retry goes over the connection that stood";
}

TEST(TraceBankClient, LaterCallSucceedsAfterATimeoutAndIgnoresTheLateReply) {
  // The first request is answered 300 ms late; the client gives up after 100 ms.
  FakeServer server([](const v1::RequestEnvelope& r, int index) {
    return index == 0 ? Delayed(AnswerAll(r), milliseconds(300)) : AnswerAll(r);
  });
  auto client = MakeClient(server.endpoint());
  v1::RetrieveRequest req;
  req.set_session_id(1);
  auto first = client.Retrieve(req, CallOptions{milliseconds(100), std::nullopt});
  ASSERT_FALSE(first.ok());
  EXPECT_EQ(first.status().code(), StatusCode::kDeadlineExceeded) << first.status().ToString();
  EXPECT_EQ(client.last_call().sockets_rebuilt, 0) << "a late server keeps its connection";
  // The second call waits long enough for the late reply to arrive: it is dropped by its
  // id, and the call gets its own reply.
  auto second = client.OpenSession(v1::OpenSessionRequest(), CallOptions{milliseconds(1000), std::nullopt});
  ASSERT_TRUE(second.ok()) << second.status().ToString();
  EXPECT_EQ(second->session_id(), 77u);
  EXPECT_EQ(client.last_call().stale_replies, 1) << "the late reply to the first call";
  const auto reqs = server.requests();
  ASSERT_EQ(reqs.size(), 2u);
  EXPECT_EQ(reqs[0].identity, reqs[1].identity);
}

TEST(TraceBankClient, StaleRepliesAreDropped) {
  // The server first answers with the id of an earlier request (and another payload).
  FakeServer server([](const v1::RequestEnvelope& r, int) {
    FakeAction a = AnswerAll(r);
    v1::ReplyEnvelope stale;
    stale.set_request_id(r.request_id() - 1);
    stale.set_code(v1::OK);
    v1::HealthReply wrong;
    wrong.set_status("STALE");
    wrong.SerializeToString(stale.mutable_payload());
    a.replies.insert(a.replies.begin(), stale);
    return a;
  });
  auto client = MakeClient(server.endpoint());
  auto reply = client.Health();
  ASSERT_TRUE(reply.ok()) << reply.status().ToString();
  EXPECT_EQ(reply->status(), "SERVING");
  EXPECT_EQ(client.last_call().stale_replies, 1);
  EXPECT_EQ(client.last_call().attempts, 1);
}

TEST(TraceBankClient, OnlyStaleRepliesEndInATimeout) {
  FakeServer server([](const v1::RequestEnvelope& r, int) {
    FakeAction a;
    auto& env = a.replies.emplace_back();
    env.set_request_id(r.request_id() + 1000);
    env.set_code(v1::OK);
    return a;
  });
  auto client = MakeClient(server.endpoint());
  v1::RetrieveRequest req;
  req.set_session_id(3);
  Result<v1::RetrieveReply> r = Status::Internal("not run");
  const auto t = TimeCall([&] { r = client.Retrieve(req, CallOptions{milliseconds(200), std::nullopt}); });
  EXPECT_EQ(r.status().code(), StatusCode::kDeadlineExceeded) << r.status().ToString();
  EXPECT_EQ(client.last_call().stale_replies, 1);
  EXPECT_LE(t.charged(), milliseconds(200) + kSlack) << t.ToString();
}

TEST(TraceBankClient, ServerStatusIsPropagatedAndNotRetried) {
  FakeServer server([](const v1::RequestEnvelope& r, int) {
    return ErrorReply(r, v1::NOT_FOUND, "no bank named 'ghost'");
  });
  // A budget no loaded machine spends on the first handshake: a retry here is a timeout's.
  auto client = MakeClient(server.endpoint(), milliseconds(3000));
  v1::GetInfoRequest req;
  req.set_bank("ghost");
  auto info = client.GetInfo(req);
  ASSERT_FALSE(info.ok());
  EXPECT_EQ(info.status().code(), StatusCode::kNotFound);
  EXPECT_NE(info.status().message().find("no bank named 'ghost'"), std::string::npos)
      << info.status().message();
  EXPECT_EQ(client.last_call().attempts, 1) << "an answer is never retried, even an error";

  server.set_handler([](const v1::RequestEnvelope& r, int) {
    return ErrorReply(r, v1::RESOURCE_EXHAUSTED, "too many sessions");
  });
  auto s = client.OpenSession(v1::OpenSessionRequest());
  EXPECT_EQ(s.status().code(), StatusCode::kResourceExhausted);
  server.set_handler([](const v1::RequestEnvelope& r, int) {
    return ErrorReply(r, static_cast<v1::StatusCode>(99), "from the future");
  });
  EXPECT_EQ(client.Health().status().code(), StatusCode::kUnknown);
}

TEST(TraceBankClient, CloseSessionNotFoundAfterARetryCountsAsClosed) {
  FakeServer server([](const v1::RequestEnvelope& r, int index) {
    return index == 0 ? Drop() : ErrorReply(r, v1::NOT_FOUND, "no session 4");
  });
  auto client = MakeClient(server.endpoint(), milliseconds(200), 2);
  EXPECT_TRUE(client.CloseSession(4).ok());
  EXPECT_EQ(client.last_call().attempts, 2);
  // On a first attempt NOT_FOUND is the truth.
  server.set_handler(
      [](const v1::RequestEnvelope& r, int) { return ErrorReply(r, v1::NOT_FOUND, "no session 4"); });
  EXPECT_EQ(client.CloseSession(4).code(), StatusCode::kNotFound);
}

TEST(TraceBankClient, NothingListeningIsUnavailableWithinTheDeadline) {
  const std::string endpoint = testing::UnusedEndpoint();
  auto client = MakeClient(endpoint, milliseconds(60), 2);
  testing::WorstOver worst{milliseconds(60)};
  for (int i = 0; i < 3; ++i) {
    Result<v1::HealthReply> r = Status::Internal("not run");
    const auto t = TimeCall([&] { r = client.Health(); });
    worst.Add(t);
    ASSERT_FALSE(r.ok());
    EXPECT_EQ(r.status().code(), StatusCode::kUnavailable) << r.status().ToString();
    EXPECT_NE(r.status().message().find(endpoint), std::string::npos);
    EXPECT_NE(r.status().message().find("60 ms"), std::string::npos);
    EXPECT_LE(t.charged(), milliseconds(60) + kSlack) << t.ToString();
    // A call whose threads waited for a CPU may spend the budget before the third attempt.
    if (t.starved < milliseconds(2)) {
      EXPECT_EQ(client.last_call().attempts, 3) << t.ToString();
    }
  }
  worst.Print("Health (3 attempts) with nothing listening");
}

TEST(TraceBankClient, ServerStartedLaterIsReachedByTheNextCall) {
  const std::string endpoint = testing::UnusedEndpoint();
  auto client = MakeClient(endpoint, milliseconds(30), 0);
  EXPECT_EQ(client.Health().status().code(), StatusCode::kUnavailable);
  FakeServer server([](const v1::RequestEnvelope& r, int) { return AnswerAll(r); }, std::nullopt, endpoint);
  auto ok = client.Health(CallOptions{milliseconds(500), 0});
  EXPECT_TRUE(ok.ok()) << ok.status().ToString();
}

TEST(TraceBankClient, ServerThatVanishesMidCallIsUnavailable) {
  auto server = std::make_unique<FakeServer>([](const v1::RequestEnvelope&, int) { return Drop(); });
  auto client = MakeClient(server->endpoint());
  EXPECT_EQ(client.Health(CallOptions{milliseconds(300), 0}).status().code(), StatusCode::kDeadlineExceeded);
  server->Stop();
  server.reset();
  Result<v1::HealthReply> r = Status::Internal("not run");
  const auto t = TimeCall([&] { r = client.Health(CallOptions{milliseconds(50), 0}); });
  EXPECT_EQ(r.status().code(), StatusCode::kUnavailable) << r.status().ToString();
  EXPECT_LE(t.charged(), milliseconds(50) + kSlack) << t.ToString();
}

TEST(TraceBankClient, MalformedReplyIsInternal) {
  FakeServer server([](const v1::RequestEnvelope& r, int) {
    FakeAction a = AnswerAll(r);
    a.replies[0].set_payload("\xff\xff\xff not a proto");
    return a;
  });
  auto client = MakeClient(server.endpoint());
  auto r = client.Health();
  EXPECT_EQ(r.status().code(), StatusCode::kInternal) << r.status().ToString();
}

TEST(TraceBankClient, OptionsAreValidated) {
  ClientOptions o;
  o.endpoint = "";
  EXPECT_EQ(TraceBankClient::Create(o).status().code(), StatusCode::kInvalidArgument);
  o.endpoint = "not-an-endpoint";
  EXPECT_EQ(TraceBankClient::Create(o).status().code(), StatusCode::kInvalidArgument);
  o.endpoint = "tcp://127.0.0.1:1";
  o.deadline = milliseconds(0);
  EXPECT_EQ(TraceBankClient::Create(o).status().code(), StatusCode::kInvalidArgument);
  o.deadline = milliseconds(10);
  o.retries = -1;
  EXPECT_EQ(TraceBankClient::Create(o).status().code(), StatusCode::kInvalidArgument);
  o.retries = 0;
  o.curve = CurveClientKeys{"short", "short", "short"};
  EXPECT_EQ(TraceBankClient::Create(o).status().code(), StatusCode::kInvalidArgument);
  o.curve.reset();
  auto c = TraceBankClient::Create(o);
  ASSERT_TRUE(c.ok());
  EXPECT_EQ(c->Health(CallOptions{milliseconds(-1), std::nullopt}).status().code(),
            StatusCode::kInvalidArgument);
}

// ---- CurveZMQ ---------------------------------------------------------------------------

struct KeyPair {
  std::string pub, sec;
};

KeyPair NewKeyPair() {
  char pub[41] = {}, sec[41] = {};
  EXPECT_EQ(zmq_curve_keypair(pub, sec), 0);
  return {pub, sec};
}

using ::traceflow::testing::TempDir;

TEST(TraceBankClient, CurveKeysLoadFromBareAndZcertFiles) {
  const KeyPair server = NewKeyPair(), client = NewKeyPair();
  TempDir dir;
  const std::string server_pub = dir.Write("server.key", server.pub + "\n");
  const std::string client_cert = dir.Write("client.key_secret",
                                            "#   ****  Generated by zmq  ****\n"
                                            "metadata\n"
                                            "curve\n"
                                            "    public-key = \"" +
                                                client.pub +
                                                "\"\n"
                                                "    secret-key = \"" +
                                                client.sec + "\"\n");
  auto keys = LoadCurveClientKeys(server_pub, client_cert);
  ASSERT_TRUE(keys.ok()) << keys.status().ToString();
  EXPECT_EQ(keys->server_public_key, server.pub);
  EXPECT_EQ(keys->client_secret_key, client.sec);
  EXPECT_EQ(keys->client_public_key, client.pub) << "derived from the secret key";
  auto with_pub = LoadCurveClientKeys(server_pub, client_cert, client_cert);
  ASSERT_TRUE(with_pub.ok());
  EXPECT_EQ(with_pub->client_public_key, client.pub);

  EXPECT_EQ(ReadZ85Key(dir.Write("bad.key", "this-is-not-z85"), "public-key").status().code(),
            StatusCode::kNotFound);
  EXPECT_EQ(ReadZ85Key(dir.Write("bad2.key", std::string(40, '~') + "\n"), "public-key").status().code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(ReadZ85Key("/nonexistent/key", "public-key").status().code(), StatusCode::kNotFound);
}

TEST(TraceBankClient, CurveClientTalksToACurveServer) {
  const KeyPair server_keys = NewKeyPair(), client_keys = NewKeyPair();
  FakeServer server([](const v1::RequestEnvelope& r, int) { return AnswerAll(r); },
                    testing::FakeCurve{server_keys.pub, server_keys.sec, {client_keys.pub}});
  ClientOptions o;
  o.endpoint = server.endpoint();
  o.deadline = milliseconds(1000);
  o.curve = CurveClientKeys{server_keys.pub, client_keys.pub, client_keys.sec};
  auto client = TraceBankClient::Create(o);
  ASSERT_TRUE(client.ok());
  auto r = client->Health();
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_EQ(r->status(), "SERVING");
}

TEST(TraceBankClient, RejectedCurveClientIsUnauthenticatedWithoutWaitingForTheDeadline) {
  const KeyPair server_keys = NewKeyPair(), allowed = NewKeyPair(), intruder = NewKeyPair();
  FakeServer server([](const v1::RequestEnvelope& r, int) { return AnswerAll(r); },
                    testing::FakeCurve{server_keys.pub, server_keys.sec, {allowed.pub}});
  ClientOptions o;
  o.endpoint = server.endpoint();
  o.deadline = milliseconds(2000);
  o.curve = CurveClientKeys{server_keys.pub, intruder.pub, intruder.sec};
  auto client = TraceBankClient::Create(o);
  ASSERT_TRUE(client.ok());
  const auto t0 = TestClock::now();
  auto r = client->Health();
  EXPECT_EQ(r.status().code(), StatusCode::kUnauthenticated) << r.status().ToString();
  EXPECT_LT(Since(t0), milliseconds(1000));
  EXPECT_GE(server.zap_rejections(), 1);
  EXPECT_EQ(server.requests().size(), 0u);
}

TEST(TraceBankClient, WrongServerKeyFailsWithinTheDeadline) {
  const KeyPair server_keys = NewKeyPair(), other = NewKeyPair(), client_keys = NewKeyPair();
  FakeServer server([](const v1::RequestEnvelope& r, int) { return AnswerAll(r); },
                    testing::FakeCurve{server_keys.pub, server_keys.sec, {}});
  ClientOptions o;
  o.endpoint = server.endpoint();
  o.deadline = milliseconds(80);
  o.retries = 0;
  o.curve = CurveClientKeys{other.pub, client_keys.pub, client_keys.sec};
  auto client = TraceBankClient::Create(o);
  ASSERT_TRUE(client.ok());
  Result<v1::HealthReply> r = Status::Internal("not run");
  const auto t = TimeCall([&] { r = client->Health(); });
  EXPECT_FALSE(r.ok());
  // The server is up and drops the connection during the handshake: not UNAVAILABLE (which
  // a caller would retry forever) but UNAUTHENTICATED, naming the key to check.
  EXPECT_EQ(r.status().code(), StatusCode::kUnauthenticated) << r.status().ToString();
  EXPECT_NE(r.status().message().find("server's public key"), std::string::npos) << r.status().ToString();
  EXPECT_LE(t.charged(), milliseconds(80) + kSlack) << t.ToString();
  EXPECT_EQ(server.requests().size(), 0u);
}

}  // namespace
}  // namespace traceflow::client
