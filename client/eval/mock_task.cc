#include "client/eval/mock_task.h"

#include <utility>
#include <vector>

#include "sim/packing_mock/random.h"

namespace traceflow::eval {
namespace {

// Random streams: every draw is DeriveSeed({seed, stream, ...}).
enum Stream : std::uint64_t {
  kLayoutStream = 1,  // (episode): the layout of evaluation episode e
  kNoiseStream = 2,   // (episode, query): the flow's A_1
  kObsStream = 3,     // (episode, query): the VLM state's observation noise
  kDemoStream = 4,    // (demo): the layout and noise of expert demonstration i
};

struct Shared {
  MockTaskConfig config;
  mock::VlmStateEncoder encoder;
  guidance::Normalizer normalizer;
};

class MockRunner final : public EpisodeRunner {
 public:
  explicit MockRunner(std::shared_ptr<const Shared> shared) : s_(std::move(shared)) {}

  Result<TaskOutcome> Run(std::uint64_t seed, std::uint64_t e, const ChunkFn& source) override {
    const mock::PackingTaskConfig& task = s_->config.task;
    const mock::Layout layout = mock::MakeLayout(task, mock::DeriveSeed({seed, kLayoutStream, e}));
    mock::PackingEnv env(task, layout);
    const std::size_t chunk_size = static_cast<std::size_t>(task.horizon) * mock::kPackingActionDim;
    state_.resize(static_cast<std::size_t>(s_->encoder.state_dim()));
    noise_.resize(chunk_size);
    chunk_.resize(chunk_size);
    robot_.resize(chunk_size);
    int executed = 0;
    for (std::uint64_t q = 0; !env.done(); ++q) {
      const mock::Observation obs = env.Observe();
      s_->encoder.Encode(obs, mock::DeriveSeed({seed, kObsStream, e, q}), state_.data());
      TF_ASSIGN_OR_RETURN(const mock::MixturePolicy policy,
                          mock::BasePolicyAt(task, s_->config.policy, obs, s_->normalizer));
      mock::Rng rng(mock::DeriveSeed({seed, kNoiseStream, e, q}));
      for (float& x : noise_) x = static_cast<float>(rng.Normal());
      const guidance::VelocityFn velocity = policy.AsVelocityFn();
      const ChunkRequest request{state_.data(), state_.size(), executed, &velocity, noise_.data(), {}};
      TF_RETURN_IF_ERROR(source(request, chunk_.data()));
      TF_RETURN_IF_ERROR(
          s_->normalizer.Unnormalize(chunk_.data(), static_cast<std::size_t>(task.horizon), robot_.data()));
      executed = 0;
      for (int i = 0; i < task.n_exec && !env.done(); ++i, ++executed) {
        TF_RETURN_IF_ERROR(env.Step(robot_.data() + static_cast<std::size_t>(i) * mock::kPackingActionDim));
      }
    }
    const mock::EpisodeOutcome o = env.Outcome();
    TaskOutcome out;
    out.success = o.success;
    out.wrong_order = o.wrong_sequence;
    out.placed = o.stages;
    out.steps = o.steps;
    out.entry_order = o.packed;
    out.executed_last = executed;
    return out;
  }

 private:
  std::shared_ptr<const Shared> s_;
  std::vector<float> state_, noise_, chunk_, robot_;
};

class MockTask final : public EvalTask {
 public:
  explicit MockTask(std::shared_ptr<const Shared> shared) : s_(std::move(shared)) {}

  std::string title() const override { return "Ordered packing (mock)"; }
  std::string bank_task() const override { return s_->config.task_name; }
  guidance::ChunkShape shape() const override {
    return {s_->config.task.horizon, mock::kPackingActionDim, mock::kPackingActionDim};
  }
  int gripper_column() const override { return 2; }  // (dx, dy, gripper)
  int stages() const override { return mock::kFruitCount; }
  int head_input_dim() const override { return s_->encoder.state_dim(); }
  guidance::NormalizationKind normalization() const override { return guidance::NormalizationKind::kZScore; }
  guidance::NormStats norm_stats() const override { return mock::PackingNormStats(s_->config.task); }
  Status WriteHead(const std::string& path) const override {
    mock::RandomHeadConfig head = s_->config.head;
    head.in_dim = s_->config.features.state_dim;
    return mock::WriteRandomHead(path, head);
  }
  Result<TaskDemo> Demonstration(int i) const override {
    const MockTaskConfig& c = s_->config;
    const auto d = static_cast<std::uint64_t>(i);
    const mock::Layout layout = mock::MakeLayout(c.task, mock::DeriveSeed({c.demo_seed, kDemoStream, d, 0}));
    TF_ASSIGN_OR_RETURN(mock::Demonstration demo,
                        mock::RunExpert(c.task, c.expert, layout, s_->encoder,
                                        mock::DeriveSeed({c.demo_seed, kDemoStream, d, 1})));
    TaskDemo out;
    out.length = demo.length();
    out.actions = std::move(demo.actions);
    out.gripper = std::move(demo.gripper);
    out.head_inputs = std::move(demo.states);
    out.success = demo.outcome.success;
    out.metadata_json = "{\"source\":\"scripted_expert\",\"demo\":" + std::to_string(i) + "}";
    return out;
  }
  Result<std::unique_ptr<EpisodeRunner>> NewRunner() const override {
    return std::unique_ptr<EpisodeRunner>(std::make_unique<MockRunner>(s_));
  }
  std::string Describe() const override {
    return "mock task: mixture base policy, random head over " + std::to_string(s_->encoder.state_dim()) +
           "-float VLM states";
  }

 private:
  std::shared_ptr<const Shared> s_;
};

}  // namespace

Result<std::unique_ptr<EvalTask>> MakeMockTask(const MockTaskConfig& config) {
  TF_RETURN_IF_ERROR(config.task.Validate());
  TF_ASSIGN_OR_RETURN(mock::VlmStateEncoder encoder, mock::VlmStateEncoder::Create(config.features));
  TF_ASSIGN_OR_RETURN(guidance::Normalizer normalizer, mock::PackingNormalizer(config.task));
  auto shared = std::make_shared<const Shared>(Shared{config, std::move(encoder), std::move(normalizer)});
  return std::unique_ptr<EvalTask>(std::make_unique<MockTask>(std::move(shared)));
}

}  // namespace traceflow::eval
