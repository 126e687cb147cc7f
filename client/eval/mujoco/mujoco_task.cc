#include "client/eval/mujoco/mujoco_task.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <sstream>
#include <utility>

#include "bank/safetensors.h"
#include "guidance/normalizer.h"
#include "sim/mujoco_packing/demo_writer.h"
#include "sim/mujoco_packing/observation_model.h"
#include "sim/mujoco_packing/packing_env.h"
#include "sim/mujoco_packing/packing_expert.h"
#include "sim/packing_mock/vlm_features.h"
#include "sim/policy/flow_policy.h"
#include "sim/policy/packing_rollout.h"

namespace traceflow::eval {
namespace {

std::string ShippedWeight(const char* name) { return std::string(TRACEFLOW_EVAL_WEIGHTS_DIR) + "/" + name; }

// The T head's causal frame offsets (SPEC §8: the states at -20, -10 and 0 frames).
constexpr std::array<int, 3> kTFrameOffsets = {-20, -10, 0};

struct Shared {
  MujocoTaskOptions options;
  sim::FlowPolicy policy;
  sim::Order order{};
  sim::Order bank_order{};
  sim::RolloutConfig rollout;
  guidance::NormalizationKind normalization = guidance::NormalizationKind::kZScore;
  guidance::NormStats norm_stats;
  bool t_input = false;  // the head reads kTFrameOffsets' states (else one state)
};

// Per step j of a recorded episode (L x v states), the head's input: the states at j + offset
// for each offset, clipped to the episode's start (SPEC §8: missing frames repeat the first),
// concatenated; one state when !t_input. As train_head.py's head_inputs().
std::vector<float> EpisodeHeadInputs(const std::vector<float>& states, int length, std::size_t v,
                                     bool t_input) {
  if (!t_input) return std::vector<float>(states.begin(), states.begin() + static_cast<std::ptrdiff_t>(length * v));
  std::vector<float> out;
  out.reserve(static_cast<std::size_t>(length) * v * kTFrameOffsets.size());
  for (int j = 0; j < length; ++j) {
    for (int o : kTFrameOffsets) {
      const auto src = static_cast<std::size_t>(std::clamp(j + o, 0, length - 1)) * v;
      out.insert(out.end(), states.begin() + static_cast<std::ptrdiff_t>(src),
                 states.begin() + static_cast<std::ptrdiff_t>(src + v));
    }
  }
  return out;
}

// Diagnostics: what a chunk heads for from `state`: the xy end point of its deltas (each
// clipped as the scene clips them) from the current target, and the nearest of the objects
// not yet in the box (0..3) and the box (kNumObjects).
int ChunkTarget(const sim::PackingState& state, const std::vector<float>& robot_chunk, int horizon,
                double max_delta) {
  double x = state.target[0], y = state.target[1];
  for (int h = 0; h < horizon; ++h) {
    const float* a = robot_chunk.data() + static_cast<std::size_t>(h) * sim::kActionDim;
    x += std::clamp(static_cast<double>(a[0]), -max_delta, max_delta);
    y += std::clamp(static_cast<double>(a[1]), -max_delta, max_delta);
  }
  int best = sim::kNumObjects;
  double best_d = std::hypot(x - state.box[0], y - state.box[1]);
  for (int k = 0; k < sim::kNumObjects; ++k) {
    if (state.in_box[static_cast<std::size_t>(k)]) continue;
    const sim::Vec3& o = state.obj[static_cast<std::size_t>(k)];
    const double d = std::hypot(x - o[0], y - o[1]);
    if (d < best_d) {
      best_d = d;
      best = k;
    }
  }
  return best;
}

class MujocoRunner final : public EpisodeRunner {
 public:
  MujocoRunner(std::shared_ptr<const Shared> shared, sim::PackingRollout rollout, guidance::Normalizer normalizer)
      : s_(std::move(shared)), rollout_(std::move(rollout)), normalizer_(std::move(normalizer)) {}

