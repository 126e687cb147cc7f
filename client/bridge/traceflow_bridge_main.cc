// traceflow-bridge: the robot's control loop as a separate client (SPEC §11,
// docs/bridge.md). Runs episodes against a policy server (WebSocket, openpi protocol), ends
// each with end_episode, asks for the label (the operator in the terminal, or the simulated
// scene's success check with --label-from sim), sends it to the bank with FinishEpisode,
// and writes each episode locally as an HDF5 trace file (robomimic layout).
//
//   traceflow-bridge --arm sim --policy ws://127.0.0.1:8000 --bank-endpoint tcp://127.0.0.1:5555
//       --episodes 10 --label-from sim --record-dir episodes/
//   traceflow-bridge --config bridge.toml
#include <CLI/CLI.hpp>

#include <atomic>
#include <chrono>
#include <csignal>
#include <poll.h>
#include <thread>
#include <unistd.h>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <memory>
#include <string>
#include <vector>

#include "client/admin/trace_files.h"
#include "client/bridge/camera_source.h"
#include "client/bridge/control_loop.h"
#include "client/bridge/packing_scene.h"
#include "client/bridge/sim_arm.h"
#include "client/bridge/websocket_policy_connection.h"
#include "client/trace_bank_client.h"
#ifdef TRACEFLOW_HAVE_V4L2
#include "client/bridge/v4l2_camera.h"
#endif
#ifdef TRACEFLOW_HAVE_ARX5
#include "client/bridge/arx5_arm.h"
#endif

namespace {

using namespace traceflow;
using namespace traceflow::bridge;

std::atomic<ControlLoop*> g_loop{nullptr};
std::atomic<int> g_interrupts{0};  // lock-free: safe in a signal handler

extern "C" void OnSigint(int) {
  const int n = g_interrupts.fetch_add(1) + 1;
  if (ControlLoop* loop = g_loop.load()) loop->EmergencyStop();  // async-signal-safe: an atomic store
  if (n >= 2) std::_Exit(130);
}

// A task for a real arm: the arm's joints and gripper as the observation; the episode ends
// at the tick limit (or an emergency stop). Cameras would add images here (CameraSource).
class ArmStateTask : public EpisodeTask {
 public:
  ArmStateTask(int dof, std::string prompt) : dof_(dof), prompt_(std::move(prompt)) {}
  Status Fill(const ArmState& arm, Observation* observation) override {
    float* s = observation->Array("observation/state", ObservationArray::Dtype::kFloat32, {dof_ + 1}).f32.data();
    for (int j = 0; j < dof_; ++j) s[j] = arm.position[j];
    s[dof_] = arm.gripper;
    observation->SetString("prompt", prompt_);
    return Status::Ok();
  }
  Status AfterTick(const ArmState&, bool) override { return Status::Ok(); }
  bool done() const override { return false; }

 private:
  int dof_;
  std::string prompt_;
};

// The emergency-stop key: while an episode runs, a line starting with 'e' on a terminal's
// stdin stops it (damping). Polls, so it ends promptly when the episode does; it reads
// nothing once stopped, so the label prompt gets the terminal back.
class EstopKey {
 public:
  EstopKey(ControlLoop* loop, bool enabled) : loop_(loop) {
    if (enabled) thread_ = std::thread([this] { Run(); });
  }
  ~EstopKey() {
    stop_.store(true);
    if (thread_.joinable()) thread_.join();
  }

