// Tests of the Sidecar against the in-test FakeServer and an analytic velocity field:
// guided when the bank answers (the chunk moves toward the success windows, which arrive
// normalized and padded), unguided within deadline + 5 ms when the bank sleeps, is absent
// or answers with an error, misses counted by reason; sessions, n_exec, the config file.
#include "guidance/sidecar/sidecar.h"

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <random>
#include <set>

#include <gtest/gtest.h>
#include <unistd.h>

#include "proto/tensor_codec.h"
#include "tests/client/fake_server.h"
#include "tests/client/timing.h"
#include "tests/sidecar/sidecar_test_util.h"
#include "tests/support/temp_dir.h"

namespace traceflow::sidecar {
namespace {

using std::chrono::milliseconds;
using testing::Answer;
using testing::Delayed;
using testing::Drop;
using testing::ErrorReply;
using testing::FakeAction;
using testing::FakeServer;
using sidecar_test::kShape;  // H, d, d_robot: 4 padded columns
using sidecar_test::MakeSidecar;
using sidecar_test::Noise;
using sidecar_test::RawWindow;
using sidecar_test::WindowsReply;

constexpr milliseconds kDeadline{20};  // SPEC §10's default: the timing tests use it
constexpr milliseconds kRelaxed{500};  // tests of behaviour, not timing: no load can make them miss
constexpr std::chrono::microseconds kSlack = testing::kDeadlineOvershoot;  // the documented bound (charged time)

// Robot-unit statistics: quantile over [-2, 2] maps x to about x/2.
guidance::NormStats Stats() {
  guidance::NormStats s;
  s.q01 = {-2.0f, -2.0f, -2.0f, -2.0f};
  s.q99 = {2.0f, 2.0f, 2.0f, 2.0f};
  s.mean = {0.0f, 0.0f, 0.0f, 0.0f};
  s.std = {1.0f, 1.0f, 1.0f, 1.0f};
  return s;
}

// The default bank: a session, then two success windows at 1.2 (robot units, ≈ 0.6
// normalized) and one failure window at −1.2.
FakeAction GoodBank(const v1::RequestEnvelope& req) {
  if (req.method().ends_with("/OpenSession")) {
    v1::OpenSessionReply r;
    r.set_session_id(42);
    r.set_as_of_round(2);  // the round of WindowsReply
    return Answer(req, r);
  }
  if (req.method().ends_with("/CloseSession")) return Answer(req, v1::CloseSessionReply());
  if (req.method().ends_with("/Retrieve")) {
    return Answer(req, WindowsReply({RawWindow(1.2f), RawWindow(1.1f)}, {0.9f, 0.8f}, {RawWindow(-1.2f)}));
  }
  return ErrorReply(req, v1::UNIMPLEMENTED, "fake: no such method");
}

SidecarConfig Config(const std::string& endpoint, milliseconds deadline = kRelaxed) {
  SidecarConfig c;
  c.client.endpoint = endpoint;
  c.bank = "bank";
  c.task = "pick";
  c.deadline = deadline;
  c.record = false;  // recording: sidecar_recording_test, sidecar_reply_checks_test
  c.shape = kShape;
  c.normalization = guidance::NormalizationKind::kQuantile;
  c.norm_stats = Stats();
  return c;
}

// The exact flow-matching velocity of a point mass at `target` (normalized coordinates):
// v = (A_t − target)/t; Euler lands exactly on the target when unguided.
guidance::VelocityFn PointMass(const std::vector<float>& target) {
  return [target](const float* a, float t, float* v) {
    for (std::size_t i = 0; i < target.size(); ++i) v[i] = (a[i] - target[i]) / t;
    return Status::Ok();
  };
}

// The exact velocity of an equal mixture of point masses m_k for the same path:
// v = (A_t − E[A_0 | A_t]) / t, posterior weights ∝ exp(−‖A_t − (1−t) m_k‖² / 2t²). Its end
// point depends on the whole trajectory, so early guidance can move it between the modes.
guidance::VelocityFn Mixture(std::vector<std::vector<float>> modes) {
  return [modes](const float* a, float t, float* v) {
    const std::size_t n = modes[0].size();
    std::vector<double> logit(modes.size());
    double top = -INFINITY;
    for (std::size_t k = 0; k < modes.size(); ++k) {
      double sq = 0.0;
      for (std::size_t i = 0; i < n; ++i) {
        const double e = a[i] - (1.0 - t) * modes[k][i];
        sq += e * e;
      }
      logit[k] = -sq / (2.0 * t * t);
      top = std::max(top, logit[k]);
    }
    double z = 0.0;
    for (double& l : logit) z += (l = std::exp(l - top));
    for (std::size_t i = 0; i < n; ++i) {
      double mean = 0.0;
      for (std::size_t k = 0; k < modes.size(); ++k) mean += logit[k] / z * modes[k][i];
      v[i] = static_cast<float>((a[i] - mean) / t);
    }
    return Status::Ok();
  };
}

// A chunk with `value` on the active block and 0 on the padded columns.
std::vector<float> ActiveConstant(float value) {
  std::vector<float> c(kShape.size(), 0.0f);
  for (int h = 0; h < kShape.horizon; ++h) {
    for (int j = 0; j < kShape.robot_dim; ++j) c[h * kShape.dim + j] = value;
  }
  return c;
}

// Frobenius distance over the active block between a chunk and a constant `value`.
double ActiveDistanceTo(const std::vector<float>& chunk, float value) {
  double s = 0.0;
  for (int h = 0; h < kShape.horizon; ++h) {
    for (int j = 0; j < kShape.robot_dim; ++j) {
      const double e = chunk[h * kShape.dim + j] - value;
      s += e * e;
    }
  }
  return std::sqrt(s);
}

const std::vector<float> kToken = {0.6f, 0.8f, 0.0f};

QueryInput TokenInput(int n_exec) {
  QueryInput in;
  in.token = kToken.data();
  in.token_size = kToken.size();
  in.n_exec = n_exec;
  return in;
}

TEST(Sidecar, GuidedWhenTheBankAnswersMovesTheChunkTowardTheSuccesses) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return GoodBank(r); });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  EXPECT_EQ(sidecar.session_id(), 42u);

  // A two-mode base policy: one mode near the successes (≈ +0.6 normalized, 1.2 robot
  // units), one near the failures (≈ −0.6).
  const guidance::VelocityFn base = Mixture({ActiveConstant(0.5f), ActiveConstant(-0.5f)});
  std::vector<float> guided(kShape.size()), plain(kShape.size());
  QueryDiagnostics diag;
  const std::vector<float> noise = Noise(3);
  ASSERT_TRUE(sidecar.Query(TokenInput(5), base, noise.data(), guided.data(), &diag).ok());
  ASSERT_TRUE(diag.guided) << UnguidedReasonName(diag.reason) << " " << diag.retrieval_status.ToString();
  EXPECT_EQ(diag.success_count, 2);
  EXPECT_EQ(diag.failure_count, 1);
  EXPECT_EQ(diag.round, 2);
  ASSERT_TRUE(diag.progress_estimate.has_value());
  EXPECT_FLOAT_EQ(*diag.progress_estimate, 0.4f);
  EXPECT_EQ(diag.server_compute_us, 123u);
  EXPECT_EQ(diag.token, (std::vector<float>{1.0f, 0.0f, 0.0f}));
  EXPECT_EQ(diag.steps.size(), 10u);
  EXPECT_GT(diag.steps[0].g_norm, 0.0f);
  EXPECT_EQ(diag.steps[9].g_norm, 0.0f) << "t = 0.1 <= t_cut: unguided";
  EXPECT_GT(diag.retrieval_latency.count(), 0);
  EXPECT_LE(diag.retrieval_latency, kRelaxed);

  // Over many noise draws, the guided chunks end nearer the successes and farther from the
  // failures than the base policy's from the same noise.
  auto sampler = guidance::EulerSampler::Create(guidance::GuidanceConfig{}, kShape);
  ASSERT_TRUE(sampler.ok());
  double guided_to_success = 0.0, plain_to_success = 0.0;
  int success_mode_guided = 0, success_mode_plain = 0;
  for (unsigned seed = 0; seed < 40; ++seed) {
    const std::vector<float> z = Noise(seed);
    ASSERT_TRUE(sidecar.Query(TokenInput(1), base, z.data(), guided.data(), &diag).ok());
    ASSERT_TRUE(diag.guided);
    ASSERT_TRUE(sampler->Sample(base, z.data(), nullptr, plain.data(), nullptr).ok());
    guided_to_success += ActiveDistanceTo(guided, 0.6f);
    plain_to_success += ActiveDistanceTo(plain, 0.6f);
    success_mode_guided += ActiveDistanceTo(guided, 0.5f) < ActiveDistanceTo(guided, -0.5f);
    success_mode_plain += ActiveDistanceTo(plain, 0.5f) < ActiveDistanceTo(plain, -0.5f);
  }
  std::printf("success mode: guided %d/40, base %d/40; mean distance to the successes %.3f vs %.3f\n",
              success_mode_guided, success_mode_plain, guided_to_success / 40, plain_to_success / 40);
  EXPECT_LT(guided_to_success, plain_to_success);
  EXPECT_GT(success_mode_guided, success_mode_plain);

  // What the bank was asked.
  const auto reqs = server.requests();
  ASSERT_EQ(reqs.size(), 42u);
  v1::OpenSessionRequest open;
  ASSERT_TRUE(open.ParseFromString(reqs[0].envelope.payload()));
  EXPECT_EQ(open.bank(), "bank");
  EXPECT_EQ(open.task(), "pick");
  v1::RetrieveRequest ret;
  ASSERT_TRUE(ret.ParseFromString(reqs[1].envelope.payload()));
  EXPECT_EQ(ret.session_id(), 42u);
  EXPECT_EQ(ret.n_exec(), 5u);
  EXPECT_EQ(ret.k_pos(), 16u);
  EXPECT_EQ(ret.k_neg(), 8u);
  EXPECT_EQ(ret.horizon(), 10u);
  EXPECT_EQ(ret.scope(), v1::SCOPE_SAME_TASK);
  auto tok = proto::DecodeTensor(ret.token(), "token");
  ASSERT_TRUE(tok.ok());
  EXPECT_EQ(tok->values, kToken);
  EXPECT_LE(reqs[1].envelope.deadline_ms(), 500u);
  EXPECT_EQ(sidecar.counters().guided, 41u);
  EXPECT_EQ(sidecar.counters().misses(), 0u);
}

