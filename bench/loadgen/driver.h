// The client driver: sessions as robots' control loops, each a thread with its own DEALER,
// querying at a fixed rate (RunLevel), and the transport floor (MeasureHealth).
#pragma once

#include <cstdint>
#include <optional>
#include <string>

#include <zmq.hpp>

#include "bench/loadgen/connection.h"
#include "bench/loadgen/options.h"
#include "bench/loadgen/report.h"
#include "bench/loadgen/workload.h"

namespace traceflow::loadgen {

// What every session of a run shares (the options, the ZeroMQ context, the bank).
struct LoadContext {
  const Options* o;
  zmq::context_t* ctx;
  std::string endpoint;
  std::string bank;
  KeyModel km;
  int n_traces;
  int failures;
};

// Opens a session on the task of `trace`; nullopt (after printing why) on an error.
std::optional<std::uint64_t> OpenSession(Connection& conn, const LoadContext& lc, int trace);

// One session: a robot that follows a stored success trace (its state near, not on, that
// trace) at a fixed rate; at the trace's end it starts a new rollout (a new session).
// With `health_only` it sends empty Health calls at the same cadence instead: the transport
// floor under the same pacing (idle threads wake up for every call, as they do for Retrieve).
void RunHealthSession(const LoadContext& lc, int index, double rate_hz, Clock::time_point start,
                      Clock::time_point end, Samples* out);

// With `health_out`, every other tick sends an empty Health instead of a Retrieve and records
// it there: the A/B pair for the transport overhead, under the same pacing and the same
// machine noise.
void RunSession(const LoadContext& lc, int index, double rate_hz, Clock::time_point start, Clock::time_point end,
                Samples* out, Samples* health_out);

// `sessions` concurrent sessions at `rate_hz` each for `duration_s`.
Level RunLevel(const LoadContext& lc, int sessions, double rate_hz, double duration_s, bool health_only = false,
               Samples* health_ab = nullptr);

// The transport floor: round trips of sequential empty Health calls.
struct Floor {
  double p50_us = 0, p99_us = 0, mean_us = 0;
  int n = 0;
};

// `calls` sequential Health calls; nullopt (after printing why) when one fails.
std::optional<Floor> MeasureHealth(Connection& conn, int calls);

}  // namespace traceflow::loadgen
