// Tests of the MuJoCo ordered-packing task (sim/mujoco_packing, docs/mujoco-packing.md):
// the scene, determinism, the scripted expert, failing grasps, the observation model's
// statistics, and the demo file read back by the trace-file reader.
#if defined(TRACEFLOW_HAVE_MUJOCO)

#include <hdf5.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <nlohmann/json.hpp>
#include <map>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>

#include "client/admin/trace_files.h"
#include "sim/mujoco_packing/demo_writer.h"
#include "sim/mujoco_packing/observation_model.h"
#include "sim/mujoco_packing/packing_env.h"
#include "sim/mujoco_packing/packing_expert.h"
#include "tests/support/temp_dir.h"

namespace traceflow::sim {
namespace {

std::unique_ptr<PackingEnv> MakeEnv(const PackingEnvConfig& config = {}) {
  auto env = PackingEnv::Create(config);
  EXPECT_TRUE(env.ok()) << env.status().ToString();
  return env.ok() ? std::move(env).value() : nullptr;
}

TEST(MujocoPacking, SceneLoadsAndSteps) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  const Layout layout = SampleLayout(3);
  ASSERT_TRUE(env->Reset(layout).ok());
  const PackingState& s0 = env->state();
  EXPECT_EQ(s0.step, 0);
  for (int k = 0; k < kNumObjects; ++k) {  // objects rest on the table where the layout put them
    const auto kk = static_cast<std::size_t>(k);
    EXPECT_NEAR(s0.obj[kk][0], layout.objects[kk][0], 2e-3) << ObjectName(k);
    EXPECT_NEAR(s0.obj[kk][1], layout.objects[kk][1], 2e-3) << ObjectName(k);
    EXPECT_NEAR(s0.obj[kk][2], ObjectHalfHeight(k), 2e-3) << ObjectName(k);
    EXPECT_GT(s0.upright[kk], 0.99);
    EXPECT_FALSE(s0.in_box[kk]);
  }
  EXPECT_NEAR(s0.finger_gap, 0.09, 2e-3);
  // Ten steps up by 0.02 and right by 0.01: the target integrates, the gantry follows.
  const float up[kActionDim] = {0.01f, 0.0f, 0.02f, 0.0f};
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(env->Step(up).ok());
  const PackingState& s = env->state();
  EXPECT_EQ(s.step, 5);
  EXPECT_NEAR(s.target[0], 0.0 + 5 * 0.01, 1e-6);
  EXPECT_NEAR(s.target[2], 0.20, 1e-6);  // 0.14 + 5 * 0.02, clamped to the workspace's 0.20
  EXPECT_NEAR(s.ee[0], s.target[0], 0.01);
  EXPECT_NEAR(s.ee[2], s.target[2], 0.01);
  // Closing with nothing in between brings the fingers together.
  const float close[kActionDim] = {0.0f, 0.0f, 0.0f, 1.0f};
  for (int i = 0; i < 5; ++i) ASSERT_TRUE(env->Step(close).ok());
  EXPECT_LT(env->state().finger_gap, 0.005);
}

TEST(MujocoPacking, NonFiniteActionIsRejectedAndNothingMoves) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  ASSERT_TRUE(env->Reset(SampleLayout(1)).ok());
  const PackingState before = env->state();
  const float bad[kActionDim] = {0.0f, std::numeric_limits<float>::quiet_NaN(), 0.0f, 0.0f};
  const Status st = env->Step(bad);
  EXPECT_EQ(st.code(), StatusCode::kInvalidArgument) << st.ToString();
  EXPECT_EQ(env->state().step, before.step);
  EXPECT_EQ(env->state().target, before.target);
  const float inf[kActionDim] = {0.0f, 0.0f, 0.0f, std::numeric_limits<float>::infinity()};
  EXPECT_EQ(env->Step(inf).code(), StatusCode::kInvalidArgument);
}

