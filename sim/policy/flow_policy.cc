#include "sim/policy/flow_policy.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <limits>
#include <numbers>
#include <utility>

#include <nlohmann/json.hpp>

#include "common/finite.h"

namespace traceflow::sim {
namespace {

constexpr char kArchName[] = "flow_mlp";
// Bounds that keep a hostile file from asking for absurd allocations.
constexpr int kMaxDim = 1 << 16;
constexpr int kMaxDepth = 64;

std::string ShapeString(const std::vector<std::int64_t>& shape) { return nlohmann::json(shape).dump(); }

const std::string* Find(const std::map<std::string, std::string>& meta, const char* key) {
  const auto it = meta.find(key);
  return it == meta.end() ? nullptr : &it->second;
}

Result<const std::string*> Require(const std::map<std::string, std::string>& meta, const char* key) {
  const std::string* v = Find(meta, key);
  if (v == nullptr) return Status::InvalidArgument(std::string("policy metadata lacks ") + key);
  return v;
}

Result<int> RequireInt(const std::map<std::string, std::string>& meta, const char* key, int lo, int hi) {
  TF_ASSIGN_OR_RETURN(const std::string* text, Require(meta, key));
  int v = 0;
  const char* end = text->data() + text->size();
  const auto [ptr, ec] = std::from_chars(text->data(), end, v);
  if (ec != std::errc() || ptr != end || v < lo || v > hi) {
    return Status::InvalidArgument(std::string("metadata ") + key + " = '" + *text +
                                   "' is not a decimal integer in [" + std::to_string(lo) + ", " +
                                   std::to_string(hi) + "]");
  }
  return v;
}

Result<double> RequirePositiveDouble(const std::map<std::string, std::string>& meta, const char* key) {
  TF_ASSIGN_OR_RETURN(const std::string* text, Require(meta, key));
  double v = 0.0;
  const char* end = text->data() + text->size();
  const auto [ptr, ec] = std::from_chars(text->data(), end, v);
  if (ec != std::errc() || ptr != end || !std::isfinite(v) || v <= 0.0) {
    return Status::InvalidArgument(std::string("metadata ") + key + " = '" + *text +
                                   "' is not a finite positive number");
  }
  return v;
}

Status CheckKnownKeys(const std::map<std::string, std::string>& meta) {
  static const char* const kKnown[] = {
      kPolicyMetaArch,     kPolicyMetaObsDim,   kPolicyMetaHorizon,       kPolicyMetaActionDim,
      kPolicyMetaHiddenDim, kPolicyMetaDepth,   kPolicyMetaTimeDim,       kPolicyMetaTimeMinPeriod,
      kPolicyMetaTimeMaxPeriod, kPolicyMetaGelu, kPolicyMetaActionNorm,   kPolicyMetaNormStats};
  for (const auto& [key, value] : meta) {
    if (key.rfind("traceflow.", 0) != 0) continue;  // provenance keys ("training.*") are ignored
    if (std::none_of(std::begin(kKnown), std::end(kKnown), [&](const char* k) { return key == k; })) {
      return Status::InvalidArgument("unknown policy metadata key '" + key + "' (a newer policy format?)");
    }
  }
  return Status::Ok();
}

Result<const bank::FloatTensor*> FindTensor(const bank::SafetensorsFile& file, const std::string& name,
                                            const std::vector<std::int64_t>& expected) {
  const auto it = file.tensors.find(name);
  if (it == file.tensors.end()) return Status::InvalidArgument("policy file lacks tensor '" + name + "'");
  const bank::FloatTensor& t = it->second;
  if (t.shape != expected) {
    return Status::InvalidArgument("tensor '" + name + "' has shape " + ShapeString(t.shape) +
                                   ", expected " + ShapeString(expected));
  }
  TF_RETURN_IF_ERROR(CheckFinite(t.values.data(), t.values.size(), "tensor '" + name + "'"));
  return &t;
}

inline float GeluErf(float x) { return 0.5f * x * (1.0f + std::erf(x * 0.70710678118654752f)); }

void Gelu(Eigen::VectorXf* h) {
  float* p = h->data();
  for (Eigen::Index i = 0; i < h->size(); ++i) p[i] = GeluErf(p[i]);
}

std::string LayerName(int i, const char* what) { return "layers." + std::to_string(i) + "." + what; }

}  // namespace

void TimeEmbedding(double t, int dim, double min_period, double max_period, float* out) {
  const int half = dim / 2;
  for (int i = 0; i < half; ++i) {
    const double fraction = half > 1 ? static_cast<double>(i) / static_cast<double>(half - 1) : 0.0;
    const double period = min_period * std::pow(max_period / min_period, fraction);
    const double x = 2.0 * std::numbers::pi * t / period;
    out[i] = static_cast<float>(std::sin(x));
    out[half + i] = static_cast<float>(std::cos(x));
  }
}

Result<FlowPolicy> FlowPolicy::Load(const std::string& path) {
  TF_ASSIGN_OR_RETURN(const bank::SafetensorsFile file, bank::ReadSafetensors(path));
  Result<FlowPolicy> policy = FromFile(file);
  if (!policy.ok()) return policy.status().WithContext(path);
  return policy;
}

Result<FlowPolicy> FlowPolicy::FromFile(const bank::SafetensorsFile& file) {
  const auto& meta = file.metadata;
  TF_RETURN_IF_ERROR(CheckKnownKeys(meta));
  TF_ASSIGN_OR_RETURN(const std::string* arch_name, Require(meta, kPolicyMetaArch));
  if (*arch_name != kArchName) {
    return Status::InvalidArgument(std::string("metadata ") + kPolicyMetaArch + " = '" + *arch_name +
                                   "': only \"" + kArchName + "\" is supported");
  }
  FlowPolicyArch arch;
  TF_ASSIGN_OR_RETURN(arch.obs_dim, RequireInt(meta, kPolicyMetaObsDim, 1, kMaxDim));
  TF_ASSIGN_OR_RETURN(arch.horizon, RequireInt(meta, kPolicyMetaHorizon, 1, kMaxDim));
  TF_ASSIGN_OR_RETURN(arch.action_dim, RequireInt(meta, kPolicyMetaActionDim, 1, kMaxDim));
  TF_ASSIGN_OR_RETURN(arch.hidden_dim, RequireInt(meta, kPolicyMetaHiddenDim, 1, kMaxDim));
  TF_ASSIGN_OR_RETURN(arch.depth, RequireInt(meta, kPolicyMetaDepth, 2, kMaxDepth));
  TF_ASSIGN_OR_RETURN(arch.time_dim, RequireInt(meta, kPolicyMetaTimeDim, 2, kMaxDim));
  if (arch.time_dim % 2 != 0) {
    return Status::InvalidArgument(std::string("metadata ") + kPolicyMetaTimeDim + " = " +
                                   std::to_string(arch.time_dim) + " must be even (sin and cos halves)");
  }
  if (static_cast<std::int64_t>(arch.horizon) * arch.action_dim > kMaxDim) {
    return Status::InvalidArgument("horizon x action_dim = " + std::to_string(arch.horizon) + " x " +
                                   std::to_string(arch.action_dim) + " is too large");
  }
  TF_ASSIGN_OR_RETURN(arch.time_min_period, RequirePositiveDouble(meta, kPolicyMetaTimeMinPeriod));
  TF_ASSIGN_OR_RETURN(arch.time_max_period, RequirePositiveDouble(meta, kPolicyMetaTimeMaxPeriod));
  TF_ASSIGN_OR_RETURN(const std::string* gelu, Require(meta, kPolicyMetaGelu));
  if (*gelu != "erf") {
    return Status::InvalidArgument(std::string("metadata ") + kPolicyMetaGelu + " = '" + *gelu +
                                   "': only \"erf\" (PyTorch nn.GELU()) is supported");
  }
  TF_ASSIGN_OR_RETURN(const std::string* norm_name, Require(meta, kPolicyMetaActionNorm));
  TF_ASSIGN_OR_RETURN(const guidance::NormalizationKind norm_kind, guidance::ParseNormalizationKind(*norm_name));
  if (norm_kind == guidance::NormalizationKind::kIdentity) {
    return Status::InvalidArgument(std::string("metadata ") + kPolicyMetaActionNorm +
                                   " = 'identity': a trained policy names its z-score or quantile stats");
  }
  TF_ASSIGN_OR_RETURN(const std::string* stats_text, Require(meta, kPolicyMetaNormStats));

  FlowPolicy p;
  p.arch_ = arch;
  p.fingerprint_ = file.sha256;
  {
    Result<guidance::NormStats> actions = guidance::ParseOpenpiNormStats(*stats_text, "actions");
    if (!actions.ok()) return actions.status().WithContext(std::string("metadata ") + kPolicyMetaNormStats);
    Result<guidance::Normalizer> an = guidance::Normalizer::FromStats(norm_kind, *actions, arch.action_dim);
    if (!an.ok()) return an.status().WithContext(std::string("metadata ") + kPolicyMetaNormStats + " actions");
    p.action_normalizer_ = std::move(*an);
    Result<guidance::NormStats> state = guidance::ParseOpenpiNormStats(*stats_text, "state");
    if (!state.ok()) return state.status().WithContext(std::string("metadata ") + kPolicyMetaNormStats);
    Result<guidance::Normalizer> sn = guidance::Normalizer::ZScore(state->mean, state->std, arch.obs_dim);
    if (!sn.ok()) return sn.status().WithContext(std::string("metadata ") + kPolicyMetaNormStats + " state");
    p.obs_normalizer_ = std::move(*sn);
  }

  // Exactly layers.0 .. layers.{depth-1}, weight and bias each.
  for (const auto& [name, t] : file.tensors) {
    bool known = false;
    for (int i = 0; i < arch.depth && !known; ++i) {
      known = name == LayerName(i, "weight") || name == LayerName(i, "bias");
    }
    if (!known) {
      return Status::InvalidArgument("policy file holds unexpected tensor '" + name + "' (a depth-" +
                                     std::to_string(arch.depth) + " flow_mlp has layers.0 .. layers." +
                                     std::to_string(arch.depth - 1) + ")");
    }
  }
  const std::int64_t hidden = arch.hidden_dim;
  for (int i = 0; i < arch.depth; ++i) {
    const std::int64_t in = i == 0 ? arch.input_dim() : hidden;
    const std::int64_t out = i == arch.depth - 1 ? arch.chunk_size() : hidden;
    TF_ASSIGN_OR_RETURN(const bank::FloatTensor* w, FindTensor(file, LayerName(i, "weight"), {out, in}));
    TF_ASSIGN_OR_RETURN(const bank::FloatTensor* b, FindTensor(file, LayerName(i, "bias"), {out}));
    const Eigen::Map<const RowMatrix> wm(w->values.data(), out, in);
    const Eigen::Map<const Eigen::VectorXf> bv(b->values.data(), out);
    if (i == 0) {
      p.w0_obs_ = wm.leftCols(arch.obs_dim);
      p.w0_act_ = wm.middleCols(arch.obs_dim, arch.chunk_size());
      p.w0_time_ = wm.rightCols(arch.time_dim);
      p.b0_ = bv;
    } else {
      p.w_.emplace_back(wm);
      p.b_.emplace_back(bv);
    }
  }
  return p;
}

std::int64_t FlowPolicy::parameter_count() const {
  std::int64_t n = w0_obs_.size() + w0_act_.size() + w0_time_.size() + b0_.size();
  for (std::size_t i = 0; i < w_.size(); ++i) n += w_[i].size() + b_[i].size();
  return n;
}

Status FlowPolicy::ObservationTerm(const float* obs, Eigen::VectorXf* out) const {
  TF_RETURN_IF_ERROR(CheckFinite(obs, static_cast<std::size_t>(arch_.obs_dim), "policy observation"));
  Eigen::VectorXf x(arch_.obs_dim);
  TF_RETURN_IF_ERROR(obs_normalizer_.Normalize(obs, 1, x.data()));
  *out = w0_obs_ * x + b0_;
  return Status::Ok();
}

Status FlowPolicy::Forward(const Eigen::VectorXf& obs_term, const float* a_t, float t, Eigen::VectorXf* h,
                           Eigen::VectorXf* g, std::vector<float>* temb, float* v) const {
  const auto chunk = static_cast<std::size_t>(arch_.chunk_size());
  TF_RETURN_IF_ERROR(CheckFinite(a_t, chunk, "policy chunk A_t"));
  if (!std::isfinite(t) || t < 0.0f || t > 1.0f) {
    return Status::InvalidArgument("policy solver time t = " + std::to_string(t) + " is outside [0, 1]");
  }
  temb->resize(static_cast<std::size_t>(arch_.time_dim));
  TimeEmbedding(static_cast<double>(t), arch_.time_dim, arch_.time_min_period, arch_.time_max_period,
                temb->data());
  const Eigen::Map<const Eigen::VectorXf> a(a_t, arch_.chunk_size());
  const Eigen::Map<const Eigen::VectorXf> e(temb->data(), arch_.time_dim);
  *h = obs_term;
  h->noalias() += w0_act_ * a;
  h->noalias() += w0_time_ * e;
  for (std::size_t i = 0; i < w_.size(); ++i) {
    Gelu(h);
    g->noalias() = w_[i] * *h;
    *g += b_[i];
    std::swap(*h, *g);
  }
  std::copy(h->data(), h->data() + chunk, v);
  return CheckFinite(v, chunk, "policy velocity (weights or input too large)");
}

Status FlowPolicy::Velocity(const float* obs, const float* a_t, float t, float* v) const {
  Eigen::VectorXf obs_term, h, g;
  std::vector<float> temb;
  TF_RETURN_IF_ERROR(ObservationTerm(obs, &obs_term));
  return Forward(obs_term, a_t, t, &h, &g, &temb, v);
}

Result<guidance::VelocityFn> FlowPolicy::VelocityAt(const float* obs) const {
  Eigen::VectorXf obs_term;
  TF_RETURN_IF_ERROR(ObservationTerm(obs, &obs_term));
  return guidance::VelocityFn(
      [this, obs_term = std::move(obs_term), h = Eigen::VectorXf(), g = Eigen::VectorXf(),
       temb = std::vector<float>()](const float* a_t, float t, float* v) mutable {
        return Forward(obs_term, a_t, t, &h, &g, &temb, v);
      });
}

}  // namespace traceflow::sim
