#include "guidance/euler_sampler.h"

#include <algorithm>
#include <string>

#include "common/finite.h"

namespace traceflow::guidance {

EulerSampler::EulerSampler(const GuidanceConfig& config, ChunkShape shape)
    : config_(config), shape_(shape), a_(shape.size()), v_(shape.size()), g_(shape.size()) {}

Result<EulerSampler> EulerSampler::Create(const GuidanceConfig& config, ChunkShape shape) {
  TF_RETURN_IF_ERROR(config.Validate());
  TF_RETURN_IF_ERROR(shape.Validate());
  return EulerSampler(config, shape);
}

Status EulerSampler::Sample(const VelocityFn& velocity, const float* noise, GuidanceField* field,
                            float* out, std::vector<StepRecord>* records) {
  const std::size_t n = shape_.size();
  if (!velocity) return Status::InvalidArgument("no base velocity function");
  if (field != nullptr && (field->shape().horizon != shape_.horizon || field->shape().dim != shape_.dim ||
                           field->shape().robot_dim != shape_.robot_dim)) {
    return Status::InvalidArgument("guidance field and sampler disagree on the chunk shape");
  }
  TF_RETURN_IF_ERROR(CheckFinite(noise, n, "initial noise A_1"));
  if (records != nullptr) {
    records->clear();
    records->reserve(static_cast<std::size_t>(config_.steps));
  }

  std::copy(noise, noise + n, a_.begin());
  const float dt = 1.0f / static_cast<float>(config_.steps);
  for (int k = 0; k < config_.steps; ++k) {
    const float t = static_cast<float>(config_.steps - k) / static_cast<float>(config_.steps);
    TF_RETURN_IF_ERROR(velocity(a_.data(), t, v_.data()).WithContext("base velocity"));
    const std::size_t bad = FirstNonFinite(v_.data(), n);
    if (bad != n) {
      return Status::InvalidArgument("base velocity at t=" + std::to_string(t) +
                                     " holds a non-finite value at flat index " + std::to_string(bad));
    }
    StepRecord rec;
    if (field != nullptr) {
      TF_RETURN_IF_ERROR(field->Compute(a_.data(), t, v_.data(), g_.data(), &rec));
    } else {
      rec.t = t;
      rec.v_norm = ActiveBlockNorm(shape_, v_.data());
      std::fill(g_.begin(), g_.end(), 0.0f);
    }
    for (std::size_t i = 0; i < n; ++i) a_[i] -= dt * (v_[i] + g_[i]);
    if (records != nullptr) records->push_back(rec);
  }
  TF_RETURN_IF_ERROR(CheckFinite(a_.data(), n, "sampled chunk"));
  std::copy(a_.begin(), a_.end(), out);
  return Status::Ok();
}

}  // namespace traceflow::guidance
