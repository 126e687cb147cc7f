#include "client/bridge/observation.h"

namespace traceflow::bridge {

ObservationArray& Observation::Array(const std::string& key, ObservationArray::Dtype dtype,
                                     std::vector<std::int64_t> shape) {
  for (ObservationArray& a : arrays) {
    if (a.key == key) return a;
  }
  ObservationArray& a = arrays.emplace_back();
  a.key = key;
  a.dtype = dtype;
  std::int64_t n = 1;
  for (std::int64_t s : shape) n *= s;
  a.shape = std::move(shape);
  if (dtype == ObservationArray::Dtype::kFloat32) {
    a.f32.assign(static_cast<std::size_t>(n), 0.0f);
  } else {
    a.u8.assign(static_cast<std::size_t>(n), 0);
  }
  return a;
}

void Observation::SetString(const std::string& key, const std::string& value) {
  for (auto& [k, v] : strings) {
    if (k == key) {
      v = value;  // same length: no allocation
      return;
    }
  }
  strings.emplace_back(key, value);
}

void Observation::SetInt(const std::string& key, std::int64_t value) {
  for (auto& [k, v] : ints) {
    if (k == key) {
      v = value;
      return;
    }
  }
  ints.emplace_back(key, value);
}

const ObservationArray* Observation::Find(const std::string& key) const {
  for (const ObservationArray& a : arrays) {
    if (a.key == key) return &a;
  }
  return nullptr;
}

std::int64_t Observation::IntOr(const std::string& key, std::int64_t fallback) const {
  for (const auto& [k, v] : ints) {
    if (k == key) return v;
  }
  return fallback;
}

}  // namespace traceflow::bridge
