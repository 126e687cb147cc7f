// The control loop against an in-process policy connection (bridge_test_util.h): rows
// reach the arm only through the SafetyStage, the executed rows reported are the ones
// sent, a dead server makes the arm hold within one tick while the loop keeps its rate,
// a restart reconnects, and emergency stop and watchdog damp the arm within a tick.
// Timing checks allow for a loaded 2-core machine: bounds are several ticks wide where a
// scheduling delay could land, and at most one late tick is tolerated per phase.
#include "client/bridge/control_loop.h"

#include <gtest/gtest.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <limits>
#include <thread>

#include "client/bridge/packing_scene.h"
#include "sim/packing_mock/packing_policy.h"
#include "tests/bridge/bridge_test_util.h"

namespace traceflow::bridge {
namespace {

using testing::FakePolicyConnection;
using testing::FreeTask;
using testing::RecordingArm;
using testing::TestClock;
using testing::TwoJointLimits;

constexpr double kPeriodMs = 20.0;

// A chunk of H = 8 absolute rows walking joint 0 up by 0.01 per row from the observed state.
void WalkChunk(const ChunkRequest& request, ChunkReply* reply) {
  reply->horizon = 8;
  reply->row_dim = 3;
  reply->actions.assign(8 * 3, 0.0f);
  const float x = request.observation.arrays.empty() ? 0.0f : request.observation.arrays[0].f32[0];
  for (int r = 0; r < 8; ++r) {
    reply->actions[r * 3 + 0] = x + 0.01f * static_cast<float>(r + 1);
    reply->actions[r * 3 + 1] = 0.0f;
    reply->actions[r * 3 + 2] = 0.5f;
  }
}

ControlLoopConfig FastConfig(int ticks) {
  ControlLoopConfig config;
  config.n_exec = 4;
  config.max_ticks = ticks;
  config.watchdog_periods = 10.0;  // only the watchdog test wants a tight one
  config.end_episode_timeout_s = 0.5;
  return config;
}

TEST(ControlLoop, ExecutesNExecRowsPerChunkAndReportsExactlyTheRowsSent) {
  const SafetyLimits limits = TwoJointLimits();
  RecordingArm arm(limits);
  FakePolicyConnection policy(WalkChunk);
  FreeTask task;
  ControlLoop loop(FastConfig(40), limits, &arm, &policy, &task);
  auto report = loop.RunEpisode("ep-1");
  ASSERT_TRUE(report.ok()) << report.status().ToString();
  EXPECT_EQ(report->stop, StopReason::kMaxTicks);
  EXPECT_EQ(report->ticks, 40);
  ASSERT_EQ(static_cast<int>(arm.commands.size()), report->rows_sent);
  EXPECT_GT(report->rows_sent, 20);  // 2 ms chunks: most ticks send a row
  ASSERT_EQ(report->executed.size(), arm.commands.size() * 3);
  for (std::size_t i = 0; i < arm.commands.size(); ++i) {
    EXPECT_FLOAT_EQ(report->executed[i * 3], arm.commands[i].position[0]);
    EXPECT_FLOAT_EQ(report->executed[i * 3 + 2], arm.commands[i].gripper);
  }
  // The requests' executed rows, concatenated, are the rows the arm received; each
  // request reports at most n_exec of them, the first none.
  const std::vector<ChunkRequest> requests = policy.Requests();
  ASSERT_GE(requests.size(), 3u);
  EXPECT_EQ(requests[0].n_exec, 0);
  EXPECT_EQ(requests[0].episode, "ep-1");
  EXPECT_TRUE(requests.back().end_episode);
  std::vector<float> reported;
  for (const ChunkRequest& r : requests) {
    EXPECT_LE(r.n_exec, 4);
    ASSERT_EQ(r.executed.size(), static_cast<std::size_t>(r.n_exec) * 3);
    reported.insert(reported.end(), r.executed.begin(), r.executed.end());
  }
  EXPECT_EQ(reported, report->executed);
  EXPECT_TRUE(report->end_acknowledged);
  ASSERT_EQ(report->episode_ids.size(), 1u);
  EXPECT_EQ(report->episode_ids[0], 1001);
  EXPECT_EQ(report->rows_per_server_episode[0], report->rows_sent);
}

TEST(ControlLoop, NonFiniteAndOutOfLimitRowsNeverReachTheArm) {
  const SafetyLimits limits = TwoJointLimits();
  RecordingArm arm(limits);  // asserts every command: finite, in limits, within the delta
  int calls = 0;
  FakePolicyConnection policy([&calls](const ChunkRequest& request, ChunkReply* reply) {
    WalkChunk(request, reply);
    const float nan = std::numeric_limits<float>::quiet_NaN();
    const float inf = std::numeric_limits<float>::infinity();
    // Rows 1 and 2: a chunk starts at row 0 (the first) or 1 (the row of its request's own
    // tick came after its observation), so both are always executed.
    switch (calls++ % 4) {
      case 0: reply->actions[3] = nan; break;
      case 1: reply->actions[6 + 1] = -inf; break;
      case 2: reply->actions[3] = 50.0f; reply->actions[6] = -50.0f; break;
      default: reply->actions[3 + 2] = 9.0f; break;
    }
  });
  FreeTask task;
  ControlLoop loop(FastConfig(40), limits, &arm, &policy, &task);
  auto report = loop.RunEpisode("ep-unsafe");
  ASSERT_TRUE(report.ok());
  EXPECT_GT(report->rejected_rows, 0);
  EXPECT_GT(report->clipped_rows, 0);
  EXPECT_GT(report->rows_sent, 10);
  EXPECT_EQ(static_cast<int>(arm.commands.size()), report->rows_sent);
  for (float v : report->executed) EXPECT_TRUE(std::isfinite(v));
}

TEST(ControlLoop, ServerGoneHoldsWithinOneTickKeepsTheRateAndReconnects) {
  const SafetyLimits limits = TwoJointLimits();
  RecordingArm arm(limits);
  FakePolicyConnection policy(WalkChunk);
  FreeTask task;
  TestClock::time_point killed_at{}, restarted_at{};
  task.on_tick = [&](int tick) {
    if (tick == 25) {
      policy.Kill();
      killed_at = TestClock::now();
    }
    if (tick == 50) {
      policy.Restart();
      restarted_at = TestClock::now();
    }
  };
  const int ticks = 80;
  ControlLoop loop(FastConfig(ticks), limits, &arm, &policy, &task);
  const TestClock::time_point t0 = TestClock::now();
  auto report = loop.RunEpisode("ep-kill");
  const double elapsed_ms = testing::SecondsSince(t0) * 1000.0;
  ASSERT_TRUE(report.ok());
  EXPECT_EQ(report->ticks, ticks);
  // The loop kept its rate through the outage (fixed deadlines: no drift).
  EXPECT_GE(elapsed_ms, (ticks - 1) * kPeriodMs);
  EXPECT_LT(elapsed_ms, ticks * kPeriodMs + 200.0);
  // Killed after tick 25's command: the arm received nothing after the kill until the restart.
  int during_outage = 0;
  for (const auto& t : arm.command_times) {
    if (t > killed_at && t < restarted_at) ++during_outage;
  }
  EXPECT_EQ(during_outage, 0);
  // It held from the next tick on (within one tick of the kill).
  bool held_soon = false;
  for (const auto& t : arm.hold_times) {
    const double ms = std::chrono::duration<double, std::milli>(t - killed_at).count();
    if (ms >= 0.0 && ms <= kPeriodMs + 10.0) held_soon = true;
  }
  EXPECT_TRUE(held_soon);
  // After the restart: a new server episode (new key, n_exec 0) and commands again.
  EXPECT_EQ(report->reconnects, 1);
  int after_restart = 0;
  for (const auto& t : arm.command_times) after_restart += t > restarted_at ? 1 : 0;
  EXPECT_GT(after_restart, 10);
  bool new_episode = false;
  for (const ChunkRequest& r : policy.Requests()) {
    if (r.episode == "ep-kill~1") {
      if (!new_episode) {
        EXPECT_EQ(r.n_exec, 0);
      }
      new_episode = true;
    }
  }
  EXPECT_TRUE(new_episode);
  ASSERT_EQ(report->episode_ids.size(), 2u);
  EXPECT_EQ(report->episode_ids[0], 1001);
  EXPECT_EQ(report->episode_ids[1], 1002);
  EXPECT_EQ(report->rows_per_server_episode[0] + report->rows_per_server_episode[1], report->rows_sent);
}

TEST(ControlLoop, LateChunksHoldWithoutBlockingTheLoop) {
  const SafetyLimits limits = TwoJointLimits();
  RecordingArm arm(limits);
  FakePolicyConnection policy(WalkChunk);
  policy.set_delay_ms(150);  // far past a tick, and past any lead (at most n_exec − 1 = 3 ticks)
  FreeTask task;
  ControlLoopConfig config = FastConfig(40);
  config.lead_ticks = 0;  // request after the last row: every chunk is 150 ms late
  ControlLoop loop(config, limits, &arm, &policy, &task);
  auto report = loop.RunEpisode("ep-late");
  ASSERT_TRUE(report.ok());
  EXPECT_EQ(report->ticks, 40);
  EXPECT_GT(report->held_ticks, 25);
  EXPECT_EQ(report->held_ticks + report->rows_sent, 40);
  EXPECT_GT(report->chunk_latency_p50_ms, 140.0);
  // Holds do not stretch the ticks: at most a few late ones on a loaded machine.
  EXPECT_LT(report->tick_error_p50_ms, kPeriodMs / 2);
}

// Requesting ahead (ControlLoopConfig::lead_ticks): a server that takes 30 ms (one and a
// half ticks) per chunk. Requested after the last row (lead 0), every chunk makes the arm
// hold; requested while rows of the current chunk remain (the automatic lead from the
// measured latency), only the first chunk of the episode is waited for. Either way each
// request reports exactly the rows sent since the previous one, and each new chunk starts
// at the row matching the rows sent since its observation was read (WalkChunk's rows are
// absolute positions from the observed state, so the arm walks on by exactly 0.01 per row:
// a start one row early repeats a position, one row late skips one).
struct LeadRun {
  EpisodeReport report;
  std::vector<ChunkRequest> requests;
  std::vector<float> joint0;  // joint 0 of every command the arm received
};

LeadRun RunWithLead(int lead_ticks, int ticks) {
  const SafetyLimits limits = TwoJointLimits();
  RecordingArm arm(limits);
  FakePolicyConnection policy(WalkChunk);
  policy.set_delay_ms(30);
  FreeTask task;
  ControlLoopConfig config = FastConfig(ticks);
  config.lead_ticks = lead_ticks;
  ControlLoop loop(config, limits, &arm, &policy, &task);
  auto report = loop.RunEpisode("ep-lead");
  EXPECT_TRUE(report.ok()) << report.status().ToString();
  LeadRun run;
  if (!report.ok()) return run;
  run.report = *report;
  run.requests = policy.Requests();
  for (const JointCommand& c : arm.commands) run.joint0.push_back(c.position[0]);
  EXPECT_EQ(static_cast<int>(arm.commands.size()), run.report.rows_sent);
  return run;
}

void ExpectExactReportsAndAlignedStarts(const LeadRun& run) {
  std::vector<float> reported;
  for (const ChunkRequest& r : run.requests) {
    ASSERT_EQ(r.executed.size(), static_cast<std::size_t>(r.n_exec) * 3);
    reported.insert(reported.end(), r.executed.begin(), r.executed.end());
  }
  EXPECT_EQ(reported, run.report.executed) << "the reported rows are exactly the rows sent, in order";
  // Commands walk up 0.01 per row, across every takeover.
  ASSERT_GT(run.joint0.size(), 20u);
  for (std::size_t i = 1; i < run.joint0.size(); ++i) {
    const float step = run.joint0[i] - run.joint0[i - 1];
    EXPECT_NEAR(step, 0.01f, 1e-4f) << "row " << i;
  }
}

TEST(ControlLoop, RequestingAheadRemovesTheHoldsOfASlowServer) {
  constexpr int kTicks = 60;
  const LeadRun at_boundary = RunWithLead(0, kTicks);
  const LeadRun ahead = RunWithLead(-1, kTicks);
  std::printf("lead 0: %s\nlead auto: %s\n", at_boundary.report.Summary().c_str(), ahead.report.Summary().c_str());
  // Lead 0: each chunk arrives a tick or two after the previous one ran out.
  EXPECT_GE(at_boundary.report.held_ticks, 10);
  EXPECT_GE(at_boundary.report.late_chunks, 6);
  // Ahead: the first chunk is waited for (30 ms: two ticks), later ones are already there;
  // one late chunk is tolerated for a scheduling hiccup on a loaded machine.
  EXPECT_LE(ahead.report.late_chunks, 1);
  EXPECT_LE(ahead.report.held_ticks, 3 + 2 * ahead.report.late_chunks);
  EXPECT_EQ(ahead.report.held_ticks + ahead.report.rows_sent, kTicks);
  EXPECT_GE(ahead.report.max_lead_ticks, 2) << "30 ms + 10 ms margin at 20 ms ticks: two rows ahead";
  EXPECT_LE(ahead.report.max_lead_ticks, 3);
  // Each chunk runs n_exec (4) rows, so once the lead is steady every request reports 4
  // rows; the first chunk's request goes out `lead` rows early (fewer), and so does one
  // whose lead grew with the measured latency.
  ASSERT_GE(ahead.requests.size(), 8u);
  EXPECT_EQ(ahead.requests.front().n_exec, 0);
  EXPECT_TRUE(ahead.requests.back().end_episode);
  int full = 0;
  for (std::size_t i = 1; i + 1 < ahead.requests.size(); ++i) {
    EXPECT_GE(ahead.requests[i].n_exec, 1) << "request " << i;
    EXPECT_LE(ahead.requests[i].n_exec, 4) << "request " << i;
    full += ahead.requests[i].n_exec == 4;
  }
  EXPECT_GE(full, static_cast<int>(ahead.requests.size()) - 5);
  ExpectExactReportsAndAlignedStarts(at_boundary);
  ExpectExactReportsAndAlignedStarts(ahead);
}

TEST(ControlLoop, LeadTicksOutsideTheChunkIsRefused) {
  ControlLoopConfig config = FastConfig(10);
  config.lead_ticks = config.n_exec;
  EXPECT_EQ(config.Validate().code(), StatusCode::kInvalidArgument);
  config.lead_ticks = -2;
  EXPECT_EQ(config.Validate().code(), StatusCode::kInvalidArgument);
  config.lead_ticks = config.n_exec - 1;
  EXPECT_TRUE(config.Validate().ok());
}

TEST(ControlLoop, EmergencyStopDampsWithinOneTick) {
  const SafetyLimits limits = TwoJointLimits();
  RecordingArm arm(limits);
  FakePolicyConnection policy(WalkChunk);
  FreeTask task;
  ControlLoop loop(FastConfig(500), limits, &arm, &policy, &task);
  TestClock::time_point stop_at{};
  std::thread stopper([&] {
    std::this_thread::sleep_for(std::chrono::milliseconds(300));
    stop_at = TestClock::now();
    loop.EmergencyStop();
  });
  auto report = loop.RunEpisode("ep-estop");
  stopper.join();
  ASSERT_TRUE(report.ok());
  EXPECT_EQ(report->stop, StopReason::kEmergencyStop);
  EXPECT_TRUE(arm.damping());
  const double ms = std::chrono::duration<double, std::milli>(arm.damp_time - stop_at).count();
  EXPECT_GE(ms, 0.0);
  EXPECT_LE(ms, kPeriodMs + 10.0);
  for (const auto& t : arm.command_times) EXPECT_LE(t, arm.damp_time);
  EXPECT_LT(report->ticks, 100);
}

TEST(ControlLoop, AnOverrunTickTriggersWatchdogDamping) {
  const SafetyLimits limits = TwoJointLimits();
  RecordingArm arm(limits);
  FakePolicyConnection policy(WalkChunk);
  FreeTask task;
  TestClock::time_point stall_at{};
  bool damped_during_stall = false;
  task.on_tick = [&](int tick) {
    if (tick == 20) {
      stall_at = TestClock::now();
      std::this_thread::sleep_for(std::chrono::milliseconds(250));  // the loop thread is stuck
      damped_during_stall = arm.damping();
    }
  };
  ControlLoopConfig config = FastConfig(200);
  config.watchdog_periods = 3.0;  // 60 ms
  ControlLoop loop(config, limits, &arm, &policy, &task);
  auto report = loop.RunEpisode("ep-stall");
  ASSERT_TRUE(report.ok());
  EXPECT_EQ(report->stop, StopReason::kWatchdog);
  EXPECT_TRUE(damped_during_stall);  // the watchdog did not wait for the stuck thread
  const double ms = std::chrono::duration<double, std::milli>(arm.damp_time - stall_at).count();
  EXPECT_GE(ms, 40.0);   // not before the tick was overdue
  EXPECT_LE(ms, 200.0);  // 60 ms limit, 5 ms polls, slack for a loaded machine
  for (const auto& t : arm.command_times) EXPECT_LE(t, arm.damp_time);
}

TEST(ControlLoop, AStaleArmStateDampsTheArm) {
  auto sim = SimArm::Create(PackingScene::ArmConfig(mock::PackingTaskConfig{}));
  ASSERT_TRUE(sim.ok());
  SimFaults faults;
  faults.stale_state = true;
  (*sim)->SetFaults(faults);
  FakePolicyConnection policy(WalkChunk);
  FreeTask task;
  ControlLoopConfig config = FastConfig(100);
  config.stale_state_ticks = 5;
  ControlLoop loop(config, TwoJointLimits(), sim->get(), &policy, &task);
  auto report = loop.RunEpisode("ep-stale");
  ASSERT_TRUE(report.ok());
  EXPECT_EQ(report->stop, StopReason::kStaleState);
  EXPECT_EQ(report->ticks, 5);
  EXPECT_TRUE((*sim)->damping());
}

// An oracle policy for the packing scene: the scripted expert's plan (carry to the next
// fruit in the correct order, or to the box) from the observed state, as delta rows.
void OracleChunk(const ChunkRequest& request, ChunkReply* reply) {
  const mock::PackingTaskConfig task;
  const Observation& o = request.observation;
  const float* ee = o.Find("observation/ee")->f32.data();
  const float* fruit = o.Find("observation/fruit")->f32.data();
  const float* box = o.Find("observation/box")->f32.data();
  const float* box_flags = o.Find("observation/in_box")->f32.data();
  const int held = static_cast<int>(o.IntOr("observation/held", -2));
  std::array<bool, mock::kFruitCount> in_box{box_flags[0] > 0.5f, box_flags[1] > 0.5f, box_flags[2] > 0.5f};
  reply->horizon = task.horizon;
  reply->row_dim = 3;
  reply->actions.assign(static_cast<std::size_t>(task.horizon) * 3, 0.0f);
  ASSERT_GE(held, -1);
  if (held >= 0) {
    mock::PlanCarry(task, {ee[0], ee[1]}, {box[0], box[1]}, 1.0f, 0.0f, reply->actions.data());
  } else {
    const int next = mock::NextFruitInCorrectOrder(in_box);
    if (next < 0) return;
    mock::PlanCarry(task, {ee[0], ee[1]}, {fruit[2 * next], fruit[2 * next + 1]}, 0.0f, 1.0f, reply->actions.data());
  }
}

TEST(ControlLoop, ThePackingSceneScoresAnOracleEpisodeAsSuccess) {
  const mock::PackingTaskConfig task_config;
  auto sim = SimArm::Create(PackingScene::ArmConfig(task_config));
  ASSERT_TRUE(sim.ok());
  PackingScene scene(sim->get(), task_config);
  ASSERT_TRUE(scene.Reset(3).ok());
  FakePolicyConnection policy(OracleChunk);
  ControlLoopConfig config = FastConfig(200);
  config.n_exec = task_config.n_exec;
  ControlLoop loop(config, PackingScene::Limits(task_config), sim->get(), &policy, &scene);
  auto report = loop.RunEpisode("ep-pack");
  ASSERT_TRUE(report.ok()) << report.status().ToString();
  EXPECT_EQ(report->stop, StopReason::kTaskDone) << report->Summary();
  const mock::EpisodeOutcome outcome = scene.outcome();
  EXPECT_TRUE(outcome.success) << "packed " << outcome.packed.size() << " in " << outcome.steps << " steps";
  EXPECT_EQ(outcome.packed, (std::vector<int>{0, 1, 2}));
}

}  // namespace
}  // namespace traceflow::bridge