TEST(Sidecar, WindowsAreNormalizedWithThePolicysStatsAndPaddedWithZeros) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return GoodBank(r); });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  std::vector<float> chunk(kShape.size());
  const std::vector<float> noise = Noise(1);
  ASSERT_TRUE(sidecar
                  .Query(TokenInput(0), PointMass(std::vector<float>(kShape.size(), 0.0f)), noise.data(),
                         chunk.data())
                  .ok());
  const auto& w = sidecar.last_success_windows();
  ASSERT_EQ(w.size(), 2 * kShape.size());
  const std::vector<float> raw = RawWindow(1.1f);  // the second window
  for (int h = 0; h < kShape.horizon; ++h) {
    for (int j = 0; j < kShape.dim; ++j) {
      const float got = w[kShape.size() + h * kShape.dim + j];
      if (j < kShape.robot_dim) {
        const double want = 2.0 * (raw[h * kShape.robot_dim + j] + 2.0) / (4.0 + 1e-6) - 1.0;  // by hand
        EXPECT_NEAR(got, want, 1e-6) << h << "," << j;
      } else {
        EXPECT_EQ(got, 0.0f) << "padded column " << j;
      }
    }
  }
  EXPECT_EQ(sidecar.last_failure_windows().size(), kShape.size());
}

