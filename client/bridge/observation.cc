#include "client/bridge/observation.h"

namespace traceflow::bridge {

ObservationArray& Observation::Array(std::string_view key, ObservationArray::Dtype dtype,
                                     std::initializer_list<std::int64_t> shape) {
  for (ObservationArray& a : arrays) {
    if (a.key == key) return a;
  }
  ObservationArray& a = arrays.emplace_back();
  a.key = std::string(key);
  a.dtype = dtype;
  std::int64_t n = 1;
  for (std::int64_t s : shape) n *= s;
  a.shape.assign(shape.begin(), shape.end());
  if (dtype == ObservationArray::Dtype::kFloat32) {
    a.f32.assign(static_cast<std::size_t>(n), 0.0f);
  } else {
    a.u8.assign(static_cast<std::size_t>(n), 0);
  }
  return a;
}

void Observation::SetString(std::string_view key, std::string_view value) {
  for (auto& [k, v] : strings) {
    if (k == key) {
      v.assign(value.data(), value.size());  // within its capacity: no allocation
      return;
    }
  }
  strings.emplace_back(std::string(key), std::string(value));
}

void Observation::SetInt(std::string_view key, std::int64_t value) {
  for (auto& [k, v] : ints) {
    if (k == key) {
      v = value;
      return;
    }
  }
  ints.emplace_back(std::string(key), value);
}

const ObservationArray* Observation::Find(std::string_view key) const {
  for (const ObservationArray& a : arrays) {
    if (a.key == key) return &a;
  }
  return nullptr;
}

std::int64_t Observation::IntOr(std::string_view key, std::int64_t fallback) const {
  for (const auto& [k, v] : ints) {
    if (k == key) return v;
  }
  return fallback;
}

}  // namespace traceflow::bridge
