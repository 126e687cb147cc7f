// Benchmark of step (1) of a session query (ProgressTracker::AdvanceAll, SPEC §5): every
// cursor a session tracks moves by local state matching, reading n_exec + radius + 1 step
// keys of its trace. The work grows with the number of tracked traces, so this prints the
// cost per tracked trace and, for the paper-scale bank (600 success traces of 313 steps at
// 1024 dims), the worst case of a session that has tracked all of them.
//
//   build-rel/bench/progress_tracker_bench
//
// The rows read differ from one iteration to the next (eight cursor sets drawn in turn, 8 ×
// 600 × 64 KiB > the last-level cache), as they do for concurrent sessions: the figure is the
// cold-row cost, not the cost of rows a previous iteration left in the cache.
#include <cstdio>
#include <random>
#include <unordered_map>
#include <vector>

#include <benchmark/benchmark.h>

#include "bank/progress_tracker.h"

namespace tb = traceflow::bank;

namespace {

constexpr int kTraces = 600;  // the success traces of the paper-scale bank (800, 25 % failures)
constexpr int kSteps = 313;
constexpr int kDim = 1024;
constexpr int kNExec = 5;
constexpr int kCursorSets = 8;

class Bank : public tb::TraceProvider {
 public:
  Bank() {
    std::mt19937 rng(7);
    std::normal_distribution<float> normal(0.0f, 1.0f);
    keys_.resize(kTraces);
    progress_.resize(kTraces);
    for (int t = 0; t < kTraces; ++t) {
      auto& k = keys_[static_cast<std::size_t>(t)];
      k.resize(static_cast<std::size_t>(kSteps) * kDim);
      for (float& x : k) x = normal(rng) / 32.0f;  // about unit norm at 1024 dims
      auto& p = progress_[static_cast<std::size_t>(t)];
      p.resize(kSteps);
      for (int s = 0; s < kSteps; ++s) p[static_cast<std::size_t>(s)] = static_cast<float>(s) / (kSteps - 1);
      tb::TraceSteps steps;
      steps.trace_id = t + 1;
      steps.length = kSteps;
      steps.key_dim = kDim;
      steps.keys = k.data();
      steps.progress = p.data();
      steps_.emplace(steps.trace_id, steps);
    }
  }
  const tb::TraceSteps* Find(std::int64_t trace_id) const override {
    auto it = steps_.find(trace_id);
    return it == steps_.end() ? nullptr : &it->second;
  }

 private:
  std::vector<std::vector<float>> keys_, progress_;
  std::unordered_map<std::int64_t, tb::TraceSteps> steps_;
};

Bank& TheBank() {
  static Bank bank;
  return bank;
}

// Sessions tracking the first `tracked` traces, cursors at random steps far enough from the
// end that every window has n_exec + radius + 1 rows.
std::vector<tb::ProgressTracker> Sessions(int tracked) {
  std::mt19937 rng(static_cast<unsigned>(tracked));
  std::uniform_int_distribution<int> step(0, kSteps - 1 - kNExec - tb::TrackerConfig{}.radius);
  std::vector<tb::ProgressTracker> sessions;
  for (int i = 0; i < kCursorSets; ++i) {
    tb::ProgressTracker s;
    for (int t = 0; t < tracked; ++t) s.StartOrGet(t + 1, step(rng), kSteps);
    sessions.push_back(std::move(s));
  }
  return sessions;
}

void BM_AdvanceAll(benchmark::State& state) {
  const int tracked = static_cast<int>(state.range(0));
  const Bank& bank = TheBank();
  const std::vector<tb::ProgressTracker> sessions = Sessions(tracked);
  std::mt19937 rng(3);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::vector<float> z(kDim);
  for (float& x : z) x = normal(rng) / 32.0f;
  std::size_t i = 0;
  for (auto _ : state) {
    tb::ProgressTracker next = sessions[i++ % sessions.size()];  // as RetrieveForSession does
    const auto s = next.AdvanceAll(z.data(), kDim, kNExec, bank);
    if (!s.ok()) {
      state.SkipWithError(s.ToString().c_str());
      return;
    }
    benchmark::DoNotOptimize(next.cursors().data());
  }
  const double rows = static_cast<double>(tracked) * (kNExec + tb::TrackerConfig{}.radius + 1);
  // Seconds per tracked trace (Google Benchmark prints it with a unit prefix: "3.1u" = 3.1 us).
  state.counters["per_trace"] = benchmark::Counter(
      static_cast<double>(tracked) * static_cast<double>(state.iterations()),
      benchmark::Counter::kIsRate | benchmark::Counter::kInvert);
  state.SetBytesProcessed(static_cast<std::int64_t>(state.iterations()) *
                          static_cast<std::int64_t>(rows * kDim * sizeof(float)));
}
BENCHMARK(BM_AdvanceAll)->Arg(16)->Arg(64)->Arg(256)->Arg(600)->ArgName("tracked")->Unit(benchmark::kMicrosecond);

}  // namespace

BENCHMARK_MAIN();
