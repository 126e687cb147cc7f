// PolicyService request handling without sockets (SPEC §11): metadata, openpi requests
// without traceflow/* keys, episodes by traceflow/episode, n_exec and executed actions,
// guidance on/off, end_episode, and the refusals. The bank is absent (a closed loopback
// port): every query runs unguided with reason "unavailable", which is what lets these
// checks see the base policy's chunk exactly. The recording path against a real bank is in
// tests/integration/policy_server_test.cc.
#include "guidance/serving/policy_service.h"

#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "guidance/serving/policy_server.h"

namespace traceflow::serving {
namespace {

using openpi::Finite;
using openpi::Value;

constexpr int kH = 4, kD = 3, kDr = 2;
const std::vector<float> kMean = {1.0f, -1.0f};
const std::vector<float> kStd = {2.0f, 0.5f};

// A policy whose flow lands exactly on a known chunk: row r, robot column c is
// state[c] + 0.1 r (robot units); the padded column is 0 (normalized). The exact velocity
// toward one point x* is v = (A_t − x*) / t, which Euler integrates without error.
class PointPolicy final : public ServedPolicy {
 public:
  PointPolicy() {
    info_.name = "point";
    info_.shape = {kH, kD, kDr};
    info_.normalization = guidance::NormalizationKind::kZScore;
    info_.norm_stats.mean = kMean;
    info_.norm_stats.std = kStd;
    info_.replan_interval = 2;
    info_.default_task = "reach";
    info_.metadata.Set("camera", Value::String("none"));
  }
  const PolicyInfo& info() const override { return info_; }
  Result<PreparedQuery> Prepare(const Value& obs, const EpisodeContext& ctx) override {
    contexts.push_back(ctx);
    const Value* s = obs.Find("state");
    if (s == nullptr) return Status::InvalidArgument("observation key \"state\" is missing");
    TF_ASSIGN_OR_RETURN(const std::vector<float> state, openpi::ToFloatVector(*s, Finite::kRequire, "state", kDr));
    std::vector<float> target(static_cast<std::size_t>(kH * kD), 0.0f);
    for (int r = 0; r < kH; ++r) {
      for (int c = 0; c < kDr; ++c) {
        const float robot = state[static_cast<std::size_t>(c)] + 0.1f * static_cast<float>(r);
        target[static_cast<std::size_t>(r * kD + c)] = (robot - kMean[static_cast<std::size_t>(c)]) / (kStd[static_cast<std::size_t>(c)] + 1e-6f);
      }
    }
    PreparedQuery q;
    q.head_input = {state[0], state[1], 1.0f};
    q.velocity = [target](const float* a, float t, float* v) {
      for (std::size_t i = 0; i < target.size(); ++i) v[i] = (a[i] - target[i]) / t;
      return Status::Ok();
    };
    return q;
  }
  std::vector<EpisodeContext> contexts;

