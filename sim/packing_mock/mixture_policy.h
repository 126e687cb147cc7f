// MixturePolicy: a frozen "action expert" whose velocity field is exact. The action chunk
// A_0 follows a Gaussian mixture sum_k w_k N(mu_k, s_k^2 I) over R^D (D = H·d), and the
// field is the closed-form flow-matching velocity of the linear path
//   A_t = t·noise + (1 − t)·A_0,  noise ~ N(0, I)   (openpi: t = 1 noise, t = 0 action),
//   v(A_t, t) = E[noise − A_0 | A_t] = sum_k r_k (E[noise | A_t, k] − E[A_0 | A_t, k]),
// so that the Euler loop A ← A − Δt·v samples the mixture (docs/mock-policy.md derives it).
// Math in double, float32 in and out; posteriors r_k in log space (log-sum-exp).
//
// Thread safety: immutable after Create; Velocity and Posterior are const, keep no scratch
// in the object and may run concurrently from any number of threads.
#pragma once

#include <cstddef>
#include <vector>

#include "common/status.h"
#include "guidance/euler_sampler.h"

namespace traceflow::mock {

// One mode of the action distribution.
struct MixtureComponent {
  std::vector<float> mean;  // mu_k: D floats (an H×d chunk, row-major, the policy's coordinates)
  double weight = 1.0;      // w_k > 0, unnormalized (Create normalizes)
  double stddev = 0.03;     // s_k > 0: isotropic std of the mode, same units as `mean`
};

class MixturePolicy {
 public:
  // Validates and normalizes the weights. INVALID_ARGUMENT when there is no component, a
  // mean is not `dim` floats or holds NaN/Inf, a weight is not finite and > 0, or a std is
  // not finite and > 0 (s_k > 0 keeps the t → 0 limit well defined).
  static Result<MixturePolicy> Create(std::vector<MixtureComponent> components, std::size_t dim);

  // Writes v(A_t, t) (dim floats) into `v`. INVALID_ARGUMENT when `a_t` holds NaN/Inf or
  // t is not in [0, 1], or when the velocity overflows float32 (|A_t| near FLT_MAX); `v`
  // is then left untouched: a non-finite velocity is never written.
  Status Velocity(const float* a_t, float t, float* v) const;

  // Writes the posterior r_k(A_t, t) (size() doubles, summing to 1) into `r`. Same errors.
  Status Posterior(const float* a_t, float t, double* r) const;

  // The velocity as the sampler's callback. The policy must outlive the function.
  guidance::VelocityFn AsVelocityFn() const;

  // Floats per chunk (D).
  std::size_t dim() const { return dim_; }
  // Number of components.
  std::size_t size() const { return components_.size(); }
  // Component k, its weight normalized to sum to 1.
  const MixtureComponent& component(std::size_t k) const { return components_[k]; }

 private:
  MixturePolicy(std::vector<MixtureComponent> components, std::size_t dim)
      : components_(std::move(components)), dim_(dim) {}

  // Shared body of Velocity and Posterior: r (size()) and, if v != nullptr, the velocity.
  Status Evaluate(const float* a_t, float t, double* r, float* v) const;

  std::vector<MixtureComponent> components_;
  std::size_t dim_ = 0;
};

}  // namespace traceflow::mock