TEST(MujocoPacking, BadConfigsAreRefused) {
  PackingEnvConfig c;
  c.model_path = "/nonexistent/packing.xml";
  EXPECT_EQ(PackingEnv::Create(c).status().code(), StatusCode::kNotFound);
  c = PackingEnvConfig{};
  c.action_map.gain = 0.0;
  EXPECT_EQ(PackingEnv::Create(c).status().code(), StatusCode::kInvalidArgument);
  c = PackingEnvConfig{};
  c.action_map.offset = {0.0, std::numeric_limits<double>::quiet_NaN(), 0.0};
  EXPECT_EQ(PackingEnv::Create(c).status().code(), StatusCode::kInvalidArgument);
}

// The embodiment's action map: the same deltas move the target by gain * d + offset.
TEST(MujocoPacking, ActionMapScalesAndOffsetsTheTarget) {
  PackingEnvConfig c;
  c.action_map.gain = 1.2;
  c.action_map.offset = {0.001, -0.002, 0.0};
  auto env = MakeEnv(c);
  ASSERT_NE(env, nullptr);
  ASSERT_TRUE(env->Reset(SampleLayout(2)).ok());
  const Vec3 start = env->state().target;
  const float d[kActionDim] = {0.01f, 0.01f, 0.0f, 0.0f};
  for (int i = 0; i < 3; ++i) ASSERT_TRUE(env->Step(d).ok());
  EXPECT_NEAR(env->state().target[0] - start[0], 3 * (1.2 * 0.01 + 0.001), 1e-6);
  EXPECT_NEAR(env->state().target[1] - start[1], 3 * (1.2 * 0.01 - 0.002), 1e-6);
}

TEST(MujocoPacking, OrdersAndTaskNames) {
  auto o = ParseOrder("pack-2013");
  ASSERT_TRUE(o.ok());
  EXPECT_EQ(*o, (Order{2, 0, 1, 3}));
  EXPECT_EQ(TaskName(*o), "pack-2013");
  EXPECT_FALSE(ParseOrder("0012").ok());
  EXPECT_FALSE(ParseOrder("01234").ok());
  EXPECT_FALSE(ParseOrder("01a3").ok());
  // Random orders are permutations, and all 24 appear over 2000 seeds about equally often.
  std::map<std::string, int> counts;
  for (std::uint64_t s = 0; s < 2400; ++s) {
    Order r = RandomOrder(s);
    Order sorted = r;
    std::sort(sorted.begin(), sorted.end());
    ASSERT_EQ(sorted, (Order{0, 1, 2, 3}));
    ++counts[TaskName(r)];
  }
  EXPECT_EQ(counts.size(), 24u);
  for (const auto& [name, n] : counts) EXPECT_NEAR(n, 100, 35) << name;
}

TEST(MujocoPacking, LayoutsAreContinuousAndDoNotOverlap) {
  const LayoutConfig c;
  std::set<double> xs;
  for (std::uint64_t seed = 0; seed < 300; ++seed) {
    const Layout l = SampleLayout(seed, c);
    EXPECT_NEAR(l.box[0], c.box_x, c.box_jitter);
    EXPECT_NEAR(l.box[1], c.box_y, c.box_jitter);
    for (int k = 0; k < kNumObjects; ++k) {
      const auto& o = l.objects[static_cast<std::size_t>(k)];
      xs.insert(o[0]);
      EXPECT_GE(o[0], c.obj_x_min);
      EXPECT_LE(o[0], c.obj_x_max);
      EXPECT_GE(std::max(std::abs(o[0] - l.box[0]), std::abs(o[1] - l.box[1])), c.box_clearance);
      for (int j = 0; j < k; ++j) {
        const auto& p = l.objects[static_cast<std::size_t>(j)];
        EXPECT_GE(std::hypot(o[0] - p[0], o[1] - p[1]), c.min_separation);
      }
    }
  }
  EXPECT_EQ(xs.size(), 1200u);  // no slots: every position is new
  const Layout a = SampleLayout(5), b = SampleLayout(5);
  EXPECT_EQ(a.objects, b.objects);
  EXPECT_EQ(a.box, b.box);
}

