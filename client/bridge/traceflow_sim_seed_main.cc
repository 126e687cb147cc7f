// traceflow-sim-seed: what a bank for the simulated deployment starts from
// (deploy/sim-deployment.sh, docs/bridge.md): the mock retrieval head (the one
// traceflow-policy-server's packing mock expects: mock::WriteRandomHead, S input of the
// 256-float mock VLM state) and N scripted expert demonstrations of the packing task as an
// HDF5 trace file (robomimic layout: actions, gripper, obs/head_inputs) for
// `tracebank-admin import --head-inputs obs/head_inputs --keys ""`.
#include <CLI/CLI.hpp>

#include <filesystem>
#include <iostream>
#include <string>
#include <vector>

#include "client/admin/trace_files.h"
#include "sim/packing_mock/packing_policy.h"
#include "sim/packing_mock/random.h"
#include "sim/packing_mock/vlm_features.h"

int main(int argc, char** argv) {
  using namespace traceflow;
  CLI::App app{"traceflow-sim-seed: the mock retrieval head and expert demonstrations for a simulated bank"};
  std::string out;
  int demos = 40;
  std::uint64_t seed = 1000;
  app.add_option("--out", out, "directory for retrieval_head.safetensors and demos.hdf5")->required();
  app.add_option("--demos", demos, "scripted expert demonstrations")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--seed", seed, "seed of the demonstrations' layouts and noise (keep it apart from the bridge's)")
      ->capture_default_str();
  CLI11_PARSE(app, argc, argv);

  std::filesystem::create_directories(out);
  const mock::PackingTaskConfig task;
  mock::RandomHeadConfig head;
  const std::string head_path = std::filesystem::absolute(out + "/retrieval_head.safetensors").string();
  if (Status s = mock::WriteRandomHead(head_path, head); !s.ok()) {
    std::cerr << "error: " << s.ToString() << "\n";
    return 1;
  }
  Result<mock::VlmStateEncoder> encoder = mock::VlmStateEncoder::Create(mock::VlmFeatureConfig{});
  if (!encoder.ok()) {
    std::cerr << "error: " << encoder.status().ToString() << "\n";
    return 1;
  }
  std::vector<bank::StoredTrace> traces;
  int successes = 0;
  for (int i = 0; i < demos; ++i) {
    const auto d = static_cast<std::uint64_t>(i);
    const mock::Layout layout = mock::MakeLayout(task, mock::DeriveSeed({seed, d, 0}));
    Result<mock::Demonstration> demo =
        mock::RunExpert(task, mock::ExpertConfig{}, layout, *encoder, mock::DeriveSeed({seed, d, 1}));
    if (!demo.ok()) {
      std::cerr << "error: " << demo.status().ToString() << "\n";
      return 1;
    }
    successes += demo->outcome.success ? 1 : 0;
    bank::StoredTrace t;
    t.data.task = "packing";
    t.data.outcome = demo->outcome.success ? bank::Outcome::kSuccess : bank::Outcome::kFailure;
    t.data.source = bank::Source::kTrain;
    t.data.metadata_json = "{\"source\":\"scripted_expert\",\"demo\":" + std::to_string(i) + "}";
    t.data.length = demo->length();
    t.data.actions = demo->actions;
    t.data.gripper = demo->gripper;
    t.data.head_inputs = demo->states;
    traces.push_back(std::move(t));
  }
  admin::Hdf5ExportOptions options;
  options.overwrite = true;
  const std::string demos_path = out + "/demos.hdf5";
  if (Status s = admin::WriteHdf5Traces(demos_path, traces, options); !s.ok()) {
    std::cerr << "error: " << s.ToString() << "\n";
    return 1;
  }
  std::cout << "wrote " << head_path << " and " << demos_path << " (" << demos << " demos, " << successes
            << " in order)\n";
  return 0;
}