  Result<TaskOutcome> Run(std::uint64_t run_seed, std::uint64_t e, const ChunkFn& chunk) override {
    history_.clear();
    const int horizon = s_->policy.arch().horizon;
    // Diagnostics: the target of a normalized chunk from the scene's state now.
    const auto target = [this, horizon](const float* normalized) {
      robot_.resize(static_cast<std::size_t>(horizon) * sim::kActionDim);
      if (!normalizer_.Unnormalize(normalized, static_cast<std::size_t>(horizon), robot_.data()).ok()) return -1;
      return ChunkTarget(rollout_.state(), robot_, horizon, s_->rollout.env.max_delta);
    };
    const sim::ChunkSource source = [this, &chunk, &target](const sim::RolloutQuery& q, float* out) -> Status {
      if (q.observation == nullptr) return Status::Internal("rollout query without an observation");
      const std::vector<float>& state = q.observation->vlm;
      if (!s_->t_input) {
        const ChunkRequest r{state.data(), state.size(), q.executed, &q.velocity, q.noise, target};
        return chunk(r, out);
      }
      // T input: the states seen at the queries `offset` frames back (the latest query at or
      // before that step; the episode's first before its start).
      history_.emplace_back(q.step, state);
      input_.clear();
      for (int o : kTFrameOffsets) {
        const int want = q.step + o;
        const std::vector<float>* pick = &history_.front().second;
        for (const auto& [step, s] : history_) {
          if (step <= want) pick = &s;
        }
        input_.insert(input_.end(), pick->begin(), pick->end());
      }
      const ChunkRequest r{input_.data(), input_.size(), q.executed, &q.velocity, q.noise, target};
      return chunk(r, out);
    };
    TF_ASSIGN_OR_RETURN(const sim::RolloutResult r, rollout_.Run(run_seed, e, s_->order, source));
    TaskOutcome out;
    out.success = r.score.success;
    out.wrong_order = r.score.wrong_order;
    out.placed = r.score.placed;
    out.steps = r.final_state.step;
    out.entry_order = r.final_state.entry_order;
    out.executed_last = r.executed_last;
    return out;
  }

 private:
  std::shared_ptr<const Shared> s_;
  sim::PackingRollout rollout_;
  guidance::Normalizer normalizer_;  // the policy's action normalizer (diagnostics)
  std::vector<std::pair<int, std::vector<float>>> history_;  // T input: (step, state) per query
  std::vector<float> input_;
  std::vector<float> robot_;
};

std::string Short(const std::string& sha) { return sha.substr(0, 12); }

class MujocoTask final : public EvalTask {
 public:
  explicit MujocoTask(std::shared_ptr<const Shared> shared) : s_(std::move(shared)) {}

  std::string title() const override { return "Ordered packing (MuJoCo, " + bank_task() + ")"; }
  std::string bank_task() const override { return sim::TaskName(s_->order); }
  guidance::ChunkShape shape() const override {
    const sim::FlowPolicyArch& a = s_->policy.arch();
    return {a.horizon, a.action_dim, a.action_dim};
  }
  int gripper_column() const override { return 3; }  // (dx, dy, dz, g)
  int stages() const override { return sim::kNumObjects; }
  int head_input_dim() const override {
    return s_->rollout.observation.vlm_dim * (s_->t_input ? static_cast<int>(kTFrameOffsets.size()) : 1);
  }
  guidance::NormalizationKind normalization() const override { return s_->normalization; }
  guidance::NormStats norm_stats() const override { return s_->norm_stats; }

  Status WriteHead(const std::string& path) const override {
    if (s_->options.head == "random") {
      mock::RandomHeadConfig head;
      head.in_dim = head_input_dim();
      head.out_dim = 64;  // the shipped trained head's token size (fc3: 256 -> 64)
      return mock::WriteRandomHead(path, head);
    }
    const std::string from = HeadPath();
    std::error_code ec;
    std::filesystem::copy_file(from, path, std::filesystem::copy_options::overwrite_existing, ec);
    if (ec)
      return Status::Unavailable("cannot copy the retrieval head " + from + " to " + path + ": " +
                                 ec.message());
    return Status::Ok();
  }