TEST(MujocoPacking, RegionsJitterEveryObjectAroundTheTasksNominalScene) {
  const Order task{0, 1, 2, 3};
  const Layout nominal = NominalLayout(task);
  // The nominal scene is the task's: the same in every call, another task's differs.
  EXPECT_EQ(nominal.objects, NominalLayout(task).objects);
  EXPECT_NE(nominal.objects, NominalLayout(Order{3, 2, 1, 0}).objects);
  for (const double jitter : {0.01, 0.03, 0.06}) {
    const LayoutConfig c = RegionsLayout(task, jitter);
    ASSERT_TRUE(ValidateLayoutConfig(c).ok());
    std::array<double, kNumObjects> max_dx{}, min_dx{};
    std::set<double> xs;
    for (std::uint64_t seed = 0; seed < 300; ++seed) {
      const Layout l = SampleLayout(seed, c);
      EXPECT_LE(std::abs(l.box[0] - nominal.box[0]), c.region_box_jitter);
      EXPECT_LE(std::abs(l.box[1] - nominal.box[1]), c.region_box_jitter);
      for (int k = 0; k < kNumObjects; ++k) {
        const auto ku = static_cast<std::size_t>(k);
        const double dx = l.objects[ku][0] - nominal.objects[ku][0];
        const double dy = l.objects[ku][1] - nominal.objects[ku][1];
        EXPECT_LE(std::abs(dx), jitter);
        EXPECT_LE(std::abs(dy), jitter);
        max_dx[ku] = std::max(max_dx[ku], dx);
        min_dx[ku] = std::min(min_dx[ku], dx);
        xs.insert(l.objects[ku][0]);
        for (int j = 0; j < k; ++j) {
          const auto& p = l.objects[static_cast<std::size_t>(j)];
          EXPECT_GE(std::hypot(l.objects[ku][0] - p[0], l.objects[ku][1] - p[1]), c.min_separation);
        }
      }
    }
    // The jitter fills its range (uniform), and no scene repeats exactly.
    for (int k = 0; k < kNumObjects; ++k) {
      EXPECT_GT(max_dx[static_cast<std::size_t>(k)], 0.8 * jitter) << jitter;
      EXPECT_LT(min_dx[static_cast<std::size_t>(k)], -0.8 * jitter) << jitter;
    }
    EXPECT_EQ(xs.size(), 1200u);
  }
  // Continuous layouts are not around one scene: their spread is the whole region.
  double spread = 0.0;
  for (std::uint64_t seed = 0; seed < 100; ++seed) {
    spread = std::max(spread, std::abs(SampleLayout(seed).objects[0][0] - nominal.objects[0][0]));
  }
  EXPECT_GT(spread, 0.1);
}

TEST(MujocoPacking, LayoutRegimeNamesAndBadJitterAreChecked) {
  EXPECT_EQ(*ParseLayoutRegime("regions"), LayoutRegime::kRegions);
  EXPECT_EQ(*ParseLayoutRegime("continuous"), LayoutRegime::kContinuous);
  EXPECT_EQ(ParseLayoutRegime("grid").status().code(), StatusCode::kInvalidArgument);
  EXPECT_STREQ(LayoutRegimeName(LayoutRegime::kRegions), "regions");
  LayoutConfig c = RegionsLayout(Order{0, 1, 2, 3}, 0.03);
  c.region_jitter = std::numeric_limits<double>::quiet_NaN();
  EXPECT_EQ(ValidateLayoutConfig(c).code(), StatusCode::kInvalidArgument);
  c.region_jitter = 0.5;
  EXPECT_EQ(ValidateLayoutConfig(c).code(), StatusCode::kInvalidArgument);
}

