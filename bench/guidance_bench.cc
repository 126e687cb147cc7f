// Benchmark of one guided Euler step (GuidanceField::Compute) against the memory-bound
// limit: a single pass that reads every retrieved window once, measured in the same run.
// The step runs with each score kernel (ScoreKernel): the fused pass (the default), the
// same pass built for the baseline ISA, and the two-pass kernel it replaced.
//
//   build/bench/guidance_bench            (prints Google Benchmark's table, then the ratios)
//
// Target (issue 14, item 4): one step costs at most 2x the single pass at pi0 shape.
#include <algorithm>
#include <cstdio>
#include <cstring>
#include <map>
#include <random>
#include <string>
#include <vector>

#include <benchmark/benchmark.h>

#include "guidance/guidance_field.h"

namespace tg = traceflow::guidance;

namespace {

struct Workload {
  tg::ChunkShape shape;
  int k_pos, k_neg;
  // Cache-line aligned, as the density's own copies: neither side pays for split loads.
  tg::AlignedFloats a, v, pos, sims, neg;

  Workload(tg::ChunkShape s, int kp, int kn) : shape(s), k_pos(kp), k_neg(kn) {
    std::mt19937 rng(42);
    std::normal_distribution<float> normal(0.0f, 1.0f);
    const std::size_t n = shape.size();
    a.resize(n);
    v.resize(n);
    for (float& x : a) x = normal(rng);
    for (float& x : v) x = normal(rng);
    pos.resize(static_cast<std::size_t>(kp) * n);
    neg.resize(static_cast<std::size_t>(kn) * n);
    for (std::size_t i = 0; i < pos.size(); ++i) pos[i] = a[i % n] + 0.1f * normal(rng);
    for (std::size_t i = 0; i < neg.size(); ++i) neg[i] = a[i % n] + 0.1f * normal(rng);
    sims.assign(kp, 0.8f);
  }
  double window_bytes() const {
    return static_cast<double>(k_pos + k_neg) * shape.horizon * shape.robot_dim * sizeof(float);
  }
};

Workload& Get(int which) {
  static Workload large({50, 32, 32}, 16, 8);  // pi0: H=50, d=32, K+=16, K-=8
  static Workload small({10, 7, 7}, 16, 8);    // pi0.5-LIBERO-like: H=10, d=7
  return which == 0 ? large : small;
}

// range(1) picks the score kernel; the last one is the two-pass kernel the others replace.
constexpr tg::ScoreKernel kKernels[] = {tg::ScoreKernel::kFused, tg::ScoreKernel::kFusedPortable,
                                        tg::ScoreKernel::kTwoPass};
constexpr int kNumKernels = 3;
constexpr const char* kKernelNames[] = {"fused (new)", "fused, baseline ISA", "two-pass (old)"};

void BM_GuidedStep(benchmark::State& state) {
  Workload& w = Get(static_cast<int>(state.range(0)));
  auto field = tg::GuidanceField::Create(tg::GuidanceConfig{}, w.shape,
                                         {w.pos.data(), w.sims.data(), static_cast<std::size_t>(w.k_pos)},
                                         {w.neg.data(), nullptr, static_cast<std::size_t>(w.k_neg)});
  if (!field.ok()) {
    state.SkipWithError(field.status().ToString().c_str());
    return;
  }
  field->set_score_kernel(kKernels[state.range(1)]);
  std::vector<float> g(w.shape.size());
  tg::StepRecord rec;
  for (auto _ : state) {
    traceflow::Status s = field->Compute(w.a.data(), 0.9f, w.v.data(), g.data(), &rec);
    benchmark::DoNotOptimize(s);
    benchmark::DoNotOptimize(g.data());
    benchmark::ClobberMemory();
  }
  state.counters["window_bytes"] = w.window_bytes();
  state.SetBytesProcessed(static_cast<int64_t>(state.iterations() * w.window_bytes()));
}

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__)
#define TF_BENCH_MULTIVERSION __attribute__((target_clones("avx2", "default")))
#else
#define TF_BENCH_MULTIVERSION
#endif

using V8 = float __attribute__((vector_size(32)));

