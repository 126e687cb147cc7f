#include "sim/policy/flow_policy.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <limits>
#include <map>
#include <numbers>
#include <utility>

#include <nlohmann/json.hpp>

#include "common/finite.h"

namespace traceflow::sim {
namespace {

constexpr char kArchName[] = "flow_mlp";
constexpr char kObjectsArchName[] = "flow_objects";
constexpr char kObsLayoutPacking32[] = "packing32";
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
      kPolicyMetaArch,          kPolicyMetaObsDim, kPolicyMetaHorizon,    kPolicyMetaActionDim,
      kPolicyMetaHiddenDim,     kPolicyMetaDepth,  kPolicyMetaTimeDim,    kPolicyMetaTimeMinPeriod,
      kPolicyMetaTimeMaxPeriod, kPolicyMetaGelu,   kPolicyMetaActionNorm, kPolicyMetaNormStats,
      kPolicyMetaObsLayout};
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
    return Status::InvalidArgument("tensor '" + name + "' has shape " + ShapeString(t.shape) + ", expected " +
                                   ShapeString(expected));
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
  FlowPolicyArch arch;
  if (*arch_name == kArchName) {
    arch.kind = FlowArchKind::kMlp;
  } else if (*arch_name == kObjectsArchName) {
    arch.kind = FlowArchKind::kObjects;
  } else {
    return Status::InvalidArgument(std::string("metadata ") + kPolicyMetaArch + " = '" + *arch_name +
                                   "': only \"" + kArchName + "\" and \"" + kObjectsArchName +
                                   "\" are supported");
  }
  const bool objects = arch.kind == FlowArchKind::kObjects;
  // Each architecture has its own keys: a key of the other one is a malformed file.
  if (objects && Find(meta, kPolicyMetaDepth) != nullptr) {
    return Status::InvalidArgument(std::string("metadata ") + kPolicyMetaDepth + " is not a key of a " +
                                   kObjectsArchName + " policy");
  }
  if (!objects && Find(meta, kPolicyMetaObsLayout) != nullptr) {
    return Status::InvalidArgument(std::string("metadata ") + kPolicyMetaObsLayout + " is not a key of a " +
                                   kArchName + " policy");
  }
  TF_ASSIGN_OR_RETURN(arch.obs_dim, RequireInt(meta, kPolicyMetaObsDim, 1, kMaxDim));
  TF_ASSIGN_OR_RETURN(arch.horizon, RequireInt(meta, kPolicyMetaHorizon, 1, kMaxDim));
  TF_ASSIGN_OR_RETURN(arch.action_dim, RequireInt(meta, kPolicyMetaActionDim, 1, kMaxDim));
  TF_ASSIGN_OR_RETURN(arch.hidden_dim, RequireInt(meta, kPolicyMetaHiddenDim, 1, kMaxDim));
  if (objects) {
    TF_ASSIGN_OR_RETURN(const std::string* layout, Require(meta, kPolicyMetaObsLayout));
    if (*layout != kObsLayoutPacking32) {
      return Status::InvalidArgument(std::string("metadata ") + kPolicyMetaObsLayout + " = '" + *layout +
                                     "': only \"" + kObsLayoutPacking32 + "\" is supported");
    }
    if (arch.obs_dim != kPackingObsDim) {
      return Status::InvalidArgument(std::string("metadata ") + kPolicyMetaObsDim + " = " +
                                     std::to_string(arch.obs_dim) + ": the " + kObsLayoutPacking32 +
                                     " layout has 32 floats");
    }
  } else {
    TF_ASSIGN_OR_RETURN(arch.depth, RequireInt(meta, kPolicyMetaDepth, 2, kMaxDepth));
  }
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
  TF_ASSIGN_OR_RETURN(const guidance::NormalizationKind norm_kind,
                      guidance::ParseNormalizationKind(*norm_name));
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
    if (!an.ok())
      return an.status().WithContext(std::string("metadata ") + kPolicyMetaNormStats + " actions");
    p.action_normalizer_ = std::move(*an);
    Result<guidance::NormStats> state = guidance::ParseOpenpiNormStats(*stats_text, "state");
    if (!state.ok()) return state.status().WithContext(std::string("metadata ") + kPolicyMetaNormStats);
    Result<guidance::Normalizer> sn = guidance::Normalizer::ZScore(state->mean, state->std, arch.obs_dim);
    if (!sn.ok()) return sn.status().WithContext(std::string("metadata ") + kPolicyMetaNormStats + " state");
    p.obs_normalizer_ = std::move(*sn);
  }
  if (objects) {
    TF_RETURN_IF_ERROR(LoadObjects(file, &p));
    return p;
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

// ---- flow_objects ----------------------------------------------------------------------
//
//   zg   = z-score(global features), zt_k = z-score(token features of object k)  (stats in the file)
//   c    = GELU(ctx.1 · GELU(ctx.0 · [zg, vec(A_t), temb(t)]))
//   e_k  = GELU(tok.1 · GELU(tok.0 · [zt_k, c]))                    k = 0..3, shared weights
//   a    = softmax_k(attn · e_k)
//   v    = out.1 · GELU(out.0 · [c, Σ a_k e_k, mean_k e_k, Σ a_k zt_k])
//
// global (16): ee(3), target(3), target − ee(3), finger gap, g, box − ee (xy), box − target
// (xy), step; token k (15): obj − ee(3), obj − target(3), obj − box (xy), obj z, in_box,
// visible, one-hot k (4). The same float32 subtractions as packing_features in flow_model.py.

struct FlowPolicy::ObjectsNet {
  int hidden = 0;
  // z-scores of the global and the token features (features.*_mean / *_std).
  guidance::Normalizer global_norm = guidance::Normalizer::Identity(1);
  guidance::Normalizer token_norm = guidance::Normalizer::Identity(1);
  RowMatrix ctx0_g, ctx0_a, ctx0_t, ctx1, tok0_z, tok0_c, tok1, attn, out0, out1;
  Eigen::VectorXf ctx0_b, ctx1_b, tok0_b, tok1_b, out0_b, out1_b;
  float attn_b = 0.0f;
};

namespace {

void PackingFeatures(const float* o, float* global, float* tokens /* 4 x 15, token-major */) {
  const float* ee = o;
  const float* tgt = o + 3;
  const float* box = o + 8;
  float* g = global;
  for (int i = 0; i < 3; ++i) g[i] = ee[i];
  for (int i = 0; i < 3; ++i) g[3 + i] = tgt[i];
  for (int i = 0; i < 3; ++i) g[6 + i] = tgt[i] - ee[i];
  g[9] = o[6];
  g[10] = o[7];
  for (int i = 0; i < 2; ++i) g[11 + i] = box[i] - ee[i];
  for (int i = 0; i < 2; ++i) g[13 + i] = box[i] - tgt[i];
  g[15] = o[30];
  for (int k = 0; k < kPackingObjects; ++k) {
    const float* ob = o + 10 + 5 * k;
    float* t = tokens + kPackingTokenDim * k;
    for (int i = 0; i < 3; ++i) t[i] = ob[i] - ee[i];
    for (int i = 0; i < 3; ++i) t[3 + i] = ob[i] - tgt[i];
    for (int i = 0; i < 2; ++i) t[6 + i] = ob[i] - box[i];
    t[8] = ob[2];
    t[9] = ob[3];
    t[10] = ob[4];
    for (int j = 0; j < kPackingObjects; ++j) t[11 + j] = j == k ? 1.0f : 0.0f;
  }
}

}  // namespace

Status FlowPolicy::LoadObjects(const bank::SafetensorsFile& file, FlowPolicy* p) {
  const FlowPolicyArch& a = p->arch_;
  const std::int64_t h = a.hidden_dim, chunk = a.chunk_size(), gdim = kPackingGlobalDim,
                     tdim = kPackingTokenDim;
  struct Spec {
    const char* name;
    std::vector<std::int64_t> shape;
  };
  const std::vector<Spec> specs = {{"ctx.0.weight", {h, gdim + chunk + a.time_dim}},
                                   {"ctx.0.bias", {h}},
                                   {"ctx.1.weight", {h, h}},
                                   {"ctx.1.bias", {h}},
                                   {"tok.0.weight", {h, tdim + h}},
                                   {"tok.0.bias", {h}},
                                   {"tok.1.weight", {h, h}},
                                   {"tok.1.bias", {h}},
                                   {"attn.weight", {1, h}},
                                   {"attn.bias", {1}},
                                   {"out.0.weight", {h, 3 * h + tdim}},
                                   {"out.0.bias", {h}},
                                   {"out.1.weight", {chunk, h}},
                                   {"out.1.bias", {chunk}},
                                   {"features.global_mean", {gdim}},
                                   {"features.global_std", {gdim}},
                                   {"features.token_mean", {tdim}},
                                   {"features.token_std", {tdim}}};
  for (const auto& [name, t] : file.tensors) {
    if (std::none_of(specs.begin(), specs.end(), [&](const Spec& s) { return name == s.name; })) {
      return Status::InvalidArgument("policy file holds unexpected tensor '" + name +
                                     "' (not a tensor of a " + kObjectsArchName + " policy)");
    }
  }
  std::map<std::string, const bank::FloatTensor*> t;
  for (const Spec& s : specs) {
    TF_ASSIGN_OR_RETURN(t[s.name], FindTensor(file, s.name, s.shape));
  }
  auto matrix = [&](const char* name) {
    const bank::FloatTensor* x = t.at(name);
    return RowMatrix(Eigen::Map<const RowMatrix>(x->values.data(), x->shape[0], x->shape[1]));
  };
  auto vec = [&](const char* name) {
    const bank::FloatTensor* x = t.at(name);
    return Eigen::VectorXf(Eigen::Map<const Eigen::VectorXf>(x->values.data(), x->shape[0]));
  };
  auto values = [&](const char* name) { return t.at(name)->values; };
  auto net = std::make_shared<ObjectsNet>();
  net->hidden = a.hidden_dim;
  const RowMatrix ctx0 = matrix("ctx.0.weight");
  net->ctx0_g = ctx0.leftCols(gdim);
  net->ctx0_a = ctx0.middleCols(gdim, chunk);
  net->ctx0_t = ctx0.rightCols(a.time_dim);
  net->ctx0_b = vec("ctx.0.bias");
  net->ctx1 = matrix("ctx.1.weight");
  net->ctx1_b = vec("ctx.1.bias");
  const RowMatrix tok0 = matrix("tok.0.weight");
  net->tok0_z = tok0.leftCols(tdim);
  net->tok0_c = tok0.rightCols(h);
  net->tok0_b = vec("tok.0.bias");
  net->tok1 = matrix("tok.1.weight");
  net->tok1_b = vec("tok.1.bias");
  net->attn = matrix("attn.weight");
  net->attn_b = t.at("attn.bias")->values[0];
  net->out0 = matrix("out.0.weight");
  net->out0_b = vec("out.0.bias");
  net->out1 = matrix("out.1.weight");
  net->out1_b = vec("out.1.bias");
  for (const char* name : {"features.global_std", "features.token_std"}) {
    for (float x : t.at(name)->values) {
      if (x <= 0.0f)
        return Status::InvalidArgument("features.global_std / features.token_std must be positive");
    }
  }
  TF_ASSIGN_OR_RETURN(net->global_norm, guidance::Normalizer::ZScore(values("features.global_mean"),
                                                                     values("features.global_std"), gdim));
  TF_ASSIGN_OR_RETURN(net->token_norm, guidance::Normalizer::ZScore(values("features.token_mean"),
                                                                    values("features.token_std"), tdim));
  p->objects_ = std::move(net);
  return Status::Ok();
}

void FlowPolicy::ForwardObjects(const ObservationTerms& terms, const float* a_t, Scratch* s) const {
  const ObjectsNet& n = *objects_;
  const int h = n.hidden;
  const Eigen::Map<const Eigen::VectorXf> a(a_t, arch_.chunk_size());
  const Eigen::Map<const Eigen::VectorXf> e(s->temb.data(), arch_.time_dim);
  s->h = terms.first;
  s->h.noalias() += n.ctx0_a * a;
  s->h.noalias() += n.ctx0_t * e;
  Gelu(&s->h);
  s->c = n.ctx1_b;
  s->c.noalias() += n.ctx1 * s->h;
  Gelu(&s->c);
  // Tokens: the observation part of tok.0 is in terms.tokens; the context part is shared.
  s->g = n.tok0_c * s->c;
  s->e.resize(h, kPackingObjects);
  float logits[kPackingObjects];
  for (int k = 0; k < kPackingObjects; ++k) {
    s->y = terms.tokens.col(k) + s->g;
    Gelu(&s->y);
    s->h = n.tok1_b;
    s->h.noalias() += n.tok1 * s->y;
    Gelu(&s->h);
    s->e.col(k) = s->h;
    logits[k] = n.attn.row(0).dot(s->h) + n.attn_b;
  }
  const float top = *std::max_element(logits, logits + kPackingObjects);
  float w[kPackingObjects];
  float sum = 0.0f;
  for (int k = 0; k < kPackingObjects; ++k) sum += (w[k] = std::exp(logits[k] - top));
  for (float& x : w) x /= sum;
  // out.0's input: [c, Σ a_k e_k, mean_k e_k, Σ a_k zt_k].
  s->input.assign(static_cast<std::size_t>(3 * h + kPackingTokenDim), 0.0f);
  Eigen::Map<Eigen::VectorXf> in(s->input.data(), 3 * h + kPackingTokenDim);
  in.head(h) = s->c;
  for (int k = 0; k < kPackingObjects; ++k) {
    in.segment(h, h) += w[k] * s->e.col(k);
    in.segment(2 * h, h) += s->e.col(k);
    in.tail(kPackingTokenDim) += w[k] * terms.zt.col(k);
  }
  in.segment(2 * h, h) /= static_cast<float>(kPackingObjects);
  s->y = n.out0_b;
  s->y.noalias() += n.out0 * in;
  Gelu(&s->y);
  s->h = n.out1_b;
  s->h.noalias() += n.out1 * s->y;
}

std::int64_t FlowPolicy::parameter_count() const {
  if (objects_ != nullptr) {
    const ObjectsNet& n = *objects_;
    std::int64_t c = 1;  // attn bias
    for (const RowMatrix* m : {&n.ctx0_g, &n.ctx0_a, &n.ctx0_t, &n.ctx1, &n.tok0_z, &n.tok0_c, &n.tok1,
                               &n.attn, &n.out0, &n.out1}) {
      c += m->size();
    }
    for (const Eigen::VectorXf* b : {&n.ctx0_b, &n.ctx1_b, &n.tok0_b, &n.tok1_b, &n.out0_b, &n.out1_b})
      c += b->size();
    return c;
  }
  std::int64_t n = w0_obs_.size() + w0_act_.size() + w0_time_.size() + b0_.size();
  for (std::size_t i = 0; i < w_.size(); ++i) n += w_[i].size() + b_[i].size();
  return n;
}

Status FlowPolicy::ObservationTerm(const float* obs, ObservationTerms* out) const {
  TF_RETURN_IF_ERROR(CheckFinite(obs, static_cast<std::size_t>(arch_.obs_dim), "policy observation"));
  if (objects_ != nullptr) {
    const ObjectsNet& n = *objects_;
    Eigen::VectorXf zg(kPackingGlobalDim);
    Eigen::MatrixXf zt(kPackingTokenDim, kPackingObjects);  // column k = token k (column-major)
    PackingFeatures(obs, zg.data(), zt.data());
    // z-scored in place (the normalizer reads each float before it writes it); the tokens
    // are 4 rows of 15 floats, contiguous.
    TF_RETURN_IF_ERROR(n.global_norm.Normalize(zg.data(), 1, zg.data()));
    TF_RETURN_IF_ERROR(n.token_norm.Normalize(zt.data(), kPackingObjects, zt.data()));
    out->first = n.ctx0_b;
    out->first.noalias() += n.ctx0_g * zg;
    out->tokens = n.tok0_z * zt;
    out->tokens.colwise() += n.tok0_b;
    out->zt = std::move(zt);
    return Status::Ok();
  }
  Eigen::VectorXf x(arch_.obs_dim);
  TF_RETURN_IF_ERROR(obs_normalizer_.Normalize(obs, 1, x.data()));
  out->first = w0_obs_ * x + b0_;
  return Status::Ok();
}

void FlowPolicy::ForwardMlp(const ObservationTerms& terms, const float* a_t, Scratch* s) const {
  const Eigen::Map<const Eigen::VectorXf> a(a_t, arch_.chunk_size());
  const Eigen::Map<const Eigen::VectorXf> e(s->temb.data(), arch_.time_dim);
  s->h = terms.first;
  s->h.noalias() += w0_act_ * a;
  s->h.noalias() += w0_time_ * e;
  for (std::size_t i = 0; i < w_.size(); ++i) {
    Gelu(&s->h);
    s->g.noalias() = w_[i] * s->h;
    s->g += b_[i];
    std::swap(s->h, s->g);
  }
}

Status FlowPolicy::Forward(const ObservationTerms& terms, const float* a_t, float t, Scratch* s,
                           float* v) const {
  const auto chunk = static_cast<std::size_t>(arch_.chunk_size());
  TF_RETURN_IF_ERROR(CheckFinite(a_t, chunk, "policy chunk A_t"));
  if (!std::isfinite(t) || t < 0.0f || t > 1.0f) {
    return Status::InvalidArgument("policy solver time t = " + std::to_string(t) + " is outside [0, 1]");
  }
  s->temb.resize(static_cast<std::size_t>(arch_.time_dim));
  TimeEmbedding(static_cast<double>(t), arch_.time_dim, arch_.time_min_period, arch_.time_max_period,
                s->temb.data());
  if (objects_ != nullptr) {
    ForwardObjects(terms, a_t, s);
  } else {
    ForwardMlp(terms, a_t, s);
  }
  std::copy(s->h.data(), s->h.data() + chunk, v);
  return CheckFinite(v, chunk, "policy velocity (weights or input too large)");
}

Status FlowPolicy::Velocity(const float* obs, const float* a_t, float t, float* v) const {
  ObservationTerms terms;
  Scratch scratch;
  TF_RETURN_IF_ERROR(ObservationTerm(obs, &terms));
  return Forward(terms, a_t, t, &scratch, v);
}

Result<guidance::VelocityFn> FlowPolicy::VelocityAt(const float* obs) const {
  ObservationTerms terms;
  TF_RETURN_IF_ERROR(ObservationTerm(obs, &terms));
  return guidance::VelocityFn(
      [this, terms = std::move(terms), scratch = Scratch()](const float* a_t, float t, float* v) mutable {
        return Forward(terms, a_t, t, &scratch, v);
      });
}

}  // namespace traceflow::sim