TEST(MujocoPacking, SwapFractionSwapsStagesTwoAndThreeOfTheTaskOrder) {
  DemoOptions o;
  o.random_order = false;
  o.order = Order{0, 1, 2, 3};
  o.swap_fraction = 0.4;
  o.seed = 7;
  int swapped = 0;
  for (std::uint64_t e = 0; e < 500; ++e) {
    const Order order = DemoOrder(o, e);
    EXPECT_EQ(order, DemoOrder(o, e));  // deterministic
    if (order == Order{0, 2, 1, 3}) {
      ++swapped;
    } else {
      EXPECT_EQ(order, o.order);
    }
  }
  EXPECT_NEAR(swapped, 200, 40);
  o.swap_fraction = 0.0;
  for (std::uint64_t e = 0; e < 50; ++e) EXPECT_EQ(DemoOrder(o, e), o.order);
}

// Episodes cut at max_steps keep these tests short; the trajectory is checked step by step.
PackingEnvConfig ShortEpisodes(int max_steps) {
  PackingEnvConfig c;
  c.max_steps = max_steps;
  return c;
}

TEST(MujocoPacking, SameSeedGivesTheSameTrajectoryBitForBit) {
  auto env = MakeEnv(ShortEpisodes(60));
  ASSERT_NE(env, nullptr);
  ObservationModel observer;
  const Order order{3, 1, 0, 2};
  auto a = RunExpertEpisode(*env, observer, ExpertConfig{}, SampleLayout(11), order, 11, 0);
  auto b = RunExpertEpisode(*env, observer, ExpertConfig{}, SampleLayout(11), order, 11, 0);
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->length, 60);
  EXPECT_EQ(a->length, b->length);
  EXPECT_EQ(a->actions, b->actions);
  EXPECT_EQ(a->object_pos, b->object_pos);
  EXPECT_EQ(a->policy_obs, b->policy_obs);
  EXPECT_EQ(a->vlm, b->vlm);
  // A fresh env from the file gives the same trajectory too.
  auto env2 = MakeEnv(ShortEpisodes(60));
  ASSERT_NE(env2, nullptr);
  auto c = RunExpertEpisode(*env2, observer, ExpertConfig{}, SampleLayout(11), order, 11, 0);
  ASSERT_TRUE(c.ok());
  EXPECT_EQ(a->object_pos, c->object_pos);
  // Another seed: another trajectory.
  auto d = RunExpertEpisode(*env, observer, ExpertConfig{}, SampleLayout(12), order, 12, 0);
  ASSERT_TRUE(d.ok());
  EXPECT_NE(a->object_pos, d->object_pos);
}

TEST(MujocoPacking, ScriptedExpertSolvesRandomLayoutsInAnyOrder) {
  constexpr int kEpisodes = 40;
  // Two workers, one env each (episodes are independent; results are kept by index).
  std::vector<Result<EpisodeRecord>> recs(kEpisodes, Status::Internal("not run"));
  auto work = [&](int first) {
    auto env = PackingEnv::Create();
    if (!env.ok()) return;
    ObservationModel observer;
    for (int e = first; e < kEpisodes; e += 2) {
      const auto ee = static_cast<std::uint64_t>(e);
      recs[static_cast<std::size_t>(e)] = RunExpertEpisode(**env, observer, ExpertConfig{},
                                                           SampleLayout(LayoutSeed(900, ee)),
                                                           RandomOrder(OrderSeed(900, ee)), 900, ee);
    }
  };
  std::thread other(work, 1);
  work(0);
  other.join();
  int successes = 0, placed = 0, wrong = 0;
  std::string failures;
  for (int e = 0; e < kEpisodes; ++e) {
    const auto& rec = recs[static_cast<std::size_t>(e)];
    ASSERT_TRUE(rec.ok()) << rec.status().ToString();
    successes += rec->score.success ? 1 : 0;
    placed += rec->score.placed;
    wrong += rec->score.wrong_order ? 1 : 0;
    if (!rec->score.success) {  // reported with the count below; up to 2 failures are allowed
      failures += "\n  episode " + std::to_string(e) + " order " + TaskName(rec->order) + ": placed " +
                  std::to_string(rec->score.placed) + ", steps " + std::to_string(rec->length) +
                  ", failed grasps " + std::to_string(rec->failed_grasps);
    }
  }
  EXPECT_GE(successes, 38) << "TSR of the expert over " << kEpisodes << " random layouts; failed:" << failures;
  EXPECT_LE(wrong, 2);
  EXPECT_GE(placed, 4 * kEpisodes - 4);
}