// Runs `n` queries and checks each runs unguided for one of `reasons`, returns within the
// sidecar's deadline + 5 ms (charged time), and yields the base chunk exactly.
void ExpectUnguidedWithinDeadline(Sidecar& sidecar, int n, std::set<UnguidedReason> reasons) {
  const milliseconds deadline = sidecar.config().deadline;
  const std::vector<float> base(kShape.size(), 0.25f);
  testing::WorstOver worst{deadline};
  std::string names;
  for (UnguidedReason r : reasons)
    names += std::string(names.empty() ? "" : "/") + std::string(UnguidedReasonName(r));
  // A hypervisor's steal time is invisible to the starvation measurement: one query of n
  // may be late by a scheduling hiccup (seen once in CI: +10 ms on a shared 2-core VM), but
  // never by more than another deadline, and a sidecar that blocks on the bank is late at
  // every query.
  int late = 0;
  for (int i = 0; i < n; ++i) {
    const std::vector<float> noise = Noise(static_cast<unsigned>(i));
    std::vector<float> chunk(kShape.size(), -9.0f);
    QueryDiagnostics diag;
    Status s;
    const auto t = testing::TimeCall(
        [&] { s = sidecar.Query(TokenInput(2), PointMass(base), noise.data(), chunk.data(), &diag); });
    worst.Add(t);
    EXPECT_TRUE(s.ok()) << s.ToString();
    EXPECT_FALSE(diag.guided);
    EXPECT_EQ(reasons.count(diag.reason), 1u) << "query " << i << ": " << UnguidedReasonName(diag.reason)
                                              << " " << diag.retrieval_status.ToString();
    if (t.charged() > deadline + kSlack) {
      ++late;
      std::printf("late query %d: %s\n", i, t.ToString().c_str());
    }
    EXPECT_LE(t.charged(), 2 * deadline + kSlack) << "query " << i << ": " << t.ToString();
    for (std::size_t k = 0; k < chunk.size(); ++k) EXPECT_NEAR(chunk[k], base[k], 1e-5) << "query " << i;
    for (const auto& step : diag.steps) EXPECT_EQ(step.g_norm, 0.0f);
  }
  worst.Print(names.c_str());
  EXPECT_LE(late, 1) << late << " of " << n << " queries returned later than deadline + " << kSlack.count() << " us";
}

