#include "sim/mujoco_packing/demo_writer.h"

#include <hdf5.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>

#include "client/admin/trace_files.h"
#include "sim/packing_mock/random.h"

namespace traceflow::sim {
namespace {

namespace fs = std::filesystem;

// Stream ids of DeriveSeed, one per kind of randomness.
enum Stream : std::uint64_t { kLayout = 101, kOrder = 102, kExpert = 103, kObservation = 104, kPerturb = 105 };

// Adds one float32 dataset `name` (rows x cols, or rows when cols == 0) under `group`.
Status AddDataset(hid_t file, const std::string& group, const std::string& name, const std::vector<float>& values,
                  hsize_t rows, hsize_t cols) {
  const std::string where = group + "/" + name;
  hid_t g = H5Gopen2(file, group.c_str(), H5P_DEFAULT);
  if (g < 0) return Status::Unavailable("cannot open group " + group);
  hid_t lcpl = H5Pcreate(H5P_LINK_CREATE);
  H5Pset_create_intermediate_group(lcpl, 1);
  const hsize_t dims[2] = {rows, cols};
  hid_t space = H5Screate_simple(cols == 0 ? 1 : 2, dims, nullptr);
  hid_t ds = space < 0 ? -1 : H5Dcreate2(g, name.c_str(), H5T_IEEE_F32LE, space, lcpl, H5P_DEFAULT, H5P_DEFAULT);
  const bool ok = ds >= 0 && H5Dwrite(ds, H5T_NATIVE_FLOAT, H5S_ALL, H5S_ALL, H5P_DEFAULT, values.data()) >= 0;
  if (ds >= 0) H5Dclose(ds);
  if (space >= 0) H5Sclose(space);
  H5Pclose(lcpl);
  H5Gclose(g);
  return ok ? Status::Ok() : Status::Unavailable("cannot write dataset " + where);
}

}  // namespace

std::uint64_t LayoutSeed(std::uint64_t seed, std::uint64_t episode) {
  return mock::DeriveSeed({seed, kLayout, episode});
}
std::uint64_t OrderSeed(std::uint64_t seed, std::uint64_t episode) { return mock::DeriveSeed({seed, kOrder, episode}); }
std::uint64_t ExpertSeed(std::uint64_t seed, std::uint64_t episode) {
  return mock::DeriveSeed({seed, kExpert, episode});
}
std::uint64_t ExecutionNoiseSeed(std::uint64_t seed, std::uint64_t episode) {
  return mock::DeriveSeed({seed, kPerturb, episode});
}
std::uint64_t ObservationSeed(std::uint64_t seed, std::uint64_t episode, std::uint64_t step) {
  return mock::DeriveSeed({seed, kObservation, episode, step});
}

Result<EpisodeRecord> RunExpertEpisode(PackingEnv& env, ObservationModel& observer, const ExpertConfig& expert_config,
                                       const Layout& layout, const Order& order, std::uint64_t seed,
                                       std::uint64_t episode, const ExecutionNoise& perturb) {
  if (!(perturb.std >= 0.0) || !(perturb.correlation >= 0.0 && perturb.correlation < 1.0)) {
    return Status::InvalidArgument("execution noise: std must be >= 0 and correlation in [0, 1)");
  }
  TF_RETURN_IF_ERROR(env.Reset(layout));
  observer.Reset();
  ScriptedExpert expert(expert_config, order, ExpertSeed(seed, episode));
  EpisodeRecord rec;
  rec.seed = seed;
  rec.order = order;
  float action[kActionDim];
  float executed[kActionDim];
  mock::Rng perturb_rng(ExecutionNoiseSeed(seed, episode));
  std::array<double, 3> drift{};
  const double innovation = perturb.std * std::sqrt(1.0 - perturb.correlation * perturb.correlation);
  while (!env.Done() && !expert.done()) {
    const PackingState& s = env.state();
    const Observation obs = observer.Observe(s, ObservationSeed(seed, episode, static_cast<std::uint64_t>(s.step)));
    expert.Act(s, action);
    rec.policy_obs.insert(rec.policy_obs.end(), obs.policy.begin(), obs.policy.end());
    rec.vlm.insert(rec.vlm.end(), obs.vlm.begin(), obs.vlm.end());
    for (const Vec3& o : s.obj) {
      for (double v : o) rec.object_pos.push_back(static_cast<float>(v));
    }
    int in_box = 0;
    for (bool b : s.in_box) in_box += b ? 1 : 0;
    rec.stage.push_back(static_cast<float>(in_box));
    rec.actions.insert(rec.actions.end(), action, action + kActionDim);
    rec.gripper.push_back(action[3]);
    std::copy(action, action + kActionDim, executed);
    if (perturb.std > 0.0) {
      for (std::size_t i = 0; i < 3; ++i) {
        drift[i] = perturb.correlation * drift[i] + innovation * perturb_rng.Normal();
        executed[i] = static_cast<float>(action[i] + drift[i]);
      }
    }
    rec.executed.insert(rec.executed.end(), executed, executed + kActionDim);
    const Status st = env.Step(executed);
    ++rec.length;
    if (st.code() == StatusCode::kInternal) {  // the physics diverged: a failed episode
      rec.diverged = true;
      break;
    }
    TF_RETURN_IF_ERROR(st);
  }
  rec.final_state = env.state();
  rec.score = ScoreEpisode(rec.final_state, order);
  rec.failed_grasps = expert.failed_grasps();
  return rec;
}

Order DemoOrder(const DemoOptions& o, std::uint64_t episode) {
  if (o.random_order) return RandomOrder(OrderSeed(o.seed, episode));
  Order order = o.order;
  if (o.swap_fraction > 0.0 && mock::Rng(OrderSeed(o.seed, episode)).Uniform() < o.swap_fraction) {
    std::swap(order[1], order[2]);
  }
  return order;
}

Result<DemoSummary> WriteDemoFile(const std::string& path, const DemoOptions& o) {
  if (o.episodes < 1) return Status::InvalidArgument("episodes must be >= 1");
  if (!(o.swap_fraction >= 0.0 && o.swap_fraction <= 1.0)) {
    return Status::InvalidArgument("swap fraction must be in [0, 1]");
  }
  TF_RETURN_IF_ERROR(ValidateLayoutConfig(o.layout));
  std::error_code ec;
  if (!o.overwrite && fs::exists(path, ec)) return Status::AlreadyExists(path + ": exists (use --overwrite)");
  TF_ASSIGN_OR_RETURN(std::unique_ptr<PackingEnv> env, PackingEnv::Create(o.env));
  ObservationConfig obs_config = o.observation;
  obs_config.max_steps = o.env.max_steps;
  ObservationModel observer(obs_config);

  DemoSummary summary;
  std::vector<bank::StoredTrace> traces;
  std::vector<EpisodeRecord> records;
  const auto t0 = std::chrono::steady_clock::now();
  for (int e = 0; e < o.episodes; ++e) {
    const auto ee = static_cast<std::uint64_t>(e);
    const Layout layout = SampleLayout(LayoutSeed(o.seed, ee), o.layout);
    const Order order = DemoOrder(o, ee);
    TF_ASSIGN_OR_RETURN(EpisodeRecord rec, RunExpertEpisode(*env, observer, o.expert, layout, order, o.seed, ee, o.perturb));
    summary.episodes += 1;
    summary.successes += rec.score.success ? 1 : 0;
    summary.placed += rec.score.placed;
    summary.steps += rec.length;
    records.push_back(std::move(rec));
  }
  summary.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();

  for (std::size_t e = 0; e < records.size(); ++e) {
    const EpisodeRecord& r = records[e];
    bank::StoredTrace st;
    st.trace_id = static_cast<std::int64_t>(e);
    bank::TraceData& t = st.data;
    t.task = TaskName(r.order);
    t.outcome = r.score.success ? bank::Outcome::kSuccess : bank::Outcome::kFailure;
    t.length = r.length;
    t.actions = r.actions;
    t.head_inputs = r.vlm;
    t.gripper = r.gripper;
    nlohmann::json meta = {
        {"seed", o.seed},
        {"episode", e},
        {"layout_seed", LayoutSeed(o.seed, e)},
        {"order", std::vector<int>(r.order.begin(), r.order.end())},
        {"mode", o.random_order ? "random" : "task"},
        {"task_order", std::vector<int>(o.order.begin(), o.order.end())},
        {"swapped", !o.random_order && r.order != o.order},
        {"layout", LayoutRegimeName(o.layout.regime)},
        {"region_jitter", o.layout.regime == LayoutRegime::kRegions ? o.layout.region_jitter : 0.0},
        {"entry_order", r.final_state.entry_order},
        {"placed", r.score.placed},
        {"wrong_order", r.score.wrong_order},
        {"failed_grasps", r.failed_grasps},
        {"diverged", r.diverged},
        {"steps", r.length},
        {"action_gain", o.env.action_map.gain},
        {"expert_gain", o.expert.gain},
        {"action_offset", o.env.action_map.offset},
        {"execution_noise_std", o.perturb.std},
        {"execution_noise_correlation", o.perturb.correlation},
        {"generator", "traceflow-sim-demos (sim/mujoco_packing)"},
    };
    t.metadata_json = meta.dump();
    traces.push_back(std::move(st));
  }
  const std::string tmp = path + ".partial-" + std::to_string(::getpid());
  admin::Hdf5ExportOptions export_options;
  export_options.overwrite = true;
  TF_RETURN_IF_ERROR(admin::WriteHdf5Traces(tmp, traces, export_options));
  Status st;
  hid_t file = H5Fopen(tmp.c_str(), H5F_ACC_RDWR, H5P_DEFAULT);
  if (file < 0) st = Status::Unavailable("cannot reopen " + tmp);
  for (std::size_t e = 0; e < records.size() && st.ok(); ++e) {
    const EpisodeRecord& r = records[e];
    const std::string g = "data/demo_" + std::to_string(e);
    const auto len = static_cast<hsize_t>(r.length);
    st = AddDataset(file, g, "obs/policy_obs", r.policy_obs, len, kPolicyObsDim);
    if (st.ok()) st = AddDataset(file, g, "obs/object_pos", r.object_pos, len, 3 * kNumObjects);
    if (st.ok()) st = AddDataset(file, g, "obs/stage", r.stage, len, 0);
    if (st.ok()) st = AddDataset(file, g, "executed_actions", r.executed, len, kActionDim);
  }
  if (file >= 0 && H5Fclose(file) < 0 && st.ok()) st = Status::Unavailable("cannot close " + tmp);
  if (st.ok() && !o.overwrite && fs::exists(path, ec)) st = Status::AlreadyExists(path + ": exists (use --overwrite)");
  if (st.ok() && std::rename(tmp.c_str(), path.c_str()) != 0) st = Status::Unavailable("cannot move " + tmp + " to " + path);
  if (!st.ok()) {
    fs::remove(tmp, ec);
    return st.WithContext(path);
  }
  return summary;
}

}  // namespace traceflow::sim
