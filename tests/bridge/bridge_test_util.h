// Test doubles for the bridge tests: a RobotArm that checks and records every command, a
// PolicyConnection served in-process by a thread with a configurable delay and kill /
// restart, and a minimal EpisodeTask.
#pragma once

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <deque>
#include <functional>
#include <mutex>
#include <thread>
#include <vector>

#include "client/bridge/policy_connection.h"
#include "client/bridge/robot_arm.h"
#include "client/bridge/safety_stage.h"

namespace traceflow::bridge::testing {

using TestClock = std::chrono::steady_clock;

inline double SecondsSince(TestClock::time_point t0) {
  return std::chrono::duration<double>(TestClock::now() - t0).count();
}

// Instant-response arm: the state is the last command. Asserts that every command is
// finite, within the limits and within max_delta of the previous one.
class RecordingArm : public RobotArm {
 public:
  explicit RecordingArm(const SafetyLimits& limits) : limits_(limits) {
    for (int j = 0; j < limits.dof; ++j) last_.position[j] = 0.5f * (limits.position_min[j] + limits.position_max[j]);
  }
  int dof() const override { return limits_.dof; }
  Status ReadState(ArmState* state) override {
    std::lock_guard<std::mutex> lock(mu_);
    state->timestamp_s = std::chrono::duration<double>(TestClock::now().time_since_epoch()).count();
    state->position = last_.position;
    state->gripper = last_.gripper;
    return Status::Ok();
  }
  Status SendCommand(const JointCommand& c) override {
    std::lock_guard<std::mutex> lock(mu_);
    for (int j = 0; j < limits_.dof; ++j) {
      EXPECT_TRUE(std::isfinite(c.position[j])) << "joint " << j;
      EXPECT_GE(c.position[j], limits_.position_min[j]) << "joint " << j;
      EXPECT_LE(c.position[j], limits_.position_max[j]) << "joint " << j;
      EXPECT_LE(std::fabs(c.position[j] - last_.position[j]), limits_.max_delta[j] * 1.0001f) << "joint " << j;
    }
    EXPECT_TRUE(std::isfinite(c.gripper));
    EXPECT_GE(c.gripper, 0.0f);
    EXPECT_LE(c.gripper, 1.0f);
    EXPECT_FALSE(damping_) << "a command reached a damping arm";
    last_ = c;
    commands.push_back(c);
    command_times.push_back(TestClock::now());
    return Status::Ok();
  }
  Status Hold() override {
    std::lock_guard<std::mutex> lock(mu_);
    ++holds;
    hold_times.push_back(TestClock::now());
    return Status::Ok();
  }
  Status Damp() override {
    std::lock_guard<std::mutex> lock(mu_);
    if (!damping_) damp_time = TestClock::now();
    damping_ = true;
    return Status::Ok();
  }
  Status GoHome() override {
    std::lock_guard<std::mutex> lock(mu_);
    damping_ = false;
    return Status::Ok();
  }
  bool damping() {
    std::lock_guard<std::mutex> lock(mu_);
    return damping_;
  }

  std::vector<JointCommand> commands;
  std::vector<TestClock::time_point> command_times;
  std::vector<TestClock::time_point> hold_times;
  int holds = 0;
  TestClock::time_point damp_time{};