// A bank that answers every Retrieve 30 ms late, at a 20 ms deadline: every query misses as
// deadline on the connection that stands (the late replies are dropped by id), none as
// unavailable, and the session opened at BeginEpisode is the only one.
TEST(Sidecar, SlowBankRunsUnguidedWithinTheDeadlineAndReadsAsDeadline) {
  FakeServer server([](const v1::RequestEnvelope& r, int) {
    if (r.method().ends_with("/Retrieve")) return Delayed(GoodBank(r), milliseconds(30));
    return GoodBank(r);
  });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint(), kDeadline));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  constexpr int kQueries = 40;
  ExpectUnguidedWithinDeadline(sidecar, kQueries, {UnguidedReason::kDeadline});
  EXPECT_EQ(sidecar.counters().count(UnguidedReason::kDeadline), static_cast<std::uint64_t>(kQueries));
  EXPECT_EQ(sidecar.counters().count(UnguidedReason::kUnavailable), 0u);
  EXPECT_EQ(sidecar.counters().misses(), static_cast<std::uint64_t>(kQueries));
  EXPECT_EQ(sidecar.counters().guided, 0u);
  EXPECT_EQ(sidecar.counters().sessions_opened, 1u);
  std::set<std::string> peers;
  for (const auto& r : server.requests()) peers.insert(r.identity);
  EXPECT_EQ(peers.size(), 1u) << "one connection all along";
}

TEST(Sidecar, AbsentBankRunsUnguidedWithinTheDeadline) {
  Sidecar sidecar = MakeSidecar(Config(testing::UnusedEndpoint(), kDeadline));
  EXPECT_EQ(sidecar.BeginEpisode().code(), StatusCode::kUnavailable);
  ExpectUnguidedWithinDeadline(sidecar, 10, {UnguidedReason::kUnavailable});
  EXPECT_EQ(sidecar.counters().count(UnguidedReason::kUnavailable), 10u);
  EXPECT_EQ(sidecar.counters().misses(), 10u);
  EXPECT_EQ(sidecar.session_id(), 0u);
}

TEST(Sidecar, BankErrorRunsUnguidedAtOnce) {
  FakeServer server([](const v1::RequestEnvelope& r, int) {
    if (r.method().ends_with("/Retrieve")) return ErrorReply(r, v1::INTERNAL, "disk on fire");
    return GoodBank(r);
  });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  ExpectUnguidedWithinDeadline(sidecar, 5, {UnguidedReason::kBankError});
  EXPECT_EQ(sidecar.counters().count(UnguidedReason::kBankError), 5u);
  QueryDiagnostics diag;
  std::vector<float> chunk(kShape.size());
  const std::vector<float> noise = Noise(0);
  ASSERT_TRUE(sidecar.Query(TokenInput(1), PointMass(chunk), noise.data(), chunk.data(), &diag).ok());
  EXPECT_EQ(diag.retrieval_status.code(), StatusCode::kInternal);
  EXPECT_NE(diag.retrieval_status.message().find("disk on fire"), std::string::npos);
  EXPECT_LT(diag.retrieval_latency, kRelaxed / 4) << "an answer needs no waiting for the deadline";
}

TEST(Sidecar, LostSessionIsReopenedAtTheNextQuery) {
  FakeServer server([](const v1::RequestEnvelope& r, int index) {
    if (r.method().ends_with("/Retrieve") && index == 1) return ErrorReply(r, v1::NOT_FOUND, "no session 42");
    return GoodBank(r);
  });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  std::vector<float> chunk(kShape.size());
  const std::vector<float> noise = Noise(0), base(kShape.size(), 0.0f);
  QueryDiagnostics diag;
  ASSERT_TRUE(sidecar.Query(TokenInput(3), PointMass(base), noise.data(), chunk.data(), &diag).ok());
  EXPECT_EQ(diag.reason, UnguidedReason::kSessionLost);
  EXPECT_EQ(sidecar.session_id(), 0u);
  ASSERT_TRUE(sidecar.Query(TokenInput(4), PointMass(base), noise.data(), chunk.data(), &diag).ok());
  EXPECT_TRUE(diag.guided) << UnguidedReasonName(diag.reason);
  EXPECT_EQ(diag.n_exec_sent, 7) << "the lost query's actions are reported to the new session";
  EXPECT_EQ(server.count("OpenSession"), 2);
  EXPECT_EQ(sidecar.counters().sessions_opened, 2u);
  EXPECT_EQ(sidecar.counters().count(UnguidedReason::kSessionLost), 1u);
}

