// Statistics of a load level (Samples, Level, percentiles) and the tables the run prints.
#pragma once

#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace traceflow::loadgen {

// The q-quantile (nearest rank) of `v`; NaN when empty.
double Percentile(std::vector<double> v, double q);

// What the sessions of a level measured (merged over sessions by Merge).
struct Samples {
  std::uint64_t sent = 0;
  std::uint64_t ok = 0;
  std::uint64_t timeouts = 0;    // no reply within the deadline
  std::uint64_t late_ticks = 0;  // control ticks skipped: the previous query was still out
  std::uint64_t reopens = 0;     // sessions reopened at a trace's end (not timed)
  std::map<std::string, std::uint64_t> errors;  // code name -> count
  std::vector<double> rtt_us, compute_us, server_us, overhead_us, wire_us;
  // compute_us by the query's place in its rollout, in buckets of kRolloutBucket queries:
  // the tracker advances every cursor a session holds, so the work may grow along a rollout.
  std::vector<std::vector<double>> compute_by_place;
  static constexpr std::uint64_t kRolloutBucket = 8;

  void AddComputeAt(std::uint64_t place, double compute) {
    const std::size_t b = static_cast<std::size_t>(place / kRolloutBucket);
    if (compute_by_place.size() <= b) compute_by_place.resize(b + 1);
    compute_by_place[b].push_back(compute);
  }

  void Merge(const Samples& o) {
    sent += o.sent;
    ok += o.ok;
    timeouts += o.timeouts;
    late_ticks += o.late_ticks;
    reopens += o.reopens;
    for (const auto& [k, v] : o.errors) errors[k] += v;
    for (auto [dst, src] : {std::pair{&rtt_us, &o.rtt_us}, std::pair{&compute_us, &o.compute_us},
                            std::pair{&server_us, &o.server_us}, std::pair{&overhead_us, &o.overhead_us},
                            std::pair{&wire_us, &o.wire_us}}) {
      dst->insert(dst->end(), src->begin(), src->end());
    }
    if (compute_by_place.size() < o.compute_by_place.size()) compute_by_place.resize(o.compute_by_place.size());
    for (std::size_t b = 0; b < o.compute_by_place.size(); ++b) {
      compute_by_place[b].insert(compute_by_place[b].end(), o.compute_by_place[b].begin(),
                                 o.compute_by_place[b].end());
    }
  }
  std::uint64_t ErrorCount() const {
    std::uint64_t n = 0;
    for (const auto& [k, v] : errors) n += v;
    return n;
  }
  std::uint64_t Misses() const { return timeouts + late_ticks + ErrorCount(); }
};

// One load level: its shape and its samples.
struct Level {
  int sessions = 0;
  double rate_hz = 0;  // per session
  double duration_s = 0;
  double loadavg = 0;  // 1-minute load average at the end (other processes share the cores)
  Samples s;
};

// The 1-minute load average.
double LoadAverage();

// "CODE=n,..." of the error replies, "-" when none.
std::string ErrorsString(const Samples& s);
// The level table: its header, then one row per level.
void PrintLevelHeader();
// Engine compute by the query's place in its rollout (1-based query numbers).
void PrintComputeByPlace(const Level& l);
void PrintLevel(const Level& l);
// The output of a shell command, trailing blanks removed.
std::string Shell(const char* cmd);
// The machine: cores, CPU, load, memory.
void PrintMachine();

}  // namespace traceflow::loadgen
