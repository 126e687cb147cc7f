// The evaluator on the MuJoCo packing task (client/eval/mujoco/, docs/evaluation.md),
// through the REAL tracebank-server and the Sidecar: the same options give the same table
// and the same episodes twice (determinism, issue 13), with a thin round-0 bank of expert
// demonstrations, and the stacking arm grows a bank from EMPTY with the robot's own rollouts. Lean: 2
// episodes x 2 arms with a short step limit. Built when the evaluator has its MuJoCo task.
#include <algorithm>
#include <memory>
#include <sstream>
#include <string>

#include <gtest/gtest.h>

#include "client/eval/evaluation.h"
#include "guidance/guidance_config.h"

#ifdef TRACEFLOW_EVAL_MUJOCO
#include "client/eval/mujoco/mujoco_task.h"
#endif

#ifdef TRACEFLOW_EVAL_MUJOCO

namespace traceflow::eval {
namespace {

EvalOptions Lean() {
  EvalOptions o;
  o.task = "mujoco";
  o.split = "dev";
  o.run_seeds = {3001};
  o.episodes = 2;
  o.demos = 2;
  o.threads = 2;
  o.server_binary = TRACEFLOW_SERVER_BINARY;
  o.mujoco.max_steps = 120;
  const std::vector<ArmSpec> all = DefaultArms(1);
  o.arms = {all[0], all[1]};  // Base, bounded
  return o;
}

TEST(MujocoEvaluation, TheSameSeedGivesTheSameTableTwice) {
  const EvalOptions o = Lean();
  std::ostringstream log;
  Result<EvalReport> a = RunEvaluation(o, &log);
  ASSERT_TRUE(a.ok()) << a.status().ToString() << "\n" << log.str();
  Result<EvalReport> b = RunEvaluation(o, nullptr);
  ASSERT_TRUE(b.ok()) << b.status().ToString();
  std::printf("%s%s", log.str().c_str(), FormatTable(*a).c_str());

  EXPECT_EQ(a->stages, 4);
  EXPECT_EQ(a->bank_task, "pack-0123");
  EXPECT_EQ(a->demo_successes, b->demo_successes);
  EXPECT_GT(a->demo_steps, 0);
  ASSERT_EQ(a->arms.size(), 2u);
  ASSERT_EQ(b->arms.size(), 2u);
  for (std::size_t i = 0; i < 2; ++i) {
    const ArmResult& x = a->arms[i];
    const ArmResult& y = b->arms[i];
    ASSERT_TRUE(x.ran);
    EXPECT_EQ(x.n, 2);
    EXPECT_EQ(x.stages_total, 8);
    ASSERT_EQ(x.episodes.size(), y.episodes.size());
    for (std::size_t e = 0; e < x.episodes.size(); ++e) {
      EXPECT_EQ(x.episodes[e].steps, y.episodes[e].steps) << x.spec.name << " ep " << e;
      EXPECT_EQ(x.episodes[e].entry_order, y.episodes[e].entry_order) << x.spec.name << " ep " << e;
      EXPECT_EQ(x.episodes[e].placed, y.episodes[e].placed) << x.spec.name << " ep " << e;
      EXPECT_GT(x.episodes[e].steps, 0);
    }
  }
  // The bounded arm really went through the bank: every query retrieved within the deadline.
  const ArmResult& bounded = a->arms[1];
  EXPECT_GT(bounded.queries, 0u);
  EXPECT_EQ(bounded.misses, 0u);
  EXPECT_EQ(bounded.session_errors, 0u);
  EXPECT_EQ(bounded.chunk_queries, bounded.queries);
  // Identical text apart from nothing: the tables are the same.
  EXPECT_EQ(FormatTable(*a).substr(0, FormatTable(*a).find("ms/query")),
            FormatTable(*b).substr(0, FormatTable(*b).find("ms/query")));
}

TEST(MujocoEvaluation, StacksTheRobotsOwnRolloutsFromAnEmptyBank) {
  EvalOptions o = Lean();
  o.demos = 0;
  o.episodes = 1;
  o.threads = 1;
  o.rounds = 2;
  o.arms = {DefaultArms(1)[0], DefaultArms(2, "joint")[3]};  // Base, two joint rounds
  std::ostringstream log;
  Result<EvalReport> r = RunEvaluation(o, &log);
  ASSERT_TRUE(r.ok()) << r.status().ToString() << "\n" << log.str();
  std::printf("%s%s", log.str().c_str(), FormatTable(*r).c_str());
  EXPECT_EQ(r->demo_steps, 0);
  const ArmResult& stacking = r->arms[1];
  ASSERT_TRUE(stacking.ran) << stacking.not_run_reason;
  ASSERT_EQ(stacking.stacked.size(), 2u);
  // Round 1: nothing to align to, the rollout becomes the bank's first trace; round 2 is a
  // real StackRound against it, through the Sidecar's recording.
  for (const ArmResult::StackedRound& s : stacking.stacked) {
    EXPECT_EQ(s.collected, 1) << "round " << s.round;
    EXPECT_EQ(s.labeled, 1) << "round " << s.round;
    EXPECT_EQ(s.admitted, 1) << "round " << s.round << ": the joint rule admits it, success or failure";
  }
  ASSERT_EQ(stacking.rounds.size(), 2u);
  EXPECT_EQ(stacking.misses, 0u);
  EXPECT_EQ(stacking.session_errors, 0u);
}

TEST(MujocoEvaluation, ThePapersRegimeRunsWithItsDiagnostics) {
  // Regions, the mostly-ordered base, the realworld preset with the T-Dense5 head.
  EvalOptions o = Lean();
  o.mujoco.layout = "regions";
  o.mujoco.base = "ordered";
  o.mujoco.head = "t-dense5";
  for (ArmSpec& a : o.arms) {
    if (a.kind == ArmKind::kBase) continue;
    Result<guidance::GuidanceConfig> real = guidance::GuidancePreset("realworld");
    ASSERT_TRUE(real.ok());
    a.guidance = *real;
  }
  std::ostringstream log;
  Result<EvalReport> r = RunEvaluation(o, &log);
  ASSERT_TRUE(r.ok()) << r.status().ToString() << "\n" << log.str();
  const std::string table = FormatTable(*r);
  std::printf("%s%s", log.str().c_str(), table.c_str());
  EXPECT_NE(r->description.find("regions J = 30 mm"), std::string::npos) << r->description;
  EXPECT_NE(r->description.find("ordered_policy"), std::string::npos) << r->description;
  const ArmResult& bounded = r->arms[1];
  ASSERT_TRUE(bounded.ran);
  EXPECT_EQ(bounded.misses, 0u);
  const ArmResult::Diagnostics& d = bounded.diagnostics;
  // Every guided query was compared with its unguided chunk; the active steps are the
  // steps above t_cut (7 of 10) of each.
  EXPECT_EQ(d.compared, bounded.guided);
  EXPECT_EQ(d.active_steps, 7u * bounded.guided);
  EXPECT_GT(d.targets, 0u);
  EXPECT_LE(d.target_changed, d.targets);
  // Bounded: |g| never exceeds c_total |v| (0.10), so neither does its mean.
  EXPECT_GT(d.g_over_v, 0.0);
  EXPECT_LE(d.g_over_v / static_cast<double>(d.active_steps), 0.10 + 1e-6);
  // The effective windows lie between 1 and K+ = 8.
  EXPECT_GE(d.eff_pos / static_cast<double>(d.active_steps), 1.0 - 1e-6);
  EXPECT_LE(d.eff_pos / static_cast<double>(d.active_steps), 8.0 + 1e-4);
  EXPECT_GT(d.chunk_shift, 0.0);
  EXPECT_NE(table.find("caps bind"), std::string::npos);
  EXPECT_EQ(DiagnosticsLine(r->arms[0]), "");  // Base has none
  // Deterministic in this regime too: the same options give the same episodes and figures.
  Result<EvalReport> again = RunEvaluation(o, nullptr);
  ASSERT_TRUE(again.ok()) << again.status().ToString();
  for (std::size_t i = 0; i < r->arms.size(); ++i) {
    ASSERT_EQ(r->arms[i].episodes.size(), again->arms[i].episodes.size());
    for (std::size_t e = 0; e < r->arms[i].episodes.size(); ++e) {
      EXPECT_EQ(r->arms[i].episodes[e].entry_order, again->arms[i].episodes[e].entry_order);
      EXPECT_EQ(r->arms[i].episodes[e].steps, again->arms[i].episodes[e].steps);
    }
  }
  EXPECT_EQ(again->arms[1].diagnostics.capped_steps, d.capped_steps);
  // (Sums over workers: the order of the additions may differ between runs.)
  EXPECT_NEAR(again->arms[1].diagnostics.chunk_shift, d.chunk_shift, 1e-9 * d.chunk_shift);
}

TEST(MujocoEvaluation, TheTHeadReadsThreeCausalStatesAndRegionsDemosRepeatTheScene) {
  MujocoTaskOptions s_opts;
  s_opts.layout = "regions";
  MujocoTaskOptions t_opts = s_opts;
  t_opts.head = "t-dense5";
  Result<std::unique_ptr<EvalTask>> s_task = MakeMujocoTask(s_opts);
  Result<std::unique_ptr<EvalTask>> t_task = MakeMujocoTask(t_opts);
  ASSERT_TRUE(s_task.ok() && t_task.ok()) << t_task.status().ToString();
  EXPECT_EQ((*t_task)->head_input_dim(), 3 * 128);
  Result<TaskDemo> s = (*s_task)->Demonstration(0);
  Result<TaskDemo> t = (*t_task)->Demonstration(0);
  ASSERT_TRUE(s.ok() && t.ok());
  ASSERT_EQ(s->length, t->length);
  ASSERT_EQ(t->head_inputs.size(), static_cast<std::size_t>(t->length) * 384u);
  // Step j's T input is [state(j - 20), state(j - 10), state(j)], clipped at the start.
  for (int j : {0, 5, 15, 40, s->length - 1}) {
    const int src[3] = {std::max(j - 20, 0), std::max(j - 10, 0), j};
    for (int part = 0; part < 3; ++part) {
      for (int i = 0; i < 128; ++i) {
        ASSERT_EQ(t->head_inputs[static_cast<std::size_t>(j) * 384 + static_cast<std::size_t>(part) * 128 + i],
                  s->head_inputs[static_cast<std::size_t>(src[part]) * 128 + i])
            << "step " << j << " part " << part;
      }
    }
  }
  EXPECT_NE(s->metadata_json.find("\"layout\":\"regions\""), std::string::npos) << s->metadata_json;
  EXPECT_NE((*t_task)->SetupLabel().find("regions J = 30 mm"), std::string::npos) << (*t_task)->SetupLabel();
  // Bad options are refused by name.
  MujocoTaskOptions bad = s_opts;
  bad.layout = "grid";
  EXPECT_EQ(MakeMujocoTask(bad).status().code(), StatusCode::kInvalidArgument);
  bad = s_opts;
  bad.jitter = -0.01;
  EXPECT_EQ(MakeMujocoTask(bad).status().code(), StatusCode::kInvalidArgument);
  bad = s_opts;
  bad.base = "clever";
  EXPECT_EQ(MakeMujocoTask(bad).status().code(), StatusCode::kInvalidArgument);
}

TEST(MujocoEvaluation, MismatchedBanksHoldWhatTheirOptionsSay) {
  MujocoTaskOptions own;
  own.bank_gain = 1.0;
  own.bank_offset = {0.0, 0.0, 0.0};
  Result<std::unique_ptr<EvalTask>> fit = MakeMujocoTask(own);
  ASSERT_TRUE(fit.ok()) << fit.status().ToString();
  EXPECT_EQ((*fit)->head_input_dim(), 128);
  EXPECT_EQ((*fit)->gripper_column(), 3);
  Result<TaskDemo> d0 = (*fit)->Demonstration(0);
  Result<TaskDemo> d1 = (*fit)->Demonstration(1);
  ASSERT_TRUE(d0.ok() && d1.ok());
  EXPECT_TRUE(d0->success) << "the scripted expert packs demo 0 in order";
  ASSERT_EQ(d0->head_inputs.size(), static_cast<std::size_t>(d0->length) * 128u);
  ASSERT_EQ(d0->actions.size(), static_cast<std::size_t>(d0->length) * 4u);

  // layout: demo 0's keys with demo 1's motions.
  MujocoTaskOptions layout = own;
  layout.bank_mismatch = "layout";
  Result<std::unique_ptr<EvalTask>> lt = MakeMujocoTask(layout);
  ASSERT_TRUE(lt.ok());
  Result<TaskDemo> m = (*lt)->Demonstration(0);
  ASSERT_TRUE(m.ok());
  EXPECT_EQ(m->length, std::min(d0->length, d1->length));
  EXPECT_TRUE(std::equal(m->head_inputs.begin(), m->head_inputs.end(), d0->head_inputs.begin()));
  EXPECT_TRUE(std::equal(m->actions.begin(), m->actions.end(), d1->actions.begin()));

  // order: another order's demos under this task's id.
  MujocoTaskOptions order = own;
  order.bank_mismatch = "order";
  order.bank_order = "3210";
  Result<std::unique_ptr<EvalTask>> ot = MakeMujocoTask(order);
  ASSERT_TRUE(ot.ok());
  EXPECT_EQ((*ot)->bank_task(), "pack-0123");
  Result<TaskDemo> o = (*ot)->Demonstration(0);
  ASSERT_TRUE(o.ok());
  EXPECT_NE(o->metadata_json.find("pack-3210"), std::string::npos) << o->metadata_json;
  EXPECT_NE(o->actions, d0->actions);

  // another embodiment: the same layout, other commands.
  MujocoTaskOptions far = own;
  far.bank_gain = 1.6;
  Result<std::unique_ptr<EvalTask>> ft = MakeMujocoTask(far);
  ASSERT_TRUE(ft.ok());
  Result<TaskDemo> f = (*ft)->Demonstration(0);
  ASSERT_TRUE(f.ok());
  EXPECT_NE(f->actions, d0->actions);

  // The plot titles name what differs from the default setup, and nothing when nothing does.
  Result<std::unique_ptr<EvalTask>> defaults = MakeMujocoTask(MujocoTaskOptions{});
  ASSERT_TRUE(defaults.ok());
  EXPECT_EQ((*defaults)->SetupLabel(), "");
  EXPECT_EQ((*ot)->SetupLabel(),
            "bank: demos of pack-3210, bank embodiment gain 1.00 offset (0.0, 0.0, 0.0) mm/step");
  EXPECT_EQ((*lt)->SetupLabel(),
            "bank: actions of another layout, bank embodiment gain 1.00 offset (0.0, 0.0, 0.0) mm/step");

  MujocoTaskOptions bad = own;
  bad.bank_mismatch = "scene";
  EXPECT_EQ(MakeMujocoTask(bad).status().code(), StatusCode::kInvalidArgument);
  bad = own;
  bad.order = "0124";
  EXPECT_EQ(MakeMujocoTask(bad).status().code(), StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace traceflow::eval

#endif  // TRACEFLOW_EVAL_MUJOCO