TEST(Sidecar, MissedQueriesAccumulateNExec) {
  FakeServer server([](const v1::RequestEnvelope& r, int index) {
    if (r.method().ends_with("/Retrieve") && index <= 2) return Drop();
    return GoodBank(r);
  });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint(), milliseconds(150)));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  std::vector<float> chunk(kShape.size());
  const std::vector<float> noise = Noise(0), base(kShape.size(), 0.0f);
  QueryDiagnostics diag;
  for (int n : {5, 6}) {
    ASSERT_TRUE(sidecar.Query(TokenInput(n), PointMass(base), noise.data(), chunk.data(), &diag).ok());
    EXPECT_EQ(diag.reason, UnguidedReason::kDeadline);
  }
  ASSERT_TRUE(sidecar.Query(TokenInput(7), PointMass(base), noise.data(), chunk.data(), &diag).ok());
  EXPECT_TRUE(diag.guided);
  EXPECT_EQ(diag.n_exec_sent, 18);
  ASSERT_TRUE(sidecar.Query(TokenInput(5), PointMass(base), noise.data(), chunk.data(), &diag).ok());
  EXPECT_EQ(diag.n_exec_sent, 5) << "reset after a successful retrieval";
  const auto reqs = server.requests();
  v1::RetrieveRequest r3;
  ASSERT_TRUE(r3.ParseFromString(reqs[3].envelope.payload()));
  EXPECT_EQ(r3.n_exec(), 18u);
}

TEST(Sidecar, RepliesThatDoNotFitTheChunkAreBadReplies) {
  FakeServer server([](const v1::RequestEnvelope& r, int) {
    if (r.method().ends_with("/Retrieve")) {
      // One action dimension too many.
      std::vector<float> w(static_cast<std::size_t>(kShape.horizon * (kShape.robot_dim + 1)), 0.5f);
      return Answer(r, WindowsReply({w}, {0.9f}, {}, kShape.robot_dim + 1));
    }
    return GoodBank(r);
  });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  ExpectUnguidedWithinDeadline(sidecar, 2, {UnguidedReason::kBadReply});
  // Similarities that do not match the windows.
  server.set_handler([](const v1::RequestEnvelope& r, int) {
    if (r.method().ends_with("/Retrieve"))
      return Answer(r, WindowsReply({RawWindow(1.0f)}, {0.9f, 0.8f}, {}));
    return GoodBank(r);
  });
  ExpectUnguidedWithinDeadline(sidecar, 1, {UnguidedReason::kBadReply});
  EXPECT_EQ(sidecar.counters().count(UnguidedReason::kBadReply), 3u);
  EXPECT_TRUE(sidecar.last_success_windows().empty());
}

TEST(Sidecar, AnEmptyAnswerIsNotAMiss) {
  FakeServer server([](const v1::RequestEnvelope& r, int) {
    if (r.method().ends_with("/Retrieve")) return Answer(r, v1::RetrieveReply());
    return GoodBank(r);
  });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ExpectUnguidedWithinDeadline(sidecar, 2, {UnguidedReason::kNoWindows});
  EXPECT_EQ(sidecar.counters().misses(), 0u);
  EXPECT_EQ(sidecar.counters().count(UnguidedReason::kNoWindows), 2u);
}

