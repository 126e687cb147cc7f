#include "sim/packing_mock/mixture_policy.h"

#include <algorithm>
#include <cmath>
#include <string>
#include <utility>

namespace traceflow::mock {

Result<MixturePolicy> MixturePolicy::Create(std::vector<MixtureComponent> components, std::size_t dim) {
  if (components.empty()) return Status::InvalidArgument("MixturePolicy: no component");
  if (dim == 0) return Status::InvalidArgument("MixturePolicy: dim must be > 0");
  double total = 0.0;
  for (std::size_t k = 0; k < components.size(); ++k) {
    const MixtureComponent& c = components[k];
    const std::string where = "MixturePolicy: component " + std::to_string(k);
    if (c.mean.size() != dim) {
      return Status::InvalidArgument(where + " has " + std::to_string(c.mean.size()) + " floats, want " +
                                     std::to_string(dim));
    }
    for (float x : c.mean) {
      if (!std::isfinite(x)) return Status::InvalidArgument(where + ": mean holds NaN/Inf");
    }
    if (!std::isfinite(c.weight) || c.weight <= 0.0) {
      return Status::InvalidArgument(where + ": weight must be finite and > 0, got " +
                                     std::to_string(c.weight));
    }
    if (!std::isfinite(c.stddev) || c.stddev <= 0.0) {
      return Status::InvalidArgument(where + ": std must be finite and > 0, got " + std::to_string(c.stddev));
    }
    total += c.weight;
  }
  if (!std::isfinite(total)) return Status::InvalidArgument("MixturePolicy: weights overflow");
  for (MixtureComponent& c : components) c.weight /= total;
  return MixturePolicy(std::move(components), dim);
}

Status MixturePolicy::Evaluate(const float* a_t, float t_in, double* r, float* v) const {
  if (!std::isfinite(t_in) || t_in < 0.0f || t_in > 1.0f) {
    return Status::InvalidArgument("MixturePolicy: t must be in [0, 1], got " + std::to_string(t_in));
  }
  for (std::size_t i = 0; i < dim_; ++i) {
    if (!std::isfinite(a_t[i])) return Status::InvalidArgument("MixturePolicy: A_t holds NaN/Inf");
  }
  const double t = t_in;
  const double u = 1.0 - t;
  const double d = static_cast<double>(dim_);
  const std::size_t n = components_.size();
  // log r_k = log w_k − D/2 log var_k − ‖A − (1−t) mu_k‖² / (2 var_k) + const.
  std::vector<double> var(n);
  double max_log = -INFINITY;
  for (std::size_t k = 0; k < n; ++k) {
    const MixtureComponent& c = components_[k];
    var[k] = u * u * c.stddev * c.stddev + t * t;  // >= min(s_k², 1)/2 > 0 on [0, 1]
    double sq = 0.0;
    for (std::size_t i = 0; i < dim_; ++i) {
      const double e = a_t[i] - u * c.mean[i];
      sq += e * e;
    }
    r[k] = std::log(c.weight) - 0.5 * d * std::log(var[k]) - sq / (2.0 * var[k]);
    max_log = std::max(max_log, r[k]);
  }
  double sum = 0.0;
  for (std::size_t k = 0; k < n; ++k) {
    r[k] = std::exp(r[k] - max_log);
    sum += r[k];
  }
  for (std::size_t k = 0; k < n; ++k) r[k] /= sum;
  if (v == nullptr) return Status::Ok();
  // v = sum_k r_k (E[noise|k] − E[A_0|k]) with
  //   E[noise|k] = t/var_k (A − (1−t) mu_k),  E[A_0|k] = mu_k + (1−t) s_k²/var_k (A − (1−t) mu_k).
  for (std::size_t i = 0; i < dim_; ++i) {
    double acc = 0.0;
    for (std::size_t k = 0; k < n; ++k) {
      if (r[k] == 0.0) continue;
      const MixtureComponent& c = components_[k];
      const double e = a_t[i] - u * c.mean[i];
      const double noise = t / var[k] * e;
      const double action = c.mean[i] + u * c.stddev * c.stddev / var[k] * e;
      acc += r[k] * (noise - action);
    }
    v[i] = static_cast<float>(acc);
    if (!std::isfinite(v[i])) return Status::InvalidArgument("MixturePolicy: velocity overflows float32");
  }
  return Status::Ok();
}

Status MixturePolicy::Velocity(const float* a_t, float t, float* v) const {
  std::vector<double> r(components_.size());
  std::vector<float> out(dim_);
  TF_RETURN_IF_ERROR(Evaluate(a_t, t, r.data(), out.data()));
  std::copy(out.begin(), out.end(), v);
  return Status::Ok();
}

Status MixturePolicy::Posterior(const float* a_t, float t, double* r) const {
  std::vector<double> tmp(components_.size());
  TF_RETURN_IF_ERROR(Evaluate(a_t, t, tmp.data(), nullptr));
  std::copy(tmp.begin(), tmp.end(), r);
  return Status::Ok();
}

guidance::VelocityFn MixturePolicy::AsVelocityFn() const {
  return [this](const float* a_t, float t, float* v) { return Velocity(a_t, t, v); };
}

}  // namespace traceflow::mock