// A plain streaming sum of n floats with four independent 8-lane chains, compiled with the
// same ISA dispatch (AVX2 or SSE2) as the guidance kernels.
TF_BENCH_MULTIVERSION float StreamSum(const float* x, std::size_t n) {
  V8 s0{}, s1{}, s2{}, s3{};
  std::size_t i = 0;
  for (; i + 32 <= n; i += 32) {
    V8 v0, v1, v2, v3;
    std::memcpy(&v0, x + i, 32);
    std::memcpy(&v1, x + i + 8, 32);
    std::memcpy(&v2, x + i + 16, 32);
    std::memcpy(&v3, x + i + 24, 32);
    s0 += v0;
    s1 += v1;
    s2 += v2;
    s3 += v3;
  }
  V8 s = (s0 + s1) + (s2 + s3);
  float lanes[8];
  std::memcpy(lanes, &s, 32);
  float total = 0.0f;
  for (float l : lanes) total += l;
  for (; i < n; ++i) total += x[i];
  return total;
}

// The memory-bound limit: read the active block of every window once (a plain sum), with
// the same ISA as the step (one flat pass when d_robot == d, row by row otherwise).
void BM_ReadWindowsOnce(benchmark::State& state) {
  Workload& w = Get(static_cast<int>(state.range(0)));
  const std::size_t n = w.shape.size();
  const bool flat = w.shape.robot_dim == w.shape.dim;
  auto sum_all = [&](const tg::AlignedFloats& windows, int count) {
    if (flat) return StreamSum(windows.data(), static_cast<std::size_t>(count) * n);
    float total = 0.0f;
    for (int i = 0; i < count; ++i) {
      for (int h = 0; h < w.shape.horizon; ++h) {
        total += StreamSum(windows.data() + i * n + static_cast<std::size_t>(h) * w.shape.dim,
                           static_cast<std::size_t>(w.shape.robot_dim));
      }
    }
    return total;
  };
  for (auto _ : state) {
    float total = sum_all(w.pos, w.k_pos) + sum_all(w.neg, w.k_neg);
    benchmark::DoNotOptimize(total);
  }
  state.counters["window_bytes"] = w.window_bytes();
  state.SetBytesProcessed(static_cast<int64_t>(state.iterations() * w.window_bytes()));
}

// The L1 probe: the score of one density of kProbeWindows success windows at pi0 shape
// (25.6 kB, which stay in L1 between iterations) against a sum over the same windows. With
// no L2 traffic left, what remains is the arithmetic and the loads from L1 of the dot
// products and the weighted sum, per window element, against one load and add: a floor for
// the ratio of the full step, which also reads its windows from L2 and runs the per-step
// passes. range(0): the kernel as in BM_GuidedStep.
constexpr int kProbeWindows = 4;

void BM_ScoreInL1(benchmark::State& state) {
  Workload& w = Get(0);
  std::vector<float> log_prior(kProbeWindows, 0.0f);
  tg::KernelDensity density(w.shape, w.pos.data(), log_prior.data(), kProbeWindows, 0.3f);
  density.set_score_kernel(kKernels[state.range(0)]);
  std::vector<float> score(w.shape.size());
  for (auto _ : state) {
    float norm = density.Score(w.a.data(), -0.2f, score.data());
    benchmark::DoNotOptimize(norm);
    benchmark::DoNotOptimize(score.data());
    benchmark::ClobberMemory();
  }
}

void BM_ReadInL1(benchmark::State& state) {
  Workload& w = Get(0);
  for (auto _ : state) {
    float total = StreamSum(w.pos.data(), static_cast<std::size_t>(kProbeWindows) * w.shape.size());
    benchmark::DoNotOptimize(total);
  }
}

BENCHMARK(BM_GuidedStep)->ArgsProduct({{0, 1}, {0, 1, 2}})->ArgNames({"shape", "kernel"});
BENCHMARK(BM_ReadWindowsOnce)->Arg(0)->Arg(1)->ArgName("shape");
BENCHMARK(BM_ScoreInL1)->Arg(0)->Arg(2)->ArgName("kernel");
BENCHMARK(BM_ReadInL1);