TEST(Sidecar, BadInputRunsUnguidedAndAsksNothing) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return GoodBank(r); });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  std::vector<float> chunk(kShape.size());
  const std::vector<float> noise = Noise(0), base(kShape.size(), 0.0f);
  QueryDiagnostics diag;
  QueryInput none;  // neither token nor head input
  ASSERT_TRUE(sidecar.Query(none, PointMass(base), noise.data(), chunk.data(), &diag).ok());
  EXPECT_EQ(diag.reason, UnguidedReason::kInvalidInput);
  const std::vector<float> nan_token = {NAN, 0.0f, 0.0f};
  QueryInput bad;
  bad.token = nan_token.data();
  bad.token_size = 3;
  ASSERT_TRUE(sidecar.Query(bad, PointMass(base), noise.data(), chunk.data(), &diag).ok());
  EXPECT_EQ(diag.reason, UnguidedReason::kInvalidInput);
  QueryInput both = TokenInput(0);
  both.head_input = kToken.data();
  both.head_input_size = kToken.size();
  ASSERT_TRUE(sidecar.Query(both, PointMass(base), noise.data(), chunk.data(), &diag).ok());
  EXPECT_EQ(diag.reason, UnguidedReason::kInvalidInput);
  ASSERT_TRUE(sidecar.Query(TokenInput(-1), PointMass(base), noise.data(), chunk.data(), &diag).ok());
  EXPECT_EQ(diag.reason, UnguidedReason::kInvalidInput);
  EXPECT_EQ(server.requests().size(), 0u);
  EXPECT_EQ(sidecar.counters().misses(), 0u);
  EXPECT_EQ(sidecar.counters().count(UnguidedReason::kInvalidInput), 4u);
  // A head input goes out as head_input, not token, to a bank whose head is loaded (a bank
  // without one refuses head inputs: the key check refuses them first, docs/sidecar.md).
  FakeServer with_head([](const v1::RequestEnvelope& r, int) {
    if (!r.method().ends_with("/OpenSession")) return GoodBank(r);
    v1::OpenSessionReply o;
    o.set_session_id(42);
    o.set_as_of_round(2);
    o.set_head_fingerprint(std::string(64, 'a'));
    o.set_head_input_dim(3);
    o.set_key_dim(3);
    return Answer(r, o);
  });
  Sidecar headed = MakeSidecar(Config(with_head.endpoint()));
  QueryInput head;
  head.head_input = kToken.data();
  head.head_input_size = kToken.size();
  ASSERT_TRUE(sidecar.Query(head, PointMass(base), noise.data(), chunk.data(), &diag).ok());
  EXPECT_EQ(diag.reason, UnguidedReason::kInvalidInput) << "the bank has no head";
  ASSERT_TRUE(headed.Query(head, PointMass(base), noise.data(), chunk.data(), &diag).ok());
  EXPECT_TRUE(diag.guided) << diag.retrieval_status.ToString();
  v1::RetrieveRequest sent;
  ASSERT_TRUE(sent.ParseFromString(with_head.requests().back().envelope.payload()));
  EXPECT_FALSE(sent.has_token());
  EXPECT_EQ(sent.head_input().shape(0), 3);
}

TEST(Sidecar, SamplerErrorsAreTheOnlyQueryErrors) {
  Sidecar sidecar = MakeSidecar(Config(testing::UnusedEndpoint()));
  std::vector<float> chunk(kShape.size(), 7.0f);
  std::vector<float> noise = Noise(0);
  auto failing = [](const float*, float, float*) { return Status::Internal("expert crashed"); };
  EXPECT_EQ(sidecar.Query(TokenInput(0), failing, noise.data(), chunk.data()).code(), StatusCode::kInternal);
  noise[3] = NAN;
  EXPECT_EQ(sidecar.Query(TokenInput(0), PointMass(chunk), noise.data(), chunk.data()).code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(chunk[0], 7.0f) << "a failed sample never writes the chunk";
}

TEST(Sidecar, DisabledGuidanceAsksTheBankNothing) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return GoodBank(r); });
  SidecarConfig c = Config(server.endpoint());
  c.guidance.k_pos = 0;
  c.guidance.k_neg = 0;
  Sidecar sidecar = MakeSidecar(c);
  ExpectUnguidedWithinDeadline(sidecar, 1, {UnguidedReason::kDisabled});
  EXPECT_EQ(server.count("Retrieve"), 0);
}

TEST(Sidecar, EpisodesOpenAndCloseSessions) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return GoodBank(r); });
  Sidecar sidecar = MakeSidecar(Config(server.endpoint()));
  ASSERT_TRUE(sidecar.BeginEpisode("place").ok());
  ASSERT_TRUE(sidecar.BeginEpisode().ok());  // closes the first
  ASSERT_TRUE(sidecar.EndEpisode().ok());
  EXPECT_EQ(sidecar.session_id(), 0u);
  ASSERT_TRUE(sidecar.EndEpisode().ok());  // nothing open: no call
  const auto reqs = server.requests();
  ASSERT_EQ(reqs.size(), 4u);
  v1::OpenSessionRequest first;
  ASSERT_TRUE(first.ParseFromString(reqs[0].envelope.payload()));
  EXPECT_EQ(first.task(), "place");
  EXPECT_EQ(reqs[1].envelope.method(), "traceflow.v1.TraceBank/CloseSession");
  v1::OpenSessionRequest second;
  ASSERT_TRUE(second.ParseFromString(reqs[2].envelope.payload()));
  EXPECT_EQ(second.task(), "pick");
  v1::CloseSessionRequest close;
  ASSERT_TRUE(close.ParseFromString(reqs[3].envelope.payload()));
  EXPECT_EQ(close.session_id(), 42u);
}

