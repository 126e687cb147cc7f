#include "guidance/guidance_config.h"

#include <cmath>
#include <exception>
#include <iterator>
#include <string>

namespace traceflow::guidance {
namespace {

Status RequireFinite(std::string_view name, float value) {
  if (std::isfinite(value)) return Status::Ok();
  return Status::InvalidArgument("guidance config: " + std::string(name) + " must be finite, got " +
                                 std::to_string(value));
}

Status RequireAtMost(std::string_view name, float value, float high) {
  if (value <= high) return Status::Ok();
  return Status::InvalidArgument("guidance config: " + std::string(name) + " must be <= " + std::to_string(high) +
                                 ", got " + std::to_string(value));
}

Status RequireAtLeast(std::string_view name, float value, float low, bool strict) {
  TF_RETURN_IF_ERROR(RequireFinite(name, value));
  const bool ok = strict ? value > low : value >= low;
  if (ok) return Status::Ok();
  return Status::InvalidArgument("guidance config: " + std::string(name) + " must be " +
                                 (strict ? "> " : ">= ") + std::to_string(low) + ", got " +
                                 std::to_string(value));
}

}  // namespace

std::string_view GuidanceModeName(GuidanceMode mode) {
  return mode == GuidanceMode::kBounded ? "bounded" : "direct";
}

Result<GuidanceMode> ParseGuidanceMode(std::string_view name) {
  if (name == "bounded") return GuidanceMode::kBounded;
  if (name == "direct") return GuidanceMode::kDirect;
  return Status::InvalidArgument("guidance mode must be 'bounded' or 'direct', got '" +
                                 std::string(name) + "'");
}

Status GuidanceConfig::Validate() const {
  if (steps < 1) {
    return Status::InvalidArgument("guidance config: steps must be >= 1, got " + std::to_string(steps));
  }
  if (k_pos < 0 || k_neg < 0) {
    return Status::InvalidArgument("guidance config: k_pos and k_neg must be >= 0, got " +
                                   std::to_string(k_pos) + " and " + std::to_string(k_neg));
  }
  // σ in [1e-6, 1e6] keeps 1/(2σ²) a finite float; λ, β and the temperature at most 1e6
  // keep every product of the field finite for inputs within kMaxGuidanceMagnitude.
  TF_RETURN_IF_ERROR(RequireAtLeast("sigma_pos", sigma_pos, kMinSigma, false));
  TF_RETURN_IF_ERROR(RequireAtMost("sigma_pos", sigma_pos, kMaxSigma));
  TF_RETURN_IF_ERROR(RequireAtLeast("sigma_neg", sigma_neg, kMinSigma, false));
  TF_RETURN_IF_ERROR(RequireAtMost("sigma_neg", sigma_neg, kMaxSigma));
  TF_RETURN_IF_ERROR(RequireAtLeast("lambda_max", lambda_max, 0.0f, false));
  TF_RETURN_IF_ERROR(RequireAtMost("lambda_max", lambda_max, kMaxGain));
  TF_RETURN_IF_ERROR(RequireAtLeast("beta_neg", beta_neg, 0.0f, false));
  TF_RETURN_IF_ERROR(RequireAtMost("beta_neg", beta_neg, kMaxGain));
  TF_RETURN_IF_ERROR(RequireAtLeast("t_cut", t_cut, 0.0f, false));
  if (!(t_cut < 1.0f)) {
    return Status::InvalidArgument("guidance config: t_cut must be < 1, got " + std::to_string(t_cut));
  }
  TF_RETURN_IF_ERROR(RequireAtLeast("c_pos", c_pos, 0.0f, false));
  TF_RETURN_IF_ERROR(RequireAtLeast("c_neg", c_neg, 0.0f, false));
  TF_RETURN_IF_ERROR(RequireAtLeast("c_total", c_total, 0.0f, false));
  TF_RETURN_IF_ERROR(RequireAtLeast("temperature", temperature, 0.0f, false));
  TF_RETURN_IF_ERROR(RequireAtMost("temperature", temperature, kMaxGain));
  TF_RETURN_IF_ERROR(RequireAtLeast("trust_gain", trust_gain, 0.0f, false));
  TF_RETURN_IF_ERROR(RequireAtMost("trust_gain", trust_gain, kMaxGain));
  TF_RETURN_IF_ERROR(RequireAtLeast("trust_similarity", trust_similarity, -1.0f, false));
  if (!(trust_similarity < 1.0f)) {
    return Status::InvalidArgument("guidance config: trust_similarity must be < 1, got " +
                                   std::to_string(trust_similarity));
  }
  if (mode != GuidanceMode::kBounded && mode != GuidanceMode::kDirect) {
    return Status::InvalidArgument("guidance config: unknown mode");
  }
  return Status::Ok();
}

float GuidanceConfig::Lambda(float t) const {
  if (!(t > t_cut)) return 0.0f;
  return lambda_max * (t - t_cut) / (1.0f - t_cut);
}

Result<GuidanceConfig> GuidancePreset(std::string_view name) {
  GuidanceConfig c;
  if (name == "reference") return c;
  if (name == "realworld") {
    c.k_pos = 8;
    c.k_neg = 8;
    c.c_total = 0.10f;
    return c;
  }
  return Status::InvalidArgument("guidance preset must be 'reference' or 'realworld', got '" + std::string(name) +
                                 "'");
}

Status ApplyGuidanceSetting(std::string_view key_value, GuidanceConfig* c) {
  const std::size_t eq = key_value.find('=');
  const auto bad = [&](const std::string& why) {
    return Status::InvalidArgument("guidance setting '" + std::string(key_value) + "': " + why);
  };
  if (eq == std::string_view::npos) return bad("expected key=value");
  const std::string key(key_value.substr(0, eq)), value(key_value.substr(eq + 1));
  if (key == "mode") {
    const Result<GuidanceMode> mode = ParseGuidanceMode(value);
    if (!mode.ok()) return bad("mode must be bounded or direct");
    c->mode = *mode;
    return Status::Ok();
  }
  int* ints[] = {&c->steps, &c->k_pos, &c->k_neg};
  const char* int_names[] = {"steps", "k_pos", "k_neg"};
  float* floats[] = {&c->sigma_pos, &c->sigma_neg, &c->lambda_max,  &c->beta_neg,        &c->t_cut, &c->c_pos,
                     &c->c_neg,     &c->c_total,   &c->temperature, &c->trust_gain, &c->trust_similarity};
  const char* float_names[] = {"sigma_pos", "sigma_neg",   "lambda_max", "beta_neg",        "t_cut", "c_pos",
                               "c_neg",     "c_total",     "temperature", "trust_gain", "trust_similarity"};
  std::size_t used = 0;
  for (std::size_t i = 0; i < std::size(ints); ++i) {
    if (key != int_names[i]) continue;
    long v = 0;
    try {
      v = std::stol(value, &used);
    } catch (const std::exception&) {
      used = 0;
    }
    if (value.empty() || used != value.size() || v < -1000000 || v > 1000000) return bad("not a whole number");
    *ints[i] = static_cast<int>(v);
    return Status::Ok();
  }
  for (std::size_t i = 0; i < std::size(floats); ++i) {
    if (key != float_names[i]) continue;
    double v = 0.0;
    try {
      v = std::stod(value, &used);
    } catch (const std::exception&) {
      used = 0;
    }
    if (value.empty() || used != value.size() || !std::isfinite(v)) return bad("not a finite number");
    *floats[i] = static_cast<float>(v);
    return Status::Ok();
  }
  return bad("unknown key (steps, k_pos, k_neg, sigma_pos, sigma_neg, lambda_max, beta_neg, t_cut, c_pos, "
             "c_neg, c_total, temperature, trust_gain, trust_similarity, mode)");
}

Status ChunkShape::Validate() const {
  if (horizon < 1 || dim < 1 || robot_dim < 1 || robot_dim > dim) {
    return Status::InvalidArgument("chunk shape must have H >= 1, d >= 1 and 1 <= d_robot <= d, got H=" +
                                   std::to_string(horizon) + " d=" + std::to_string(dim) +
                                   " d_robot=" + std::to_string(robot_dim));
  }
  return Status::Ok();
}

}  // namespace traceflow::guidance
