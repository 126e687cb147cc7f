#include "client/eval/evaluation.h"

#include <algorithm>
#include <atomic>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iomanip>
#include <memory>
#include <mutex>
#include <optional>
#include <ostream>
#include <sstream>
#include <thread>

#include <fcntl.h>
#include <nlohmann/json.hpp>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include "client/eval/mcnemar.h"
#include "client/eval/server_launcher.h"
#include "client/trace_bank_client.h"
#include "guidance/euler_sampler.h"
#include "guidance/sidecar/sidecar.h"
#include "proto/tensor_codec.h"
#include "tests/support/mock/random.h"

extern char** environ;

namespace traceflow::eval {

// Random streams: every draw of the evaluation is DeriveSeed({seed, stream, ...}).
enum Stream : std::uint64_t {
  kLayoutStream = 1,  // (episode): the layout of evaluation episode e
  kNoiseStream = 2,   // (episode, query): the flow's A_1
  kObsStream = 3,     // (episode, query): the VLM state's observation noise
  kDemoStream = 4,    // (demo): the layout and noise of expert demonstration i
};

// What every arm of one evaluation shares.
struct EvalContext {
  EvalOptions options;
  std::string endpoint;
  std::string bank;
  std::string head_fingerprint;
  mock::VlmStateEncoder encoder;
  guidance::Normalizer normalizer;
};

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

guidance::ChunkShape Shape(const mock::PackingTaskConfig& task) {
  return {task.horizon, mock::kPackingActionDim, mock::kPackingActionDim};
}

// The per-thread state of one arm: a Sidecar (TraceFlow arms) or a bare sampler (Base).
struct Worker {
  std::optional<sidecar::Sidecar> sidecar;
  std::optional<guidance::EulerSampler> sampler;
  std::uint64_t session_errors = 0;
};

Result<Worker> MakeWorker(const EvalContext& ctx, const ArmSpec& spec, bool record = false) {
  Worker w;
  const EvalOptions& o = ctx.options;
  if (spec.kind == ArmKind::kBase) {
    TF_ASSIGN_OR_RETURN(guidance::EulerSampler sampler,
                        guidance::EulerSampler::Create(spec.guidance, Shape(o.task)));
    w.sampler.emplace(std::move(sampler));
    return w;
  }
  sidecar::SidecarConfig config;
  config.client.endpoint = ctx.endpoint;
  config.client.deadline = o.session_deadline;
  config.bank = ctx.bank;
  config.task = o.task_name;
  config.deadline = o.deadline;
  config.session_deadline = o.session_deadline;
  config.shape = Shape(o.task);
  config.guidance = spec.guidance;
  config.normalization = guidance::NormalizationKind::kZScore;
  config.norm_stats = mock::PackingNormStats(o.task);
  config.record = record;  // only the stacking arm's collection rollouts are recorded
  config.gripper_column = 2;  // the task's actions are (dx, dy, gripper)
  TF_ASSIGN_OR_RETURN(sidecar::Sidecar sc, sidecar::Sidecar::Create(std::move(config)));
  w.sidecar.emplace(std::move(sc));
  return w;
}

// Collection rollouts of stacking round r use episode indices from r * kCollectOffset on,
// so they never share a layout or a noise with the paired evaluation episodes.
constexpr std::uint64_t kCollectOffset = 10'000'000;

// One paired episode of one arm. With `label`, the recorded episode gets its terminal bit
// from the task's own success check (the evaluator's role in SPEC §6).
Result<mock::EpisodeOutcome> RunEpisode(const EvalContext& ctx, std::uint64_t e, Worker& w, bool label = false) {
  const EvalOptions& o = ctx.options;
  const mock::Layout layout = mock::MakeLayout(o.task, mock::DeriveSeed({o.seed, kLayoutStream, e}));
  mock::PackingEnv env(o.task, layout);
  const std::size_t chunk_size = Shape(o.task).size();
  std::vector<float> state(static_cast<std::size_t>(ctx.encoder.state_dim()));
  std::vector<float> noise(chunk_size), chunk(chunk_size), robot(chunk_size);
  if (w.sidecar && !w.sidecar->BeginEpisode().ok()) ++w.session_errors;  // the first query retries
  int executed = 0;
  for (std::uint64_t q = 0; !env.done(); ++q) {
    const mock::Observation obs = env.Observe();
    ctx.encoder.Encode(obs, mock::DeriveSeed({o.seed, kObsStream, e, q}), state.data());
    TF_ASSIGN_OR_RETURN(const mock::MixturePolicy policy,
                        mock::BasePolicyAt(o.task, o.policy, obs, ctx.normalizer));
    mock::Rng rng(mock::DeriveSeed({o.seed, kNoiseStream, e, q}));
    for (float& x : noise) x = static_cast<float>(rng.Normal());
    if (w.sidecar) {
      sidecar::QueryInput in;
      in.head_input = state.data();
      in.head_input_size = state.size();
      in.n_exec = executed;
      TF_RETURN_IF_ERROR(w.sidecar->Query(in, policy.AsVelocityFn(), noise.data(), chunk.data()));
    } else {
      TF_RETURN_IF_ERROR(
          w.sampler->Sample(policy.AsVelocityFn(), noise.data(), nullptr, chunk.data(), nullptr));
    }
    TF_RETURN_IF_ERROR(
        ctx.normalizer.Unnormalize(chunk.data(), static_cast<std::size_t>(o.task.horizon), robot.data()));
    executed = 0;
    for (int i = 0; i < o.task.n_exec && !env.done(); ++i, ++executed) {
      TF_RETURN_IF_ERROR(env.Step(robot.data() + static_cast<std::size_t>(i) * mock::kPackingActionDim));
    }
  }
  if (w.sidecar && !w.sidecar->EndEpisode(executed).ok()) ++w.session_errors;
  const mock::EpisodeOutcome outcome = env.Outcome();
  if (label && w.sidecar && !w.sidecar->LabelEpisode(outcome.success).ok()) ++w.session_errors;
  return outcome;
}

// Runs the paired episodes of `spec` on `threads` workers; fills episodes and counters.
// `collect_round` > 0: instead, the collection rollouts of that stacking round, recorded
// into the bank and labeled.
Status RunEpisodes(const EvalContext& ctx, const ArmSpec& spec, ArmResult* result, int collect_round = 0) {
  const EvalOptions& o = ctx.options;
  const int threads = std::max(1, std::min(o.threads, o.episodes));
  const bool collect = collect_round > 0;
  const std::uint64_t first = collect ? static_cast<std::uint64_t>(collect_round) * kCollectOffset : 0;
  std::vector<Worker> workers;
  for (int i = 0; i < threads; ++i) {
    TF_ASSIGN_OR_RETURN(Worker w, MakeWorker(ctx, spec, collect));
    workers.push_back(std::move(w));
  }
  std::vector<std::optional<mock::EpisodeOutcome>> outcomes(static_cast<std::size_t>(o.episodes));
  std::atomic<int> next{0};
  std::atomic<bool> failed{false};
  std::mutex mu;
  Status first_error;
  const auto work = [&](Worker& w) {
    while (!failed.load()) {
      const int e = next.fetch_add(1);
      if (e >= o.episodes) return;
      Result<mock::EpisodeOutcome> r = RunEpisode(ctx, first + static_cast<std::uint64_t>(e), w, collect);
      if (!r.ok()) {
        std::lock_guard<std::mutex> lock(mu);
        if (first_error.ok()) first_error = r.status().WithContext("episode " + std::to_string(e));
        failed.store(true);
        return;
      }
      outcomes[static_cast<std::size_t>(e)] = std::move(r).value();
    }
  };
  std::vector<std::thread> pool;
  for (int i = 1; i < threads; ++i) pool.emplace_back(work, std::ref(workers[static_cast<std::size_t>(i)]));
  work(workers[0]);
  for (std::thread& t : pool) t.join();
  TF_RETURN_IF_ERROR(first_error);
  result->episodes.clear();
  for (auto& out : outcomes) result->episodes.push_back(std::move(*out));
  for (const Worker& w : workers) {
    result->session_errors += w.session_errors;
    if (!w.sidecar) continue;
    const sidecar::SidecarCounters& c = w.sidecar->counters();
    result->queries += c.queries;
    result->guided += c.guided;
    result->misses += c.misses();
    result->max_retrieval_latency = std::max(result->max_retrieval_latency, c.max_retrieval_latency);
  }
  return Status::Ok();
}

void Summarize(ArmResult* r) {
  r->n = static_cast<int>(r->episodes.size());
  r->tsr = r->ws = r->stages = 0;
  for (const mock::EpisodeOutcome& e : r->episodes) {
    r->tsr += e.success ? 1 : 0;
    r->ws += e.wrong_sequence ? 1 : 0;
    r->stages += e.stages;
  }
}

// Builds the expert's demonstrations and imports them into the bank as round 0.
Status ImportDemonstrations(const EvalContext& ctx, client::TraceBankClient& client, EvalReport* report,
                            std::ostream* log) {
  const EvalOptions& o = ctx.options;
  constexpr int kBatch = 25;
  v1::ImportTracesRequest request;
  request.set_bank(ctx.bank);
  const auto flush = [&]() -> Status {
    if (request.traces_size() == 0) return Status::Ok();
    client::CallOptions call;
    call.deadline = std::chrono::milliseconds(120000);
    TF_ASSIGN_OR_RETURN(v1::ImportTracesReply reply, client.ImportTraces(request, call));
    if (reply.trace_ids_size() != request.traces_size())
      return Status::Internal("ImportTraces: trace count mismatch");
    request.clear_traces();
    return Status::Ok();
  };
  for (int i = 0; i < o.demos; ++i) {
    const std::uint64_t d = static_cast<std::uint64_t>(i);
    const mock::Layout layout = mock::MakeLayout(o.task, mock::DeriveSeed({o.seed, kDemoStream, d, 0}));
    TF_ASSIGN_OR_RETURN(mock::Demonstration demo,
                        mock::RunExpert(o.task, o.expert, layout, ctx.encoder,
                                        mock::DeriveSeed({o.seed, kDemoStream, d, 1})));
    report->demo_successes += demo.outcome.success ? 1 : 0;
    report->demo_steps += demo.length();
    v1::Trace* t = request.add_traces();
    t->set_task(o.task_name);
    t->set_success(demo.outcome.success);
    t->set_rollout(false);
    t->set_metadata_json("{\"source\":\"scripted_expert\",\"demo\":" + std::to_string(i) + "}");
    const std::int64_t length = demo.length();
    proto::EncodeTensor(demo.actions, {length, mock::kPackingActionDim}, t->mutable_actions());
    proto::EncodeTensor(demo.gripper, {length}, t->mutable_gripper());
    proto::EncodeTensor(demo.states, {length, ctx.encoder.state_dim()}, t->mutable_head_inputs());
    if (request.traces_size() == kBatch) TF_RETURN_IF_ERROR(flush());
  }
  TF_RETURN_IF_ERROR(flush());
  if (log != nullptr) {
    *log << "imported " << o.demos << " expert demonstrations (" << report->demo_successes << " in order, "
         << report->demo_steps << " steps) into bank " << ctx.bank << "\n";
  }
  return Status::Ok();
}

// Evaluation body once the server is up.
Status Evaluate(EvalContext& ctx, const std::string& workdir, EvalReport* report, std::ostream* log) {
  const EvalOptions& o = ctx.options;
  const std::string head_path = std::filesystem::absolute(workdir + "/retrieval_head.safetensors").string();
  mock::RandomHeadConfig head = o.head;
  head.in_dim = o.features.state_dim;
  TF_RETURN_IF_ERROR(mock::WriteRandomHead(head_path, head));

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
  create.set_action_dim(mock::kPackingActionDim);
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
    Status s;
    if (spec.kind == ArmKind::kStacking) {
      s = RunStackingArm(spec, ctx, &r);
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
    Summarize(&r);
    if (r.rounds.empty()) r.rounds.push_back({0, r.tsr, r.n});
    r.seconds = SecondsSince(start);
    if (log != nullptr) {
      *log << "arm " << spec.name << ": TSR " << r.tsr << "/" << r.n << ", WS " << r.ws << "/" << r.n
           << ", CSR " << r.stages << "/" << 3 * r.n << ", misses " << r.misses << " (" << std::fixed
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

  // Paired exact McNemar tests against the first Base arm.
  const ArmResult* base = nullptr;
  for (const ArmResult& r : report->arms) {
    if (r.ran && r.spec.kind == ArmKind::kBase) {
      base = &r;
      break;
    }
  }
  if (base != nullptr) {
    std::vector<bool> base_tsr, base_ws;
    for (const mock::EpisodeOutcome& e : base->episodes) {
      base_tsr.push_back(e.success);
      base_ws.push_back(e.wrong_sequence);
    }
    for (ArmResult& r : report->arms) {
      if (!r.ran || &r == base) continue;
      std::vector<bool> tsr, ws;
      for (const mock::EpisodeOutcome& e : r.episodes) {
        tsr.push_back(e.success);
        ws.push_back(e.wrong_sequence);
      }
      const Discordance dt = CountDiscordant(tsr, base_tsr);
      const Discordance dw = CountDiscordant(ws, base_ws);
      r.tsr_b = dt.b;
      r.tsr_c = dt.c;
      r.ws_b = dw.b;
      r.ws_c = dw.c;
      r.p_tsr = McNemarExactP(dt.b, dt.c);
      r.p_ws = McNemarExactP(dw.b, dw.c);
    }
  }
  return Status::Ok();
}

std::string Percent(int k, int n) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%5.1f%%", n > 0 ? 100.0 * k / n : 0.0);
  return buf;
}

std::string PValue(double p) {
  char buf[32];
  if (p < 1e-4) {
    std::snprintf(buf, sizeof buf, "%.1e", p);
  } else {
    std::snprintf(buf, sizeof buf, "%.4f", p);
  }
  return buf;
}

std::string CsvEscape(const std::string& s) {
  if (s.find_first_of(",\"\n") == std::string::npos) return s;
  std::string out = "\"";
  for (char c : s) out += c == '"' ? std::string("\"\"") : std::string(1, c);
  return out + "\"";
}

std::string ArmKindName(ArmKind kind) {
  switch (kind) {
    case ArmKind::kBase:
      return "base";
    case ArmKind::kTraceFlow:
      return "traceflow";
    case ArmKind::kStacking:
      return "stacking";
  }
  return "unknown";
}

// The first executable `name` on PATH, or "".
std::string FindOnPath(const std::string& name) {
  const char* path = std::getenv("PATH");
  std::stringstream ss(path != nullptr ? path : "/usr/bin:/bin");
  std::string dir;
  while (std::getline(ss, dir, ':')) {
    if (dir.empty()) continue;
    const std::string candidate = dir + "/" + name;
    if (access(candidate.c_str(), X_OK) == 0) return candidate;
  }
  return "";
}

// Runs `args` to completion with stdout/stderr into `log_path`; the exit code or -1.
int RunProgram(const std::vector<std::string>& args, const std::string& log_path) {
  posix_spawn_file_actions_t actions;
  posix_spawn_file_actions_init(&actions);
  posix_spawn_file_actions_addopen(&actions, 1, log_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
  posix_spawn_file_actions_adddup2(&actions, 1, 2);
  std::vector<char*> argv;
  for (const std::string& a : args) argv.push_back(const_cast<char*>(a.c_str()));
  argv.push_back(nullptr);
  pid_t pid = -1;
  const int rc = posix_spawn(&pid, argv[0], &actions, nullptr, argv.data(), environ);
  posix_spawn_file_actions_destroy(&actions);
  if (rc != 0) return -1;
  int status = 0;
  while (waitpid(pid, &status, 0) < 0) {
    if (errno != EINTR) return -1;
  }
  return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
}

}  // namespace

std::vector<ArmSpec> DefaultArms(int rounds) {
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
  const std::vector<std::string> rules =
      rounds == 1 ? std::vector<std::string>{"joint"} : std::vector<std::string>{"success", "failure", "joint"};
  for (const std::string& rule : rules) {
    ArmSpec stacking = bounded;
    stacking.name = "TraceFlow + " + std::to_string(rounds) + " " + rule + " round" + (rounds == 1 ? "" : "s");
    stacking.kind = ArmKind::kStacking;
    stacking.admission = rule;
    stacking.rounds = rounds;
    arms.push_back(stacking);
  }
  return arms;
}

Status EvalOptions::Validate() const {
  if (episodes < 1) return Status::InvalidArgument("--episodes must be >= 1");
  if (demos < 1) return Status::InvalidArgument("--demos must be >= 1");
  if (threads < 1 || threads > 64) return Status::InvalidArgument("--threads must be in [1, 64]");
  if (rounds < 1) return Status::InvalidArgument("--rounds must be >= 1");
  if (deadline.count() <= 0 || session_deadline.count() <= 0) {
    return Status::InvalidArgument("deadlines must be > 0");
  }
  TF_RETURN_IF_ERROR(task.Validate());
  for (const ArmSpec& a : arms) {
    if (a.name.empty()) return Status::InvalidArgument("an arm needs a name");
    TF_RETURN_IF_ERROR(a.guidance.Validate().WithContext("arm " + a.name));
    if (a.kind == ArmKind::kStacking && a.rounds < 1) {
      return Status::InvalidArgument("arm " + a.name + ": rounds must be >= 1");
    }
  }
  return Status::Ok();
}

Status RunStackingArm(const ArmSpec& spec, EvalContext& context, ArmResult* result) {
  v1::AdmissionRule rule = v1::ADMISSION_RULE_UNSPECIFIED;
  if (spec.admission == "success") rule = v1::ADMISSION_RULE_SUCCESS;
  if (spec.admission == "failure") rule = v1::ADMISSION_RULE_FAILURE;
  if (spec.admission == "joint") rule = v1::ADMISSION_RULE_JOINT;
  if (rule == v1::ADMISSION_RULE_UNSPECIFIED) {
    return Status::InvalidArgument("arm " + spec.name + ": unknown admission rule '" + spec.admission + "'");
  }
  client::ClientOptions copts;
  copts.endpoint = context.endpoint;
  copts.deadline = std::chrono::milliseconds(120000);
  TF_ASSIGN_OR_RETURN(client::TraceBankClient admin, client::TraceBankClient::Create(copts));
  // Each stacking arm grows its own branch of the round-0 bank (SPEC §6: fork), so arms
  // never see each other's rounds.
  EvalContext ctx = context;
  static std::atomic<int> branches{0};
  ctx.bank = context.bank + "-" + spec.admission + "-" + std::to_string(branches.fetch_add(1));
  v1::ForkBankRequest fork;
  fork.set_bank(context.bank);
  fork.set_round(0);
  fork.set_new_name(ctx.bank);
  TF_RETURN_IF_ERROR(admin.ForkBank(fork).status().WithContext("forking the round-0 bank"));

  for (int round = 1; round <= spec.rounds; ++round) {
    // 1-2. One round of TraceFlow rollouts at round - 1, recorded by the Sidecar and labeled
    //      by the task's own success check.
    ArmResult collected;
    TF_RETURN_IF_ERROR(RunEpisodes(ctx, spec, &collected, round).WithContext("collecting round " + std::to_string(round)));
    result->session_errors += collected.session_errors;
    // 3. Stack round `round` under the arm's admission rule.
    v1::StackRoundRequest stack;
    stack.set_bank(ctx.bank);
    stack.set_rule(rule);
    stack.set_expected_round(round - 1);
    TF_ASSIGN_OR_RETURN(v1::StackRoundReply stacked, admin.StackRound(stack));
    int admitted = 0;
    for (const v1::StackedEpisode& e : stacked.episodes()) admitted += e.admitted() ? 1 : 0;
    if (stacked.round() != round) return Status::Internal("stacked round " + std::to_string(stacked.round()));
    // 4. The paired evaluation episodes at this round.
    ArmResult at_round;
    at_round.spec = spec;
    TF_RETURN_IF_ERROR(RunEpisodes(ctx, spec, &at_round).WithContext("evaluating round " + std::to_string(round)));
    Summarize(&at_round);
    result->rounds.push_back({round, at_round.tsr, at_round.n});
    result->stacked.push_back({round, static_cast<int>(collected.episodes.size()), stacked.episodes_size(), admitted});
    result->episodes = std::move(at_round.episodes);
    result->queries += at_round.queries;
    result->guided += at_round.guided;
    result->misses += at_round.misses;
    result->session_errors += at_round.session_errors;
    result->max_retrieval_latency = std::max(result->max_retrieval_latency, at_round.max_retrieval_latency);
  }
  return Status::Ok();
}

Result<EvalReport> RunEvaluation(const EvalOptions& options_in, std::ostream* log) {
  const Clock::time_point start = Clock::now();
  EvalOptions options = options_in;
  if (options.arms.empty()) options.arms = DefaultArms(options.rounds);
  TF_RETURN_IF_ERROR(options.Validate());
  TF_ASSIGN_OR_RETURN(mock::VlmStateEncoder encoder, mock::VlmStateEncoder::Create(options.features));
  TF_ASSIGN_OR_RETURN(guidance::Normalizer normalizer, mock::PackingNormalizer(options.task));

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

  EvalContext ctx{options, "", "", "", std::move(encoder), std::move(normalizer)};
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

  EvalReport report;
  report.seed = options.seed;
  report.episodes = options.episodes;
  report.demos = options.demos;
  report.endpoint = ctx.endpoint;
  const Status s = Evaluate(ctx, workdir, &report, log);
  const Status stopped = server.Stop();
  TF_RETURN_IF_ERROR(s);
  if (!stopped.ok() && log != nullptr) *log << "warning: " << stopped.ToString() << "\n";
  report.seconds = SecondsSince(start);
  return report;
}

std::string FormatTable(const EvalReport& report) {
  std::ostringstream out;
  out << "Ordered packing (mock), seed " << report.seed << ", " << report.episodes
      << " paired episodes per arm, " << report.demos << " expert demos in round 0\n";
  char line[512];
  std::snprintf(line, sizeof line, "%-28s %-16s %-16s %-17s %-9s %-9s %-14s %s\n", "Arm", "TSR (up)",
                "WS (down)", "CSR (up)", "p TSR", "p WS", "guided", "misses");
  out << line;
  out << std::string(120, '-') << "\n";
  for (const ArmResult& r : report.arms) {
    if (!r.ran) {
      std::snprintf(line, sizeof line, "%-28s not run: %s\n", r.spec.name.c_str(), r.not_run_reason.c_str());
      out << line;
      continue;
    }
    const std::string tsr = std::to_string(r.tsr) + "/" + std::to_string(r.n) + " " + Percent(r.tsr, r.n);
    const std::string ws = std::to_string(r.ws) + "/" + std::to_string(r.n) + " " + Percent(r.ws, r.n);
    const std::string csr =
        std::to_string(r.stages) + "/" + std::to_string(3 * r.n) + " " + Percent(r.stages, 3 * r.n);
    const bool base = r.spec.kind == ArmKind::kBase;
    const std::string guided =
        base ? std::string("-") : std::to_string(r.guided) + "/" + std::to_string(r.queries);
    std::snprintf(line, sizeof line, "%-28s %-16s %-16s %-17s %-9s %-9s %-14s %s\n", r.spec.name.c_str(),
                  tsr.c_str(), ws.c_str(), csr.c_str(), base ? "-" : PValue(r.p_tsr).c_str(),
                  base ? "-" : PValue(r.p_ws).c_str(), guided.c_str(),
                  base ? "-" : std::to_string(r.misses).c_str());
    out << line;
  }
  out << "p: exact two-sided McNemar vs Base on the paired episodes. CSR counts stages in the box, any "
         "order.\n";
  return out.str();
}

Status WriteReportFiles(const EvalReport& report, const std::string& out_dir, std::ostream* log) {
  std::error_code ec;
  std::filesystem::create_directories(out_dir, ec);
  if (ec) return Status::Unavailable("cannot create " + out_dir + ": " + ec.message());

  std::ofstream csv(out_dir + "/results.csv");
  csv << "arm,kind,ran,n,tsr,ws,stages,tsr_rate,ws_rate,csr_rate,tsr_b,tsr_c,p_tsr,ws_b,ws_c,p_ws,queries,"
         "guided,"
         "misses,seconds,note\n";
  nlohmann::json j;
  j["seed"] = report.seed;
  j["episodes"] = report.episodes;
  j["demos"] = report.demos;
  j["demo_successes"] = report.demo_successes;
  j["head_fingerprint"] = report.head_fingerprint;
  j["seconds"] = report.seconds;
  j["arms"] = nlohmann::json::array();
  for (const ArmResult& r : report.arms) {
    const double n = std::max(r.n, 1);
    csv << CsvEscape(r.spec.name) << "," << ArmKindName(r.spec.kind) << "," << (r.ran ? 1 : 0) << "," << r.n
        << "," << r.tsr << "," << r.ws << "," << r.stages << "," << r.tsr / n << "," << r.ws / n << ","
        << r.stages / (3 * n) << "," << r.tsr_b << "," << r.tsr_c << "," << r.p_tsr << "," << r.ws_b << ","
        << r.ws_c << "," << r.p_ws << "," << r.queries << "," << r.guided << "," << r.misses << ","
        << r.seconds << "," << CsvEscape(r.not_run_reason) << "\n";
    nlohmann::json a;
    a["name"] = r.spec.name;
    a["kind"] = ArmKindName(r.spec.kind);
    a["ran"] = r.ran;
    if (!r.ran) a["not_run_reason"] = r.not_run_reason;
    a["n"] = r.n;
    a["tsr"] = r.tsr;
    a["ws"] = r.ws;
    a["stages"] = r.stages;
    a["mcnemar_tsr"] = {{"b", r.tsr_b}, {"c", r.tsr_c}, {"p", r.p_tsr}};
    a["mcnemar_ws"] = {{"b", r.ws_b}, {"c", r.ws_c}, {"p", r.p_ws}};
    a["queries"] = r.queries;
    a["guided"] = r.guided;
    a["misses"] = r.misses;
    a["session_errors"] = r.session_errors;
    a["max_retrieval_latency_us"] = r.max_retrieval_latency.count();
    a["seconds"] = r.seconds;
    a["guidance_mode"] = std::string(guidance::GuidanceModeName(r.spec.guidance.mode));
    nlohmann::json rounds = nlohmann::json::array();
    for (const RoundPoint& p : r.rounds)
      rounds.push_back({{"round", p.round}, {"tsr", p.success}, {"n", p.episodes}});
    a["rounds"] = rounds;
    j["arms"].push_back(a);
  }
  std::ofstream(out_dir + "/results.json") << j.dump(2) << "\n";

  // TSR per round; arms without stacking are a flat reference line over the rounds.
  int max_round = 1;
  for (const ArmResult& r : report.arms) {
    if (r.spec.kind == ArmKind::kStacking) max_round = std::max(max_round, r.spec.rounds);
  }
  std::ofstream rounds(out_dir + "/rounds.csv");
  rounds << "arm,round,tsr,n,tsr_rate\n";
  std::ofstream dat(out_dir + "/tsr_rounds.dat");
  std::vector<std::string> series;
  for (const ArmResult& r : report.arms) {
    if (!r.ran) continue;
    for (const RoundPoint& p : r.rounds) {
      rounds << CsvEscape(r.spec.name) << "," << p.round << "," << p.success << "," << p.episodes << ","
             << (p.episodes > 0 ? static_cast<double>(p.success) / p.episodes : 0.0) << "\n";
    }
    dat << "# " << r.spec.name << "\n";
    if (r.spec.kind == ArmKind::kStacking) {
      for (const RoundPoint& p : r.rounds)
        dat << p.round << " " << 100.0 * p.success / std::max(p.episodes, 1) << "\n";
    } else {
      const double tsr = 100.0 * r.tsr / std::max(r.n, 1);
      dat << 0 << " " << tsr << "\n" << max_round << " " << tsr << "\n";
    }
    dat << "\n\n";
    series.push_back(r.spec.name);
  }
  dat.close();
  rounds.close();
  csv.close();
  if (!csv || !rounds) return Status::Unavailable("cannot write the result files in " + out_dir);

  const std::string gnuplot = FindOnPath("gnuplot");
  if (gnuplot.empty()) {
    if (log != nullptr) *log << "gnuplot not found on PATH: skipping tsr_rounds.png\n";
    return Status::Ok();
  }
  const std::string script = out_dir + "/tsr_rounds.gp";
  {
    std::ofstream gp(script);
    gp << "set terminal pngcairo size 800,500\n"
       << "set output '" << out_dir << "/tsr_rounds.png'\n"
       << "set title 'Ordered packing (mock): TSR per round, seed " << report.seed
       << ", n = " << report.episodes << "'\n"
       << "set xlabel 'round'\nset ylabel 'TSR (%)'\nset yrange [0:100]\nset xrange [-0.2:" << max_round + 0.2
       << "]\nset xtics 1\nset key outside right\nset grid\n"
       << "plot ";
    for (std::size_t i = 0; i < series.size(); ++i) {
      std::string title = series[i];
      std::replace(title.begin(), title.end(), '\'', ' ');
      gp << (i == 0 ? "" : ", ") << "'" << out_dir << "/tsr_rounds.dat' index " << i
         << " using 1:2 with linespoints lw 2 title '" << title << "'";
    }
    gp << "\n";
  }
  const int rc = RunProgram({gnuplot, script}, out_dir + "/gnuplot.log");
  if (rc != 0 && log != nullptr) {
    *log << "gnuplot failed (exit " << rc << ", see " << out_dir << "/gnuplot.log): no PNG\n";
  }
  return Status::Ok();
}

}  // namespace traceflow::eval