TEST(MujocoPacking, PerturbedGraspsCanFail) {
  auto env = MakeEnv(ShortEpisodes(150));
  ASSERT_NE(env, nullptr);
  ObservationModel observer;
  ExpertConfig bad;
  bad.grasp_offset = {0.0, 0.0, 0.03};  // close the fingers above the objects' centres
  bad.max_attempts = 1;
  int placed = 0, failed_grasps = 0;
  constexpr int kEpisodes = 6;
  for (int e = 0; e < kEpisodes; ++e) {
    const auto ee = static_cast<std::uint64_t>(e);
    auto rec = RunExpertEpisode(*env, observer, bad, SampleLayout(LayoutSeed(77, ee)), Order{0, 1, 2, 3}, 77, ee);
    ASSERT_TRUE(rec.ok());
    placed += rec->score.placed;
    failed_grasps += rec->failed_grasps;
  }
  EXPECT_LT(placed, 4 * kEpisodes) << "CSR must be able to fall below 100 %";
  EXPECT_GT(failed_grasps, 0);
}

// Statistics of the observation model on one fixed true state.
TEST(MujocoPacking, ObservationNoiseAndPerceptionErrorsHaveTheDocumentedRates) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  ASSERT_TRUE(env->Reset(SampleLayout(21)).ok());
  const PackingState& s = env->state();
  ObservationConfig config;
  ObservationModel observer(config);
  constexpr int kDraws = 4000;
  int swaps = 0, occlusions = 0;
  double sum_sq = 0.0;
  long n_sq = 0;
  for (int i = 0; i < kDraws; ++i) {
    const Observation o = observer.Observe(s, static_cast<std::uint64_t>(i) * 7919u + 1);
    ASSERT_EQ(o.vlm.size(), static_cast<std::size_t>(config.vlm_dim));
    if (o.events.swapped_a >= 0) {
      ++swaps;
      ASSERT_NE(o.events.swapped_a, o.events.swapped_b);
      // The exchanged slots hold each other's objects (up to noise).
      const auto a = static_cast<std::size_t>(o.events.swapped_a), b = static_cast<std::size_t>(o.events.swapped_b);
      if (o.events.occluded != o.events.swapped_a && o.events.occluded != o.events.swapped_b) {
        EXPECT_NEAR(o.policy[kObsObjects + kObsPerObject * a], s.obj[b][0], 0.03);
        EXPECT_NEAR(o.policy[kObsObjects + kObsPerObject * b], s.obj[a][0], 0.03);
      }
    }
    if (o.events.occluded >= 0) {
      ++occlusions;
      EXPECT_EQ(o.policy[kObsObjects + kObsPerObject * o.events.occluded + 4], 0.0f);
    }
    for (int k = 0; k < kNumObjects; ++k) {
      const auto kk = static_cast<std::size_t>(k);
      const bool clean = o.events.swapped_a < 0 && o.events.occluded < 0;
      if (clean) {
        EXPECT_EQ(o.policy[kObsObjects + kObsPerObject * kk + 4], 1.0f);
        for (int a = 0; a < 3; ++a) {
          const double err = o.policy[kObsObjects + kObsPerObject * kk + static_cast<std::size_t>(a)] -
                             s.obj[kk][static_cast<std::size_t>(a)];
          sum_sq += err * err;
          ++n_sq;
        }
      }
    }
  }
  const double noise_std = std::sqrt(sum_sq / static_cast<double>(n_sq));
  EXPECT_NEAR(noise_std, config.pos_noise, 0.1 * config.pos_noise);
  // Binomial rates: 4000 draws, 5 standard errors.
  auto tol = [](double p) { return 5.0 * std::sqrt(p * (1 - p) / kDraws); };
  EXPECT_NEAR(swaps / static_cast<double>(kDraws), config.p_swap, tol(config.p_swap));
  EXPECT_NEAR(occlusions / static_cast<double>(kDraws), config.p_occlude, tol(config.p_occlude));
  // The proprio part is exact.
  const Observation o = observer.Observe(s, 5);
  EXPECT_FLOAT_EQ(o.policy[kObsEe], static_cast<float>(s.ee[0]));
  EXPECT_FLOAT_EQ(o.policy[kObsGap], static_cast<float>(s.finger_gap));
  EXPECT_EQ(o.policy[kObsBias], 1.0f);
}

