// The robot bridge end to end (SPEC §11, docs/bridge.md): a real tracebank-server with a
// bank of a few expert demonstrations, a real traceflow-policy-server (child processes, free
// loopback ports), and the bridge's ControlLoop in this process on a SimArm playing the
// packing scene, through the WebSocket connection. A whole episode runs; the bank holds it
// with exactly the rows the arm received (read back from the bank's SQLite file through
// TraceStore); the label arrives; after `stack`, the next episode retrieves the stacked
// round (windows beyond what round 0 can give). The policy server SIGKILLed mid-episode: the
// arm runs out the chunk it has and holds at the next tick, the loop keeps its rate, and the bridge reconnects to the
// restarted server (a new server episode).
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "bank/trace_store.h"
#include "client/admin/trace_files.h"
#include "client/bridge/control_loop.h"
#include "client/bridge/packing_scene.h"
#include "client/bridge/sim_arm.h"
#include "client/bridge/websocket_policy_connection.h"
#include "client/trace_bank_client.h"
#include "proto/tensor_codec.h"
#include "sim/packing_mock/packing_policy.h"
#include "sim/packing_mock/random.h"
#include "sim/packing_mock/vlm_features.h"
#include "tests/server/server_process.h"
#include "tests/support/temp_dir.h"

#if defined(TRACEFLOW_POLICY_SERVER_BINARY)

namespace traceflow {
namespace {

using namespace std::chrono_literals;
using server::testing::ReadFile;
using server::testing::ServerProcess;
using server::testing::StartChild;

constexpr char kBank[] = "bridge";
constexpr int kDemos = 4;

// A SimArm that remembers every command it was sent (the rows "the arm received").
class CommandLog : public bridge::RobotArm {
 public:
  explicit CommandLog(bridge::SimArm* arm) : arm_(arm) {}
  int dof() const override { return arm_->dof(); }
  Status ReadState(bridge::ArmState* s) override { return arm_->ReadState(s); }
  Status SendCommand(const bridge::JointCommand& c) override {
    commands.push_back(c);
    command_times.push_back(std::chrono::steady_clock::now());
    return arm_->SendCommand(c);
  }
  Status Hold() override {
    hold_times.push_back(std::chrono::steady_clock::now());
    return arm_->Hold();
  }
  Status Damp() override { return arm_->Damp(); }
  Status GoHome() override { return arm_->GoHome(); }
  std::vector<bridge::JointCommand> commands;
  std::vector<std::chrono::steady_clock::time_point> command_times;
  std::vector<std::chrono::steady_clock::time_point> hold_times;