 private:
  void Run() {
    std::string line;
    while (!stop_.load()) {
      pollfd fd{0, POLLIN, 0};
      if (::poll(&fd, 1, 50) <= 0 || (fd.revents & POLLIN) == 0) continue;
      char c = 0;
      if (::read(0, &c, 1) != 1) return;
      if (c == '\n') {
        if (!line.empty() && (line[0] == 'e' || line[0] == 'E')) {
          loop_->EmergencyStop();
          std::cout << "emergency stop (key)\n" << std::flush;
        }
        line.clear();
      } else {
        line += c;
      }
    }
  }
  ControlLoop* loop_;
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

enum class Label { kSuccess, kFailure, kDiscard };

Label AskOperator(int episode) {
  while (true) {
    std::cout << "episode " << episode << ": label? [s]uccess / [f]ailure / [d]iscard: " << std::flush;
    std::string answer;
    if (!std::getline(std::cin, answer)) return Label::kDiscard;
    if (answer == "s" || answer == "success") return Label::kSuccess;
    if (answer == "f" || answer == "failure") return Label::kFailure;
    if (answer == "d" || answer == "discard") return Label::kDiscard;
  }
}

const char* LabelName(Label l) { return l == Label::kSuccess ? "success" : l == Label::kFailure ? "failure" : "discard"; }

// The episode as a trace file: executed rows, the gripper column, the scene's head inputs.
Status WriteEpisodeFile(const std::string& path, const std::string& task, const EpisodeReport& report, int row_dim,
                        const std::vector<float>& head_inputs, int head_dim, Label label, const std::string& meta) {
  bank::StoredTrace trace;
  trace.data.task = task;
  trace.data.outcome = label == Label::kSuccess ? bank::Outcome::kSuccess : bank::Outcome::kFailure;
  trace.data.source = bank::Source::kRollout;
  trace.data.metadata_json = meta;
  trace.data.length = report.rows_sent;
  trace.data.actions = report.executed;
  for (int r = 0; r < report.rows_sent; ++r) trace.data.gripper.push_back(report.executed[r * row_dim + row_dim - 1]);
  if (head_dim > 0 && head_inputs.size() == static_cast<std::size_t>(report.rows_sent) * head_dim) {
    trace.data.head_inputs = head_inputs;
  }
  admin::Hdf5ExportOptions options;
  options.overwrite = true;
  return admin::WriteHdf5Traces(path, {trace}, options);
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"traceflow-bridge: the robot's control loop against a TraceFlow (or openpi) policy server"};
  app.set_config("--config", "", "TOML file of these options (long names as keys; docs/bridge.md)");
  std::string arm_kind;
  std::string policy_uri = "ws://127.0.0.1:8000";
  std::string bank_endpoint;
  int episodes = 1;
  std::string label_from = "terminal";
  double rate_hz = 50.0;
  int n_exec = 5;
  int max_ticks = 0;
  int lead_ticks = -1;
  double lead_margin_ms = 10.0;
  std::uint64_t seed = 1;
  std::string task = "packing";
  std::string guidance;
  std::string record_dir;
  std::string summary_json;
  std::string episode_prefix;
  double connect_timeout_s = 30.0;
  std::string arx5_model, arx5_interface;
  std::vector<std::string> camera_specs;
  int image_size = 224;
  app.add_option("--arm", arm_kind, "sim (the packing scene on SimArm) or arx5")->required()->check(CLI::IsMember({"sim", "arx5"}));
  app.add_option("--policy", policy_uri, "policy server URI")->capture_default_str();
  app.add_option("--bank-endpoint", bank_endpoint, "tracebank-server endpoint for labels (FinishEpisode); empty: no labels sent");
  app.add_option("--episodes", episodes, "episodes to run")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--label-from", label_from, "terminal (ask the operator) or sim (the scene's success check)")
      ->capture_default_str()->check(CLI::IsMember({"terminal", "sim"}));
  app.add_option("--rate-hz", rate_hz, "control rate")->capture_default_str();
  app.add_option("--n-exec", n_exec, "rows of each chunk executed")->capture_default_str();
  app.add_option("--lead-ticks", lead_ticks,
                 "request the next chunk when this many rows of the current one remain (-1: from the measured "
                 "chunk latency + --lead-margin-ms; 0: after the last row)")
      ->capture_default_str();
  app.add_option("--lead-margin-ms", lead_margin_ms, "margin over the measured chunk latency for --lead-ticks -1")
      ->capture_default_str();
  app.add_option("--max-ticks", max_ticks, "tick limit per episode (0: the task's step limit + 60 for sim, 1500 for a robot)");
  app.add_option("--seed", seed, "first layout seed of the simulated scene (episode i uses seed + i)")->capture_default_str();
  app.add_option("--task", task, "traceflow/task sent with every request")->capture_default_str();
  app.add_option("--guidance", guidance, "traceflow/guidance: on, off, or empty (the server's choice)")
      ->check(CLI::IsMember({"", "on", "off"}));
  app.add_option("--record-dir", record_dir, "write each episode as <dir>/<episode>.hdf5 (robomimic layout)");
  app.add_option("--summary-json", summary_json, "write the run's per-episode results as JSON here");
  app.add_option("--episode-prefix", episode_prefix, "prefix of traceflow/episode keys (default: bridge-<pid>-<time>)");
  app.add_option("--connect-timeout", connect_timeout_s, "seconds to wait for the policy server at start")->capture_default_str();
  app.add_option("--arx5-model", arx5_model, "ARX robot model: X5, L5, X5_umi, X5_iphumi, L5_umi or L5_iphumi (required with --arm arx5; no default)");
  app.add_option("--arx5-interface", arx5_interface, "arx5-sdk interface: can* (USB-CAN) or en*/eth* (EtherCAT-CAN), e.g. can0 (required with --arm arx5; no default)");
  app.add_option("--camera", camera_specs,
                 "KEY=SOURCE, repeatable: an image under observation key KEY (e.g. observation/image), SOURCE "
                 "scene (sim: the scene seen from above), synthetic (a moving gradient) or v4l2:/dev/videoN");
  app.add_option("--image-size", image_size, "images are resized with padding to this square size (openpi: 224)")
      ->capture_default_str()
      ->check(CLI::Range(16, 2048));
  CLI11_PARSE(app, argc, argv);
  if (arm_kind == "arx5" && label_from == "sim") {
    std::cerr << "error: --label-from sim needs --arm sim\n";
    return 2;
  }

  const mock::PackingTaskConfig task_config;
  std::unique_ptr<SimArm> sim;
  std::unique_ptr<PackingScene> scene;
  std::unique_ptr<RobotArm> real_arm;
  std::unique_ptr<ArmStateTask> real_task;
  RobotArm* arm = nullptr;
  EpisodeTask* episode_task = nullptr;
  SafetyLimits limits;
  if (arm_kind == "sim") {
    Result<std::unique_ptr<SimArm>> created = SimArm::Create(PackingScene::ArmConfig(task_config));
    if (!created.ok()) {
      std::cerr << "error: " << created.status().ToString() << "\n";
      return 1;
    }
    sim = std::move(*created);
    scene = std::make_unique<PackingScene>(sim.get(), task_config);
    arm = sim.get();
    episode_task = scene.get();
    limits = PackingScene::Limits(task_config);
    if (max_ticks == 0) max_ticks = task_config.max_steps + 60;
  } else {
#ifdef TRACEFLOW_HAVE_ARX5
    Arx5ArmConfig arx5_config;
    arx5_config.model = arx5_model;
    arx5_config.interface = arx5_interface;
    arx5_config.rate_hz = rate_hz;  // commands are stamped one tick ahead
    Result<std::unique_ptr<Arx5Arm>> created = Arx5Arm::Create(arx5_config);
    if (!created.ok()) {
      std::cerr << "error: " << created.status().ToString() << "\n";
      return 1;
    }
    limits = (*created)->Limits(rate_hz);
    real_task = std::make_unique<ArmStateTask>((*created)->dof(), task);
    real_arm = std::move(*created);
    arm = real_arm.get();
    episode_task = real_task.get();
    if (max_ticks == 0) max_ticks = 1500;
#else
    (void)arx5_model;
    (void)arx5_interface;
    std::cerr << "error: this traceflow-bridge was built without arx5-sdk (-DTRACEFLOW_WITH_ARX5=ON -DARX5_SDK_DIR=...)\n";
    return 2;
#endif
  }

  std::optional<client::TraceBankClient> bank;
  if (!bank_endpoint.empty()) {
    client::ClientOptions options;
    options.endpoint = bank_endpoint;
    options.deadline = std::chrono::milliseconds(2000);
    Result<client::TraceBankClient> created = client::TraceBankClient::Create(options);
    if (!created.ok()) {
      std::cerr << "error: " << created.status().ToString() << "\n";
      return 1;
    }
    bank.emplace(std::move(*created));
  }
  if (!record_dir.empty()) std::filesystem::create_directories(record_dir);
  if (episode_prefix.empty()) {
    episode_prefix = "bridge-" + std::to_string(::getpid()) + "-" +
                     std::to_string(std::chrono::system_clock::now().time_since_epoch().count() / 1000000);
  }

  WebSocketPolicyOptions ws_options;
  ws_options.uri = policy_uri;
  WebSocketPolicyConnection policy(ws_options);
  if (Status s = policy.Start(); !s.ok()) {
    std::cerr << "error: " << s.ToString() << "\n";
    return 2;
  }
  if (!policy.WaitConnected(connect_timeout_s)) {
    std::cerr << "error: no policy server at " << policy_uri << ": " << policy.last_error() << "\n";
    return 1;
  }
  const PolicyMetadata meta = policy.metadata();
  if (meta.action_dim > 0 && meta.action_dim != limits.dof + 1) {
    std::cerr << "error: the policy's action_dim is " << meta.action_dim << ", the arm takes " << limits.dof + 1 << "\n";
    return 1;
  }
  std::cout << "connected to " << policy_uri << " (horizon " << meta.action_horizon << ", action_dim "
            << meta.action_dim << (meta.traceflow ? ", bank " + meta.bank : std::string(", plain openpi")) << ")\n";

  // Cameras: their frames join the task's observations (uint8 [S, S, 3], resized with padding).
  std::vector<std::unique_ptr<CameraSource>> cameras;
  std::vector<std::pair<std::string, CameraSource*>> camera_keys;
  for (const std::string& spec : camera_specs) {
    const auto eq = spec.find('=');
    const std::string key = eq == std::string::npos ? "" : spec.substr(0, eq);
    const std::string source = eq == std::string::npos ? "" : spec.substr(eq + 1);
    if (key.empty() || source.empty()) {
      std::cerr << "error: --camera wants KEY=SOURCE, got '" << spec << "'\n";
      return 2;
    }
    if (source == "scene") {
      if (!scene) {
        std::cerr << "error: --camera " << key << "=scene needs --arm sim\n";
        return 2;
      }
      cameras.push_back(std::make_unique<PackingSceneCamera>(scene.get()));
    } else if (source == "synthetic") {
      cameras.push_back(std::make_unique<SyntheticCamera>(480, 640));
    } else if (source.rfind("v4l2:", 0) == 0) {
#ifdef TRACEFLOW_HAVE_V4L2
      V4l2CameraConfig camera_config;
      camera_config.device = source.substr(5);
      Result<std::unique_ptr<V4l2Camera>> opened = V4l2Camera::Open(camera_config);
      if (!opened.ok()) {
        std::cerr << "error: " << opened.status().ToString() << "\n";
        return 1;
      }
      cameras.push_back(std::move(*opened));
#else
      std::cerr << "error: this traceflow-bridge was built without V4L2 (-DTRACEFLOW_WITH_V4L2=ON)\n";
      return 2;
#endif
    } else {
      std::cerr << "error: unknown camera source '" << source << "' (scene, synthetic, v4l2:/dev/videoN)\n";
      return 2;
    }
    camera_keys.emplace_back(key, cameras.back().get());
  }
  std::unique_ptr<CameraObservation> with_cameras;
  if (!camera_keys.empty()) {
    with_cameras = std::make_unique<CameraObservation>(episode_task, camera_keys, image_size, image_size);
    episode_task = with_cameras.get();
  }

  ControlLoopConfig loop_config;
  loop_config.rate_hz = rate_hz;
  loop_config.n_exec = n_exec;
  loop_config.lead_ticks = lead_ticks;
  loop_config.lead_margin_ms = lead_margin_ms;
  loop_config.max_ticks = max_ticks;
  loop_config.task = task;
  loop_config.guidance = guidance;
  ControlLoop loop(loop_config, limits, arm, &policy, episode_task);
  g_loop.store(&loop);
  std::signal(SIGINT, OnSigint);
  const bool estop_key = ::isatty(0) != 0;
  if (estop_key) std::cout << "emergency stop: Ctrl-C, or type e and Enter while an episode runs\n";

  int successes = 0, wrong = 0, labeled = 0, failed_labels = 0, truncated_episodes = 0;
  std::ofstream summary;
  if (!summary_json.empty()) summary.open(summary_json);
  if (summary) summary << "{\"episodes\": [\n";
  int exit_code = 0;
  for (int e = 0; e < episodes; ++e) {
    const std::string key = episode_prefix + "-" + std::to_string(e);
    if (scene) {
      if (Status s = scene->Reset(seed + static_cast<std::uint64_t>(e)); !s.ok()) {
        std::cerr << "error: " << s.ToString() << "\n";
        return 1;
      }
    } else if (Status s = arm->GoHome(); !s.ok()) {
      std::cerr << "error: going home: " << s.ToString() << "\n";
      return 1;
    }
    Result<EpisodeReport> report = [&] {
      EstopKey key_watch(&loop, estop_key);
      return loop.RunEpisode(key);
    }();
    if (!report.ok()) {
      std::cerr << "error: " << report.status().ToString() << "\n";
      return 1;
    }
    std::cout << "episode " << e << " (" << key << "): " << report->Summary() << "\n";
    Label label = Label::kDiscard;
    bool wrong_sequence = false;
    if (report->stop == StopReason::kEmergencyStop || report->stop == StopReason::kWatchdog ||
        report->stop == StopReason::kStaleState || report->stop == StopReason::kArmError) {
      std::cout << "episode " << e << " stopped (" << StopReasonName(report->stop) << "): discarded\n";
      exit_code = 3;
    } else if (label_from == "sim") {
      const mock::EpisodeOutcome outcome = scene->outcome();
      label = outcome.success ? Label::kSuccess : Label::kFailure;
      wrong_sequence = outcome.wrong_sequence;
    } else {
      label = AskOperator(e);
    }
    successes += label == Label::kSuccess ? 1 : 0;
    wrong += wrong_sequence ? 1 : 0;
    // The label goes to the bank with the rows the arm executed per server episode: the bank
    // compares them with what it stored (a mismatch: truncated). A fragment of a rollout
    // split by a reconnect, or one whose end_episode reached no server, is sent truncated:
    // listed as such, never stacked (docs/bridge.md, "Episode integrity").
    std::string sent = "not sent";
    if (label != Label::kDiscard && bank && !report->episode_ids.empty()) {
      int ok = 0, truncated = 0;
      std::string failure;
      for (const EpisodeLabel& l : LabelsForEpisode(*report, label == Label::kSuccess)) {
        v1::FinishEpisodeRequest request;
        request.set_episode_id(l.episode_id);
        request.set_success(l.success);
        request.set_executed_steps(l.executed_steps);
        request.set_truncated(l.truncated);
        request.set_truncated_reason(l.truncated_reason);
        Result<v1::FinishEpisodeReply> finished = bank->FinishEpisode(request);
        if (finished.ok()) {
          ++ok;
          truncated += finished->episode().truncated() ? 1 : 0;
        } else if (finished.status().code() == StatusCode::kNotFound && l.executed_steps == 0) {
          // A server episode under which the arm executed nothing: the bank discards such an
          // episode when its session closes (docs/stacking.md, "Truncated episodes").
        } else {
          failure = finished.status().ToString();
          ++failed_labels;
        }
      }
      if (ok > 0) ++labeled;
      truncated_episodes += truncated;
      sent = failure.empty() ? "sent" : "failed: " + failure;
      if (truncated > 0) sent += ", truncated: " + std::to_string(truncated) + " of " + std::to_string(ok);
    }
    std::cout << "episode " << e << ": label " << LabelName(label) << " (bank: " << sent << ")\n";
    if (!record_dir.empty() && report->rows_sent > 0) {
      const std::string path = record_dir + "/" + key + ".hdf5";
      const std::string meta_json = "{\"episode\": \"" + key + "\", \"label\": \"" + LabelName(label) + "\"}";
      Status w = WriteEpisodeFile(path, task, *report, limits.dof + 1, scene ? scene->head_inputs() : std::vector<float>{},
                                  scene ? scene->head_input_dim() : 0, label, meta_json);
      if (!w.ok()) std::cerr << "warning: " << w.ToString() << "\n";
    }
    if (summary) {
      summary << (e ? ",\n" : "") << "  {\"episode\": \"" << key << "\", \"label\": \"" << LabelName(label)
              << "\", \"wrong_sequence\": " << (wrong_sequence ? "true" : "false")
              << ", \"episode_id\": " << (report->episode_ids.empty() ? -1 : report->episode_ids[0])
              << ", \"rows\": " << report->rows_sent << ", \"held_ticks\": " << report->held_ticks
              << ", \"ticks\": " << report->ticks << ", \"tick_error_p99_ms\": " << report->tick_error_p99_ms
              << ", \"chunk_latency_p50_ms\": " << report->chunk_latency_p50_ms << "}";
    }
    if (loop.emergency_stopped()) break;
  }
  g_loop.store(nullptr);
  if (summary) summary << "\n]}\n";
  std::cout << "summary: episodes " << episodes << ", success " << successes << ", wrong_sequence " << wrong
            << ", labels sent " << labeled << ", label failures " << failed_labels << ", truncated " << truncated_episodes
            << ", policy requests failed "
            << policy.failed_requests() << ", policy connections failed " << policy.failed_attempts() << "\n";
  return exit_code;
}