 private:
  SafetyLimits limits_;
  std::mutex mu_;
  JointCommand last_;
  bool damping_ = false;
};

// Fills `reply` (actions, horizon, row_dim) for `request`.
using ChunkFn = std::function<void(const ChunkRequest& request, ChunkReply* reply)>;

// An in-process policy server on its own thread: each request is answered after
// delay_ms (settable while running) with ChunkFn's chunk and a fixed episode id per
// connection. Kill() drops the connection (queued work is lost), Restart() opens a new one.
class FakePolicyConnection : public PolicyConnection {
 public:
  explicit FakePolicyConnection(ChunkFn fn) : fn_(std::move(fn)), thread_([this] { Run(); }) {}
  ~FakePolicyConnection() override {
    {
      std::lock_guard<std::mutex> lock(mu_);
      stop_ = true;
    }
    cv_.notify_all();
    thread_.join();
  }
  Status Submit(const ChunkRequest& request) override {
    std::lock_guard<std::mutex> lock(mu_);
    if (!connected_) return Status::FailedPrecondition("fake: not connected");
    queue_.push_back({request, TestClock::now(), generation_});
    requests.push_back(request);
    cv_.notify_all();
    return Status::Ok();
  }
  bool TryTakeReply(ChunkReply* reply) override {
    std::lock_guard<std::mutex> lock(mu_);
    if (replies_.empty()) return false;
    *reply = std::move(replies_.front());
    replies_.pop_front();
    return true;
  }
  bool connected() const override { return connected_.load(); }
  std::uint64_t generation() const override { return generation_.load(); }

  void Kill() {
    std::lock_guard<std::mutex> lock(mu_);
    connected_ = false;
    queue_.clear();
    replies_.clear();
  }
  void Restart() {
    std::lock_guard<std::mutex> lock(mu_);
    ++generation_;
    connected_ = true;
  }
  void set_delay_ms(int ms) { delay_ms_ = ms; }
  std::vector<ChunkRequest> Requests() {
    std::lock_guard<std::mutex> lock(mu_);
    return requests;
  }

  std::vector<ChunkRequest> requests;  // guarded by mu_; read through Requests()

 private:
  struct Item {
    ChunkRequest request;
    TestClock::time_point at;
    std::uint64_t generation;
  };
  void Run() {
    std::unique_lock<std::mutex> lock(mu_);
    while (!stop_) {
      if (queue_.empty()) {
        cv_.wait(lock);
        continue;
      }
      Item item = std::move(queue_.front());
      queue_.pop_front();
      const auto ready = item.at + std::chrono::milliseconds(delay_ms_.load());
      lock.unlock();
      std::this_thread::sleep_until(ready);
      ChunkReply reply;
      reply.seq = item.request.seq;
      reply.episode_id = 1000 + static_cast<std::int64_t>(item.generation);
      if (!item.request.end_episode) fn_(item.request, &reply);
      reply.latency_ms = std::chrono::duration<double, std::milli>(TestClock::now() - item.at).count();
      lock.lock();
      if (connected_ && item.generation == generation_) replies_.push_back(std::move(reply));
    }
  }

  ChunkFn fn_;
  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<Item> queue_;
  std::deque<ChunkReply> replies_;
  std::atomic<bool> connected_{true};
  std::atomic<std::uint64_t> generation_{1};
  std::atomic<int> delay_ms_{2};
  bool stop_ = false;
  std::thread thread_;
};

// A task that never ends by itself and sends the arm's joints as the observation.
class FreeTask : public EpisodeTask {
 public:
  Status Fill(const ArmState& arm, Observation* observation) override {
    ObservationArray& a = observation->Array("observation/state", ObservationArray::Dtype::kFloat32, {2});
    a.f32[0] = arm.position[0];
    a.f32[1] = arm.position[1];
    return Status::Ok();
  }
  Status AfterTick(const ArmState& /*arm*/, bool /*row_sent*/) override {
    ++ticks;
    if (on_tick) on_tick(ticks);
    return Status::Ok();
  }
  bool done() const override { return false; }
  int ticks = 0;
  std::function<void(int)> on_tick;
};

// Limits for a 2-joint test arm: [−1, 1], 0.05 per tick, absolute rows.
inline SafetyLimits TwoJointLimits(ActionMode mode = ActionMode::kAbsolute) {
  SafetyLimits limits;
  limits.dof = 2;
  limits.mode = mode;
  for (int j = 0; j < 2; ++j) {
    limits.position_min[j] = -1.0f;
    limits.position_max[j] = 1.0f;
    limits.max_delta[j] = 0.05f;
  }
  return limits;
}

}  // namespace traceflow::bridge::testing