TEST(MujocoPacking, OccludedObjectIsReportedWhereItWasLastSeen) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  ASSERT_TRUE(env->Reset(SampleLayout(4)).ok());
  ObservationConfig config;
  config.p_swap = 0.0;
  config.p_occlude = 1.0;  // every step one object is unseen
  ObservationModel observer(config);
  Observation prev = observer.Observe(env->state(), 1);
  for (std::uint64_t i = 2; i < 40; ++i) {
    const Observation o = observer.Observe(env->state(), i);
    const int k = o.events.occluded;
    ASSERT_GE(k, 0);
    const std::size_t base = kObsObjects + kObsPerObject * static_cast<std::size_t>(k);
    // Last seen: the previous step's value if it was visible then, else still older (same).
    if (prev.policy[base + 4] == 1.0f) {
      EXPECT_EQ(o.policy[base], prev.policy[base]);
      EXPECT_EQ(o.policy[base + 1], prev.policy[base + 1]);
    }
    prev = o;
  }
}

TEST(MujocoPacking, VlmStateIsAFixedNoisyProjection) {
  auto env = MakeEnv();
  ASSERT_NE(env, nullptr);
  ASSERT_TRUE(env->Reset(SampleLayout(8)).ok());
  const PackingState& s = env->state();
  ObservationConfig quiet;  // only the VLM noise is left
  quiet.pos_noise = quiet.box_noise = quiet.p_swap = quiet.p_occlude = 0.0;
  ObservationModel a(quiet), b(quiet);
  std::array<double, kVlmInputDim> u{};
  for (std::size_t i = 0; i < 3; ++i) u[i] = s.ee[i] / 0.1;
  u[3] = s.grip_cmd;
  for (std::size_t k = 0; k < kNumObjects; ++k) {
    for (std::size_t i = 0; i < 3; ++i) u[4 + 4 * k + i] = s.obj[k][i] / 0.1;
  }
  const std::vector<float> clean = a.Project(u);
  EXPECT_EQ(clean, b.Project(u));  // the projection is fixed by its seed
  double norm = 0.0;
  for (float v : clean) norm += v * v;
  EXPECT_NEAR(std::sqrt(norm), 1.0, 0.25);
  double sum_sq = 0.0;
  constexpr int kDraws = 200;
  for (int i = 0; i < kDraws; ++i) {
    const Observation o = a.Observe(s, static_cast<std::uint64_t>(i));
    for (std::size_t j = 0; j < clean.size(); ++j) sum_sq += (o.vlm[j] - clean[j]) * (o.vlm[j] - clean[j]);
  }
  const double vlm_std = std::sqrt(sum_sq / (kDraws * static_cast<double>(clean.size())));
  EXPECT_NEAR(vlm_std, quiet.vlm_noise, 0.1 * quiet.vlm_noise);
  // A moved object changes the state by far more than the noise: keys can tell scenes apart.
  std::array<double, kVlmInputDim> u2 = u;
  u2[4] += 0.5;  // object 0 moved by 5 cm
  const std::vector<float> moved = a.Project(u2);
  double d = 0.0;
  for (std::size_t j = 0; j < clean.size(); ++j) d += (moved[j] - clean[j]) * (moved[j] - clean[j]);
  EXPECT_GT(std::sqrt(d), 3.0 * quiet.vlm_noise * std::sqrt(static_cast<double>(clean.size())));
}

