#include "guidance/serving/policy_service.h"

#include <cmath>
#include <utility>

namespace traceflow::serving {

using openpi::Finite;
using openpi::Value;
using Clock = std::chrono::steady_clock;

namespace {

constexpr std::string_view kTraceflowPrefix = "traceflow/";

double Ms(Clock::duration d) { return std::chrono::duration<double, std::milli>(d).count(); }

Value GuidanceMetadata(const guidance::GuidanceConfig& g) {
  Value m = Value::Map();
  m.Set("steps", Value::Int(g.steps))
      .Set("k_pos", Value::Int(g.k_pos))
      .Set("k_neg", Value::Int(g.k_neg))
      .Set("sigma_pos", Value::Float(g.sigma_pos))
      .Set("sigma_neg", Value::Float(g.sigma_neg))
      .Set("lambda_max", Value::Float(g.lambda_max))
      .Set("beta_neg", Value::Float(g.beta_neg))
      .Set("t_cut", Value::Float(g.t_cut))
      .Set("c_pos", Value::Float(g.c_pos))
      .Set("c_neg", Value::Float(g.c_neg))
      .Set("c_total", Value::Float(g.c_total))
      .Set("temperature", Value::Float(g.temperature))
      .Set("mode", Value::String(std::string(guidance::GuidanceModeName(g.mode))));
  return m;
}

bool SameShape(const guidance::ChunkShape& a, const guidance::ChunkShape& b) {
  return a.horizon == b.horizon && a.dim == b.dim && a.robot_dim == b.robot_dim;
}

// n_exec and the executed rows of a request (query or end_episode).
struct Executed {
  std::optional<int> n_exec;      // as sent
  openpi::FloatMatrix rows;       // n_exec × d_robot when sent
  bool has_rows = false;
};

Result<Executed> ReadExecuted(const Value& tf, const guidance::ChunkShape& shape) {
  Executed e;
  if (const Value* ea = tf.Find(kExecutedActionsKey)) {
    TF_ASSIGN_OR_RETURN(e.rows, openpi::ToFloatMatrix(*ea, Finite::kRequire, kExecutedActionsKey, -1, shape.robot_dim));
    e.has_rows = true;
  }
  if (const Value* ne = tf.Find(kNExecKey)) {
    TF_ASSIGN_OR_RETURN(const std::int64_t n, openpi::ToInt(*ne, kNExecKey));
    if (n < 0 || n > shape.horizon) {
      return Status::InvalidArgument(std::string(kNExecKey) + " must be in [0, " + std::to_string(shape.horizon) +
                                     "] (rows of the previous chunk), got " + std::to_string(n));
    }
    e.n_exec = static_cast<int>(n);
  }
  if (e.has_rows) {
    if (!e.n_exec) {
      if (e.rows.rows > shape.horizon) {
        return Status::InvalidArgument(std::string(kExecutedActionsKey) + " has more rows than a chunk");
      }
      e.n_exec = static_cast<int>(e.rows.rows);
    }
    if (e.rows.rows != *e.n_exec) {
      return Status::InvalidArgument(std::string(kExecutedActionsKey) + " has " + std::to_string(e.rows.rows) +
                                     " rows, " + std::string(kNExecKey) + " says " + std::to_string(*e.n_exec));
    }
  }
  return e;
}

}  // namespace

PolicyService::PolicyService(PolicyServiceOptions options, std::unique_ptr<ServedPolicy> policy)
    : options_(std::move(options)), policy_(std::move(policy)), rng_(options_.seed) {}

PolicyService::~PolicyService() = default;

Result<std::unique_ptr<PolicyService>> PolicyService::Create(PolicyServiceOptions options,
                                                             std::unique_ptr<ServedPolicy> policy) {
  if (policy == nullptr) return Status::InvalidArgument("policy server: no policy");
  const PolicyInfo& info = policy->info();
  TF_RETURN_IF_ERROR(info.shape.Validate().WithContext("policy '" + info.name + "'"));
  sidecar::SidecarConfig& sc = options.sidecar;
  const guidance::ChunkShape unset{};
  if (!SameShape(sc.shape, unset) && !SameShape(sc.shape, info.shape)) {
    return Status::InvalidArgument("the sidecar config's chunk (" + std::to_string(sc.shape.horizon) + ", " +
                                   std::to_string(sc.shape.dim) + ", " + std::to_string(sc.shape.robot_dim) +
                                   ") differs from the policy's (" + std::to_string(info.shape.horizon) + ", " +
                                   std::to_string(info.shape.dim) + ", " + std::to_string(info.shape.robot_dim) + ")");
  }
  if (sc.normalization != guidance::NormalizationKind::kIdentity) {
    return Status::InvalidArgument(
        "the sidecar config names a normalizer; in the policy server the policy's own normalizer applies "
        "(leave the sidecar's normalizer out)");
  }
  if (!sc.action_transforms.empty()) {
    // The wire's requests carry no robot state for the sidecar (docs/sidecar.md, "Action transforms").
    return Status::InvalidArgument(
        "the sidecar config names action_transforms; the policy server does not support them (use the Python "
        "integration, which passes the observation's state)");
  }
  sc.shape = info.shape;
  sc.normalization = info.normalization;
  sc.norm_stats = info.norm_stats;
  if (sc.gripper_column < 0) sc.gripper_column = info.gripper_column;
  if (sc.task.empty()) sc.task = info.default_task;
  TF_RETURN_IF_ERROR(sc.Validate().WithContext("policy server"));
  if (options.replan_interval < 0 || options.replan_interval > info.shape.horizon) {
    return Status::InvalidArgument("replan_interval must be in [0, H = " + std::to_string(info.shape.horizon) +
                                   "], got " + std::to_string(options.replan_interval));
  }
  if (options.max_connections < 1) return Status::InvalidArgument("max_connections must be >= 1");

  std::unique_ptr<PolicyService> s(new PolicyService(std::move(options), std::move(policy)));
  const PolicyInfo& pi = s->policy_->info();
  s->replan_interval_ = s->options_.replan_interval > 0 ? s->options_.replan_interval : pi.replan_interval;
  if (s->replan_interval_ < 1 || s->replan_interval_ > pi.shape.horizon) {
    return Status::InvalidArgument("the policy's replan_interval must be in [1, H], got " +
                                   std::to_string(s->replan_interval_));
  }
  Value md = pi.metadata.is_map() ? pi.metadata : Value::Map();
  if (md.Find("policy") == nullptr) md.Set("policy", Value::String(pi.name));
  if (md.Find("action_horizon") == nullptr) md.Set("action_horizon", Value::Int(pi.shape.horizon));
  if (md.Find("action_dim") == nullptr) md.Set("action_dim", Value::Int(pi.shape.robot_dim));
  Value tf = Value::Map();
  tf.Set("version", Value::Int(1))
      .Set("bank", Value::String(s->options_.sidecar.bank))
      .Set("action_horizon", Value::Int(pi.shape.horizon))
      .Set("action_dim", Value::Int(pi.shape.robot_dim))
      .Set("model_action_dim", Value::Int(pi.shape.dim))
      .Set("replan_interval", Value::Int(s->replan_interval_))
      .Set("task", Value::String(s->options_.sidecar.task))
      .Set("guidance", GuidanceMetadata(s->options_.sidecar.guidance));
  md.Set("traceflow", std::move(tf));
  s->metadata_ = std::move(md);
  s->encoded_metadata_ = openpi::EncodeValue(s->metadata_);
  s->noise_.resize(pi.shape.size());
  s->chunk_.resize(pi.shape.size());
  s->robot_.resize(static_cast<std::size_t>(pi.shape.horizon) * static_cast<std::size_t>(pi.shape.robot_dim));
  return s;
}

Result<std::unique_ptr<PolicyService::Connection>> PolicyService::Open() {
  if (open_connections_ >= options_.max_connections) {
    return Status::ResourceExhausted("the policy server serves at most " + std::to_string(options_.max_connections) +
                                     " connections");
  }
  ++open_connections_;
  return std::make_unique<Connection>();
}

void PolicyService::Close(std::unique_ptr<Connection> connection) {
  if (connection == nullptr) return;
  if (connection->episode_open) (void)EndEpisode(*connection, 0, nullptr, nullptr);
  --open_connections_;
}

Result<sidecar::Sidecar*> PolicyService::SidecarFor(Connection& c, bool guided) {
  std::optional<sidecar::Sidecar>& slot = guided ? c.guided : c.unguided;
  if (!slot) {
    sidecar::SidecarConfig config = options_.sidecar;
    if (!guided) config.guidance.k_pos = config.guidance.k_neg = 0;  // no retrieval; still recorded
    TF_ASSIGN_OR_RETURN(sidecar::Sidecar created, sidecar::Sidecar::Create(std::move(config)));
    slot.emplace(std::move(created));
  }
  return &*slot;
}

Status PolicyService::BeginEpisode(Connection& c, std::string key, std::string task, bool guided) {
  TF_ASSIGN_OR_RETURN(sidecar::Sidecar* const sc, SidecarFor(c, guided));
  // Nothing waits on the bank here: the episode's first query opens the session inside its
  // own deadline, and runs unguided (saying why) if it cannot.
  (void)sc->BeginEpisode(task, /*open_session=*/false);
  c.active = sc;
  c.episode_open = true;
  c.episode_guided = guided;
  c.episode_key = std::move(key);
  c.task = std::move(task);
  c.episode_index = episodes_begun_++;
  c.queries = 0;
  return Status::Ok();
}

Status PolicyService::EndEpisode(Connection& c, int n_exec, const float* executed, Value* reply_fields,
                                 std::optional<std::chrono::milliseconds> budget) {
  Status ended = c.active->EndEpisode(n_exec, executed, budget);
  if (reply_fields != nullptr) {
    reply_fields->Set("episode_id", Value::Int(c.active->episode_id()))
        .Set("ended", Value::Bool(true))
        .Set("recorded_steps", Value::Int(c.active->recorded_steps()))
        .Set("status", Value::String(ended.ToString()));
  }
  c.episode_open = false;
  c.queries = 0;
  return ended;
}

Result<Value> PolicyService::HandleControl(Connection& c, const Value& tf) {
  TF_ASSIGN_OR_RETURN(const std::string control, openpi::ToString(*tf.Find(kControlKey), kControlKey));
  if (control != "end_episode") {
    return Status::InvalidArgument(std::string(kControlKey) + " must be \"end_episode\", got \"" + control + "\"");
  }
  for (std::string_view k : {kTaskKey, kGuidanceKey}) {
    if (tf.Find(k) != nullptr) return Status::InvalidArgument(std::string(k) + " is not part of an end_episode");
  }
  const PolicyInfo& info = policy_->info();
  TF_ASSIGN_OR_RETURN(Executed e, ReadExecuted(tf, info.shape));
  Value fields = Value::Map();
  if (const Value* ep = tf.Find(kEpisodeKey)) {
    TF_ASSIGN_OR_RETURN(const std::string key, openpi::ToString(*ep, kEpisodeKey));
    if (c.episode_open && key != c.episode_key) {
      return Status::InvalidArgument("end_episode names episode \"" + key + "\", the open one is \"" +
                                     c.episode_key + "\"");
    }
  }
  if (!c.episode_open) {
    fields.Set("episode_id", Value::Int(0))
        .Set("ended", Value::Bool(false))
        .Set("recorded_steps", Value::Int(0))
        .Set("status", Value::String("no episode is open on this connection"));
  } else {
    (void)EndEpisode(c, e.n_exec.value_or(0), e.has_rows ? e.rows.data.data() : nullptr, &fields);
  }
  Value reply = Value::Map();
  reply.Set("traceflow", std::move(fields));
  return reply;
}

Result<Value> PolicyService::Handle(Connection& c, Value request) {
  const auto t0 = Clock::now();
  if (!request.is_map()) {
    return Status::InvalidArgument("a request is a msgpack map, got " + std::string(Value::KindName(request.kind())));
  }
  // Split the traceflow/* keys from the observation.
  Value tf = Value::Map();
  Value obs = Value::Map();
  for (std::size_t i = 0; i < request.keys().size(); ++i) {
    const std::string& k = request.keys()[i];
    if (k.compare(0, kTraceflowPrefix.size(), kTraceflowPrefix) == 0) {
      if (k != kEpisodeKey && k != kTaskKey && k != kNExecKey && k != kExecutedActionsKey && k != kGuidanceKey &&
          k != kControlKey) {
        return Status::InvalidArgument("unknown request key \"" + k + "\"");
      }
      tf.Set(k, std::move(request.mutable_items()[i]));
    } else {
      obs.Set(k, std::move(request.mutable_items()[i]));
    }
  }
  if (tf.Find(kControlKey) != nullptr) {
    if (!obs.keys().empty()) {
      return Status::InvalidArgument("a control message carries no observation (found \"" + obs.keys()[0] + "\")");
    }
    return HandleControl(c, tf);
  }
  const PolicyInfo& info = policy_->info();
  const guidance::ChunkShape& shape = info.shape;

  // Episode boundaries.
  std::optional<std::string> key;
  if (const Value* ep = tf.Find(kEpisodeKey)) {
    if (ep->kind() == Value::Kind::kInt) {
      key = std::to_string(ep->as_int());
    } else {
      TF_ASSIGN_OR_RETURN(key, openpi::ToString(*ep, kEpisodeKey));
    }
  }
  std::optional<bool> guided;
  if (const Value* g = tf.Find(kGuidanceKey)) {
    TF_ASSIGN_OR_RETURN(const std::string mode, openpi::ToString(*g, kGuidanceKey));
    if (mode != "on" && mode != "off") {
      return Status::InvalidArgument(std::string(kGuidanceKey) + " must be \"on\" or \"off\", got \"" + mode + "\"");
    }
    guided = mode == "on";
  }
  TF_ASSIGN_OR_RETURN(const Executed executed, ReadExecuted(tf, shape));
  const bool new_episode = !c.episode_open || (key && *key != c.episode_key);
  std::string task = c.task;
  if (new_episode) {
    task = info.default_task;
    if (const Value* t = tf.Find(kTaskKey)) {
      TF_ASSIGN_OR_RETURN(task, openpi::ToString(*t, kTaskKey));
    } else if (const Value* prompt = obs.Find("prompt");
               prompt != nullptr && (prompt->kind() == Value::Kind::kString || prompt->kind() == Value::Kind::kBytes)) {
      task = prompt->as_string();
    }
    if (executed.n_exec.value_or(0) > 0) {
      return Status::FailedPrecondition("the first query of an episode sends " + std::string(kNExecKey) +
                                        " 0 and no executed actions (got " + std::to_string(*executed.n_exec) + ")");
    }
  } else if (guided && *guided != c.episode_guided) {
    return Status::FailedPrecondition(std::string(kGuidanceKey) + " is per episode; it changed within episode \"" +
                                      c.episode_key + "\"");
  }
  const int n_exec = executed.n_exec ? *executed.n_exec : (new_episode || c.queries == 0 ? 0 : replan_interval_);

  // The policy: head input and velocity of this observation. Validate, then act: the
  // request is checked in full (the policy's observation included) before it ends or
  // begins an episode, so a failing request leaves the connection's episode as it was.
  const auto t_policy = Clock::now();
  const EpisodeContext ctx{new_episode ? key.value_or("") : c.episode_key, task,
                           new_episode ? episodes_begun_ : c.episode_index, new_episode ? 0 : c.queries};
  TF_ASSIGN_OR_RETURN(PreparedQuery q, policy_->Prepare(obs, ctx));
  if (!q.velocity) return Status::Internal("policy '" + info.name + "' prepared no velocity function");
  if (q.head_input.empty() == q.token.empty()) {
    return Status::Internal("policy '" + info.name + "' must prepare exactly one of a head input and a token");
  }
  if (!q.noise.empty() && q.noise.size() != noise_.size()) {
    return Status::Internal("policy '" + info.name + "' prepared noise of " + std::to_string(q.noise.size()) +
                            " floats, the chunk has " + std::to_string(noise_.size()));
  }
  for (float x : q.noise) {
    if (!std::isfinite(x)) return Status::InvalidArgument("policy '" + info.name + "' prepared non-finite noise");
  }
  if (new_episode) {
    // An episode left open (the client moved on without end_episode) ends here; the rows
    // executed of its last chunk are unknown and not recorded. Inside this query's deadline:
    // what cannot be flushed in time is missing from that episode (its label marks it
    // truncated), and the query keeps its budget.
    if (c.episode_open) (void)EndEpisode(c, 0, nullptr, nullptr, options_.sidecar.deadline);
    TF_RETURN_IF_ERROR(BeginEpisode(c, key.value_or(""), std::move(task), guided.value_or(true)));
  }
  if (q.noise.empty()) {
    std::normal_distribution<float> normal(0.0f, 1.0f);
    for (float& x : noise_) x = normal(rng_);
  } else {
    noise_ = q.noise;
  }
  sidecar::QueryInput in;
  if (!q.head_input.empty()) {
    in.head_input = q.head_input.data();
    in.head_input_size = q.head_input.size();
  } else {
    in.token = q.token.data();
    in.token_size = q.token.size();
  }
  in.n_exec = n_exec;
  in.executed_actions = executed.has_rows && n_exec > 0 ? executed.rows.data.data() : nullptr;
  sidecar::QueryDiagnostics diag;
  TF_RETURN_IF_ERROR(c.active->Query(in, q.velocity, noise_.data(), chunk_.data(), &diag));
  const auto t_sampled = Clock::now();
  // Robot units, the first d_robot columns (Unnormalize refuses NaN/Inf: never sent).
  TF_RETURN_IF_ERROR(c.active->normalizer().Unnormalize(chunk_.data(), static_cast<std::size_t>(shape.horizon),
                                                        robot_.data(), static_cast<std::size_t>(shape.dim),
                                                        static_cast<std::size_t>(shape.robot_dim)));
  ++c.queries;

  Value reply = Value::Map();
  reply.Set("actions", Value::Array(openpi::NdArray::Float32({shape.horizon, shape.robot_dim}, robot_.data())));
  Value policy_timing = Value::Map();
  policy_timing.Set("infer_ms", Value::Float(Ms(t_sampled - t_policy)));
  reply.Set("policy_timing", std::move(policy_timing));
  Value server_timing = Value::Map();
  server_timing.Set("infer_ms", Value::Float(Ms(Clock::now() - t0)));
  if (c.last_request) server_timing.Set("prev_total_ms", Value::Float(Ms(t0 - *c.last_request)));
  c.last_request = t0;
  reply.Set("server_timing", std::move(server_timing));
  Value fields = Value::Map();
  fields.Set("episode_id", Value::Int(c.active->episode_id()))
      .Set("guided", Value::Bool(diag.guided))
      .Set("reason", Value::String(std::string(sidecar::UnguidedReasonName(diag.reason))))
      .Set("retrieval_ms", Value::Float(static_cast<double>(diag.retrieval_latency.count()) / 1000.0))
      .Set("success_windows", Value::Int(diag.success_count))
      .Set("failure_windows", Value::Int(diag.failure_count))
      .Set("progress", diag.progress_estimate ? Value::Float(*diag.progress_estimate) : Value::Nil())
      .Set("n_exec", Value::Int(n_exec))
      .Set("query", Value::Int(c.queries - 1));
  reply.Set("traceflow", std::move(fields));
  return reply;
}

Result<std::string> PolicyService::HandleFrame(Connection& connection, std::string_view frame) {
  TF_ASSIGN_OR_RETURN(Value request, openpi::DecodeValue(frame, options_.limits));
  TF_ASSIGN_OR_RETURN(const Value reply, Handle(connection, std::move(request)));
  return openpi::EncodeValue(reply);
}

}  // namespace traceflow::serving
