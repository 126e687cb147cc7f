#include "client/eval/arm_runner.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <memory>
#include <mutex>
#include <optional>
#include <thread>

#include "client/trace_bank_client.h"
#include "guidance/euler_sampler.h"
#include "guidance/sidecar/sidecar.h"
#include "proto/tensor_codec.h"

namespace traceflow::eval {
namespace {

using Clock = std::chrono::steady_clock;

// The per-thread state of one arm: the task's runner and a Sidecar (TraceFlow arms) or a
// bare sampler (Base).
struct Worker {
  std::unique_ptr<EpisodeRunner> runner;
  std::optional<sidecar::Sidecar> sidecar;
  std::optional<guidance::EulerSampler> sampler;
  std::uint64_t session_errors = 0;
  double query_seconds = 0.0;
  std::uint64_t chunk_queries = 0;
  // Diagnostics (EvalOptions::diagnostics) of a TraceFlow arm: the unguided sampler of the
  // same noise, its chunk, and the sums over this worker's guided queries.
  std::optional<guidance::EulerSampler> reference;
  std::vector<float> reference_chunk;
  guidance::ChunkShape shape;
  sidecar::QueryDiagnostics query;
  ArmResult::Diagnostics diagnostics;
  RetrievalLag lag{0};
  // The previous guided query of this episode (the consecutive-query diagnostics).
  bool previous_guided = false;
  std::vector<float> previous_token;
  std::vector<float> previous_progress;
};

// Adds one guided query's step records and progress to `d`.
void AddQueryDiagnostics(const sidecar::QueryDiagnostics& q, ArmResult::Diagnostics* d) {
  const guidance::StepSummary s = guidance::SummarizeSteps(q.steps);
  const double n = s.active_steps;  // the sums over this query's active steps
  d->active_steps += static_cast<std::uint64_t>(s.active_steps);
  d->capped_steps += static_cast<std::uint64_t>(s.capped_steps);
  d->g_over_v += n * s.g_over_v;
  d->eff_pos += n * s.eff_pos;
  d->similarity += n * s.similarity;
  d->cap_scale += n * s.cap_scale;
  if (q.progress_estimate && !q.success_progress.empty()) {
    double sum = 0.0;
    for (float p : q.success_progress) sum += std::abs(static_cast<double>(p) - *q.progress_estimate);
    d->progress_spread += sum / static_cast<double>(q.success_progress.size());
    ++d->progress_queries;
  }
}

// Adds the pair (previous guided query, this one) of one episode to `d`.
void AddConsecutive(Worker& w, const sidecar::QueryDiagnostics& q, ArmResult::Diagnostics* d) {
  if (w.previous_guided) {
    ++d->consecutive;
    if (q.success_progress != w.previous_progress) ++d->windows_changed;
    if (q.token.size() == w.previous_token.size() && !q.token.empty()) {
      double dot = 0.0, a = 0.0, b = 0.0;
      for (std::size_t i = 0; i < q.token.size(); ++i) {
        dot += static_cast<double>(q.token[i]) * w.previous_token[i];
        a += static_cast<double>(q.token[i]) * q.token[i];
        b += static_cast<double>(w.previous_token[i]) * w.previous_token[i];
      }
      if (a > 0.0 && b > 0.0) d->token_cosine += dot / std::sqrt(a * b);
    }
  }
  w.previous_guided = true;
  w.previous_token = q.token;
  w.previous_progress = q.success_progress;
}

}  // namespace

const float* RetrievalLag::Key(const float* current, std::size_t size) {
  if (lag_ <= 0 || current == nullptr || size == 0) return current;
  if (previous_.size() == size) {
    sent_.swap(previous_);
    ++lagged_;
  } else {
    sent_.assign(current, current + size);
  }
  previous_.assign(current, current + size);
  return sent_.data();
}

void ArmResult::Diagnostics::Add(const Diagnostics& o) {
  active_steps += o.active_steps;
  capped_steps += o.capped_steps;
  g_over_v += o.g_over_v;
  eff_pos += o.eff_pos;
  similarity += o.similarity;
  cap_scale += o.cap_scale;
  progress_queries += o.progress_queries;
  progress_spread += o.progress_spread;
  compared += o.compared;
  chunk_shift += o.chunk_shift;
  targets += o.targets;
  target_changed += o.target_changed;
  consecutive += o.consecutive;
  windows_changed += o.windows_changed;
  token_cosine += o.token_cosine;
}

namespace {

// The relative distance of two chunks over the active block (H x d_robot).
double ChunkShift(const guidance::ChunkShape& shape, const float* guided, const float* unguided) {
  double diff = 0.0, norm = 0.0;
  for (int h = 0; h < shape.horizon; ++h) {
    for (int c = 0; c < shape.robot_dim; ++c) {
      const std::size_t i = static_cast<std::size_t>(h) * static_cast<std::size_t>(shape.dim) + static_cast<std::size_t>(c);
      diff += (static_cast<double>(guided[i]) - unguided[i]) * (static_cast<double>(guided[i]) - unguided[i]);
      norm += static_cast<double>(unguided[i]) * unguided[i];
    }
  }
  return norm > 0.0 ? std::sqrt(diff / norm) : 0.0;
}

Result<Worker> MakeWorker(const EvalContext& ctx, const ArmSpec& spec, bool record) {
  Worker w;
  const EvalOptions& o = ctx.options;
  TF_ASSIGN_OR_RETURN(w.runner, ctx.task->NewRunner());
  if (spec.kind == ArmKind::kBase) {
    TF_ASSIGN_OR_RETURN(guidance::EulerSampler sampler,
                        guidance::EulerSampler::Create(spec.guidance, ctx.task->shape()));
    w.sampler.emplace(std::move(sampler));
    return w;
  }
  sidecar::SidecarConfig config;
  config.client.endpoint = ctx.endpoint;
  config.client.deadline = o.session_deadline;
  config.bank = ctx.bank;
  config.task = ctx.task->bank_task();
  config.deadline = o.deadline;
  config.session_deadline = o.session_deadline;
  config.shape = ctx.task->shape();
  config.guidance = spec.guidance;
  config.normalization = ctx.task->normalization();
  config.norm_stats = ctx.task->norm_stats();
  config.record = record;  // only the stacking arm's collection rollouts are recorded
  config.gripper_column = ctx.task->gripper_column();
  config.record_effective_windows = o.diagnostics;
  TF_ASSIGN_OR_RETURN(sidecar::Sidecar sc, sidecar::Sidecar::Create(std::move(config)));
  w.sidecar.emplace(std::move(sc));
  w.lag = RetrievalLag(spec.retrieval_lag);
  if (o.diagnostics) {
    TF_ASSIGN_OR_RETURN(guidance::EulerSampler sampler,
                        guidance::EulerSampler::Create(spec.guidance, ctx.task->shape()));
    w.reference.emplace(std::move(sampler));
    w.shape = ctx.task->shape();
    w.reference_chunk.resize(w.shape.size());
  }
  return w;
}

// One paired episode of one arm. With `label`, the recorded episode gets its terminal bit
// from the task's own success check (the evaluator's role in SPEC §6).
Result<TaskOutcome> RunEpisode(const EpisodeKey& key, Worker& w, bool label) {
  if (w.sidecar && !w.sidecar->BeginEpisode().ok()) ++w.session_errors;  // the first query retries
  w.lag.BeginEpisode();
  w.previous_guided = false;
  const ChunkFn source = [&](const ChunkRequest& r, float* chunk) -> Status {
    const Clock::time_point start = Clock::now();
    Status s;
    if (w.sidecar) {
      sidecar::QueryInput in;
      in.head_input = w.lag.Key(r.head_input, r.head_input_size);
      in.head_input_size = r.head_input_size;
      in.n_exec = r.n_exec;
      s = w.sidecar->Query(in, *r.velocity, r.noise, chunk, w.reference ? &w.query : nullptr);
    } else {
      s = w.sampler->Sample(*r.velocity, r.noise, nullptr, chunk, nullptr);
    }
    w.query_seconds += std::chrono::duration<double>(Clock::now() - start).count();
    ++w.chunk_queries;
    if (s.ok() && w.reference && w.query.guided) {
      // Diagnostics, outside the timed query: what guidance changed against the unguided
      // chunk of the same noise.
      AddQueryDiagnostics(w.query, &w.diagnostics);
      AddConsecutive(w, w.query, &w.diagnostics);
      TF_RETURN_IF_ERROR(w.reference->Sample(*r.velocity, r.noise, nullptr, w.reference_chunk.data(), nullptr));
      ++w.diagnostics.compared;
      w.diagnostics.chunk_shift += ChunkShift(w.shape, chunk, w.reference_chunk.data());
      if (r.target) {
        const int guided = r.target(chunk), unguided = r.target(w.reference_chunk.data());
        if (guided >= 0 && unguided >= 0) {
          ++w.diagnostics.targets;
          if (guided != unguided) ++w.diagnostics.target_changed;
        }
      }
    }
    if (w.reference && !(s.ok() && w.query.guided)) w.previous_guided = false;
    return s;
  };
  TF_ASSIGN_OR_RETURN(TaskOutcome outcome, w.runner->Run(key.first, key.second, source));
  if (w.sidecar && !w.sidecar->EndEpisode(outcome.executed_last).ok()) ++w.session_errors;
  if (label && w.sidecar && !w.sidecar->LabelEpisode(outcome.success).ok()) ++w.session_errors;
  return outcome;
}

}  // namespace

console::ProgressOptions EvalProgress(const EvalOptions& options, const std::string& unit) {
  console::ProgressOptions p;
  p.mode = options.progress;
  p.plain_interval = options.progress_interval;
  p.unit = unit;
  p.rate_unit = unit == "episodes" ? "ep/s" : unit + "/s";
  return p;
}

Status RunEpisodes(const EvalContext& ctx, const ArmSpec& spec, ArmResult* result, int collect_round,
                   const std::string& label) {
  const int count = static_cast<int>(ctx.episodes.size());
  const int threads = std::max(1, std::min(ctx.options.threads, count));
  const bool collect = collect_round > 0;
  const std::uint64_t first = collect ? static_cast<std::uint64_t>(collect_round) * kCollectOffset : 0;
  std::vector<Worker> workers;
  for (int i = 0; i < threads; ++i) {
    TF_ASSIGN_OR_RETURN(Worker w, MakeWorker(ctx, spec, collect));
    workers.push_back(std::move(w));
  }
  std::vector<std::optional<TaskOutcome>> outcomes(static_cast<std::size_t>(count));
  console::ProgressLine progress(label.empty() ? "arm " + spec.name : label, static_cast<std::size_t>(count),
                                 EvalProgress(ctx.options));
  std::atomic<int> next{0};
  std::atomic<bool> failed{false};
  std::mutex mu;
  Status first_error;
  const auto work = [&](Worker& w) {
    while (!failed.load()) {
      const int e = next.fetch_add(1);
      if (e >= count) return;
      EpisodeKey key = ctx.episodes[static_cast<std::size_t>(e)];
      key.second += first;
      Result<TaskOutcome> r = RunEpisode(key, w, collect);
      if (!r.ok()) {
        std::lock_guard<std::mutex> lock(mu);
        if (first_error.ok()) {
          first_error = r.status().WithContext("episode " + std::to_string(key.second) + " of run seed " +
                                               std::to_string(key.first));
        }
        failed.store(true);
        return;
      }
      outcomes[static_cast<std::size_t>(e)] = std::move(r).value();
      progress.Add();
    }
  };
  std::vector<std::thread> pool;
  for (int i = 1; i < threads; ++i) pool.emplace_back(work, std::ref(workers[static_cast<std::size_t>(i)]));
  work(workers[0]);
  for (std::thread& t : pool) t.join();
  progress.Finish();
  TF_RETURN_IF_ERROR(first_error);
  result->episodes.clear();
  for (auto& out : outcomes) result->episodes.push_back(std::move(*out));
  for (const Worker& w : workers) {
    result->session_errors += w.session_errors;
    result->query_seconds += w.query_seconds;
    result->chunk_queries += w.chunk_queries;
    if (!w.sidecar) continue;
    const sidecar::SidecarCounters& c = w.sidecar->counters();
    result->queries += c.queries;
    result->guided += c.guided;
    result->misses += c.misses();
    result->max_retrieval_latency = std::max(result->max_retrieval_latency, c.max_retrieval_latency);
    result->diagnostics.Add(w.diagnostics);
  }
  return Status::Ok();
}

Status ImportTaskTraces(client::TraceBankClient& client, const std::string& bank, const EvalTask& task,
                        const std::vector<TaskDemo>& traces, bool rollout) {
  if (traces.empty()) return Status::Ok();
  v1::ImportTracesRequest request;
  request.set_bank(bank);
  const std::int64_t d = task.shape().robot_dim;
  for (const TaskDemo& demo : traces) {
    v1::Trace* t = request.add_traces();
    t->set_task(task.bank_task());
    t->set_success(demo.success);
    t->set_rollout(rollout);
    t->set_metadata_json(demo.metadata_json);
    const std::int64_t length = demo.length;
    proto::EncodeTensor(demo.actions, {length, d}, t->mutable_actions());
    proto::EncodeTensor(demo.gripper, {length}, t->mutable_gripper());
    proto::EncodeTensor(demo.head_inputs, {length, task.head_input_dim()}, t->mutable_head_inputs());
  }
  client::CallOptions call;
  call.deadline = std::chrono::milliseconds(120000);
  TF_ASSIGN_OR_RETURN(v1::ImportTracesReply reply, client.ImportTraces(request, call));
  if (reply.trace_ids_size() != request.traces_size()) return Status::Internal("ImportTraces: trace count mismatch");
  return Status::Ok();
}

void Summarize(int stages_per_episode, ArmResult* r) {
  r->n = static_cast<int>(r->episodes.size());
  r->tsr = r->ws = r->stages = r->complete = 0;
  for (const TaskOutcome& e : r->episodes) {
    r->tsr += e.success ? 1 : 0;
    r->ws += e.wrong_order ? 1 : 0;
    r->stages += e.placed;
    r->complete += e.placed >= stages_per_episode ? 1 : 0;
  }
  r->stages_total = stages_per_episode * r->n;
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
  // never see each other's rounds. From an empty round 0 (--demos 0) as well: the branch's
  // first stack admits the rollouts as recorded, on the round-0 rule, and later rounds
  // align against them (docs/stacking.md, "Empty banks").
  EvalContext ctx = context;
  static std::atomic<int> branches{0};
  ctx.bank = context.bank + "-" + spec.admission + "-" + std::to_string(branches.fetch_add(1));
  v1::ForkBankRequest fork;
  fork.set_bank(context.bank);
  fork.set_round(0);
  fork.set_new_name(ctx.bank);
  TF_RETURN_IF_ERROR(admin.ForkBank(fork).status().WithContext("forking the round-0 bank"));
  std::int64_t bank_round = 0;  // the branch's latest round
  for (int round = 1; round <= spec.rounds; ++round) {
    const std::string at =
        "arm " + spec.name + ", round " + std::to_string(round) + "/" + std::to_string(spec.rounds);
    // 1-2. One round of TraceFlow rollouts at the branch's latest round, recorded by the
    //      Sidecar and labeled by the task's success check.
    ArmResult collected;
    TF_RETURN_IF_ERROR(RunEpisodes(ctx, spec, &collected, round, at + ", collecting")
                           .WithContext("collecting round " + std::to_string(round)));
    result->session_errors += collected.session_errors;
    // 3. Stack a new round under the arm's admission rule.
    v1::StackRoundRequest stack;
    stack.set_bank(ctx.bank);
    stack.set_rule(rule);
    stack.set_expected_round(bank_round);
    TF_ASSIGN_OR_RETURN(v1::StackRoundReply stacked, admin.StackRound(stack));
    int admitted = 0;
    for (const v1::StackedEpisode& e : stacked.episodes()) admitted += e.admitted() ? 1 : 0;
    const int labeled = stacked.episodes_size();
    if (stacked.round() != bank_round + 1) {
      return Status::Internal("stacked round " + std::to_string(stacked.round()));
    }
    bank_round = stacked.round();
    // 4. The paired evaluation episodes at this round.
    ArmResult at_round;
    at_round.spec = spec;
    TF_RETURN_IF_ERROR(RunEpisodes(ctx, spec, &at_round, 0, at + ", evaluating")
                           .WithContext("evaluating round " + std::to_string(round)));
    Summarize(ctx.task->stages(), &at_round);
    result->rounds.push_back({round, at_round.tsr, at_round.n});
    result->stacked.push_back({round, static_cast<int>(collected.episodes.size()), labeled, admitted});
    result->episodes = std::move(at_round.episodes);
    result->queries += at_round.queries;
    result->guided += at_round.guided;
    result->misses += at_round.misses;
    result->session_errors += at_round.session_errors;
    result->query_seconds += at_round.query_seconds;
    result->chunk_queries += at_round.chunk_queries;
    result->max_retrieval_latency = std::max(result->max_retrieval_latency, at_round.max_retrieval_latency);
    result->diagnostics = at_round.diagnostics;  // the evaluation at the latest round
  }
  return Status::Ok();
}

}  // namespace traceflow::eval
