// The synthetic bank: deterministic keys of demonstrations at the paper's scale (KeyModel),
// and its import over the wire (BuildBank).
#pragma once

#include <cstdint>
#include <functional>
#include <initializer_list>
#include <optional>
#include <string>
#include <vector>

#include "bench/loadgen/connection.h"
#include "bench/loadgen/key_model.h"
#include "bench/loadgen/options.h"

namespace traceflow::loadgen {

void SetTensor(v1::Tensor* t, std::initializer_list<std::int64_t> shape, std::size_t count,
               const std::function<void(float*)>& fill);

struct BankShape {
  int traces = 0;
  int failures = 0;
  std::int64_t anchors = 0;
  double key_bytes = 0;
  double import_s = 0;
  double mb_per_s = 0;
};

// Whether trace `trace` of `traces` is one of the `failures` failures.
bool IsFailure(int trace, int failures, int traces);

// The task of a trace: "task-<trace mod tasks>".
std::string TaskName(int trace, int tasks);

// Creates bank `bank` and imports `n_traces` traces; nullopt (after printing why) on an error.
std::optional<BankShape> BuildBank(Connection& conn, const Options& o, const std::string& bank, const KeyModel& km,
                                   int n_traces);

}  // namespace traceflow::loadgen