  Result<TaskDemo> Demonstration(int i) const override {
    const MujocoTaskOptions& o = s_->options;
    sim::PackingEnvConfig env_config = s_->rollout.env;
    env_config.max_steps = sim::PackingEnvConfig{}.max_steps;  // the expert's own budget, not --max-steps
    env_config.action_map.gain = o.bank_gain;
    env_config.action_map.offset = o.bank_offset;
    TF_ASSIGN_OR_RETURN(std::unique_ptr<sim::PackingEnv> env, sim::PackingEnv::Create(env_config));
    sim::ObservationModel observer(s_->rollout.observation);
    const sim::Order order = o.bank_mismatch == "order" ? s_->bank_order : s_->order;
    const auto record = [&](int k) {
      const auto kk = static_cast<std::uint64_t>(k);
      return sim::RunExpertEpisode(*env, observer, sim::ExpertConfig{},
                                   sim::SampleLayout(sim::LayoutSeed(o.bank_seed, kk), s_->rollout.layout), order,
                                   o.bank_seed, kk);
    };
    const auto v = static_cast<std::size_t>(s_->rollout.observation.vlm_dim);
    TF_ASSIGN_OR_RETURN(sim::EpisodeRecord keys, record(i));
    TaskDemo out;
    out.success = keys.score.success;
    if (o.bank_mismatch == "layout") {
      // Demo i's head inputs with demo i+1's motions: windows retrieved for scene i carry
      // the actions of another layout.
      TF_ASSIGN_OR_RETURN(sim::EpisodeRecord moves, record(i + 1));
      const int length = std::min(keys.length, moves.length);
      const auto d = static_cast<std::size_t>(sim::kActionDim);
      out.length = length;
      out.actions.assign(moves.actions.begin(),
                         moves.actions.begin() + static_cast<std::ptrdiff_t>(length * d));
      out.gripper.assign(moves.gripper.begin(), moves.gripper.begin() + length);
      out.head_inputs = EpisodeHeadInputs(keys.vlm, length, v, s_->t_input);
      out.success = keys.score.success && moves.score.success;
    } else {
      out.length = keys.length;
      out.actions = std::move(keys.actions);
      out.gripper = std::move(keys.gripper);
      out.head_inputs = EpisodeHeadInputs(keys.vlm, keys.length, v, s_->t_input);
    }
    std::ostringstream meta;
    meta << "{\"source\":\"scripted_expert\",\"demo\":" << i << ",\"seed\":" << o.bank_seed << ",\"order\":\""
         << sim::TaskName(order) << "\",\"gain\":" << o.bank_gain << ",\"offset\":[" << o.bank_offset[0]
         << "," << o.bank_offset[1] << "," << o.bank_offset[2] << "],\"mismatch\":\"" << o.bank_mismatch
         << "\",\"layout\":\"" << o.layout << "\",\"jitter\":" << (o.layout == "regions" ? o.jitter : 0.0)
         << "}";
    out.metadata_json = meta.str();
    return out;
  }

  Result<std::unique_ptr<EpisodeRunner>> NewRunner() const override {
    TF_ASSIGN_OR_RETURN(sim::PackingRollout rollout, sim::PackingRollout::Create(s_->policy, s_->rollout));
    TF_ASSIGN_OR_RETURN(guidance::Normalizer normalizer,
                        guidance::Normalizer::FromStats(s_->normalization, s_->norm_stats, sim::kActionDim));
    return std::unique_ptr<EpisodeRunner>(
        std::make_unique<MujocoRunner>(s_, std::move(rollout), std::move(normalizer)));
  }

  std::string Describe() const override {
    const MujocoTaskOptions& o = s_->options;
    char line[512];
    std::snprintf(
        line, sizeof line,
        "MuJoCo task %s: layouts %s; policy %s (sha256 %s), n_exec %d, max_steps %d; head %s%s; bank demos "
        "from seed %llu, embodiment gain %.3f offset (%.4f, %.4f, %.4f) m/step, mismatch %s%s",
        bank_task().c_str(), LayoutLabel().c_str(), PolicyPath().c_str(), Short(s_->policy.fingerprint()).c_str(),
        s_->rollout.n_exec, s_->rollout.env.max_steps, o.head.c_str(),
        o.head == "random" ? "" : (" (" + HeadPath() + ")").c_str(),
        static_cast<unsigned long long>(o.bank_seed), o.bank_gain, o.bank_offset[0], o.bank_offset[1],
        o.bank_offset[2], o.bank_mismatch.c_str(),
        o.bank_mismatch == "order" ? (" (" + sim::TaskName(s_->bank_order) + ")").c_str() : "");
    return line;
  }

  std::string SetupLabel() const override {
    const MujocoTaskOptions& o = s_->options;
    const MujocoTaskOptions defaults;
    std::string label;
    const auto add = [&label](const std::string& part) { label += (label.empty() ? "" : ", ") + part; };
    if (o.layout != defaults.layout) add(LayoutLabel());
    if (!o.policy_path.empty()) {
      add("policy " + std::filesystem::path(o.policy_path).filename().string());
    } else if (o.base != defaults.base) {
      add(o.base + " base");
    }
    if (o.head != defaults.head) add("head " + o.head);
    if (o.bank_mismatch == "order") add("bank: demos of " + sim::TaskName(s_->bank_order));
    if (o.bank_mismatch == "layout") add("bank: actions of another layout");
    if (o.bank_gain != defaults.bank_gain || o.bank_offset != defaults.bank_offset) {
      char text[128];
      std::snprintf(text, sizeof text, "bank embodiment gain %.2f offset (%.1f, %.1f, %.1f) mm/step",
                    o.bank_gain, 1000.0 * o.bank_offset[0], 1000.0 * o.bank_offset[1],
                    1000.0 * o.bank_offset[2]);
      add(text);
    }
    return label;
  }