TEST(Sidecar, StatelessQueriesSendNoSession) {
  FakeServer server([](const v1::RequestEnvelope& r, int) { return GoodBank(r); });
  SidecarConfig c = Config(server.endpoint());
  c.use_session = false;
  c.scope = RetrievalScope::kWholeBank;
  Sidecar sidecar = MakeSidecar(c);
  ASSERT_TRUE(sidecar.BeginEpisode().ok());
  std::vector<float> chunk(kShape.size());
  const std::vector<float> noise = Noise(0);
  QueryDiagnostics diag;
  ASSERT_TRUE(sidecar.Query(TokenInput(1), PointMass(chunk), noise.data(), chunk.data(), &diag).ok());
  EXPECT_TRUE(diag.guided);
  EXPECT_EQ(server.count("OpenSession"), 0);
  v1::RetrieveRequest sent;
  ASSERT_TRUE(sent.ParseFromString(server.requests().back().envelope.payload()));
  EXPECT_EQ(sent.session_id(), 0u);
  EXPECT_EQ(sent.scope(), v1::SCOPE_WHOLE_BANK);
}

// ---- config file ----------------------------------------------------------------------

using ::traceflow::testing::TempDir;

TEST(SidecarConfig, LoadsAFullFileWithRelativePaths) {
  TempDir dir;
  dir.Write("assets/norm_stats.json", R"({"norm_stats": {"actions": {
      "mean": [0, 0, 0, 0, 9], "std": [1, 1, 1, 1, 9], "q01": [-1, -1, -1, -1, 9], "q99": [1, 1, 1, 1, 9]}}})");
  char pub[41] = {}, sec[41] = {}, spub[41] = {}, ssec[41] = {};
  ASSERT_EQ(zmq_curve_keypair(pub, sec), 0);
  ASSERT_EQ(zmq_curve_keypair(spub, ssec), 0);
  dir.Write("keys/server.pub", std::string(spub) + "\n");
  dir.Write("keys/client.key", std::string(sec) + "\n");
  const std::string path = dir.Write("sidecar.json", R"({
    "_comment": "keys starting with _ are ignored",
    "endpoint": "tcp://10.0.0.5:5555",
    "bank": "libero",
    "task": "put the bowl on the plate",
    "deadline_ms": 15,
    "session_deadline_ms": 300,
    "scope": "tasks",
    "tasks": ["a", "b"],
    "retries": 1,
    "chunk": {"horizon": 10, "dim": 32, "robot_dim": 4},
    "guidance": {"k_pos": 8, "lambda_max": 0.3, "mode": "direct"},
    "normalizer": {"kind": "quantile", "norm_stats": "assets/norm_stats.json"},
    "curve": {"server_public_key_file": "keys/server.pub", "client_secret_key_file": "keys/client.key"}
  })");
  auto c = LoadSidecarConfig(path);
  ASSERT_TRUE(c.ok()) << c.status().ToString();
  EXPECT_EQ(c->client.endpoint, "tcp://10.0.0.5:5555");
  EXPECT_EQ(c->bank, "libero");
  EXPECT_EQ(c->deadline, milliseconds(15));
  EXPECT_EQ(c->session_deadline, milliseconds(300));
  EXPECT_EQ(c->scope, RetrievalScope::kTasks);
  EXPECT_EQ(c->tasks, (std::vector<std::string>{"a", "b"}));
  EXPECT_EQ(c->client.retries, 1);
  EXPECT_EQ(c->shape.dim, 32);
  EXPECT_EQ(c->guidance.k_pos, 8);
  EXPECT_EQ(c->guidance.k_neg, 8);  // default kept
  EXPECT_FLOAT_EQ(c->guidance.lambda_max, 0.3f);
  EXPECT_EQ(c->guidance.mode, guidance::GuidanceMode::kDirect);
  EXPECT_EQ(c->normalization, guidance::NormalizationKind::kQuantile);
  EXPECT_EQ(c->norm_stats.q99.size(), 5u);
  ASSERT_TRUE(c->client.curve.has_value());
  EXPECT_EQ(c->client.curve->server_public_key, spub);
  EXPECT_EQ(c->client.curve->client_public_key, pub);
  auto sidecar = Sidecar::Create(*c);
  ASSERT_TRUE(sidecar.ok()) << sidecar.status().ToString();
  EXPECT_EQ(sidecar->normalizer().dim(), 4);
}

