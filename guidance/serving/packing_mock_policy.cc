#include "guidance/serving/packing_mock_policy.h"

#include <cmath>
#include <utility>

#include "sim/packing_mock/random.h"

namespace traceflow::serving {

using openpi::Finite;
using openpi::Value;

namespace {

// Random streams of the server's draws (distinct from the evaluator's numbering on purpose:
// the server's episodes are its own).
enum Stream : std::uint64_t { kNoiseStream = 101, kObsStream = 102 };

const Value& Require(const Value& obs, std::string_view key) {
  static const Value kNil;
  const Value* v = obs.Find(key);
  return v != nullptr ? *v : kNil;
}

Status Missing(std::string_view key) {
  return Status::InvalidArgument("observation key \"" + std::string(key) + "\" is missing (the packing mock policy needs " +
                                 "observation/ee, gripper, held, fruit, in_box, box, last_move, step)");
}

Result<mock::Vec2> ReadVec2(const Value& obs, std::string_view key) {
  const Value& v = Require(obs, key);
  if (v.is_nil()) return Missing(key);
  TF_ASSIGN_OR_RETURN(const std::vector<float> xy, openpi::ToFloatVector(v, Finite::kRequire, key, 2));
  return mock::Vec2{xy[0], xy[1]};
}

Result<std::int64_t> ReadInt(const Value& obs, std::string_view key) {
  const Value& v = Require(obs, key);
  if (v.is_nil()) return Missing(key);
  return openpi::ToInt(v, key);
}

Value Vec(std::initializer_list<float> values) {
  const std::vector<float> v(values);
  return Value::Array(openpi::NdArray::Float32({static_cast<std::int64_t>(v.size())}, v.data()));
}

}  // namespace

PackingMockPolicy::PackingMockPolicy(const PackingMockOptions& options, mock::VlmStateEncoder encoder,
                                     guidance::Normalizer normalizer)
    : options_(options), encoder_(std::move(encoder)), normalizer_(std::move(normalizer)) {
  info_.name = "packing-mock";
  info_.shape = {options.task.horizon, mock::kPackingActionDim, mock::kPackingActionDim};
  info_.normalization = guidance::NormalizationKind::kZScore;
  info_.norm_stats = mock::PackingNormStats(options.task);
  info_.replan_interval = options.task.n_exec;
  info_.default_task = options.task_name;
  info_.gripper_column = 2;  // actions are (dx, dy, gripper)
  std::vector<Value> keys;
  for (const char* k : kPackingObservationKeys) keys.push_back(Value::String(k));
  info_.metadata.Set("observation_keys", Value::List(std::move(keys)));
  info_.metadata.Set("head_input_dim", Value::Int(encoder_.state_dim()));
}

Result<std::unique_ptr<PackingMockPolicy>> PackingMockPolicy::Create(const PackingMockOptions& options) {
  TF_RETURN_IF_ERROR(options.task.Validate().WithContext("packing mock policy"));
  TF_ASSIGN_OR_RETURN(mock::VlmStateEncoder encoder, mock::VlmStateEncoder::Create(options.features));
  TF_ASSIGN_OR_RETURN(guidance::Normalizer normalizer, mock::PackingNormalizer(options.task));
  return std::unique_ptr<PackingMockPolicy>(new PackingMockPolicy(options, std::move(encoder), std::move(normalizer)));
}

Result<mock::Observation> PackingMockPolicy::ParseObservation(const Value& obs) {
  if (!obs.is_map()) return Status::InvalidArgument("the observation is not a map");
  mock::Observation o;
  TF_ASSIGN_OR_RETURN(o.ee, ReadVec2(obs, "observation/ee"));
  {
    const Value& g = Require(obs, "observation/gripper");
    if (g.is_nil()) return Missing("observation/gripper");
    TF_ASSIGN_OR_RETURN(const std::vector<float> gv, openpi::ToFloatVector(g, Finite::kRequire, "observation/gripper", 1));
    o.gripper = gv[0];
  }
  TF_ASSIGN_OR_RETURN(const std::int64_t held, ReadInt(obs, "observation/held"));
  if (held < -1 || held >= mock::kFruitCount) {
    return Status::InvalidArgument("observation/held must be -1 or a fruit in [0, 3), got " + std::to_string(held));
  }
  o.held = static_cast<int>(held);
  {
    const Value& f = Require(obs, "observation/fruit");
    if (f.is_nil()) return Missing("observation/fruit");
    TF_ASSIGN_OR_RETURN(const std::vector<float> fv,
                        openpi::ToFloatVector(f, Finite::kRequire, "observation/fruit", 2 * mock::kFruitCount));
    for (int i = 0; i < mock::kFruitCount; ++i) o.fruit[static_cast<std::size_t>(i)] = {fv[2 * i], fv[2 * i + 1]};
  }
  {
    const Value& b = Require(obs, "observation/in_box");
    if (b.is_nil()) return Missing("observation/in_box");
    TF_ASSIGN_OR_RETURN(const std::vector<float> bv,
                        openpi::ToFloatVector(b, Finite::kRequire, "observation/in_box", mock::kFruitCount));
    for (int i = 0; i < mock::kFruitCount; ++i) o.in_box[static_cast<std::size_t>(i)] = bv[static_cast<std::size_t>(i)] > 0.5f;
  }
  TF_ASSIGN_OR_RETURN(o.box, ReadVec2(obs, "observation/box"));
  TF_ASSIGN_OR_RETURN(o.last_move, ReadVec2(obs, "observation/last_move"));
  TF_ASSIGN_OR_RETURN(const std::int64_t step, ReadInt(obs, "observation/step"));
  if (step < 0) return Status::InvalidArgument("observation/step must be >= 0");
  o.step = static_cast<int>(std::min<std::int64_t>(step, 1 << 30));
  return o;
}

Value PackingMockPolicy::ObservationToValue(const mock::Observation& o) {
  Value v = Value::Map();
  const auto f = [](double x) { return static_cast<float>(x); };
  std::vector<float> fruit, in_box;
  for (int i = 0; i < mock::kFruitCount; ++i) {
    fruit.push_back(f(o.fruit[static_cast<std::size_t>(i)].x));
    fruit.push_back(f(o.fruit[static_cast<std::size_t>(i)].y));
    in_box.push_back(o.in_box[static_cast<std::size_t>(i)] ? 1.0f : 0.0f);
  }
  v.Set("observation/ee", Vec({f(o.ee.x), f(o.ee.y)}))
      .Set("observation/gripper", Vec({f(o.gripper)}))
      .Set("observation/held", Value::Int(o.held))
      .Set("observation/fruit", Value::Array(openpi::NdArray::Float32({mock::kFruitCount, 2}, fruit.data())))
      .Set("observation/in_box", Value::Array(openpi::NdArray::Float32({mock::kFruitCount}, in_box.data())))
      .Set("observation/box", Vec({f(o.box.x), f(o.box.y)}))
      .Set("observation/last_move", Vec({f(o.last_move.x), f(o.last_move.y)}))
      .Set("observation/step", Value::Int(o.step));
  return v;
}

Result<PreparedQuery> PackingMockPolicy::Prepare(const Value& observation, const EpisodeContext& context) {
  TF_ASSIGN_OR_RETURN(const mock::Observation obs, ParseObservation(observation));
  const auto episode = static_cast<std::uint64_t>(context.episode_index);
  const auto query = static_cast<std::uint64_t>(context.query_index);
  PreparedQuery q;
  q.head_input.resize(static_cast<std::size_t>(encoder_.state_dim()));
  encoder_.Encode(obs, mock::DeriveSeed({options_.seed, kObsStream, episode, query}), q.head_input.data());
  mock::Rng rng(mock::DeriveSeed({options_.seed, kNoiseStream, episode, query}));
  q.noise.resize(info_.shape.size());
  for (float& x : q.noise) x = static_cast<float>(rng.Normal());

  Result<mock::MixturePolicy> base = mock::BasePolicyAt(options_.task, options_.policy, obs, normalizer_);
  if (base.ok()) {
    auto policy = std::make_shared<mock::MixturePolicy>(std::move(base).value());
    guidance::VelocityFn fn = policy->AsVelocityFn();
    q.velocity = [policy, fn](const float* a, float t, float* v) { return fn(a, t, v); };
    return q;
  }
  if (base.status().code() != StatusCode::kFailedPrecondition) return base.status();
  // Every fruit is packed: hold still with the gripper open. The exact flow toward one
  // point x*: v = (A_t − x*) / t.
  std::vector<float> hold(info_.shape.size(), 0.0f);
  TF_RETURN_IF_ERROR(normalizer_.Normalize(hold.data(), static_cast<std::size_t>(info_.shape.horizon), hold.data()));
  q.velocity = [hold](const float* a, float t, float* v) {
    const float inv = 1.0f / std::max(t, 1e-3f);
    for (std::size_t i = 0; i < hold.size(); ++i) v[i] = (a[i] - hold[i]) * inv;
    return Status::Ok();
  };
  return q;
}

}  // namespace traceflow::serving