 private:
  std::string PolicyPath() const { return MujocoPolicyPath(s_->options); }
  std::string HeadPath() const {
    if (!s_->options.head_path.empty()) return s_->options.head_path;
    return ShippedWeight(s_->options.head == "t-dense5" ? "retrieval_head_t5.safetensors"
                                                        : "retrieval_head.safetensors");
  }
  std::string LayoutLabel() const {
    const MujocoTaskOptions& o = s_->options;
    if (o.layout != "regions") return o.layout;
    char text[64];
    std::snprintf(text, sizeof text, "regions J = %.0f mm", 1000.0 * o.jitter);
    return text;
  }

  std::shared_ptr<const Shared> s_;
};

}  // namespace

std::string MujocoPolicyPath(const MujocoTaskOptions& options) {
  if (!options.policy_path.empty()) return options.policy_path;
  return ShippedWeight(options.base == "ordered" ? "ordered_policy.safetensors" : "base_policy.safetensors");
}

Result<std::unique_ptr<EvalTask>> MakeMujocoTask(const MujocoTaskOptions& options) {
  if (options.head != "trained" && options.head != "t-dense5" && options.head != "random") {
    return Status::InvalidArgument("--head must be trained, t-dense5 or random");
  }
  if (options.base != "indifferent" && options.base != "ordered") {
    return Status::InvalidArgument("--base must be indifferent or ordered");
  }
  TF_ASSIGN_OR_RETURN(const sim::LayoutRegime regime, sim::ParseLayoutRegime(options.layout));
  if (!std::isfinite(options.jitter) || options.jitter < 0.0 || options.jitter > 0.1) {
    return Status::InvalidArgument("--jitter must be in [0, 0.1] m");
  }
  if (options.bank_mismatch != "none" && options.bank_mismatch != "order" &&
      options.bank_mismatch != "layout") {
    return Status::InvalidArgument("--bank-mismatch must be none, order or layout");
  }
  if (!(options.bank_gain > 0.0) || options.bank_gain > 10.0) {
    return Status::InvalidArgument("--bank-gain must be in (0, 10]");
  }
  for (double x : options.bank_offset) {
    if (!std::isfinite(x) || std::abs(x) > 0.03)
      return Status::InvalidArgument("--bank-offset must be within 0.03 m");
  }
  if (options.n_exec < 0 || options.max_steps < 0) {
    return Status::InvalidArgument("--n-exec and --max-steps must be >= 0");
  }
  const std::string path = MujocoPolicyPath(options);
  TF_ASSIGN_OR_RETURN(bank::SafetensorsFile file, bank::ReadSafetensors(path));
  TF_ASSIGN_OR_RETURN(sim::FlowPolicy policy, sim::FlowPolicy::FromFile(file));
  TF_ASSIGN_OR_RETURN(const sim::Order order, sim::ParseOrder(options.order));
  TF_ASSIGN_OR_RETURN(const sim::Order bank_order, sim::ParseOrder(options.bank_order));
  TF_ASSIGN_OR_RETURN(guidance::NormStats stats,
                      guidance::ParseOpenpiNormStats(file.metadata[sim::kPolicyMetaNormStats], "actions"));
  TF_ASSIGN_OR_RETURN(const guidance::NormalizationKind kind,
                      guidance::ParseNormalizationKind(file.metadata[sim::kPolicyMetaActionNorm]));
  sim::RolloutConfig rollout;
  if (regime == sim::LayoutRegime::kRegions) rollout.layout = sim::RegionsLayout(order, options.jitter);
  if (options.n_exec > 0) rollout.n_exec = options.n_exec;
  if (options.max_steps > 0) {
    rollout.env.max_steps = options.max_steps;
    rollout.observation.max_steps = options.max_steps;
  }
  // Validates the shapes and that the scene loads, before any server work.
  TF_RETURN_IF_ERROR(sim::PackingRollout::Create(policy, rollout).status().WithContext("policy " + path));
  auto shared = std::make_shared<const Shared>(Shared{options, std::move(policy), order, bank_order, rollout, kind,
                                                      std::move(stats), options.head == "t-dense5"});
  return std::unique_ptr<EvalTask>(std::make_unique<MujocoTask>(std::move(shared)));
}

}  // namespace traceflow::eval
