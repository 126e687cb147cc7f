// What the sidecar tests share: the chunk shape, drifting unit keys, traces made of them,
// seeded noise, and MakeSidecar.
#pragma once

#include <cmath>
#include <random>
#include <vector>

#include <gtest/gtest.h>

#include "client/trace_bank_client.h"
#include "guidance/guidance_config.h"
#include "guidance/sidecar/sidecar.h"
#include "proto/tensor_codec.h"
#include "traceflow/v1/tracebank.pb.h"

namespace traceflow::sidecar::sidecar_test {

inline constexpr guidance::ChunkShape kShape{10, 8, 4};  // H, d, d_robot: 4 padded columns
inline constexpr int kKeyDim = 4;

// A unit key that drifts with the step, so that the anchors and cursors of a trace differ.
inline std::vector<float> Key(int step, float phase = 0.0f) {
  std::vector<float> k = {1.0f, 0.05f * static_cast<float>(step) + phase, 0.1f, -0.2f};
  float n = 0.0f;
  for (float x : k) n += x * x;
  for (float& x : k) x /= std::sqrt(n);
  return k;
}

// A trace of `length` steps of task "pick": keys Key(s, phase), actions near `level`.
inline v1::Trace MakeTrace(bool success, float level, float phase, int length) {
  v1::Trace t;
  t.set_task("pick");
  t.set_success(success);
  std::vector<float> keys, actions;
  for (int s = 0; s < length; ++s) {
    const auto k = Key(s, phase);
    keys.insert(keys.end(), k.begin(), k.end());
    for (int j = 0; j < kShape.robot_dim; ++j) actions.push_back(level + 0.01f * static_cast<float>(s - j));
  }
  proto::EncodeTensor(keys, {length, kKeyDim}, t.mutable_keys());
  proto::EncodeTensor(actions, {length, kShape.robot_dim}, t.mutable_actions());
  return t;
}

// Robot-unit windows and replies of a fake bank (tests/client/fake_server.h).
// A raw (robot units) window whose every action is `value` + small per-step variation.
inline std::vector<float> RawWindow(float value) {
  std::vector<float> w(static_cast<std::size_t>(kShape.horizon * kShape.robot_dim));
  for (int h = 0; h < kShape.horizon; ++h) {
    for (int j = 0; j < kShape.robot_dim; ++j)
      w[h * kShape.robot_dim + j] = value + 0.01f * static_cast<float>(h - j);
  }
  return w;
}

inline v1::RetrieveReply WindowsReply(const std::vector<std::vector<float>>& success,
                               const std::vector<float>& similarity,
                               const std::vector<std::vector<float>>& failure,
                               int action_dim = kShape.robot_dim) {
  v1::RetrieveReply r;
  auto fill = [&](const std::vector<std::vector<float>>& ws, v1::WindowSet* set) {
    if (ws.empty()) return;
    std::vector<float> flat;
    for (const auto& w : ws) flat.insert(flat.end(), w.begin(), w.end());
    const auto k = static_cast<std::int64_t>(ws.size());
    const std::int64_t h = static_cast<std::int64_t>(flat.size()) / (k * action_dim);
    proto::EncodeTensor(flat, {k, h, action_dim}, set->mutable_windows());
    for (std::size_t i = 0; i < ws.size(); ++i) {
      set->add_trace_id(static_cast<std::int64_t>(i + 1));  // one window per trace
      set->add_anchor_step(0);
      set->add_start_step(0);
      set->add_progress(0.5f);
    }
  };
  fill(success, r.mutable_success());
  for (float s : similarity) r.mutable_success()->add_similarity(s);
  fill(failure, r.mutable_failure());
  for (std::size_t i = 0; i < failure.size(); ++i) r.mutable_failure()->add_similarity(0.5f);
  r.set_progress_estimate(0.4f);
  r.set_round(2);
  const std::vector<float> token = {1.0f, 0.0f, 0.0f};
  proto::EncodeTensor(token, {3}, r.mutable_token());
  r.set_compute_us(123);
  return r;
}

// Standard normal noise for one chunk, from `seed`.
inline std::vector<float> Noise(unsigned seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> n(0.0f, 1.0f);
  std::vector<float> x(kShape.size());
  for (float& v : x) v = n(rng);
  return x;
}

// Creates bank `bank` of tokens (no head, key_dim kKeyDim, stride 5) through `admin` and
// imports two successes (actions near 1.2 and 1.1) and one failure (near -1.2), 40 steps each.
inline ::testing::AssertionResult CreateBankOfThreeTraces(client::TraceBankClient& admin, const std::string& bank) {
  v1::CreateBankRequest create;
  create.set_name(bank);
  create.set_key_dim(kKeyDim);
  create.set_action_dim(static_cast<std::uint32_t>(kShape.robot_dim));
  create.set_anchor_stride(5);
  auto created = admin.CreateBank(create);
  if (!created.ok()) return ::testing::AssertionFailure() << "CreateBank: " << created.status().ToString();
  v1::ImportTracesRequest import;
  import.set_bank(bank);
  *import.add_traces() = MakeTrace(true, 1.2f, 0.0f, 40);
  *import.add_traces() = MakeTrace(true, 1.1f, 0.01f, 40);
  *import.add_traces() = MakeTrace(false, -1.2f, 0.005f, 40);
  auto imported = admin.ImportTraces(import);
  if (!imported.ok()) return ::testing::AssertionFailure() << "ImportTraces: " << imported.status().ToString();
  if (imported->trace_ids_size() != 3) {
    return ::testing::AssertionFailure() << "ImportTraces stored " << imported->trace_ids_size() << " traces, not 3";
  }
  return ::testing::AssertionSuccess();
}

// A sidecar made from `c` (a failure is a test failure, not an abort).
inline Sidecar MakeSidecar(const SidecarConfig& c) {
  auto s = Sidecar::Create(c);
  EXPECT_TRUE(s.ok()) << s.status().ToString();
  return std::move(s).value();
}

}  // namespace traceflow::sidecar::sidecar_test
