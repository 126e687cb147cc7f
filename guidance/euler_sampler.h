// EulerSampler: the flow-matching Euler loop of the frozen policy, with optional TraceFlow
// guidance (SPEC §2.5). Time runs from t = 1 (Gaussian noise) to t = 0 (the action chunk),
// openpi's convention: v ≈ noise − action, and A_{t−Δt} = A_t − Δt (v + g).
//
// The sampler owns no model: the caller supplies the base velocity v_base(A_t, t).
// One sampler serves one thread at a time (it reuses scratch buffers).
#pragma once

#include <functional>
#include <vector>

#include "common/status.h"
#include "guidance/guidance_config.h"
#include "guidance/guidance_field.h"

namespace traceflow::guidance {

// The policy's base velocity: reads A_t (H×d) at solver time t, writes v (H×d).
// A non-OK status aborts the sample and is returned to the caller.
using VelocityFn = std::function<Status(const float* a_t, float t, float* v)>;

class EulerSampler {
 public:
  // Validates config (its `steps` sets Δt = 1/steps) and shape.
  static Result<EulerSampler> Create(const GuidanceConfig& config, ChunkShape shape);

  // Integrates from `noise` (A_1, H×d) to t = 0 and writes the chunk A_0 to `out` (H×d).
  // `field` null runs the base policy alone. `records`, if non-null, receives one
  // StepRecord per Euler step, in order. The steps are at t_k = (steps − k)/steps.
  // INVALID_ARGUMENT when the noise, a base velocity or the result holds NaN/Inf: a
  // non-finite chunk is never written to `out`.
  Status Sample(const VelocityFn& velocity, const float* noise, GuidanceField* field, float* out,
                std::vector<StepRecord>* records);

  const GuidanceConfig& config() const { return config_; }
  const ChunkShape& shape() const { return shape_; }

 private:
  EulerSampler(const GuidanceConfig& config, ChunkShape shape);

  GuidanceConfig config_;
  ChunkShape shape_;
  std::vector<float> a_;
  std::vector<float> v_;
  std::vector<float> g_;
};

}  // namespace traceflow::guidance