TEST(SidecarConfig, DefaultsAndErrors) {
  auto minimal = ParseSidecarConfig(
      R"({"bank": "b", "task": "t", "chunk": {"horizon": 50, "dim": 32, "robot_dim": 14}})");
  ASSERT_TRUE(minimal.ok()) << minimal.status().ToString();
  EXPECT_EQ(minimal->deadline, milliseconds(20));
  EXPECT_EQ(minimal->client.endpoint, "tcp://127.0.0.1:5555");
  EXPECT_EQ(minimal->guidance.k_pos, 16);
  EXPECT_EQ(minimal->normalization, guidance::NormalizationKind::kIdentity);

  auto typo = ParseSidecarConfig(
      R"({"bank": "b", "task": "t", "deadlin_ms": 5, "chunk": {"horizon": 1, "dim": 1, "robot_dim": 1}})");
  ASSERT_EQ(typo.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(typo.status().message().find("deadlin_ms"), std::string::npos) << typo.status().message();
  auto nested_typo =
      ParseSidecarConfig(R"({"bank": "b", "task": "t", "chunk": {"horizon": 1, "dim": 1, "robot_dim": 1},
                                           "guidance": {"sigma": 0.2}})");
  EXPECT_NE(nested_typo.status().message().find("guidance.sigma"), std::string::npos);
  EXPECT_EQ(ParseSidecarConfig(R"({"bank": "b", "task": "t"})").status().code(), StatusCode::kInvalidArgument)
      << "no chunk shape";
  EXPECT_EQ(ParseSidecarConfig(R"({"bank": "b", "task": "t", "deadline_ms": "20",
                                   "chunk": {"horizon": 1, "dim": 1, "robot_dim": 1}})")
                .status()
                .code(),
            StatusCode::kInvalidArgument);
  EXPECT_EQ(ParseSidecarConfig(R"({"bank": "b", "task": "t", "scope": "everything",
                                   "chunk": {"horizon": 1, "dim": 1, "robot_dim": 1}})")
                .status()
                .code(),
            StatusCode::kInvalidArgument);
  auto no_stats =
      ParseSidecarConfig(R"({"bank": "b", "task": "t", "chunk": {"horizon": 1, "dim": 1, "robot_dim": 1},
                                        "normalizer": {"kind": "zscore"}})");
  EXPECT_EQ(no_stats.status().code(), StatusCode::kInvalidArgument);
  auto missing_file =
      ParseSidecarConfig(R"({"bank": "b", "task": "t", "chunk": {"horizon": 1, "dim": 1, "robot_dim": 1},
                                            "normalizer": {"kind": "zscore", "norm_stats": "/nonexistent.json"}})");
  EXPECT_EQ(missing_file.status().code(), StatusCode::kNotFound);
  EXPECT_EQ(ParseSidecarConfig("[1, 2]").status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(LoadSidecarConfig("/nonexistent/sidecar.json").status().code(), StatusCode::kNotFound);
}

TEST(SidecarConfig, GuidancePresetThenFieldsOverIt) {
  auto real = ParseSidecarConfig(R"({"bank": "b", "task": "t", "chunk": {"horizon": 1, "dim": 1, "robot_dim": 1},
                                     "guidance": {"preset": "realworld", "k_neg": 4}})");
  ASSERT_TRUE(real.ok()) << real.status().ToString();
  EXPECT_EQ(real->guidance.k_pos, 8);
  EXPECT_EQ(real->guidance.k_neg, 4);  // the field beside the preset wins
  EXPECT_FLOAT_EQ(real->guidance.c_total, 0.10f);
  auto bad = ParseSidecarConfig(R"({"bank": "b", "task": "t", "chunk": {"horizon": 1, "dim": 1, "robot_dim": 1},
                                    "guidance": {"preset": "lab"}})");
  EXPECT_EQ(bad.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(bad.status().message().find("lab"), std::string::npos);
}

TEST(SidecarConfig, StatsShorterThanTheRobotAreRejected) {
  TempDir dir;
  dir.Write("ns.json", R"({"norm_stats": {"actions": {"mean": [0, 0], "std": [1, 1]}}})");
  const std::string path = dir.Write("c.json", R"({"bank": "b", "task": "t",
      "chunk": {"horizon": 10, "dim": 32, "robot_dim": 14}, "normalizer": {"kind": "zscore", "norm_stats": "ns.json"}})");
  auto c = LoadSidecarConfig(path);
  ASSERT_EQ(c.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(c.status().message().find("d_robot = 14"), std::string::npos) << c.status().message();
}

}  // namespace
}  // namespace traceflow::sidecar
