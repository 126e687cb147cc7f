#include "guidance/guidance_field.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <string>

#include "common/finite.h"
#include "guidance/score_kernel.h"

namespace traceflow::guidance {
namespace {

float ActiveNorm(const ChunkShape& s, const float* chunk) { return ActiveBlockNorm(s, chunk); }

// Scales `x` (whole chunk) so that its norm is at most `limit`, updates *norm, and returns
// true when it had to. A zero norm never divides: a zero term stays zero.
bool CapNorm(float* x, std::size_t n, float* norm, float limit) {
  if (*norm <= limit || *norm == 0.0f) return false;
  const float scale = limit / *norm;
  for (std::size_t i = 0; i < n; ++i) x[i] *= scale;
  *norm = limit;
  return true;
}

// INVALID_ARGUMENT naming the first entry of x (finite, checked before) beyond ±kMaxGuidanceMagnitude.
Status OutOfRange(const char* what, const float* x, std::size_t n, int dim) {
  std::size_t i = 0;
  while (i < n && std::fabs(x[i]) <= kMaxGuidanceMagnitude) ++i;
  const auto d = static_cast<std::size_t>(dim);
  return Status::InvalidArgument(std::string(what) + " holds " + std::to_string(i < n ? x[i] : 0.0f) + " at row " +
                                 std::to_string(i / d) + ", column " + std::to_string(i % d) +
                                 ", beyond the guidance range ±1e9");
}

Status CheckWindows(const char* outcome, const WindowSet& set, const ChunkShape& shape,
                    bool needs_similarities) {
  if (set.count == 0) return Status::Ok();
  if (set.windows == nullptr || (needs_similarities && set.similarities == nullptr)) {
    return Status::InvalidArgument(std::string(outcome) + " window set has count " +
                                   std::to_string(set.count) + " but no data");
  }
  const std::size_t per = shape.size();
  for (std::size_t i = 0; i < set.count; ++i) {
    const float* w = set.windows + i * per;
    if (AllWithin(w, per, kMaxGuidanceMagnitude)) continue;
    const std::size_t bad = FirstNonFinite(w, per);
    if (bad != per) {
      return Status::InvalidArgument(std::string(outcome) + " window " + std::to_string(i) +
                                     " holds a non-finite value at row " + std::to_string(bad / shape.dim) +
                                     ", column " + std::to_string(bad % shape.dim));
    }
    return OutOfRange((std::string(outcome) + " window " + std::to_string(i)).c_str(), w, per, shape.dim);
  }
  if (needs_similarities) {
    TF_RETURN_IF_ERROR(CheckFinite(set.similarities, set.count, std::string(outcome) + " similarities"));
  }
  return Status::Ok();
}

}  // namespace

GuidanceField::GuidanceField(const GuidanceConfig& config, ChunkShape shape, WindowSet success,
                             WindowSet failure)
    : config_(config), shape_(shape), g_pos_(shape.size()), g_neg_(shape.size()) {
  std::vector<float> log_prior(std::max(success.count, failure.count));
  LogSoftmaxPrior(success.similarities, success.count, config.temperature, log_prior.data());
  double mean = 0.0;
  for (std::size_t i = 0; i < success.count; ++i) mean += std::exp(static_cast<double>(log_prior[i])) * success.similarities[i];
  similarity_ = static_cast<float>(mean);
  if (config.trust_gain > 0.0f && success.count > 0) {
    const float s0 = config.trust_similarity;
    const float trust = std::clamp((similarity_ - s0) / (1.0f - s0), 0.0f, 1.0f);
    cap_scale_ = 1.0f + config.trust_gain * trust;
  }
  success_ = KernelDensity(shape, success.windows, log_prior.data(), success.count, config.sigma_pos);
  LogUniformPrior(failure.count, log_prior.data());
  failure_ = KernelDensity(shape, failure.windows, log_prior.data(), failure.count, config.sigma_neg);
}

Result<GuidanceField> GuidanceField::Create(const GuidanceConfig& config, ChunkShape shape,
                                            WindowSet success, WindowSet failure) {
  TF_RETURN_IF_ERROR(config.Validate());
  TF_RETURN_IF_ERROR(shape.Validate());
  TF_RETURN_IF_ERROR(CheckWindows("success", success, shape, /*needs_similarities=*/true));
  TF_RETURN_IF_ERROR(CheckWindows("failure", failure, shape, /*needs_similarities=*/false));
  return GuidanceField(config, shape, success, failure);
}

void GuidanceField::set_score_kernel(ScoreKernel kernel) {
  kernel_ = kernel;
  success_.set_score_kernel(kernel);
  failure_.set_score_kernel(kernel);
}

Status GuidanceField::InputError(const float* a_t, const float* v) const {
  const std::size_t n = shape_.size();
  if (!AllWithin(a_t, n, kMaxGuidanceMagnitude)) {
    TF_RETURN_IF_ERROR(CheckFinite(a_t, n, "A_t"));
    return OutOfRange("A_t", a_t, n, shape_.dim);
  }
  TF_RETURN_IF_ERROR(CheckFinite(v, n, "v_base"));
  return OutOfRange("v_base", v, n, shape_.dim);
}

Status GuidanceField::Compute(const float* a_t, float t, const float* v, float* g, StepRecord* record) {
  if (kernel_ == ScoreKernel::kTwoPass) return ComputeTwoPass(a_t, t, v, g, record);
  const detail::Isa isa = detail::KernelIsa(kernel_);
  const std::size_t n = shape_.size();
  if (!std::isfinite(t)) return Status::InvalidArgument("solver time t must be finite");
  // One pass checks A_t and v and takes ‖v‖²; only a failure searches for the culprit.
  float v_sq = 0.0f;
  if (!detail::BothWithinSquaredNorm(isa, a_t, v, n, kMaxGuidanceMagnitude, &v_sq)) return InputError(a_t, v);

  StepRecord rec;
  rec.t = t;
  rec.lambda = config_.Lambda(t);
  // v within ±1e9 can still overflow a float sum of squares: then the exact norm.
  rec.v_norm = shape_.robot_dim == shape_.dim && std::isfinite(v_sq) ? std::sqrt(v_sq) : ActiveNorm(shape_, v);
  if (rec.lambda == 0.0f || (success_.empty() && failure_.empty())) {
    std::fill(g, g + n, 0.0f);
    if (record != nullptr) *record = rec;
    return Status::Ok();
  }

  // g+ = −λ s^+ and g− = λ β− s^−; scores are zero on padded columns and for empty sets,
  // so norms over the whole chunk equal norms over the active block.
  rec.g_pos_raw_norm = success_.Score(a_t, -rec.lambda, g_pos_.data());
  rec.g_neg_raw_norm = failure_.Score(a_t, rec.lambda * config_.beta_neg, g_neg_.data());
  rec.g_pos_norm = rec.g_pos_raw_norm;
  rec.g_neg_norm = rec.g_neg_raw_norm;

  // The caps of g+ and g− become factors of the one pass that adds them.
  const bool bounded = config_.mode == GuidanceMode::kBounded;
  float scale_pos = 1.0f, scale_neg = 1.0f;
  auto cap = [](float* norm, float limit, float* scale) {
    if (*norm <= limit || *norm == 0.0f) return false;
    *scale = limit / *norm;
    *norm = limit;
    return true;
  };
  rec.similarity = similarity_;
  rec.cap_scale = cap_scale_;
  if (bounded) {
    rec.cap_pos = cap(&rec.g_pos_norm, cap_scale_ * config_.c_pos * rec.v_norm, &scale_pos);
    rec.cap_neg = cap(&rec.g_neg_norm, config_.c_neg * rec.v_norm, &scale_neg);
  }
  float g_sq = detail::AddScaledSquaredNorm(isa, g_pos_.data(), scale_pos, g_neg_.data(), scale_neg, g, n);
  if (!std::isfinite(g_sq)) {
    double sum = 0.0;
    for (std::size_t i = 0; i < n; ++i) sum += static_cast<double>(g[i]) * g[i];
    g_sq = static_cast<float>(std::min(sum, static_cast<double>(std::numeric_limits<float>::max())));
  }
  rec.g_norm = std::sqrt(g_sq);
  if (bounded) rec.cap_total = CapNorm(g, n, &rec.g_norm, cap_scale_ * config_.c_total * rec.v_norm);
  if (record != nullptr) {
    RecordEffectiveWindows(a_t, &rec);
    *record = rec;
  }
  return Status::Ok();
}

StepSummary SummarizeSteps(const std::vector<StepRecord>& steps) {
  StepSummary s;
  for (const StepRecord& st : steps) {
    if (!(st.lambda > 0.0f)) continue;
    ++s.active_steps;
    if (st.cap_pos || st.cap_neg || st.cap_total) ++s.capped_steps;
    if (st.v_norm > 0.0f) s.g_over_v += static_cast<double>(st.g_norm) / st.v_norm;
    s.eff_pos += st.eff_pos;
    s.similarity += st.similarity;
    s.cap_scale += st.cap_scale;
  }
  if (s.active_steps > 0) {
    const double n = s.active_steps;
    s.g_over_v /= n;
    s.eff_pos /= n;
    s.similarity /= n;
    s.cap_scale /= n;
  }
  return s;
}

void GuidanceField::RecordEffectiveWindows(const float* a_t, StepRecord* rec) {
  if (!effective_windows_) return;
  const auto effective = [&](KernelDensity& density) {
    if (density.empty()) return 0.0f;
    responsibilities_.resize(density.count());
    density.Responsibilities(a_t, responsibilities_.data());
    double entropy = 0.0;
    for (float r : responsibilities_) {
      if (r > 0.0f) entropy -= static_cast<double>(r) * std::log(static_cast<double>(r));
    }
    return static_cast<float>(std::exp(entropy));
  };
  rec->eff_pos = effective(success_);
  rec->eff_neg = effective(failure_);
}

Status GuidanceField::ComputeTwoPass(const float* a_t, float t, const float* v, float* g, StepRecord* record) {
  const std::size_t n = shape_.size();
  if (!std::isfinite(t)) return Status::InvalidArgument("solver time t must be finite");
  // The fast check runs every step; the exact search only names the culprit.
  if (!AllWithin(a_t, n, kMaxGuidanceMagnitude)) {
    TF_RETURN_IF_ERROR(CheckFinite(a_t, n, "A_t"));
    return OutOfRange("A_t", a_t, n, shape_.dim);
  }
  if (!AllWithin(v, n, kMaxGuidanceMagnitude)) {
    TF_RETURN_IF_ERROR(CheckFinite(v, n, "v_base"));
    return OutOfRange("v_base", v, n, shape_.dim);
  }

  StepRecord rec;
  rec.t = t;
  rec.lambda = config_.Lambda(t);
  rec.v_norm = ActiveNorm(shape_, v);
  if (rec.lambda == 0.0f || (success_.empty() && failure_.empty())) {
    std::fill(g, g + n, 0.0f);
    if (record != nullptr) *record = rec;
    return Status::Ok();
  }

  // g+ = −λ s^+ and g− = λ β− s^−; scores are zero on padded columns and for empty sets,
  // so norms over the whole chunk equal norms over the active block.
  rec.g_pos_raw_norm = success_.Score(a_t, -rec.lambda, g_pos_.data());
  rec.g_neg_raw_norm = failure_.Score(a_t, rec.lambda * config_.beta_neg, g_neg_.data());
  rec.g_pos_norm = rec.g_pos_raw_norm;
  rec.g_neg_norm = rec.g_neg_raw_norm;

  const bool bounded = config_.mode == GuidanceMode::kBounded;
  rec.similarity = similarity_;
  rec.cap_scale = cap_scale_;
  if (bounded) {
    rec.cap_pos = CapNorm(g_pos_.data(), n, &rec.g_pos_norm, cap_scale_ * config_.c_pos * rec.v_norm);
    rec.cap_neg = CapNorm(g_neg_.data(), n, &rec.g_neg_norm, config_.c_neg * rec.v_norm);
  }
  rec.g_norm = std::sqrt(AddSquaredNorm(g_pos_.data(), g_neg_.data(), g, n));
  if (bounded) rec.cap_total = CapNorm(g, n, &rec.g_norm, cap_scale_ * config_.c_total * rec.v_norm);
  if (record != nullptr) {
    RecordEffectiveWindows(a_t, &rec);
    *record = rec;
  }
  return Status::Ok();
}

}  // namespace traceflow::guidance