// Collects per-iteration times so that the ratio is printed from the same run.
class RatioReporter : public benchmark::ConsoleReporter {
 public:
  void ReportRuns(const std::vector<Run>& runs) override {
    for (const Run& r : runs) {
      if (r.run_type == Run::RT_Iteration && r.iterations > 0) {
        // Keyed without the repetition: repetitions add up to a mean and a minimum.
        const std::string key = r.run_name.function_name + "/" + r.run_name.args;
        real_[key].Add(r.GetAdjustedRealTime());
        cpu_[key].Add(r.GetAdjustedCPUTime());
      }
    }
    ConsoleReporter::ReportRuns(runs);
  }

  // One line per shape and kernel, from the same run: the mean over repetitions and in
  // brackets the fastest repetition, in real time (what Google Benchmark's table shows) and
  // in CPU time (which leaves out the time a shared VM kept the thread waiting); ratios are
  // of means [of the fastest runs].
  void PrintRatios() const {
    const char* names[] = {"H=50 d=32 K+=16 K-=8", "H=10 d=7 K+=16 K-=8"};
    std::printf("\nguided step / single pass over the windows (target <= 2.0 at pi0 shape), mean [fastest]:\n");
    for (int shape = 0; shape < 2; ++shape) {
      const std::string pass = "BM_ReadWindowsOnce/shape:" + std::to_string(shape);
      if (!real_.count(pass)) continue;
      std::printf("  %s (%.0f window bytes)\n", names[shape], Get(shape).window_bytes());
      std::printf("    %-20s real %8.1f [%8.1f] ns              cpu %8.1f [%8.1f] ns\n", "single pass",
                  real_.at(pass).Mean(), real_.at(pass).min, cpu_.at(pass).Mean(), cpu_.at(pass).min);
      const std::string step = "BM_GuidedStep/shape:" + std::to_string(shape) + "/kernel:";
      const std::string old = step + std::to_string(kNumKernels - 1);
      for (int kernel = 0; kernel < kNumKernels; ++kernel) {
        const std::string name = step + std::to_string(kernel);
        if (!real_.count(name)) continue;
        const Stat& r = real_.at(name);
        const Stat& c = cpu_.at(name);
        std::printf("    %-20s real %8.1f [%8.1f] ns  ratio %5.2f [%5.2f]  cpu %8.1f [%8.1f] ns  ratio %5.2f [%5.2f]",
                    kKernelNames[kernel], r.Mean(), r.min, r.Mean() / real_.at(pass).Mean(),
                    r.min / real_.at(pass).min, c.Mean(), c.min, c.Mean() / cpu_.at(pass).Mean(),
                    c.min / cpu_.at(pass).min);
        if (kernel != kNumKernels - 1 && cpu_.count(old)) {
          std::printf("  cpu time vs two-pass %.2f [%.2f]", c.Mean() / cpu_.at(old).Mean(), c.min / cpu_.at(old).min);
        }
        std::printf("\n");
      }
    }
    if (!cpu_.count("BM_ReadInL1/")) return;
    const Stat& pass = cpu_.at("BM_ReadInL1/");
    std::printf("  L1 probe: one density of %d windows at pi0 shape (%.1f kB, in L1), cpu time:"
                " single pass %.1f [%.1f] ns\n",
                kProbeWindows, kProbeWindows * 6.4, pass.Mean(), pass.min);
    for (int kernel : {0, 2}) {
      const std::string name = "BM_ScoreInL1/kernel:" + std::to_string(kernel);
      if (!cpu_.count(name)) continue;
      const Stat& c = cpu_.at(name);
      std::printf("    %-20s score %8.1f [%8.1f] ns  ratio %5.2f [%5.2f]\n", kKernelNames[kernel], c.Mean(), c.min,
                  c.Mean() / pass.Mean(), c.min / pass.min);
    }
  }

 private:
  struct Stat {
    double total = 0.0, min = 0.0;
    int count = 0;
    void Add(double t) {
      total += t;
      min = count == 0 ? t : std::min(min, t);
      ++count;
    }
    double Mean() const { return count == 0 ? 0.0 : total / count; }
  };
  std::map<std::string, Stat> real_, cpu_;
};

}  // namespace

int main(int argc, char** argv) {
  benchmark::Initialize(&argc, argv);
  RatioReporter reporter;
  benchmark::RunSpecifiedBenchmarks(&reporter);
  reporter.PrintRatios();
  benchmark::Shutdown();
  return 0;
}
