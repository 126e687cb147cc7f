#include "client/eval/evaluation.h"

#include <cstdlib>
#include <filesystem>
#include <iomanip>
#include <optional>
#include <ostream>

#include <unistd.h>

#include "client/eval/arm_runner.h"
#include "client/eval/mcnemar.h"
#include "client/eval/server_launcher.h"
#include "client/trace_bank_client.h"
#ifdef TRACEFLOW_EVAL_MUJOCO
#include "client/eval/mujoco/mujoco_task.h"
#endif

namespace traceflow::eval {
namespace {

using Clock = std::chrono::steady_clock;

double SecondsSince(Clock::time_point start) {
  return std::chrono::duration<double>(Clock::now() - start).count();
}

// A temporary directory removed on destruction (unless released).
class TempDir {
 public:
  static Result<TempDir> Create() {
    const char* base = std::getenv("TMPDIR");
    std::string templ =
        std::string(base != nullptr && *base != '\0' ? base : "/tmp") + "/traceflow-eval-XXXXXX";
    if (mkdtemp(templ.data()) == nullptr) return Status::Unavailable("cannot create a temporary directory");
    return TempDir(templ);
  }
  TempDir(TempDir&& o) noexcept : path_(std::move(o.path_)) { o.path_.clear(); }
  TempDir& operator=(TempDir&&) = delete;
  ~TempDir() {
    if (path_.empty()) return;
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  const std::string& path() const { return path_; }

 private:
  explicit TempDir(std::string path) : path_(std::move(path)) {}
  std::string path_;
};

// Builds the task's demonstrations and imports them into the bank as round 0, in batches.
Status ImportDemonstrations(const EvalContext& ctx, client::TraceBankClient& client, EvalReport* report,
                            std::ostream* log) {
  constexpr int kBatch = 25;
  std::vector<TaskDemo> batch;
  console::ProgressOptions shown = EvalProgress(ctx.options, "demos");
  if (ctx.options.demos == 0) shown.mode = console::ProgressMode::kOff;  // an empty bank: nothing to wait for
  console::ProgressLine progress("round 0", static_cast<std::size_t>(ctx.options.demos), shown);
  for (int i = 0; i < ctx.options.demos; ++i) {
    TF_ASSIGN_OR_RETURN(TaskDemo demo, ctx.task->Demonstration(i));
    report->demo_successes += demo.success ? 1 : 0;
    report->demo_steps += demo.length;
    batch.push_back(std::move(demo));
    progress.Add();  // building a demonstration (the expert's rollout) is the slow part
    if (static_cast<int>(batch.size()) == kBatch || i + 1 == ctx.options.demos) {
      TF_RETURN_IF_ERROR(ImportTaskTraces(client, ctx.bank, *ctx.task, batch, /*rollout=*/false));
      batch.clear();
    }
  }
  progress.Finish();
  if (log != nullptr) {
    *log << "imported " << ctx.options.demos << " demonstrations (" << report->demo_successes
         << " successful, " << report->demo_steps << " steps) into bank " << ctx.bank << "\n";
  }
  return Status::Ok();
}

// Exact paired tests of every arm against the first Base arm.
void CompareWithBase(EvalReport* report) {
  const ArmResult* base = nullptr;
  for (const ArmResult& r : report->arms) {
    if (r.ran && r.spec.kind == ArmKind::kBase) {
      base = &r;
      break;
    }
  }
  if (base == nullptr) return;
  const int stages = report->stages;
  const auto flags = [stages](const ArmResult& r, int which) {
    std::vector<bool> out;
    for (const TaskOutcome& e : r.episodes) {
      out.push_back(which == 0 ? e.success : which == 1 ? e.wrong_order : e.placed >= stages);
    }
    return out;
  };
  const auto placed = [](const ArmResult& r) {
    std::vector<int> out;
    for (const TaskOutcome& e : r.episodes) out.push_back(e.placed);
    return out;
  };
  for (ArmResult& r : report->arms) {
    if (!r.ran || &r == base) continue;
    const Discordance dt = CountDiscordant(flags(r, 0), flags(*base, 0));
    const Discordance dw = CountDiscordant(flags(r, 1), flags(*base, 1));
    const Discordance dc = CountDiscordant(flags(r, 2), flags(*base, 2));
    const Discordance ds = CountSigns(placed(r), placed(*base));
    r.tsr_b = dt.b;
    r.tsr_c = dt.c;
    r.ws_b = dw.b;
    r.ws_c = dw.c;
    r.complete_b = dc.b;
    r.complete_c = dc.c;
    r.csr_b = ds.b;
    r.csr_c = ds.c;
    r.p_tsr = McNemarExactP(dt.b, dt.c);
    r.p_ws = McNemarExactP(dw.b, dw.c);
    r.p_complete = McNemarExactP(dc.b, dc.c);
    r.p_csr = McNemarExactP(ds.b, ds.c);
  }
}

// Evaluation body once the server is up.
Status Evaluate(EvalContext& ctx, const std::string& workdir, EvalReport* report, std::ostream* log) {
  const EvalOptions& o = ctx.options;
  const std::string head_path = std::filesystem::absolute(workdir + "/retrieval_head.safetensors").string();
  TF_RETURN_IF_ERROR(ctx.task->WriteHead(head_path));

  client::ClientOptions copts;
  copts.endpoint = ctx.endpoint;
  copts.deadline = std::chrono::milliseconds(10000);
  TF_ASSIGN_OR_RETURN(client::TraceBankClient admin, client::TraceBankClient::Create(copts));
  // A name of our own, so that --connect never collides with an existing bank.
  ctx.bank = "pack-s" + std::to_string(o.seed) + "-" + std::to_string(getpid()) + "-" +
             std::to_string(std::chrono::duration_cast<std::chrono::milliseconds>(
                                std::chrono::system_clock::now().time_since_epoch())
                                .count());
  v1::CreateBankRequest create;
  create.set_name(ctx.bank);
  create.set_key_dim(0);
  create.set_action_dim(ctx.task->shape().robot_dim);
  create.set_anchor_stride(5);
  create.set_head_path(head_path);
  TF_ASSIGN_OR_RETURN(v1::CreateBankReply created, admin.CreateBank(create));
  ctx.head_fingerprint = created.bank().head_fingerprint();
  report->bank = ctx.bank;
  report->head_fingerprint = ctx.head_fingerprint;
  TF_RETURN_IF_ERROR(ImportDemonstrations(ctx, admin, report, log));

  for (const ArmSpec& spec : o.arms) {
    ArmResult r;
    r.spec = spec;
    const Clock::time_point start = Clock::now();
    if (spec.kind == ArmKind::kStacking) {
      const Status s = RunStackingArm(spec, ctx, &r);
      if (!s.ok()) {
        r.ran = false;
        r.not_run_reason = s.message();
        r.episodes.clear();
        r.rounds.clear();
        if (log != nullptr) *log << "arm " << spec.name << ": not run (" << s.ToString() << ")\n";
        report->arms.push_back(std::move(r));
        continue;
      }
    } else {
      TF_RETURN_IF_ERROR(RunEpisodes(ctx, spec, &r).WithContext("arm " + spec.name));
    }
    r.ran = true;
    Summarize(ctx.task->stages(), &r);
    if (r.rounds.empty()) r.rounds.push_back({0, r.tsr, r.n});
    r.seconds = SecondsSince(start);
    if (log != nullptr) {
      *log << "arm " << spec.name << ": TSR " << r.tsr << "/" << r.n << ", WS " << r.ws << "/" << r.n
           << ", CSR " << r.stages << "/" << r.stages_total << ", misses " << r.misses << " (" << std::fixed
           << std::setprecision(1) << r.seconds << " s)\n"
           << std::defaultfloat;
    }
    report->arms.push_back(std::move(r));
  }

  // Round 0 of a stacking arm is the bounded TraceFlow arm on the same episodes.
  for (ArmResult& r : report->arms) {
    if (!r.ran || r.spec.kind != ArmKind::kStacking) continue;
    for (const ArmResult& t : report->arms) {
      if (t.ran && t.spec.kind == ArmKind::kTraceFlow && t.spec.guidance.mode == r.spec.guidance.mode) {
        r.rounds.insert(r.rounds.begin(), RoundPoint{0, t.tsr, t.n});
        break;
      }
    }
  }
  CompareWithBase(report);
  return Status::Ok();
}

}  // namespace

ArmSpec WithRetrievalLag(ArmSpec arm, int lag) {
  arm.retrieval_lag = lag;
  if (lag == 0) return arm;
  const std::string tag = "lag " + std::to_string(lag);
  if (!arm.name.empty() && arm.name.back() == ')') {
    arm.name.insert(arm.name.size() - 1, ", " + tag);
  } else {
    arm.name += " (" + tag + ")";
  }
  return arm;
}

ArmSpec SimilarityCapsArm() {
  ArmSpec arm;
  arm.name = "TraceFlow (bounded, sim. caps)";
  arm.kind = ArmKind::kTraceFlow;
  arm.similarity_caps = true;
  arm.guidance.trust_gain = kSimilarityCapsGain;
  arm.guidance.trust_similarity = kSimilarityCapsThreshold;
  return arm;
}

std::vector<ArmSpec> DefaultArms(int rounds, const std::string& admission) {
  std::vector<ArmSpec> arms;
  ArmSpec base;
  base.name = "Base";
  base.kind = ArmKind::kBase;
  base.guidance.k_pos = 0;
  base.guidance.k_neg = 0;
  arms.push_back(base);
  ArmSpec bounded;
  bounded.name = "TraceFlow (bounded)";
  bounded.kind = ArmKind::kTraceFlow;
  arms.push_back(bounded);
  ArmSpec direct = bounded;
  direct.name = "TraceFlow (direct)";
  direct.guidance.mode = guidance::GuidanceMode::kDirect;
  arms.push_back(direct);
  // One joint round (Table III); with more rounds, every admission rule (Fig. 3).
  std::vector<std::string> rules = rounds == 1 ? std::vector<std::string>{"joint"}
                                               : std::vector<std::string>{"success", "failure", "joint"};
  if (!admission.empty()) rules = {admission};
  for (const std::string& rule : rules) {
    ArmSpec stacking = bounded;
    stacking.name =
        "TraceFlow + " + std::to_string(rounds) + " " + rule + " round" + (rounds == 1 ? "" : "s");
    stacking.kind = ArmKind::kStacking;
    stacking.admission = rule;
    stacking.rounds = rounds;
    arms.push_back(stacking);
  }
  return arms;
}

std::vector<std::uint64_t> EvalOptions::EffectiveRunSeeds() const {
  return run_seeds.empty() ? std::vector<std::uint64_t>{seed} : run_seeds;
}

Status EvalOptions::Validate() const {
  if (task != "mock" && task != "mujoco") {
    return Status::InvalidArgument("--task must be mock or mujoco, not '" + task + "'");
  }
  if (episodes < 1) return Status::InvalidArgument("--episodes must be >= 1");
  if (demos < 0) return Status::InvalidArgument("--demos must be >= 0");
  if (threads < 1 || threads > 64) return Status::InvalidArgument("--threads must be in [1, 64]");
  if (rounds < 1) return Status::InvalidArgument("--rounds must be >= 1");
  if (!admission.empty() && admission != "success" && admission != "failure" && admission != "joint") {
    return Status::InvalidArgument("--admission must be success, failure or joint");
  }
  if (deadline.count() <= 0 || session_deadline.count() <= 0) {
    return Status::InvalidArgument("deadlines must be > 0");
  }
  for (const ArmSpec& a : arms) {
    if (a.name.empty()) return Status::InvalidArgument("an arm needs a name");
    TF_RETURN_IF_ERROR(a.guidance.Validate().WithContext("arm " + a.name));
    if (a.retrieval_lag < 0 || a.retrieval_lag > 1) {
      return Status::InvalidArgument("arm " + a.name + ": retrieval lag must be 0 or 1, not " +
                                     std::to_string(a.retrieval_lag));
    }
    if (a.kind == ArmKind::kBase && a.retrieval_lag != 0) {
      return Status::InvalidArgument("arm " + a.name + ": Base does not retrieve, so it has no retrieval lag");
    }
    if (a.kind == ArmKind::kStacking && a.rounds < 1) {
      return Status::InvalidArgument("arm " + a.name + ": rounds must be >= 1");
    }
  }
  return Status::Ok();
}

Result<std::unique_ptr<EvalTask>> MakeTask(const EvalOptions& options) {
  if (options.task == "mock") {
    MockTaskConfig config = options.mock;
    config.demo_seed = options.seed;
    return MakeMockTask(config);
  }
  if (options.task == "mujoco") {
#ifdef TRACEFLOW_EVAL_MUJOCO
    return MakeMujocoTask(options.mujoco);
#else
    return Status::FailedPrecondition(
        "this build has no MuJoCo task (MuJoCo or sim/policy/packing_rollout missing)");
#endif
  }
  return Status::InvalidArgument("unknown task '" + options.task + "' (mock, mujoco)");
}

Result<EvalReport> RunEvaluation(const EvalOptions& options, std::ostream* log) {
  TF_RETURN_IF_ERROR(options.Validate());
  TF_ASSIGN_OR_RETURN(std::unique_ptr<EvalTask> task, MakeTask(options));
  return RunEvaluation(options, *task, log);
}

Result<EvalReport> RunEvaluation(const EvalOptions& options_in, const EvalTask& task, std::ostream* log) {
  const Clock::time_point start = Clock::now();
  EvalOptions options = options_in;
  if (options.arms.empty()) options.arms = DefaultArms(options.rounds, options.admission);
  TF_RETURN_IF_ERROR(options.Validate());

  std::optional<TempDir> temp;
  std::string workdir = options.workdir;
  if (workdir.empty()) {
    TF_ASSIGN_OR_RETURN(TempDir t, TempDir::Create());
    temp.emplace(std::move(t));
    workdir = temp->path();
  } else {
    std::error_code ec;
    std::filesystem::create_directories(workdir, ec);
    if (ec) return Status::Unavailable("cannot create --workdir " + workdir + ": " + ec.message());
  }

  EvalContext ctx;
  ctx.options = options;
  ctx.task = &task;
  for (const std::uint64_t s : options.EffectiveRunSeeds()) {
    for (int e = 0; e < options.episodes; ++e) ctx.episodes.emplace_back(s, static_cast<std::uint64_t>(e));
  }
  ServerLauncher server;  // stops the server on every return below
  if (options.connect.empty()) {
    std::string binary = options.server_binary;
    if (binary.empty()) {
      TF_ASSIGN_OR_RETURN(binary, FindServerBinary());
    }
    ServerLaunchOptions launch;
    launch.binary = binary;
    launch.db_path = workdir + "/bank.db";
    launch.endpoint_file = workdir + "/endpoint";
    launch.log_path = workdir + "/server.log";
    launch.threads = options.server_threads;
    // A fresh database per run: stale banks of an earlier run in the same workdir go.
    for (const char* suffix : {"", "-wal", "-shm"}) std::filesystem::remove(launch.db_path + suffix);
    TF_RETURN_IF_ERROR(server.Start(launch));
    ctx.endpoint = server.endpoint();
    if (log != nullptr)
      *log << "started " << binary << " on " << ctx.endpoint << " (db " << launch.db_path << ")\n";
  } else {
    ctx.endpoint = options.connect;
  }
  if (log != nullptr) *log << task.Describe() << "\n";

  EvalReport report;
  report.task = options.task;
  report.title = task.title();
  report.description = task.Describe();
  report.setup_label = task.SetupLabel();
  report.bank_task = task.bank_task();
  report.stages = task.stages();
  report.split = options.split;
  report.run_seeds = options.EffectiveRunSeeds();
  report.seed = options.seed;
  report.episodes = static_cast<int>(ctx.episodes.size());
  report.demos = options.demos;
  report.endpoint = ctx.endpoint;
  const Status s = Evaluate(ctx, workdir, &report, log);
  const Status stopped = server.Stop();
  TF_RETURN_IF_ERROR(s);
  if (!stopped.ok() && log != nullptr) *log << "warning: " << stopped.ToString() << "\n";
  report.seconds = SecondsSince(start);
  return report;
}

}  // namespace traceflow::eval
