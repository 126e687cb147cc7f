// Helpers shared by the server tests: deterministic traces, proto conversions and
// envelope building. Header-only; every test binary includes it once.
#pragma once

#include <unistd.h>

#include <cmath>
#include <cstdint>
#include <filesystem>
#include <map>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include <gtest/gtest.h>

#include "tests/support/random_head.h"
#include "bank/safetensors.h"
#include "bank/trace_bank.h"
#include "proto/tensor_codec.h"
#include "tests/support/random_traces.h"
#include "traceflow/v1/envelope.pb.h"
#include "traceflow/v1/tracebank.pb.h"
#include "tests/support/temp_dir.h"

namespace traceflow::server::testing {

namespace v1 = traceflow::v1;
namespace fs = std::filesystem;

inline constexpr int kKeyDim = 16;
inline constexpr int kActionDim = 3;
inline const std::string kPrefix = "traceflow.v1.TraceBank/";

using testing_support::UnitVector;

inline bank::TraceData RandomTrace(std::mt19937& rng, const std::string& task, bool success, int length) {
  return testing_support::RandomTrace(rng, task, success ? bank::Outcome::kSuccess : bank::Outcome::kFailure,
                                      length, kKeyDim, kActionDim);
}

// An in-process engine at `path` holding bank "b" with `traces`: what the server must match.
inline std::unique_ptr<bank::TraceBank> OpenDirectEngine(const std::string& path,
                                                         const std::vector<bank::TraceData>& traces) {
  auto direct = bank::TraceBank::Open(path);
  EXPECT_TRUE(direct.ok()) << direct.status().ToString();
  if (!direct.ok()) return nullptr;
  bank::BankInfo info;
  info.name = "b";
  info.key_dim = kKeyDim;
  info.action_dim = kActionDim;
  EXPECT_TRUE((*direct)->CreateBank(info).ok());
  EXPECT_TRUE((*direct)->ImportTraces("b", traces).ok());
  return std::move(direct).value();
}

// `n` traces over two tasks, both outcomes; the same seed gives the same traces.
inline std::vector<bank::TraceData> MixedTraces(unsigned seed, int n) {
  std::mt19937 rng(seed);
  std::uniform_int_distribution<int> len(8, 40);
  std::vector<bank::TraceData> out;
  for (int i = 0; i < n; ++i) out.push_back(RandomTrace(rng, i % 3 == 0 ? "place" : "pick", i % 4 != 1, len(rng)));
  return out;
}

inline v1::Trace ToProto(const bank::TraceData& t) {
  v1::Trace p;
  p.set_task(t.task);
  p.set_success(t.outcome == bank::Outcome::kSuccess);
  p.set_rollout(t.source == bank::Source::kRollout);
  const std::int64_t L = t.length;
  if (!t.keys.empty()) proto::EncodeTensor(t.keys, {L, static_cast<std::int64_t>(t.keys.size()) / L}, p.mutable_keys());
  proto::EncodeTensor(t.actions, {L, static_cast<std::int64_t>(t.actions.size()) / L}, p.mutable_actions());
  if (!t.progress.empty()) proto::EncodeTensor(t.progress, {L}, p.mutable_progress());
  if (!t.head_inputs.empty()) {
    proto::EncodeTensor(t.head_inputs, {L, static_cast<std::int64_t>(t.head_inputs.size()) / L},
                        p.mutable_head_inputs());
  }
  return p;
}

inline v1::RequestEnvelope Envelope(const std::string& method, const google::protobuf::MessageLite& payload,
                                    std::uint64_t request_id = 1, std::uint32_t deadline_ms = 0) {
  v1::RequestEnvelope e;
  e.set_method(kPrefix + method);
  e.set_request_id(request_id);
  e.set_deadline_ms(deadline_ms);
  e.set_payload(payload.SerializeAsString());
  e.set_protocol_version(1);
  return e;
}

inline v1::CreateBankRequest CreateBankRequest(const std::string& name = "b") {
  v1::CreateBankRequest r;
  r.set_name(name);
  r.set_key_dim(kKeyDim);
  r.set_action_dim(kActionDim);
  return r;
}

inline v1::ImportTracesRequest ImportRequest(const std::vector<bank::TraceData>& traces,
                                             const std::string& bank = "b") {
  v1::ImportTracesRequest r;
  r.set_bank(bank);
  for (const bank::TraceData& t : traces) *r.add_traces() = ToProto(t);
  return r;
}

inline v1::RetrieveRequest RetrieveRequest(const std::vector<float>& token, std::uint64_t session = 0,
                                           std::uint32_t n_exec = 0) {
  v1::RetrieveRequest r;
  r.set_bank("b");
  r.set_session_id(session);
  proto::EncodeTensor(token, {static_cast<std::int64_t>(token.size())}, r.mutable_token());
  r.set_n_exec(n_exec);
  r.set_k_pos(4);
  r.set_k_neg(3);
  r.set_horizon(6);
  r.set_scope(session == 0 ? v1::SCOPE_WHOLE_BANK : v1::SCOPE_SAME_TASK);
  return r;
}

// The windows of a reply equal those of the engine's result, field by field, bit for bit.
inline void ExpectSameWindows(const v1::WindowSet& got, const std::vector<bank::RetrievedWindow>& want,
                              int horizon, const std::string& what) {
  SCOPED_TRACE(what);
  ASSERT_EQ(got.trace_id_size(), static_cast<int>(want.size()));
  auto windows = proto::DecodeTensorShaped(got.windows(), "windows",
                                           {static_cast<std::int64_t>(want.size()), horizon, kActionDim});
  ASSERT_TRUE(windows.ok()) << windows.status().ToString();
  std::size_t offset = 0;
  for (std::size_t i = 0; i < want.size(); ++i) {
    const int k = static_cast<int>(i);
    EXPECT_EQ(got.trace_id(k), want[i].trace_id) << i;
    EXPECT_EQ(got.anchor_step(k), want[i].anchor_step) << i;
    EXPECT_EQ(got.start_step(k), want[i].start_step) << i;
    EXPECT_EQ(got.similarity(k), want[i].similarity) << i;
    EXPECT_EQ(got.progress(k), want[i].progress) << i;
    ASSERT_EQ(want[i].window.size(), static_cast<std::size_t>(horizon * kActionDim));
    for (float v : want[i].window) EXPECT_EQ(windows->values[offset++], v) << i;
  }
}

using testing_support::WriteHead;

using ::traceflow::testing::TempDir;

}  // namespace traceflow::server::testing
