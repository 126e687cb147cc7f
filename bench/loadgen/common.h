// What the load generator's parts share: the wire types and the clock.
#pragma once

#include <chrono>

#include "traceflow/v1/envelope.pb.h"
#include "traceflow/v1/tensor.pb.h"
#include "traceflow/v1/tracebank.pb.h"

namespace traceflow::loadgen {

namespace v1 = traceflow::v1;
using Clock = std::chrono::steady_clock;
using std::chrono::duration;
using std::chrono::duration_cast;
using std::chrono::microseconds;
using std::chrono::milliseconds;

}  // namespace traceflow::loadgen
