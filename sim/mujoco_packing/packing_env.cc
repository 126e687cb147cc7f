#include "sim/mujoco_packing/packing_env.h"

#include <mujoco/mujoco.h>
#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <mutex>
#include <numbers>

#include "common/finite.h"
#include "sim/packing_mock/random.h"

namespace traceflow::sim {
namespace {

namespace fs = std::filesystem;

constexpr const char* kObjectNames[kNumObjects] = {"cube", "cylinder", "ball", "prism"};
constexpr double kObjectHalfHeight[kNumObjects] = {0.02, 0.025, 0.021, 0.035};
// The box's inner volume (relative to its centre): |x|, |y| < kBoxInner, floor to rim.
constexpr double kBoxInner = 0.09;
constexpr double kBoxRim = 0.075;  // an object centre above this is not "in" the box
constexpr int kSettleSteps = 50;   // physics steps after Reset, before step 0

}  // namespace

const char* ObjectName(int k) { return k >= 0 && k < kNumObjects ? kObjectNames[k] : "?"; }
double ObjectHalfHeight(int k) { return k >= 0 && k < kNumObjects ? kObjectHalfHeight[k] : 0.0; }

std::string DefaultModelPath() {
  std::error_code ec;
  const fs::path exe = fs::read_symlink("/proc/self/exe", ec);
  if (!ec) {
    const fs::path beside = exe.parent_path() / "assets" / "packing.xml";
    if (fs::exists(beside, ec)) return beside.string();
  }
  return std::string(TRACEFLOW_SIM_ASSET_DIR) + "/packing.xml";
}

std::string TaskName(const Order& order) {
  std::string s = "pack-";
  for (int k : order) s += static_cast<char>('0' + k);
  return s;
}

Result<Order> ParseOrder(const std::string& text) {
  std::string digits = text.rfind("pack-", 0) == 0 ? text.substr(5) : text;
  Order order{};
  std::array<bool, kNumObjects> seen{};
  if (digits.size() != kNumObjects) {
    return Status::InvalidArgument("order " + text + ": expected " + std::to_string(kNumObjects) +
                                   " digits, a permutation of 0..3 (e.g. 0213)");
  }
  for (int i = 0; i < kNumObjects; ++i) {
    const int k = digits[static_cast<std::size_t>(i)] - '0';
    if (k < 0 || k >= kNumObjects || seen[static_cast<std::size_t>(k)]) {
      return Status::InvalidArgument("order " + text + ": not a permutation of 0..3");
    }
    seen[static_cast<std::size_t>(k)] = true;
    order[static_cast<std::size_t>(i)] = k;
  }
  return order;
}

Order RandomOrder(std::uint64_t seed) {
  mock::Rng rng(seed);
  Order order{0, 1, 2, 3};
  for (int i = kNumObjects - 1; i > 0; --i) {  // Fisher-Yates
    const int j = rng.UniformInt(i + 1);
    std::swap(order[static_cast<std::size_t>(i)], order[static_cast<std::size_t>(j)]);
  }
  return order;
}

const char* LayoutRegimeName(LayoutRegime regime) {
  return regime == LayoutRegime::kRegions ? "regions" : "continuous";
}

Result<LayoutRegime> ParseLayoutRegime(const std::string& name) {
  if (name == "continuous") return LayoutRegime::kContinuous;
  if (name == "regions") return LayoutRegime::kRegions;
  return Status::InvalidArgument("layout regime '" + name + "': expected continuous or regions");
}

Layout NominalLayout(const Order& task_order) {
  constexpr double kSlotX[kNumObjects] = {-0.21, -0.07, 0.07, 0.21};
  constexpr double kSlotY[kNumObjects] = {-0.12, -0.16, -0.12, -0.16};
  // The slot of each object: a permutation fixed by the task's name (its digits).
  std::uint64_t name = 0;
  for (int k : task_order) name = name * 10 + static_cast<std::uint64_t>(k);
  const Order slot = RandomOrder(mock::DeriveSeed({0x4E4F4D494E414CULL /* "NOMINAL" */, name}));
  Layout layout;
  layout.box = {0.0, 0.22};
  for (int k = 0; k < kNumObjects; ++k) {
    const int s = slot[static_cast<std::size_t>(k)];
    layout.objects[static_cast<std::size_t>(k)] = {kSlotX[s], kSlotY[s]};
  }
  return layout;
}

LayoutConfig RegionsLayout(const Order& task_order, double jitter) {
  LayoutConfig c;
  c.regime = LayoutRegime::kRegions;
  c.region_jitter = jitter;
  c.nominal = NominalLayout(task_order);
  return c;
}

Status ValidateLayoutConfig(const LayoutConfig& c) {
  const auto in_range = [](double v) { return std::isfinite(v) && v >= 0.0 && v <= 0.1; };
  if (!in_range(c.region_jitter) || !in_range(c.region_box_jitter) || !in_range(c.box_jitter)) {
    return Status::InvalidArgument("layout: jitters must be finite and in [0, 0.1] m (region jitter " +
                                   std::to_string(c.region_jitter) + ")");
  }
  if (!(c.min_separation > 0.0) || !std::isfinite(c.min_separation)) {
    return Status::InvalidArgument("layout: min_separation must be positive");
  }
  return Status::Ok();
}

namespace {

// Places the objects one by one: `draw(k)` proposes object k's centre (from `rng`), kept when
// `accept(x, y)` holds and it is at least the separation from the objects already placed;
// every 1000 refused proposals the separation shrinks by 10 % (only for configs the region
// cannot hold). Each object then gets a uniform yaw.
template <class Draw, class Accept>
void PlaceObjects(mock::Rng& rng, double min_separation, Draw draw, Accept accept, Layout* layout) {
  double separation = min_separation;
  for (int k = 0; k < kNumObjects; ++k) {
    for (int attempt = 0;; ++attempt) {
      if (attempt > 0 && attempt % 1000 == 0) separation *= 0.9;
      const std::array<double, 2> p = draw(k);
      bool ok = accept(p[0], p[1]);
      for (int j = 0; j < k && ok; ++j) {
        const auto& o = layout->objects[static_cast<std::size_t>(j)];
        ok = std::hypot(p[0] - o[0], p[1] - o[1]) >= separation;
      }
      if (ok) {
        layout->objects[static_cast<std::size_t>(k)] = p;
        break;
      }
    }
    layout->yaw[static_cast<std::size_t>(k)] = rng.Uniform(-std::numbers::pi, std::numbers::pi);
  }
}

}  // namespace

Layout SampleLayout(std::uint64_t seed, const LayoutConfig& c) {
  mock::Rng rng(seed);
  Layout layout;
  if (c.regime == LayoutRegime::kRegions) {
    // The nominal scene with each object moved by +-J per axis.
    const double bj = c.region_box_jitter, j = c.region_jitter;
    layout.box = {c.nominal.box[0] + rng.Uniform(-bj, bj), c.nominal.box[1] + rng.Uniform(-bj, bj)};
    const auto draw = [&](int k) -> std::array<double, 2> {
      const auto& centre = c.nominal.objects[static_cast<std::size_t>(k)];
      const double x = centre[0] + rng.Uniform(-j, j);
      return {x, centre[1] + rng.Uniform(-j, j)};
    };
    PlaceObjects(rng, c.min_separation, draw, [](double, double) { return true; }, &layout);
    return layout;
  }
  layout.box = {c.box_x + rng.Uniform(-c.box_jitter, c.box_jitter),
                c.box_y + rng.Uniform(-c.box_jitter, c.box_jitter)};
  const auto draw = [&](int) -> std::array<double, 2> {
    const double x = rng.Uniform(c.obj_x_min, c.obj_x_max);
    return {x, rng.Uniform(c.obj_y_min, c.obj_y_max)};
  };
  const auto clear_of_box = [&](double x, double y) {
    return std::max(std::abs(x - layout.box[0]), std::abs(y - layout.box[1])) >= c.box_clearance;
  };
  PlaceObjects(rng, c.min_separation, draw, clear_of_box, &layout);
  return layout;
}

EpisodeScore ScoreEpisode(const PackingState& s, const Order& order) {
  EpisodeScore score;
  for (bool b : s.in_box) score.placed += b ? 1 : 0;
  // WS: the i-th object to enter is not order[i] (an object entered before an earlier one).
  bool in_order = true;
  for (std::size_t i = 0; i < s.entry_order.size(); ++i) {
    if (s.entry_order[i] != order[i]) in_order = false;
  }
  score.wrong_order = !in_order;
  score.success = in_order && score.placed == kNumObjects && s.entry_order.size() == kNumObjects;
  return score;
}

// ---- PackingEnv ----------------------------------------------------------------------------

PackingEnv::PackingEnv(const PackingEnvConfig& config, mjModel_* model, mjData_* data)
    : config_(config), model_(model), data_(data) {}

PackingEnv::~PackingEnv() {
  if (data_ != nullptr) mj_deleteData(data_);
  if (model_ != nullptr) mj_deleteModel(model_);
}

Result<std::unique_ptr<PackingEnv>> PackingEnv::Create(const PackingEnvConfig& config) {
  if (config.substeps < 1 || config.max_steps < 1 || !(config.max_delta > 0.0)) {
    return Status::InvalidArgument("PackingEnvConfig: substeps, max_steps and max_delta must be positive");
  }
  const ActionMap& map = config.action_map;
  if (!std::isfinite(map.gain) || map.gain <= 0.0 ||
      !std::all_of(map.offset.begin(), map.offset.end(),
                   [&](double v) { return std::isfinite(v) && std::abs(v) < config.max_delta; })) {
    return Status::InvalidArgument("PackingEnvConfig: the action map needs a finite gain > 0 and offsets below max_delta");
  }
  const std::string path = config.model_path.empty() ? DefaultModelPath() : config.model_path;
  std::error_code ec;
  if (!fs::exists(path, ec)) return Status::NotFound(path + ": no such MJCF file");
  char error[1000] = {0};
  mjModel* model = nullptr;
  {
    // The XML parser is not documented as thread-safe in MuJoCo 2.2; loads are serialized.
    static std::mutex load_mutex;
    std::lock_guard<std::mutex> lock(load_mutex);
    model = mj_loadXML(path.c_str(), nullptr, error, sizeof(error));
  }
  if (model == nullptr) return Status::InvalidArgument(path + ": MuJoCo cannot load it: " + error);
  mjData* data = mj_makeData(model);
  if (data == nullptr) {
    mj_deleteModel(model);
    return Status::ResourceExhausted(path + ": mj_makeData failed");
  }
  std::unique_ptr<PackingEnv> env(new PackingEnv(config, model, data));
  TF_RETURN_IF_ERROR(env->ResolveIds().WithContext(path));
  return env;
}

Status PackingEnv::ResolveIds() {
  auto id = [&](int type, const std::string& name, int* out) -> Status {
    *out = mj_name2id(model_, type, name.c_str());
    return *out < 0 ? Status::InvalidArgument("the model has no " + name) : Status::Ok();
  };
  int j = -1;
  auto joint_qpos = [&](const char* name, int* out) -> Status {
    TF_RETURN_IF_ERROR(id(mjOBJ_JOINT, name, &j));
    *out = model_->jnt_qposadr[j];
    return Status::Ok();
  };
  TF_RETURN_IF_ERROR(id(mjOBJ_BODY, "box", &box_body_));
  TF_RETURN_IF_ERROR(joint_qpos("gx", &qpos_gx_));
  TF_RETURN_IF_ERROR(joint_qpos("gy", &qpos_gy_));
  TF_RETURN_IF_ERROR(joint_qpos("gz", &qpos_gz_));
  dof_gz_ = model_->jnt_dofadr[j];
  TF_RETURN_IF_ERROR(joint_qpos("fl", &qpos_fl_));
  TF_RETURN_IF_ERROR(joint_qpos("fr", &qpos_fr_));
  TF_RETURN_IF_ERROR(id(mjOBJ_GEOM, "finger_l", &finger_geom_l_));
  TF_RETURN_IF_ERROR(id(mjOBJ_GEOM, "finger_r", &finger_geom_r_));
  for (int k = 0; k < kNumObjects; ++k) {
    const std::string n = "obj" + std::to_string(k);
    const auto kk = static_cast<std::size_t>(k);
    TF_RETURN_IF_ERROR(id(mjOBJ_GEOM, n, &obj_geom_[kk]));
    TF_RETURN_IF_ERROR(id(mjOBJ_JOINT, n, &j));
    obj_qpos_[kk] = model_->jnt_qposadr[j];
    obj_dof_[kk] = model_->jnt_dofadr[j];
    obj_body_[kk] = model_->jnt_bodyid[j];
  }
  if (model_->nu != 5) return Status::InvalidArgument("expected 5 actuators (x, y, z, two fingers)");
  int hand = -1;
  TF_RETURN_IF_ERROR(id(mjOBJ_BODY, "hand", &hand));
  hand_weight_ = model_->body_subtreemass[hand] * -model_->opt.gravity[2];
  return Status::Ok();
}

Status PackingEnv::Reset(const Layout& layout) {
  mj_resetData(model_, data_);
  diverged_ = false;
  model_->body_pos[3 * box_body_ + 0] = layout.box[0];
  model_->body_pos[3 * box_body_ + 1] = layout.box[1];
  for (int k = 0; k < kNumObjects; ++k) {
    const auto kk = static_cast<std::size_t>(k);
    mjtNum* q = data_->qpos + obj_qpos_[kk];
    q[0] = layout.objects[kk][0];
    q[1] = layout.objects[kk][1];
    q[2] = kObjectHalfHeight[k] + 0.001;
    q[3] = std::cos(0.5 * layout.yaw[kk]);
    q[4] = 0.0;
    q[5] = 0.0;
    q[6] = std::sin(0.5 * layout.yaw[kk]);
  }
  const Vec3& s = config_.start;
  data_->qpos[qpos_gx_] = s[0];
  data_->qpos[qpos_gy_] = s[1];
  data_->qpos[qpos_gz_] = s[2];
  data_->qpos[qpos_fl_] = 0.5 * config_.open_gap;
  data_->qpos[qpos_fr_] = 0.5 * config_.open_gap;
  data_->ctrl[0] = s[0];
  data_->ctrl[1] = s[1];
  data_->ctrl[2] = s[2];
  data_->ctrl[3] = data_->ctrl[4] = 0.5 * config_.open_gap;
  data_->qfrc_applied[dof_gz_] = hand_weight_;
  mj_forward(model_, data_);
  for (int i = 0; i < kSettleSteps; ++i) mj_step(model_, data_);
  state_ = PackingState{};
  state_.target = s;
  state_.box = layout.box;
  UpdateState();
  return Status::Ok();
}

Status PackingEnv::Step(const float* action) {
  if (action == nullptr) return Status::InvalidArgument("PackingEnv::Step: null action");
  TF_RETURN_IF_ERROR(CheckFinite(action, kActionDim, "PackingEnv::Step: the action (nothing moved)"));
  const ActionMap& map = config_.action_map;
  for (int i = 0; i < 3; ++i) {
    const double d = std::clamp(static_cast<double>(action[i]), -config_.max_delta, config_.max_delta);
    const auto ii = static_cast<std::size_t>(i);
    state_.target[ii] = std::clamp(state_.target[ii] + map.gain * d + map.offset[ii], config_.workspace_min[ii],
                                   config_.workspace_max[ii]);
  }
  state_.grip_cmd = std::clamp(static_cast<double>(action[3]), 0.0, 1.0);
  data_->ctrl[0] = state_.target[0];
  data_->ctrl[1] = state_.target[1];
  data_->ctrl[2] = state_.target[2];
  data_->ctrl[3] = data_->ctrl[4] = 0.5 * config_.open_gap * (1.0 - state_.grip_cmd);
  if (diverged_) return Status::FailedPrecondition("PackingEnv::Step: the physics diverged; Reset first");
  const int bad_before = data_->warning[mjWARN_BADQACC].number;
  for (int i = 0; i < config_.substeps; ++i) {
    mj_step(model_, data_);
    if (data_->warning[mjWARN_BADQACC].number != bad_before) {  // MuJoCo has reset the data
      diverged_ = true;
      ++state_.step;
      return Status::Internal("PackingEnv::Step: the physics diverged at step " + std::to_string(state_.step));
    }
  }
  ++state_.step;
  UpdateState();
  return Status::Ok();
}

bool PackingEnv::Done() const {
  if (diverged_ || state_.step >= config_.max_steps) return true;
  return std::all_of(state_.in_box.begin(), state_.in_box.end(), [](bool b) { return b; });
}

void PackingEnv::UpdateState() {
  PackingState& s = state_;
  s.ee = {data_->qpos[qpos_gx_], data_->qpos[qpos_gy_], data_->qpos[qpos_gz_]};
  s.finger_gap = data_->qpos[qpos_fl_] + data_->qpos[qpos_fr_];
  std::array<bool, kNumObjects> touch_l{}, touch_r{};
  for (int i = 0; i < data_->ncon; ++i) {
    const mjContact& c = data_->contact[i];
    for (int k = 0; k < kNumObjects; ++k) {
      const int g = obj_geom_[static_cast<std::size_t>(k)];
      if (c.geom1 != g && c.geom2 != g) continue;
      const int other = c.geom1 == g ? c.geom2 : c.geom1;
      if (other == finger_geom_l_) touch_l[static_cast<std::size_t>(k)] = true;
      if (other == finger_geom_r_) touch_r[static_cast<std::size_t>(k)] = true;
    }
  }
  for (int k = 0; k < kNumObjects; ++k) {
    const auto kk = static_cast<std::size_t>(k);
    const mjtNum* p = data_->xpos + 3 * obj_body_[kk];
    const mjtNum* r = data_->xmat + 9 * obj_body_[kk];
    const mjtNum* v = data_->qvel + obj_dof_[kk];
    s.obj[kk] = {p[0], p[1], p[2]};
    s.upright[kk] = r[8];
    s.speed[kk] = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    s.held[kk] = touch_l[kk] && touch_r[kk];
    const bool inside = std::abs(p[0] - s.box[0]) < kBoxInner && std::abs(p[1] - s.box[1]) < kBoxInner &&
                        p[2] < kBoxRim;
    s.inside[kk] = inside;
    s.in_box[kk] = inside && s.speed[kk] < config_.rest_speed && !touch_l[kk] && !touch_r[kk];
    if (s.in_box[kk] && std::find(s.entry_order.begin(), s.entry_order.end(), k) == s.entry_order.end()) {
      s.entry_order.push_back(k);
    }
  }
}

}  // namespace traceflow::sim