 private:
  bridge::SimArm* arm_;
};

void MakeBank(client::TraceBankClient& admin, const std::string& head_path) {
  ASSERT_TRUE(mock::WriteRandomHead(head_path, mock::RandomHeadConfig{}).ok());
  v1::CreateBankRequest create;
  create.set_name(kBank);
  create.set_action_dim(mock::kPackingActionDim);
  create.set_anchor_stride(5);
  create.set_head_path(head_path);
  ASSERT_TRUE(admin.CreateBank(create).ok());
  Result<mock::VlmStateEncoder> encoder = mock::VlmStateEncoder::Create(mock::VlmFeatureConfig{});
  ASSERT_TRUE(encoder.ok());
  const mock::PackingTaskConfig task;
  v1::ImportTracesRequest request;
  request.set_bank(kBank);
  for (int i = 0; i < kDemos; ++i) {
    const auto d = static_cast<std::uint64_t>(i);
    Result<mock::Demonstration> demo = mock::RunExpert(task, mock::ExpertConfig{},
                                                       mock::MakeLayout(task, mock::DeriveSeed({11, d, 0})), *encoder,
                                                       mock::DeriveSeed({11, d, 1}));
    ASSERT_TRUE(demo.ok());
    v1::Trace* t = request.add_traces();
    t->set_task("packing");
    t->set_success(true);
    const std::int64_t length = demo->length();
    proto::EncodeTensor(demo->actions, {length, mock::kPackingActionDim}, t->mutable_actions());
    proto::EncodeTensor(demo->gripper, {length}, t->mutable_gripper());
    proto::EncodeTensor(demo->states, {length, encoder->state_dim()}, t->mutable_head_inputs());
  }
  Result<v1::ImportTracesReply> imported = admin.ImportTraces(request);
  ASSERT_TRUE(imported.ok()) << imported.status().ToString();
}

// The bank server with the demo bank and the policy server on free loopback ports.
struct Servers {
  explicit Servers(const std::string& dir) : work(dir), bank(dir) {}
  void Start() {
    ASSERT_TRUE(bank.Start({}));
    client::ClientOptions copts;
    copts.endpoint = bank.endpoint();
    copts.deadline = 10s;
    Result<client::TraceBankClient> created = client::TraceBankClient::Create(copts);
    ASSERT_TRUE(created.ok());
    admin.emplace(std::move(*created));
    ASSERT_NO_FATAL_FAILURE(MakeBank(*admin, work + "/head.safetensors"));
    StartPolicyServer("0");
  }
  // Starts traceflow-policy-server on `port_arg` ("0": a free one) and reads its port.
  // `from_short_thread`: called from a thread that ends before the test does; the child then
  // does not take PR_SET_PDEATHSIG, which Linux ties to the starting thread (the ChildProcess
  // still kills it when `policy` goes).
  void StartPolicyServer(const std::string& port_arg, bool from_short_thread = false) {
    const std::string port_file = work + "/policy.port";
    std::filesystem::remove(port_file);
    port.clear();
    process::SpawnOptions options;
    options.argv = {TRACEFLOW_POLICY_SERVER_BINARY, "--bank", kBank, "--bank-endpoint", bank.endpoint(),
                    "--port", port_arg, "--port-file", port_file};
    options.log_path = work + "/policy.log";
    options.die_with_parent = !from_short_thread;
    const Status started = policy.Start(options);
    ASSERT_TRUE(started.ok()) << started.ToString();
    Result<std::string> announced = process::WaitForLine(policy, port_file, 20s);
    ASSERT_TRUE(announced.ok()) << announced.status().ToString();
    port = *announced;
  }
  std::string work;
  ServerProcess bank;
  std::optional<client::TraceBankClient> admin;
  process::ChildProcess policy;  // killed (and reaped) before the bank server stops
  std::string port;
};

TEST(BridgeDeployment, AnEpisodeIsRecordedAsSentLabeledAndItsStackedRoundRetrieved) {
  testing::TempDir dir("bridge-deploy");
  Servers servers(dir.path().string());
  ASSERT_NO_FATAL_FAILURE(servers.Start());
  const std::string port = servers.port;
  ServerProcess& bank = servers.bank;
  client::TraceBankClient* admin = &*servers.admin;

  bridge::WebSocketPolicyOptions ws;
  ws.uri = "ws://127.0.0.1:" + port;
  bridge::WebSocketPolicyConnection policy(ws);
  ASSERT_TRUE(policy.Start().ok());
  ASSERT_TRUE(policy.WaitConnected(20.0)) << policy.last_error();
  EXPECT_EQ(policy.metadata().action_dim, 3);

  const mock::PackingTaskConfig task;
  auto sim = bridge::SimArm::Create(bridge::PackingScene::ArmConfig(task));
  ASSERT_TRUE(sim.ok());
  CommandLog arm(sim->get());
  bridge::PackingScene scene(sim->get(), task);
  bridge::ControlLoopConfig config;
  config.n_exec = task.n_exec;
  config.max_ticks = task.max_steps + 60;
  config.task = "packing";
  config.watchdog_periods = 10.0;  // a loaded CI machine must not damp this run
  bridge::ControlLoop loop(config, bridge::PackingScene::Limits(task), &arm, &policy, &scene);

  // Episode 1: round 0 (expert successes only).
  ASSERT_TRUE(scene.Reset(5).ok());
  Result<bridge::EpisodeReport> first = loop.RunEpisode("it-ep-1");
  ASSERT_TRUE(first.ok()) << first.status().ToString();
  EXPECT_EQ(first->stop, bridge::StopReason::kTaskDone) << first->Summary();
  EXPECT_TRUE(first->end_acknowledged);
  ASSERT_EQ(first->episode_ids.size(), 1u) << first->Summary();
  EXPECT_GT(first->guided_chunks, 0) << first->Summary();
  EXPECT_LE(first->max_success_windows, kDemos);
  EXPECT_EQ(first->max_failure_windows, 0);  // round 0 holds no failures
  const mock::EpisodeOutcome outcome = scene.outcome();

  // The label, by episode id, as the bridge sends it: with the rows the arm executed.
  const std::int64_t episode_id = first->episode_ids[0];
  const std::vector<bridge::EpisodeLabel> labels = bridge::LabelsForEpisode(*first, outcome.success);
  ASSERT_EQ(labels.size(), 1u);
  EXPECT_FALSE(labels[0].truncated);
  v1::FinishEpisodeRequest finish;
  finish.set_episode_id(labels[0].episode_id);
  finish.set_success(labels[0].success);
  finish.set_executed_steps(labels[0].executed_steps);
  Result<v1::FinishEpisodeReply> finished = admin->FinishEpisode(finish);
  ASSERT_TRUE(finished.ok()) << finished.status().ToString();
  EXPECT_FALSE(finished->episode().truncated()) << finished->episode().truncated_reason();

  // The bank holds exactly the rows the arm received: the deltas between its commands.
  ASSERT_EQ(arm.commands.size(), static_cast<std::size_t>(first->rows_sent));
  {
    bank::TraceStoreOptions ro;
    ro.read_only = true;
    auto store = bank::TraceStore::Open(bank.db(), ro);
    ASSERT_TRUE(store.ok()) << store.status().ToString();
    Result<bank::EpisodeData> stored = (*store)->ReadEpisode(episode_id);
    ASSERT_TRUE(stored.ok()) << stored.status().ToString();
    ASSERT_EQ(stored->info.length, first->rows_sent);
    ASSERT_EQ(stored->actions.size(), first->executed.size());
    EXPECT_EQ(stored->actions, first->executed);  // bit for bit: what the SafetyStage sent
    float x = arm.commands.empty() ? 0.0f : arm.commands[0].position[0] - first->executed[0];
    for (std::size_t i = 0; i < arm.commands.size(); ++i) {
      const float dx = arm.commands[i].position[0] - x;
      x = arm.commands[i].position[0];
      EXPECT_NEAR(stored->actions[i * 3], dx, 1e-6f) << "row " << i;
      EXPECT_FLOAT_EQ(stored->actions[i * 3 + 2], arm.commands[i].gripper) << "row " << i;
    }
    EXPECT_EQ(stored->info.state, bank::EpisodeState::kLabeled);
  }

  // Stack round 1 (joint: the episode enters whatever its label).
  v1::StackRoundRequest stack;
  stack.set_bank(kBank);
  stack.set_rule(v1::ADMISSION_RULE_JOINT);
  Result<v1::StackRoundReply> stacked = admin->StackRound(stack);
  ASSERT_TRUE(stacked.ok()) << stacked.status().ToString();

  // Episode 2 retrieves the stacked trace: a failure window (round 0 has none), or a
  // success window beyond the kDemos that round 0 holds.
  arm.commands.clear();
  ASSERT_TRUE(scene.Reset(6).ok());
  Result<bridge::EpisodeReport> second = loop.RunEpisode("it-ep-2");
  ASSERT_TRUE(second.ok());
  EXPECT_EQ(second->stop, bridge::StopReason::kTaskDone) << second->Summary();
  if (outcome.success) {
    EXPECT_EQ(second->max_success_windows, kDemos + 1) << second->Summary();
  } else {
    EXPECT_GT(second->max_failure_windows, 0) << second->Summary();
  }
}

// The real policy server SIGKILLed in the middle of an episode, restarted on the same port
// half a second later: no command reaches the arm while it is gone, the arm holds from the
// next tick on, the loop keeps its 50 Hz deadlines, and the bridge reconnects (the rest of
// the episode is a new server episode, "<key>~1") and sends rows again.
TEST(BridgeDeployment, ThePolicyServerKilledMidEpisodeHoldsAndTheBridgeReconnects) {
  testing::TempDir dir("bridge-kill");
  Servers servers(dir.path().string());
  ASSERT_NO_FATAL_FAILURE(servers.Start());
  const std::string port = servers.port;

  bridge::WebSocketPolicyOptions ws;
  ws.uri = "ws://127.0.0.1:" + port;
  bridge::WebSocketPolicyConnection policy(ws);
  ASSERT_TRUE(policy.Start().ok());
  ASSERT_TRUE(policy.WaitConnected(20.0)) << policy.last_error();

  const mock::PackingTaskConfig task;
  auto sim = bridge::SimArm::Create(bridge::PackingScene::ArmConfig(task));
  ASSERT_TRUE(sim.ok());
  CommandLog arm(sim->get());
  bridge::PackingScene scene(sim->get(), task);
  bridge::ControlLoopConfig config;
  config.n_exec = task.n_exec;
  config.max_ticks = 100;  // 2 s: kill at 0.5 s, restart at 1.0 s
  config.task = "packing";
  config.watchdog_periods = 10.0;
  bridge::ControlLoop loop(config, bridge::PackingScene::Limits(task), &arm, &policy, &scene);
  ASSERT_TRUE(scene.Reset(7).ok());

  std::atomic<bool> restarted{false};
  std::chrono::steady_clock::time_point killed_at{}, restarted_at{};
  std::thread killer([&] {
    std::this_thread::sleep_for(500ms);
    killed_at = std::chrono::steady_clock::now();
    servers.policy.Kill();
    std::this_thread::sleep_for(500ms);
    servers.StartPolicyServer(port, /*from_short_thread=*/true);
    restarted_at = std::chrono::steady_clock::now();
    restarted = true;
  });
  const auto t0 = std::chrono::steady_clock::now();
  Result<bridge::EpisodeReport> report = loop.RunEpisode("it-kill");
  const double elapsed_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
  killer.join();
  ASSERT_TRUE(report.ok()) << report.status().ToString();
  ASSERT_TRUE(restarted);
  ASSERT_EQ(servers.port, port) << "restarted on the same port";
  ASSERT_NE(report->stop, bridge::StopReason::kTaskDone) << "the episode must still run at the kill";
  EXPECT_EQ(report->stop, bridge::StopReason::kMaxTicks) << report->Summary();
  EXPECT_EQ(report->ticks, 100);
  // The rate: fixed deadlines, nothing waited on the dead server.
  EXPECT_GE(elapsed_ms, 99 * 20.0);
  EXPECT_LT(elapsed_ms, 100 * 20.0 + 300.0) << report->Summary();
  EXPECT_LT(report->tick_error_p99_ms, 10.0) << report->Summary();
  // After the kill the arm may still run the rows of the chunk it already had (at most
  // n_exec), then holds at the very next tick (within one period plus slack), and no command
  // reaches it from that hold until the restart.
  std::vector<std::chrono::steady_clock::time_point> rows_after_kill;
  for (const auto& t : arm.command_times) {
    if (t > killed_at && t < restarted_at) rows_after_kill.push_back(t);
  }
  std::optional<std::chrono::steady_clock::time_point> first_hold;
  for (const auto& t : arm.hold_times) {
    if (t > killed_at && (!first_hold || t < *first_hold)) first_hold = t;
  }
  ASSERT_TRUE(first_hold.has_value()) << "the arm never held after the kill";
  EXPECT_LE(rows_after_kill.size(), static_cast<std::size_t>(config.n_exec)) << report->Summary();
  std::chrono::steady_clock::time_point last_row = killed_at;
  int after_hold = 0;
  for (const auto& t : rows_after_kill) {
    if (t < *first_hold) last_row = std::max(last_row, t);
    if (t > *first_hold) ++after_hold;
  }
  EXPECT_EQ(after_hold, 0) << "a command reached the arm after it held, before the restart";
  const double hold_delay_ms = std::chrono::duration<double, std::milli>(*first_hold - last_row).count();
  EXPECT_LE(hold_delay_ms, 20.0 + 10.0) << "the arm held " << hold_delay_ms << " ms after its last row";
  // Reconnected: a second server episode, and rows again after the restart.
  EXPECT_EQ(report->reconnects, 1) << report->Summary();
  EXPECT_EQ(report->episode_ids.size(), 2u) << report->Summary();
  int after = 0;
  for (const auto& t : arm.command_times) after += t > restarted_at ? 1 : 0;
  EXPECT_GT(after, 5) << report->Summary();
  std::printf("%s\n", report->Summary().c_str());
}

// Issue 25's case: the policy server SIGKILLed mid-episode and not restarted. The rows of
// the chunk in hand still ran, the last ones never reached any server, and end_episode
// reached none: the bank holds fewer rows than the arm executed. Before, the bridge still
// labeled the one server episode and a stack admitted it (44 rows sent, 39 stored). Now the
// bridge's FinishEpisode carries the executed rows and the truncated mark; the bank records
// the episode truncated, lists it so, and no rule admits it.
TEST(BridgeDeployment, AnEpisodeCutByAPolicyServerKillIsTruncatedNeverStacked) {
  testing::TempDir dir("bridge-truncated");
  Servers servers(dir.path().string());
  ASSERT_NO_FATAL_FAILURE(servers.Start());
  bridge::WebSocketPolicyOptions ws;
  ws.uri = "ws://127.0.0.1:" + servers.port;
  bridge::WebSocketPolicyConnection policy(ws);
  ASSERT_TRUE(policy.Start().ok());
  ASSERT_TRUE(policy.WaitConnected(20.0)) << policy.last_error();
  const mock::PackingTaskConfig task;
  auto sim = bridge::SimArm::Create(bridge::PackingScene::ArmConfig(task));
  ASSERT_TRUE(sim.ok());
  bridge::PackingScene scene(sim->get(), task);
  bridge::ControlLoopConfig config;
  config.n_exec = task.n_exec;
  config.max_ticks = 50;  // 1 s: the kill at 0.5 s
  config.task = "packing";
  config.watchdog_periods = 10.0;
  config.end_episode_timeout_s = 0.3;
  bridge::ControlLoop loop(config, bridge::PackingScene::Limits(task), sim->get(), &policy, &scene);
  ASSERT_TRUE(scene.Reset(7).ok());
  std::thread killer([&] {
    std::this_thread::sleep_for(500ms);
    servers.policy.Kill();
  });
  Result<bridge::EpisodeReport> report = loop.RunEpisode("it-cut");
  killer.join();
  ASSERT_TRUE(report.ok()) << report.status().ToString();
  ASSERT_NE(report->stop, bridge::StopReason::kTaskDone) << "the episode must still run at the kill";
  ASSERT_EQ(report->episode_ids.size(), 1u) << report->Summary();
  EXPECT_FALSE(report->end_acknowledged);
  const std::int64_t episode_id = report->episode_ids[0];

  v1::ListEpisodesRequest list;
  list.set_bank(kBank);
  Result<v1::ListEpisodesReply> before = servers.admin->ListEpisodes(list);
  ASSERT_TRUE(before.ok());
  ASSERT_EQ(before->episodes_size(), 1);
  EXPECT_LT(before->episodes(0).length(), report->rows_sent) << "the rows after the last query never arrived";

  const std::vector<bridge::EpisodeLabel> labels = bridge::LabelsForEpisode(*report, /*success=*/true);
  ASSERT_EQ(labels.size(), 1u);
  EXPECT_TRUE(labels[0].truncated);
  EXPECT_EQ(labels[0].episode_id, episode_id);
  EXPECT_EQ(labels[0].executed_steps, report->rows_sent);
  v1::FinishEpisodeRequest finish;
  finish.set_episode_id(labels[0].episode_id);
  finish.set_success(true);
  finish.set_executed_steps(labels[0].executed_steps);
  finish.set_truncated(labels[0].truncated);
  finish.set_truncated_reason(labels[0].truncated_reason);
  Result<v1::FinishEpisodeReply> finished = servers.admin->FinishEpisode(finish);
  ASSERT_TRUE(finished.ok()) << finished.status().ToString();
  EXPECT_TRUE(finished->episode().truncated());
  // Even without the bridge's mark, the count alone gives it away.
  EXPECT_EQ(finished->episode().executed_steps(), report->rows_sent);

  for (v1::AdmissionRule rule : {v1::ADMISSION_RULE_SUCCESS, v1::ADMISSION_RULE_JOINT}) {
    v1::StackRoundRequest stack;
    stack.set_bank(kBank);
    stack.set_rule(rule);
    stack.set_dry_run(true);
    Result<v1::StackRoundReply> dry = servers.admin->StackRound(stack);
    ASSERT_TRUE(dry.ok()) << dry.status().ToString();
    ASSERT_EQ(dry->episodes_size(), 1);
    EXPECT_FALSE(dry->episodes(0).admitted());
    EXPECT_EQ(dry->truncated(), 1);
  }
  Result<v1::ListEpisodesReply> after = servers.admin->ListEpisodes(list);
  ASSERT_TRUE(after.ok());
  EXPECT_TRUE(after->episodes(0).truncated());
  v1::GetInfoRequest info_request;
  Result<v1::GetInfoReply> info = servers.admin->GetInfo(info_request);
  ASSERT_TRUE(info.ok());
  for (const v1::BankInfo& b : info->banks()) {
    if (b.name() == kBank) {
      EXPECT_EQ(b.truncated_episodes(), 1);
    }
  }
  std::printf("%s; bank length %lld\n", report->Summary().c_str(),
              static_cast<long long>(before->episodes(0).length()));
}

#if defined(TRACEFLOW_BRIDGE_BINARY)
// The traceflow-bridge binary, --label-from sim: its label reaches the bank by episode id,
// and its local HDF5 copy holds the same rows as the bank's recording.
TEST(BridgeDeployment, TheBridgeBinaryLabelsItsEpisodesAndKeepsALocalCopy) {
  testing::TempDir dir("bridge-binary");
  const std::string work = dir.path().string();
  Servers servers(work);
  ASSERT_NO_FATAL_FAILURE(servers.Start());
  const std::string& port = servers.port;
  ServerProcess& bank = servers.bank;
  client::TraceBankClient* admin = &*servers.admin;

  process::ChildProcess bridge;
  ASSERT_TRUE(StartChild(bridge,
                         {TRACEFLOW_BRIDGE_BINARY, "--arm", "sim", "--policy", "ws://127.0.0.1:" + port,
                          "--bank-endpoint", bank.endpoint(), "--label-from", "sim", "--episodes", "1", "--seed", "9",
                          "--episode-prefix", "bin", "--record-dir", work + "/episodes"},
                         work + "/bridge.log"));
  const std::optional<int> rc = bridge.WaitFor(60s);
  ASSERT_TRUE(rc.has_value()) << ReadFile(work + "/bridge.log");
  ASSERT_EQ(*rc, 0) << ReadFile(work + "/bridge.log");
  const std::string out = ReadFile(work + "/bridge.log");
  EXPECT_NE(out.find("(bank: sent)"), std::string::npos) << out;
  const bool success = out.find("label success") != std::string::npos;
  EXPECT_TRUE(success || out.find("label failure") != std::string::npos) << out;

  v1::ListEpisodesRequest list;
  list.set_bank(kBank);
  Result<v1::ListEpisodesReply> episodes = admin->ListEpisodes(list);
  ASSERT_TRUE(episodes.ok());
  ASSERT_EQ(episodes->episodes_size(), 1);
  const v1::Episode& e = episodes->episodes(0);
  ASSERT_TRUE(e.has_success());
  EXPECT_EQ(e.success(), success);

  admin::TraceFileOptions read;
  read.hdf5.keys = "";
  read.hdf5.head_inputs = "obs/head_inputs";
  read.hdf5.gripper = "gripper";
  Result<std::vector<bank::TraceData>> local = admin::ReadTraceFile(work + "/episodes/bin-0.hdf5", read);
  ASSERT_TRUE(local.ok()) << local.status().ToString();
  ASSERT_EQ(local->size(), 1u);
  EXPECT_EQ((*local)[0].outcome == bank::Outcome::kSuccess, success);
  bank::TraceStoreOptions ro;
  ro.read_only = true;
  auto store = bank::TraceStore::Open(bank.db(), ro);
  ASSERT_TRUE(store.ok());
  Result<bank::EpisodeData> stored = (*store)->ReadEpisode(e.episode_id());
  ASSERT_TRUE(stored.ok());
  EXPECT_EQ((*local)[0].actions, stored->actions);  // the local copy = the bank's recording
  EXPECT_EQ((*local)[0].length * 256, static_cast<std::int64_t>((*local)[0].head_inputs.size()));
}
#endif  // TRACEFLOW_BRIDGE_BINARY

}  // namespace
}  // namespace traceflow

#endif  // TRACEFLOW_POLICY_SERVER_BINARY