// Reads a float dataset of a demo with the HDF5 C API, as h5py would.
std::vector<float> ReadFloats(const std::string& path, const std::string& name, std::vector<hsize_t>* dims) {
  std::vector<float> out;
  hid_t f = H5Fopen(path.c_str(), H5F_ACC_RDONLY, H5P_DEFAULT);
  if (f < 0) return out;
  hid_t ds = H5Dopen2(f, name.c_str(), H5P_DEFAULT);
  if (ds >= 0) {
    hid_t space = H5Dget_space(ds);
    const int rank = H5Sget_simple_extent_ndims(space);
    dims->assign(static_cast<std::size_t>(std::max(rank, 0)), 0);
    H5Sget_simple_extent_dims(space, dims->data(), nullptr);
    hsize_t n = 1;
    for (hsize_t d : *dims) n *= d;
    out.resize(n);
    H5Dread(ds, H5T_NATIVE_FLOAT, H5S_ALL, H5S_ALL, H5P_DEFAULT, out.data());
    H5Sclose(space);
    H5Dclose(ds);
  }
  H5Fclose(f);
  return out;
}

TEST(MujocoPacking, DemoFileReadsBackWithTheTraceFileReader) {
  testing::TempDir dir("sim");
  DemoOptions o;
  o.episodes = 3;
  o.seed = 5;
  o.random_order = true;
  o.env.max_steps = 60;
  const std::string path = dir.File("demos.hdf5");
  auto summary = WriteDemoFile(path, o);
  ASSERT_TRUE(summary.ok()) << summary.status().ToString();
  EXPECT_EQ(summary->episodes, 3);
  // Refused a second time without overwrite.
  EXPECT_EQ(WriteDemoFile(path, o).status().code(), StatusCode::kAlreadyExists);

  admin::Hdf5ImportOptions in;
  in.keys = "";
  in.head_inputs = "obs/head_inputs";
  in.gripper = "gripper";
  in.progress = "progress";
  auto traces = admin::ReadHdf5Traces(path, in);
  ASSERT_TRUE(traces.ok()) << traces.status().ToString();
  ASSERT_EQ(traces->size(), 3u);

  // Episode 1 re-run by hand equals demo_1 in the file.
  auto env = MakeEnv(o.env);
  ASSERT_NE(env, nullptr);
  ObservationConfig oc = o.observation;
  oc.max_steps = o.env.max_steps;
  ObservationModel observer(oc);
  const Order order = RandomOrder(OrderSeed(5, 1));
  auto rec = RunExpertEpisode(*env, observer, o.expert, SampleLayout(LayoutSeed(5, 1)), order, 5, 1);
  ASSERT_TRUE(rec.ok());
  const bank::TraceData& t = (*traces)[1];
  EXPECT_EQ(t.task, TaskName(order));
  EXPECT_EQ(t.length, rec->length);
  EXPECT_EQ(t.actions, rec->actions);
  EXPECT_EQ(t.head_inputs, rec->vlm);
  EXPECT_EQ(t.gripper, rec->gripper);
  EXPECT_EQ(t.outcome == bank::Outcome::kSuccess, rec->score.success);
  const auto meta = nlohmann::json::parse(t.metadata_json);
  EXPECT_EQ(meta.at("order").get<std::vector<int>>(), std::vector<int>(order.begin(), order.end()));
  EXPECT_EQ(meta.at("mode"), "random");

  std::vector<hsize_t> dims;
  const std::vector<float> policy_obs = ReadFloats(path, "data/demo_1/obs/policy_obs", &dims);
  ASSERT_EQ(dims, (std::vector<hsize_t>{static_cast<hsize_t>(rec->length), kPolicyObsDim}));
  EXPECT_EQ(policy_obs, rec->policy_obs);
  const std::vector<float> stage = ReadFloats(path, "data/demo_1/obs/stage", &dims);
  EXPECT_EQ(stage, rec->stage);
  const std::vector<float> object_pos = ReadFloats(path, "data/demo_1/obs/object_pos", &dims);
  EXPECT_EQ(object_pos, rec->object_pos);
  const std::vector<float> executed = ReadFloats(path, "data/demo_1/executed_actions", &dims);
  EXPECT_EQ(executed, rec->executed);
  EXPECT_EQ(executed, rec->actions);  // no execution noise: what ran is the label
}

