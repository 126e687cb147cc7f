// What the bridge sends the policy server besides its own traceflow/* keys: the
// observation map the policy expects (SPEC §11), as named float32 / uint8 arrays and
// strings. Buffers are filled in place: once their sizes are set (the first fill), filling
// again does not allocate, so the control loop can build a request every chunk.
//
// Thread safety: plain values.
#pragma once

#include <cstdint>
#include <initializer_list>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "client/bridge/robot_arm.h"
#include "common/status.h"

namespace traceflow::bridge {

struct ObservationArray {
  enum class Dtype { kFloat32, kUint8 };
  std::string key;
  Dtype dtype = Dtype::kFloat32;
  std::vector<std::int64_t> shape;
  std::vector<float> f32;         // when kFloat32: product(shape) values, row-major
  std::vector<std::uint8_t> u8;   // when kUint8
};

struct Observation {
  std::vector<ObservationArray> arrays;
  std::vector<std::pair<std::string, std::string>> strings;  // e.g. {"prompt", "pack the fruits"}
  std::vector<std::pair<std::string, std::int64_t>> ints;     // integer scalars, e.g. {"observation/step", 12}

  // The array named `key`, created (with that dtype and shape) when missing. Finding an
  // existing one does not allocate (views and an initializer list, no temporaries).
  ObservationArray& Array(std::string_view key, ObservationArray::Dtype dtype, std::initializer_list<std::int64_t> shape);
  // Sets the string `key` (no allocation once it exists with a value at least as long).
  void SetString(std::string_view key, std::string_view value);
  // Sets the integer `key`.
  void SetInt(std::string_view key, std::int64_t value);
  // The array named `key`, or null.
  const ObservationArray* Find(std::string_view key) const;
  // The integer named `key`, or `fallback`.
  std::int64_t IntOr(std::string_view key, std::int64_t fallback) const;
};

// The world the control loop runs in: it builds observations, advances after each tick and
// says when the episode is over (the simulated scene; on a robot, cameras + arm state).
class EpisodeTask {
 public:
  virtual ~EpisodeTask() = default;
  // Writes the observation for a chunk request, given the arm's latest state.
  virtual Status Fill(const ArmState& arm, Observation* observation) = 0;
  // Called once per tick after the command went out (the scene steps here); `row_sent`
  // says whether a chunk row went to the arm this tick (false: it held).
  virtual Status AfterTick(const ArmState& arm, bool row_sent) = 0;
  // True when the episode is over (success check reached, or the task's own limit).
  virtual bool done() const = 0;
};

}  // namespace traceflow::bridge