 private:
  PolicyInfo info_;
};

// A loopback port nothing listens on (bound, then closed).
int ClosedPort() {
  const int fd = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  addr.sin_port = 0;
  socklen_t len = sizeof(addr);
  EXPECT_EQ(bind(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
  EXPECT_EQ(getsockname(fd, reinterpret_cast<sockaddr*>(&addr), &len), 0);
  close(fd);
  return ntohs(addr.sin_port);
}

// A loopback port that accepts TCP connections and never answers (listening, never
// accepting): a bank that hangs. Every bank call waits its whole deadline.
class SilentPort {
 public:
  SilentPort() {
    fd_ = socket(AF_INET, SOCK_STREAM, 0);
    sockaddr_in addr{};
    addr.sin_family = AF_INET;
    addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    socklen_t len = sizeof(addr);
    EXPECT_EQ(bind(fd_, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)), 0);
    EXPECT_EQ(listen(fd_, 16), 0);
    EXPECT_EQ(getsockname(fd_, reinterpret_cast<sockaddr*>(&addr), &len), 0);
    port_ = ntohs(addr.sin_port);
  }
  ~SilentPort() { close(fd_); }
  SilentPort(const SilentPort&) = delete;
  SilentPort& operator=(const SilentPort&) = delete;
  std::string endpoint() const { return "tcp://127.0.0.1:" + std::to_string(port_); }

 private:
  int fd_ = -1;
  int port_ = 0;
};

PolicyServiceOptions Options() {
  PolicyServiceOptions o;
  o.sidecar.client.endpoint = "tcp://127.0.0.1:" + std::to_string(ClosedPort());
  o.sidecar.bank = "demo";
  o.sidecar.deadline = std::chrono::milliseconds(5);
  o.sidecar.session_deadline = std::chrono::milliseconds(5);
  o.max_connections = 2;
  return o;
}

struct Fixture {
  PointPolicy* policy = nullptr;
  std::unique_ptr<PolicyService> service;
  std::unique_ptr<PolicyService::Connection> conn;
};

Fixture Make(PolicyServiceOptions options = Options()) {
  Fixture f;
  auto policy = std::make_unique<PointPolicy>();
  f.policy = policy.get();
  Result<std::unique_ptr<PolicyService>> s = PolicyService::Create(std::move(options), std::move(policy));
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  if (!s.ok()) return f;
  f.service = std::move(s).value();
  Result<std::unique_ptr<PolicyService::Connection>> c = f.service->Open();
  EXPECT_TRUE(c.ok());
  f.conn = std::move(c).value();
  return f;
}

Value Obs(float x, float y) {
  const float s[] = {x, y};
  Value v = Value::Map();
  v.Set("state", Value::Array(openpi::NdArray::Float32({2}, s)));
  v.Set("prompt", Value::String("reach the cup"));
  return v;
}

Value Rows(int n, float base) {
  std::vector<float> rows(static_cast<std::size_t>(n * kDr));
  for (std::size_t i = 0; i < rows.size(); ++i) rows[i] = base + static_cast<float>(i);
  return Value::Array(openpi::NdArray::Float32({n, kDr}, rows.data()));
}

const Value& Tf(const Value& reply) {
  static const Value kNil;
  const Value* tf = reply.Find("traceflow");
  return tf != nullptr ? *tf : kNil;
}

TEST(PolicyService, MetadataCarriesTheTraceflowMap) {
  Fixture f = Make();
  ASSERT_NE(f.service, nullptr);
  Result<Value> md = openpi::DecodeValue(f.service->encoded_metadata());
  ASSERT_TRUE(md.ok());
  EXPECT_EQ(md->Find("camera")->as_string(), "none");  // the policy's own metadata
  EXPECT_EQ(md->Find("policy")->as_string(), "point");
  const Value* tf = md->Find("traceflow");
  ASSERT_NE(tf, nullptr);
  EXPECT_EQ(tf->Find("version")->as_int(), 1);
  EXPECT_EQ(tf->Find("bank")->as_string(), "demo");
  EXPECT_EQ(tf->Find("action_horizon")->as_int(), kH);
  EXPECT_EQ(tf->Find("action_dim")->as_int(), kDr);
  EXPECT_EQ(tf->Find("replan_interval")->as_int(), 2);
  const Value* g = tf->Find("guidance");
  ASSERT_NE(g, nullptr);
  EXPECT_EQ(g->Find("k_pos")->as_int(), 16);
  EXPECT_EQ(g->Find("mode")->as_string(), "bounded");
  EXPECT_NEAR(g->Find("lambda_max")->as_float(), 0.2, 1e-6);
  // SPEC §11: float fields stay msgpack floats when whole (temperature 10, lambda 0.2).
  EXPECT_EQ(g->Find("temperature")->kind(), Value::Kind::kFloat);
  EXPECT_EQ(g->Find("temperature")->as_float(), 10.0);
}

// The reply's float fields are msgpack floats on the wire even when whole (retrieval_ms
// of an absent bank is often 0), read back from the raw reply bytes.
TEST(PolicyService, ReplyFloatsAreMsgpackFloats) {
  Fixture f = Make();
  ASSERT_NE(f.service, nullptr);
  Result<std::string> frame = f.service->HandleFrame(*f.conn, openpi::EncodeValue(Obs(0, 0)));
  ASSERT_TRUE(frame.ok()) << frame.status().ToString();
  Result<Value> r = openpi::DecodeValue(*frame);
  ASSERT_TRUE(r.ok());
  EXPECT_EQ(Tf(*r).Find("retrieval_ms")->kind(), Value::Kind::kFloat);
  EXPECT_EQ(r->Find("policy_timing")->Find("infer_ms")->kind(), Value::Kind::kFloat);
  // And a whole 0.0 written by the codec is the 9-byte float64, not the int 0.
  Value m = Value::Map();
  m.Set("progress", Value::Float(0.0));
  const std::string bytes = openpi::EncodeValue(m);
  ASSERT_GE(bytes.size(), 9u);
  EXPECT_EQ(static_cast<unsigned char>(bytes[bytes.size() - 9]), 0xcbu);
}

// Validate, then act: a request that fails (here: the observation the policy refuses)
// neither ends the open episode nor begins the one it names; a connection whose first
// request fails has begun no episode.
TEST(PolicyService, AFailingRequestLeavesTheEpisodeAlone) {
  Fixture f = Make();
  ASSERT_NE(f.service, nullptr);
  Value bad_first = Value::Map();
  bad_first.Set("traceflow/episode", Value::String("e0")).Set("nostate", Value::Int(1));
  EXPECT_EQ(f.service->Handle(*f.conn, bad_first).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(f.service->episodes_begun(), 0u);  // no 0-step episode for a failed first request
  Value q = Obs(0, 0);
  q.Set("traceflow/episode", Value::String("e1"));
  ASSERT_TRUE(f.service->Handle(*f.conn, q).ok());
  EXPECT_EQ(f.service->episodes_begun(), 1u);
  Value next_bad = Obs(std::nanf(""), 0);
  next_bad.Set("traceflow/episode", Value::String("e2"));
  EXPECT_EQ(f.service->Handle(*f.conn, next_bad).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(f.service->episodes_begun(), 1u);  // e1 is still the open episode
  Value more = Obs(0, 0);
  more.Set("traceflow/episode", Value::String("e1")).Set("traceflow/n_exec", Value::Int(2));
  Result<Value> r = f.service->Handle(*f.conn, more);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_EQ(Tf(*r).Find("query")->as_int(), 1);
  // A bad task type in a new episode's first request changes nothing either.
  Value bad_task = Obs(0, 0);
  bad_task.Set("traceflow/episode", Value::String("e3")).Set("traceflow/task", Value::Int(4));
  EXPECT_EQ(f.service->Handle(*f.conn, bad_task).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(f.service->episodes_begun(), 1u);
}

TEST(PolicyService, PlainOpenpiRequestsAreOneEpisode) {
  Fixture f = Make();
  ASSERT_NE(f.service, nullptr);
  for (int q = 0; q < 3; ++q) {
    Result<Value> r = f.service->Handle(*f.conn, Obs(0.5f, -0.25f));
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    Result<openpi::FloatMatrix> a = openpi::ToFloatMatrix(*r->Find("actions"), Finite::kRequire, "actions", kH, kDr);
    ASSERT_TRUE(a.ok()) << a.status().ToString();
    for (int row = 0; row < kH; ++row) {
      EXPECT_NEAR(a->data[static_cast<std::size_t>(row * kDr)], 0.5f + 0.1f * static_cast<float>(row), 1e-4);
      EXPECT_NEAR(a->data[static_cast<std::size_t>(row * kDr + 1)], -0.25f + 0.1f * static_cast<float>(row), 1e-4);
    }
    const Value& tf = Tf(*r);
    EXPECT_FALSE(tf.Find("guided")->as_bool());
    EXPECT_EQ(tf.Find("reason")->as_string(), "unavailable");
    EXPECT_TRUE(tf.Find("progress")->is_nil());
    EXPECT_EQ(tf.Find("success_windows")->as_int(), 0);
    EXPECT_EQ(tf.Find("n_exec")->as_int(), q == 0 ? 0 : 2);  // the replan interval after the first
    EXPECT_EQ(tf.Find("query")->as_int(), q);
    EXPECT_GE(r->Find("policy_timing")->Find("infer_ms")->as_float(), 0.0);
    EXPECT_GE(r->Find("server_timing")->Find("infer_ms")->as_float(), 0.0);
    EXPECT_EQ(r->Find("server_timing")->Find("prev_total_ms") != nullptr, q > 0);
  }
  EXPECT_EQ(f.service->episodes_begun(), 1u);
  ASSERT_EQ(f.policy->contexts.size(), 3u);
  EXPECT_EQ(f.policy->contexts[2].task, "reach the cup");  // the prompt names the task
  EXPECT_EQ(f.policy->contexts[2].query_index, 2);
}

TEST(PolicyService, EpisodesFollowTheEpisodeKey) {
  Fixture f = Make();
  ASSERT_NE(f.service, nullptr);
  Value q0 = Obs(0, 0);
  q0.Set("traceflow/episode", Value::String("ep-1")).Set("traceflow/task", Value::String("stack")).Set("traceflow/n_exec", Value::Int(0));
  ASSERT_TRUE(f.service->Handle(*f.conn, q0).ok());
  Value q1 = Obs(0, 0);
  q1.Set("traceflow/episode", Value::String("ep-1")).Set("traceflow/n_exec", Value::Int(3)).Set("traceflow/executed_actions", Rows(3, 0.0f));
  Result<Value> r1 = f.service->Handle(*f.conn, q1);
  ASSERT_TRUE(r1.ok()) << r1.status().ToString();
  EXPECT_EQ(Tf(*r1).Find("n_exec")->as_int(), 3);
  EXPECT_EQ(f.service->episodes_begun(), 1u);
  EXPECT_EQ(f.policy->contexts.back().task, "stack");  // traceflow/task beats the prompt
  // A new key starts a new episode (its first query must send n_exec 0).
  Value bad = Obs(0, 0);
  bad.Set("traceflow/episode", Value::String("ep-2")).Set("traceflow/n_exec", Value::Int(2));
  Result<Value> rb = f.service->Handle(*f.conn, bad);
  EXPECT_EQ(rb.status().code(), StatusCode::kFailedPrecondition) << rb.status().ToString();
  Value q2 = Obs(0, 0);
  q2.Set("traceflow/episode", Value::Int(2));  // an int key is accepted as its decimal string
  Result<Value> r2 = f.service->Handle(*f.conn, q2);
  ASSERT_TRUE(r2.ok()) << r2.status().ToString();
  EXPECT_EQ(Tf(*r2).Find("query")->as_int(), 0);
  EXPECT_EQ(f.policy->contexts.back().episode, "2");
  EXPECT_EQ(f.service->episodes_begun(), 2u);
  // executed_actions alone gives n_exec.
  Value q3 = Obs(0, 0);
  q3.Set("traceflow/episode", Value::Int(2)).Set("traceflow/executed_actions", Rows(1, 0.0f));
  Result<Value> r3 = f.service->Handle(*f.conn, q3);
  ASSERT_TRUE(r3.ok()) << r3.status().ToString();
  EXPECT_EQ(Tf(*r3).Find("n_exec")->as_int(), 1);
}

// Issue 25: with a bank that hangs, the first query of an episode opened the session
// eagerly (BeginEpisode) and waited the session deadline, and a query that began the next
// episode flushed and closed the open one within the session deadline too. Both now stay
// inside the query's deadline: 20 ms here against a 2 s session deadline.
TEST(PolicyService, AHangingBankCostsAQueryItsDeadlineNotTheSessionDeadline) {
  SilentPort silent;
  PolicyServiceOptions o = Options();
  o.sidecar.client.endpoint = silent.endpoint();
  o.sidecar.deadline = std::chrono::milliseconds(20);
  o.sidecar.session_deadline = std::chrono::milliseconds(2000);
  o.sidecar.client.deadline = o.sidecar.session_deadline;
  Fixture f = Make(o);
  ASSERT_NE(f.service, nullptr);
  struct Step {
    const char* episode;
    int n_exec;
  };
  for (const Step& step : {Step{"a", 0}, Step{"a", 2}, Step{"b", 0}, Step{"b", 2}}) {
    Value q = Obs(0, 0);
    q.Set("traceflow/episode", Value::String(step.episode)).Set("traceflow/n_exec", Value::Int(step.n_exec));
    if (step.n_exec > 0) q.Set("traceflow/executed_actions", Rows(step.n_exec, 0.0f));
    const auto start = std::chrono::steady_clock::now();
    Result<Value> r = f.service->Handle(*f.conn, q);
    const auto took = std::chrono::steady_clock::now() - start;
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    EXPECT_FALSE(Tf(*r).Find("guided")->as_bool());
    // Two bank waits at most (the ended episode's flush, the new session's open), each
    // bounded by the 20 ms deadline; the margin is for a loaded machine, far below 2 s.
    EXPECT_LT(took, std::chrono::milliseconds(1000)) << step.episode << " n_exec " << step.n_exec;
  }
  EXPECT_EQ(f.service->episodes_begun(), 2u);
}

TEST(PolicyService, RefusesMalformedTraceflowKeys) {
  Fixture f = Make();
  ASSERT_NE(f.service, nullptr);
  ASSERT_TRUE(f.service->Handle(*f.conn, Obs(0, 0)).ok());
  const auto expect_code = [&](Value req, StatusCode code, const std::string& needle) {
    Result<Value> r = f.service->Handle(*f.conn, std::move(req));
    ASSERT_FALSE(r.ok());
    EXPECT_EQ(r.status().code(), code) << r.status().ToString();
    EXPECT_NE(r.status().message().find(needle), std::string::npos) << r.status().message();
  };
  Value typo = Obs(0, 0);
  typo.Set("traceflow/nexec", Value::Int(1));
  expect_code(typo, StatusCode::kInvalidArgument, "traceflow/nexec");
  Value big = Obs(0, 0);
  big.Set("traceflow/n_exec", Value::Int(kH + 1));
  expect_code(big, StatusCode::kInvalidArgument, "traceflow/n_exec");
  Value negative = Obs(0, 0);
  negative.Set("traceflow/n_exec", Value::Int(-1));
  expect_code(negative, StatusCode::kInvalidArgument, "traceflow/n_exec");
  Value mismatch = Obs(0, 0);
  mismatch.Set("traceflow/n_exec", Value::Int(2)).Set("traceflow/executed_actions", Rows(3, 0.0f));
  expect_code(mismatch, StatusCode::kInvalidArgument, "traceflow/executed_actions");
  Value wrong_cols = Obs(0, 0);
  const float three[] = {1, 2, 3};
  wrong_cols.Set("traceflow/executed_actions", Value::Array(openpi::NdArray::Float32({1, 3}, three)));
  expect_code(wrong_cols, StatusCode::kInvalidArgument, "traceflow/executed_actions");
  Value nan_rows = Obs(0, 0);
  const float nan2[] = {1.0f, std::nanf("")};
  nan_rows.Set("traceflow/executed_actions", Value::Array(openpi::NdArray::Float32({1, 2}, nan2)));
  expect_code(nan_rows, StatusCode::kInvalidArgument, "non-finite");
  Value guidance = Obs(0, 0);
  guidance.Set("traceflow/guidance", Value::String("maybe"));
  expect_code(guidance, StatusCode::kInvalidArgument, "traceflow/guidance");
  Value nan_obs = Obs(std::nanf(""), 0);
  expect_code(nan_obs, StatusCode::kInvalidArgument, "state");
  expect_code(Value::List({}), StatusCode::kInvalidArgument, "map");
  Result<std::string> garbage = f.service->HandleFrame(*f.conn, "\xc1");
  EXPECT_EQ(garbage.status().code(), StatusCode::kInvalidArgument);
}

TEST(PolicyService, GuidanceOffIsPerEpisode) {
  Fixture f = Make();
  ASSERT_NE(f.service, nullptr);
  Value off = Obs(0, 0);
  off.Set("traceflow/episode", Value::String("b")).Set("traceflow/guidance", Value::String("off"));
  Result<Value> r = f.service->Handle(*f.conn, off);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_EQ(Tf(*r).Find("reason")->as_string(), "disabled");  // no retrieval asked for
  Value flip = Obs(0, 0);
  flip.Set("traceflow/episode", Value::String("b")).Set("traceflow/guidance", Value::String("on"));
  EXPECT_EQ(f.service->Handle(*f.conn, flip).status().code(), StatusCode::kFailedPrecondition);
  Value on = Obs(0, 0);
  on.Set("traceflow/episode", Value::String("c")).Set("traceflow/guidance", Value::String("on"));
  Result<Value> r2 = f.service->Handle(*f.conn, on);
  ASSERT_TRUE(r2.ok());
  EXPECT_EQ(Tf(*r2).Find("reason")->as_string(), "unavailable");  // asked the (absent) bank
}

TEST(PolicyService, EndEpisodeControl) {
  Fixture f = Make();
  ASSERT_NE(f.service, nullptr);
  Value end = Value::Map();
  end.Set("traceflow/control", Value::String("end_episode"));
  Result<Value> none = f.service->Handle(*f.conn, end);
  ASSERT_TRUE(none.ok()) << none.status().ToString();
  EXPECT_FALSE(Tf(*none).Find("ended")->as_bool());
  EXPECT_EQ(none->Find("actions"), nullptr);

  Value q = Obs(0, 0);
  q.Set("traceflow/episode", Value::String("e1"));
  ASSERT_TRUE(f.service->Handle(*f.conn, q).ok());
  Value wrong = end;
  wrong.Set("traceflow/episode", Value::String("e0"));
  EXPECT_EQ(f.service->Handle(*f.conn, wrong).status().code(), StatusCode::kInvalidArgument);
  Value with_obs = Obs(0, 0);
  with_obs.Set("traceflow/control", Value::String("end_episode"));
  EXPECT_EQ(f.service->Handle(*f.conn, with_obs).status().code(), StatusCode::kInvalidArgument);
  Value unknown = Value::Map();
  unknown.Set("traceflow/control", Value::String("reset"));
  EXPECT_EQ(f.service->Handle(*f.conn, unknown).status().code(), StatusCode::kInvalidArgument);

  Value ok = end;
  ok.Set("traceflow/episode", Value::String("e1")).Set("traceflow/n_exec", Value::Int(2)).Set("traceflow/executed_actions", Rows(2, 1.0f));
  Result<Value> r = f.service->Handle(*f.conn, ok);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_TRUE(Tf(*r).Find("ended")->as_bool());
  EXPECT_EQ(r->Find("actions"), nullptr);
  // The next plain query starts a new episode.
  ASSERT_TRUE(f.service->Handle(*f.conn, Obs(0, 0)).ok());
  EXPECT_EQ(f.service->episodes_begun(), 2u);
}

TEST(PolicyService, ValidatesOptionsAndLimitsConnections) {
  PolicyServiceOptions shape = Options();
  shape.sidecar.shape = {kH, kD, 1};
  EXPECT_EQ(PolicyService::Create(shape, std::make_unique<PointPolicy>()).status().code(), StatusCode::kInvalidArgument);
  PolicyServiceOptions norm = Options();
  norm.sidecar.normalization = guidance::NormalizationKind::kQuantile;
  EXPECT_EQ(PolicyService::Create(norm, std::make_unique<PointPolicy>()).status().code(), StatusCode::kInvalidArgument);
  // Its requests carry no robot state for a delta action map (docs/sidecar.md, "Action transforms").
  PolicyServiceOptions delta = Options();
  delta.sidecar.action_transforms.delta_mask = {true};
  const Status refused = PolicyService::Create(delta, std::make_unique<PointPolicy>()).status();
  EXPECT_EQ(refused.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(refused.message().find("action_transforms"), std::string::npos) << refused.message();
  PolicyServiceOptions replan = Options();
  replan.replan_interval = kH + 1;
  EXPECT_FALSE(PolicyService::Create(replan, std::make_unique<PointPolicy>()).ok());
  EXPECT_FALSE(PolicyService::Create(Options(), nullptr).ok());

  Fixture f = Make();  // max_connections 2; f holds one
  ASSERT_NE(f.service, nullptr);
  Result<std::unique_ptr<PolicyService::Connection>> second = f.service->Open();
  ASSERT_TRUE(second.ok());
  EXPECT_EQ(f.service->Open().status().code(), StatusCode::kResourceExhausted);
  f.service->Close(std::move(second).value());
  EXPECT_TRUE(f.service->Open().ok());
}

// The transport's HTTP side: GET /healthz answers 200, other paths 404 (a raw socket).
std::string HttpGet(int port, const std::string& path) {
  const int fd = socket(AF_INET, SOCK_STREAM, 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  addr.sin_port = htons(static_cast<std::uint16_t>(port));
  timeval tv{2, 0};
  setsockopt(fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof(tv));
  if (connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof(addr)) != 0) {
    close(fd);
    return "";
  }
  const std::string req = "GET " + path + " HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n";
  (void)!write(fd, req.data(), req.size());
  std::string out;
  char buf[512];
  ssize_t n = 0;
  while ((n = read(fd, buf, sizeof(buf))) > 0) out.append(buf, static_cast<std::size_t>(n));
  close(fd);
  return out;
}

TEST(PolicyServer, HealthzOnAFreePortAndStop) {
  Result<std::unique_ptr<PolicyService>> s = PolicyService::Create(Options(), std::make_unique<PointPolicy>());
  ASSERT_TRUE(s.ok());
  PolicyServerOptions o;
  o.port = 0;
  Result<std::unique_ptr<PolicyServer>> server = PolicyServer::Create(o, std::move(s).value());
  ASSERT_TRUE(server.ok()) << server.status().ToString();
  const int port = (*server)->port();
  EXPECT_GT(port, 0);
  Status run_status = Status::Internal("not run");
  std::thread loop([&] { run_status = (*server)->Run(); });
  const std::string health = HttpGet(port, "/healthz");
  const std::string other = HttpGet(port, "/");
  (*server)->Stop();
  loop.join();
  EXPECT_TRUE(run_status.ok()) << run_status.ToString();
  EXPECT_EQ(health.rfind("HTTP/1.1 200", 0), 0u) << health;
  EXPECT_NE(health.find("OK"), std::string::npos);
  EXPECT_EQ(other.rfind("HTTP/1.1 404", 0), 0u) << other;
}

TEST(PolicyServer, RefusesABadAddress) {
  Result<std::unique_ptr<PolicyService>> s = PolicyService::Create(Options(), std::make_unique<PointPolicy>());
  ASSERT_TRUE(s.ok());
  PolicyServerOptions o;
  o.host = "not-an-ip";
  o.port = 0;
  EXPECT_EQ(PolicyServer::Create(o, std::move(s).value()).status().code(), StatusCode::kUnavailable);
}

}  // namespace
}  // namespace traceflow::serving