// A proportional expert (gain < 1) approaches geometrically and still packs everything.
TEST(MujocoPacking, ProportionalExpertSolvesLayouts) {
  auto env = MakeEnv(PackingEnvConfig{});
  ASSERT_NE(env, nullptr);
  ObservationModel observer;
  ExpertConfig proportional;
  proportional.gain = 0.5;
  for (std::uint64_t e = 0; e < 3; ++e) {
    const Layout layout = SampleLayout(LayoutSeed(41, e));
    const Order order = RandomOrder(OrderSeed(41, e));
    auto p = RunExpertEpisode(*env, observer, proportional, layout, order, 41, e);
    auto full = RunExpertEpisode(*env, observer, ExpertConfig{}, layout, order, 41, e);
    ASSERT_TRUE(p.ok() && full.ok());
    EXPECT_TRUE(p->score.success) << "episode " << e;
    EXPECT_NE(p->actions, full->actions);
    // Consecutive motion deltas of a proportional approach never jump from full speed to
    // (almost) nothing; the gain-1 expert's do.
    int jumps = 0;
    for (std::size_t t = kActionDim; t < p->actions.size(); t += kActionDim) {
      const double prev = std::abs(p->actions[t - kActionDim]), now = std::abs(p->actions[t]);
      jumps += (prev > 0.028 && now < 0.004) ? 1 : 0;
    }
    EXPECT_EQ(jumps, 0) << "episode " << e;
  }
}

// DART noise: the env runs the label plus correlated noise, the label stays the expert's
// reaction to the true (perturbed) state, and the expert still packs everything.
TEST(MujocoPacking, ExecutionNoisePerturbsWhatRunsNotTheLabels) {
  auto env = MakeEnv(PackingEnvConfig{});
  ASSERT_NE(env, nullptr);
  ObservationModel observer;
  const Order order{2, 0, 3, 1};
  const Layout layout = SampleLayout(LayoutSeed(31, 0));
  ExecutionNoise perturb;
  perturb.std = 0.006;
  perturb.correlation = 0.8;
  auto clean = RunExpertEpisode(*env, observer, ExpertConfig{}, layout, order, 31, 0);
  auto noisy = RunExpertEpisode(*env, observer, ExpertConfig{}, layout, order, 31, 0, perturb);
  auto again = RunExpertEpisode(*env, observer, ExpertConfig{}, layout, order, 31, 0, perturb);
  ASSERT_TRUE(clean.ok() && noisy.ok() && again.ok());
  EXPECT_EQ(clean->executed, clean->actions);
  EXPECT_EQ(noisy->executed, again->executed);  // deterministic
  ASSERT_EQ(noisy->executed.size(), noisy->actions.size());
  double sum_sq = 0.0;
  for (std::size_t t = 0; t < noisy->actions.size(); t += kActionDim) {
    for (std::size_t i = 0; i < 3; ++i) {
      const double n = noisy->executed[t + i] - noisy->actions[t + i];
      sum_sq += n * n;
    }
    EXPECT_EQ(noisy->executed[t + 3], noisy->actions[t + 3]);  // the gripper is not perturbed
  }
  const double rms = std::sqrt(sum_sq / (3.0 * noisy->length));
  EXPECT_GT(rms, 0.004);
  EXPECT_LT(rms, 0.008);
  EXPECT_NE(noisy->object_pos, clean->object_pos);
  EXPECT_EQ(noisy->score.placed, kNumObjects);
  ExecutionNoise bad;
  bad.correlation = 1.0;
  EXPECT_EQ(RunExpertEpisode(*env, observer, ExpertConfig{}, layout, order, 31, 0, bad).status().code(),
            StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace traceflow::sim

#endif  // TRACEFLOW_HAVE_MUJOCO
