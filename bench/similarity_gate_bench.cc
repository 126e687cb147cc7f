// Similarity Gate bench: latency of the exact success/failure searches against the time to
// stream the key matrix once (the lower bound of any exact scan) and against a naive
// brute-force scan (plain loop + full sort), at N = 10k, 100k, 300k anchors per outcome,
// D = 1024, with the bf16 screen on (the default) and off, side by side. The keys are
// random directions, where the screen skips nearly every row (the best case);
// tracebank_loadgen_bench measures it on demonstration-like keys. Batched searches (Q = 1,
// 4, 16 queries in one pass) run with the old kernel (GateKernel::kLegacy) and the new
// blocked one (bf16 dot where the CPU has it, and the portable one forced) side by side,
// with the issue-14 target (Q = 16 per query <= 0.2x Q = 1) as a line. Prints one table;
// the whole run takes a few minutes.
//
// Last, the gate's share of a Retrieve at paper scale, with the failure screen in progress
// buckets and in row order (PaperLayout).
//
//   similarity_gate_bench [--quick]     (--quick: N = 10k, 30k only, fewer repetitions)
//   similarity_gate_bench --paper-layout   (only the paper-scale layout)

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <numeric>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "bank/gate_screen.h"
#include "bank/similarity_gate.h"
#include "bench/loadgen/key_model.h"

namespace tb = traceflow::bank;
using Clock = std::chrono::steady_clock;

namespace {

constexpr int kDim = 1024;
constexpr int kTraces = 300;
constexpr int kTasks = 4;
constexpr int kPos = 16;
constexpr int kNeg = 8;

struct Rng {
  std::uint64_t s;
  std::uint64_t Next() {
    s ^= s << 13;
    s ^= s >> 7;
    s ^= s << 17;
    return s;
  }
  float Uniform() { return static_cast<float>(Next() >> 40) * (1.0f / 16777216.0f) * 2.0f - 1.0f; }
};

void RandomUnit(Rng& rng, float* x, int d) {
  double sq = 0.0;
  for (int i = 0; i < d; ++i) {
    x[i] = rng.Uniform();
    sq += static_cast<double>(x[i]) * x[i];
  }
  const float inv = static_cast<float>(1.0 / std::sqrt(sq));
  for (int i = 0; i < d; ++i) x[i] *= inv;
}

long VmRssKb() {
  std::ifstream f("/proc/self/status");
  std::string line;
  while (std::getline(f, line)) {
    if (line.rfind("VmRSS:", 0) == 0) return std::stol(line.substr(6));
  }
  return -1;
}

std::string CpuModel() {
  std::ifstream f("/proc/cpuinfo");
  std::string line;
  while (std::getline(f, line)) {
    if (line.rfind("model name", 0) == 0) return line.substr(line.find(':') + 2);
  }
  return "unknown";
}

std::string LoadAvg() {
  std::ifstream f("/proc/loadavg");
  std::string a, b, c;
  f >> a >> b >> c;
  return a + " " + b + " " + c;
}

double Seconds(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

struct Stats {
  double median = 0;
  double p99 = 0;
};

Stats Summarize(std::vector<double> t) {
  std::sort(t.begin(), t.end());
  Stats s;
  s.median = t[t.size() / 2];
  s.p99 = t[std::min(t.size() - 1, static_cast<std::size_t>(std::ceil(0.99 * t.size())) - 1)];
  return s;
}

// The memory read bound: a multi-accumulator sum over the same bytes, built like the gate's
// kernel (AVX2 clone where the CPU has it, SSE2 otherwise) so that the ratio compares
// like with like.
typedef float V8 __attribute__((vector_size(32)));
#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__)
__attribute__((target_clones("avx2", "default")))
#endif
float StreamSum(const float* x, std::size_t n) {
  V8 acc[4] = {};
  std::size_t i = 0;
  for (; i + 32 <= n; i += 32) {
    for (int j = 0; j < 4; ++j) {
      V8 v;
      std::memcpy(&v, x + i + 8 * j, sizeof(V8));
      acc[j] += v;
    }
  }
  float s = 0;
  for (; i < n; ++i) s += x[i];
  for (int j = 0; j < 4; ++j) {
    for (int l = 0; l < 8; ++l) s += acc[j][l];
  }
  return s;
}

struct NaiveHit {
  float sim;
  std::int64_t trace;
  std::int32_t step;
};

// Naive brute force: score every row with a plain loop, sort everything, group by trace.
std::vector<NaiveHit> NaiveSuccess(const tb::SimilarityGate& gate, const float* q, int k) {
  const std::int64_t n = gate.size(tb::Outcome::kSuccess);
  const float* keys = gate.keys(tb::Outcome::kSuccess);
  std::vector<NaiveHit> all;
  all.reserve(static_cast<std::size_t>(n));
  for (std::int64_t r = 0; r < n; ++r) {
    float s = 0.0f;
    for (int d = 0; d < kDim; ++d) s += keys[r * kDim + d] * q[d];
    const auto& a = gate.anchor(tb::Outcome::kSuccess, r);
    all.push_back({s, a.trace_id, a.step});
  }
  std::sort(all.begin(), all.end(), [](const NaiveHit& a, const NaiveHit& b) {
    if (a.sim != b.sim) return a.sim > b.sim;
    if (a.trace != b.trace) return a.trace < b.trace;
    return a.step < b.step;
  });
  std::vector<NaiveHit> out;
  for (const NaiveHit& h : all) {
    if (static_cast<int>(out.size()) == k) break;
    bool seen = false;
    for (const NaiveHit& o : out) seen = seen || o.trace == h.trace;
    if (!seen) out.push_back(h);
  }
  return out;
}

volatile float g_sink = 0.0f;

// The gate's share of one Retrieve at paper scale, laid out as the server holds it
// (docs/operations.md §7): 600 success and 200 failure traces of 63 anchors (313 steps,
// D = 5), one task, 1024 dims. Per repetition, as the engine runs them: the success search
// (the task filter, the session's own trace excluded: every success anchor a candidate),
// then the failure search with the progress band ±0.15 around a random centre (about 30 %
// of the failure anchors, in runs of about 19 per trace). Three gates with the same rows,
// interleaved per repetition, the order rotating: the int8 screen in progress buckets (the
// default), the bf16 screen in progress buckets (stop 20), and the bf16 screen in row order
// (before that). The issue-14 line: success + failure <= 1.25x the
// success search alone leaves the cursors and windows a margin; the failure search's cost per candidate row
// against the success search's says whether the band costs more than its rows.
//
// Two sets of keys: random unit vectors (every score near 0 but the best few: the screen
// drops almost every row), and the load generator's synthetic demonstrations
// (loadgen::KeyModel: one task, traces alike at the same progress; each query the key of its
// own trace at the band's centre plus noise 0.25, as a session's), where many rows score
// within the screen's bound of the K-th and go to the exact pass.
enum class PaperKeys { kRandom, kDemonstrations };

void PaperLayout(Rng& rng, bool quick, PaperKeys keys) {
  constexpr int kSucc = 600;
  constexpr int kFailTraces = 200;
  constexpr int kPerTrace = 63;
  constexpr float kBand = 0.15f;
  constexpr int kV = 3;
  const char* names[kV] = {"NEW int8 screen, buckets", "bf16 screen, buckets", "OLD bf16, row order"};
  tb::SimilarityGate gates[kV] = {tb::SimilarityGate(kDim), tb::SimilarityGate(kDim),
                                  tb::SimilarityGate(kDim)};
  gates[0].SetScreenFormat(tb::ScreenFormat::kInt8);
  gates[1].SetScreenFormat(tb::ScreenFormat::kBf16);
  gates[2].SetScreenFormat(tb::ScreenFormat::kBf16);
  gates[2].SetFailureBuckets(false);
  constexpr int kSteps = 313;  // anchors every 5th step
  const traceflow::loadgen::KeyModel km{0x5EED5EEDull, kDim, kSteps, 1};
  std::vector<float> row(kDim), base, dir;
  for (tb::Outcome o : {tb::Outcome::kSuccess, tb::Outcome::kFailure}) {
    const int traces = o == tb::Outcome::kSuccess ? kSucc : kFailTraces;
    for (tb::SimilarityGate& g : gates) g.Reserve(o, static_cast<std::int64_t>(traces) * kPerTrace);
    for (int tr = 0; tr < traces; ++tr) {
      const int model_trace = (o == tb::Outcome::kSuccess ? 0 : kSucc) + tr;
      if (keys == PaperKeys::kDemonstrations) km.Base(model_trace, &base, &dir);
      for (int st = 0; st < kPerTrace; ++st) {
        if (keys == PaperKeys::kDemonstrations) {
          km.Key(base, dir, st * 5, km.StepSeed(model_trace, st * 5), 0.25f, row.data());
        } else {
          RandomUnit(rng, row.data(), kDim);
        }
        tb::AnchorRef a;
        a.trace_id = (o == tb::Outcome::kSuccess ? 1 : 100001) + tr;
        a.step = st * 5;
        a.progress = static_cast<float>(st) / static_cast<float>(kPerTrace - 1);
        a.task_id = 7;
        a.round = 0;
        for (tb::SimilarityGate& g : gates) {
          if (!g.Append(o, row.data(), kDim, a).ok()) std::abort();
        }
      }
    }
  }
  std::vector<float> queries(static_cast<std::size_t>(16) * kDim);
  for (int q = 0; q < 16; ++q) RandomUnit(rng, queries.data() + q * kDim, kDim);
  const std::int64_t task[] = {7};
  tb::GateScratch scratch;
  const int reps = quick ? 40 : 200;
  // [variant][success, failure]
  std::vector<double> t[kV][2];
  std::vector<double> band_rows;
  bool same = true;
  std::vector<float> qd(kDim);
  for (int i = 0; i < reps; ++i) {
    const float* q = queries.data() + (i % 16) * kDim;
    const std::int64_t own[] = {1 + (i * 37) % kSucc};
    tb::GateFilter filter;
    filter.task_ids = task;
    filter.exclude_trace_ids = own;
    const float centre = static_cast<float>((i * 0.618034) - std::floor(i * 0.618034));
    if (keys == PaperKeys::kDemonstrations) {
      km.Base(static_cast<int>(own[0] - 1), &base, &dir);
      km.Key(base, dir, static_cast<int>(std::lround(centre * (kSteps - 1))),
             0xA11CEull + static_cast<std::uint64_t>(i), 0.25f, qd.data());
      q = qd.data();
    }
    const std::optional<tb::ProgressBand> band = tb::ProgressBand{centre, kBand};
    int in_band = 0;
    for (int st = 0; st < kPerTrace; ++st) {
      const float p = static_cast<float>(st) / static_cast<float>(kPerTrace - 1);
      in_band += std::fabs(p - centre) <= kBand ? 1 : 0;
    }
    band_rows.push_back(static_cast<double>(in_band) * kFailTraces);
    std::vector<tb::GateHit> ref_s, ref_f;
    for (int vi = 0; vi < kV; ++vi) {
      const int v = (vi + i) % kV;
      const tb::SimilarityGate& gate = gates[v];
      const auto t0 = Clock::now();
      auto rs = gate.SearchSuccess(q, kDim, kPos, filter, &scratch);
      const auto t1 = Clock::now();
      auto rf = gate.SearchFailure(q, kDim, kNeg, filter, band, &scratch);
      const auto t2 = Clock::now();
      t[v][0].push_back(Seconds(t0, t1));
      t[v][1].push_back(Seconds(t1, t2));
      if (vi == 0) {
        ref_s = *rs;
        ref_f = *rf;
      } else {
        same = same && *rs == ref_s && *rf == ref_f;
      }
    }
  }
  const tb::SimilarityGate& gate = gates[0];
  std::printf(
      "\npaper layout, %s: %d success + %d failure traces x %d anchors (%lld + %lld), one task, own trace "
      "excluded, failure band +-%.2f (mean %.0f rows in band); %d repetitions, loadavg %s\n",
      keys == PaperKeys::kRandom ? "random unit keys"
                                 : "demonstrations' keys (loadgen::KeyModel, query noise 0.25)",
      kSucc, kFailTraces, kPerTrace, static_cast<long long>(gate.size(tb::Outcome::kSuccess)),
      static_cast<long long>(gate.size(tb::Outcome::kFailure)), kBand,
      std::accumulate(band_rows.begin(), band_rows.end(), 0.0) / static_cast<double>(band_rows.size()), reps,
      LoadAvg().c_str());
  double sum_ratio[kV] = {0, 0, 0};
  double succ_ms[kV] = {0, 0, 0};
  for (int v = 0; v < kV; ++v) {
    std::vector<double> total, row_ratio;
    for (std::size_t i = 0; i < t[v][0].size(); ++i) {
      total.push_back((t[v][0][i] + t[v][1][i]) / t[v][0][i]);
      const double per_succ_row =
          t[v][0][i] / static_cast<double>(gate.size(tb::Outcome::kSuccess) - kPerTrace);
      row_ratio.push_back(t[v][1][i] / band_rows[i] / per_succ_row);
    }
    sum_ratio[v] = Summarize(total).median;
    succ_ms[v] = Summarize(t[v][0]).median * 1e3;
    std::printf(
        "  %-26s success %6.3f ms  failure %6.3f ms  (success + failure) / success x%.3f  failure "
        "per band row / success per row x%.2f\n",
        names[v], succ_ms[v], Summarize(t[v][1]).median * 1e3, sum_ratio[v], Summarize(row_ratio).median);
  }
  std::printf(
      "  target (success + failure) <= x1.25 of success: OLD x%.3f  bf16 buckets x%.3f  NEW x%.3f (%s)\n",
      sum_ratio[2], sum_ratio[1], sum_ratio[0], sum_ratio[0] <= 1.25 ? "met" : "NOT met");
  std::printf("  success search, int8 / bf16 screen: x%.3f\n", succ_ms[0] / succ_ms[1]);
  std::printf("  all three equal on every search: %s\n", same ? "yes" : "NO");
}

}  // namespace

int main(int argc, char** argv) {
  if (argc > 2 ||
      (argc == 2 && std::strcmp(argv[1], "--quick") != 0 && std::strcmp(argv[1], "--paper-layout") != 0)) {
    const bool help = std::strcmp(argv[1], "--help") == 0 || std::strcmp(argv[1], "-h") == 0;
    std::fprintf(help ? stdout : stderr,
                 "usage: similarity_gate_bench [--quick | --paper-layout]\n"
                 "  (no flag)       N = 10k, 100k, 300k anchors per outcome, then the paper layout\n"
                 "  --quick         N = 10k, 30k only, fewer repetitions\n"
                 "  --paper-layout  only the paper-scale layout (int8 and bf16 screens side by side)\n");
    return help ? 0 : 2;
  }
  const bool quick = argc > 1 && std::strcmp(argv[1], "--quick") == 0;
  if (argc > 1 && std::strcmp(argv[1], "--paper-layout") == 0) {
    Rng rng{0x2545F4914F6CDD1Dull};
    PaperLayout(rng, false, PaperKeys::kRandom);
    PaperLayout(rng, false, PaperKeys::kDemonstrations);
    return 0;
  }
  const std::vector<std::int64_t> sizes =
      quick ? std::vector<std::int64_t>{10000, 30000} : std::vector<std::int64_t>{10000, 100000, 300000};

  std::printf("similarity_gate_bench: D=%d, K+=%d, K-=%d, %d traces, %d tasks per outcome\n",
              kDim, kPos, kNeg, kTraces, kTasks);
  std::printf("machine: nproc=%u, cpu=\"%s\", loadavg %s; single thread\n",
              std::thread::hardware_concurrency(), CpuModel().c_str(), LoadAvg().c_str());

  Rng rng{0x9E3779B97F4A7C15ull};
  std::vector<float> queries(static_cast<std::size_t>(64) * kDim);
  for (int q = 0; q < 64; ++q) RandomUnit(rng, queries.data() + q * kDim, kDim);

  // Read before every timed batched search, so that each starts from the same cache state:
  // 64 MB evicts what the previous search left (OLD leaves a buffer of every screened
  // score of its scan, whose dirty lines would otherwise be written back during the next
  // search and bill it).
  std::vector<float> flush(static_cast<std::size_t>(16) << 20, 1.0f);
  double base_ns_per_row = 0.0;
  for (const std::int64_t n : sizes) {
    const long rss0 = VmRssKb();
    // The bf16 screen for the sections up to the batched ones, which then run the int8
    // screen too (the gate's default; SetScreenFormat rebuilds the copy).
    tb::SimilarityGate gate(kDim);
    gate.SetScreenFormat(tb::ScreenFormat::kBf16);
    std::vector<float> row(kDim);
    const std::int64_t per_trace = std::max<std::int64_t>(1, n / kTraces);
    for (tb::Outcome o : {tb::Outcome::kSuccess, tb::Outcome::kFailure}) {
      gate.Reserve(o, n);
      for (std::int64_t r = 0; r < n; ++r) {
        RandomUnit(rng, row.data(), kDim);
        tb::AnchorRef a;
        a.trace_id = (o == tb::Outcome::kSuccess ? 0 : 1000000) + r / per_trace;
        a.step = static_cast<std::int32_t>((r % per_trace) * 5);
        a.progress = static_cast<float>(r % per_trace) / static_cast<float>(std::max<std::int64_t>(1, per_trace - 1));
        a.task_id = (r / per_trace) % kTasks;
        a.round = (r / per_trace) % 3;
        if (!gate.Append(o, row.data(), kDim, a).ok()) return 1;
      }
    }
    const long rss1 = VmRssKb();
    const double raw = 2.0 * static_cast<double>(n) * kDim * sizeof(float);
    const int reps = quick ? 20 : (n <= 10000 ? 200 : n <= 100000 ? 60 : 30);
    const double bytes = static_cast<double>(n) * kDim * sizeof(float);

    // Stream bound and searches, interleaved per repetition so that every variant sees the
    // same machine state (the box is shared); ratios are medians of per-repetition ratios.
    tb::GateScratch scratch;
    tb::GateFilter all;
    const std::optional<tb::ProgressBand> band = tb::ProgressBand{0.5f, 0.15f};
    const std::int64_t one_task[] = {1};
    tb::GateFilter task_filter;
    task_filter.task_ids = one_task;
    task_filter.as_of_round = 1;
    // Each search is paired with a stream over the matrix it reads, run just before it.
    enum { kStream, kSucc, kSuccTask, kStreamFail, kFail, kFailBand, kVariants };
    const std::size_t floats = static_cast<std::size_t>(n) * kDim;
    std::vector<double> t[kVariants];
    std::vector<double> ratio[kVariants];
    std::vector<double> plain_t[kVariants];
    std::vector<double> plain_ratio[kVariants];
    auto interleaved = [&](std::vector<double>* times, std::vector<double>* ratios) {
      for (int i = 0; i < reps; ++i) {
        const float* q = queries.data() + (i % 64) * kDim;
        double ti[kVariants];
        auto t0 = Clock::now();
        g_sink = g_sink + StreamSum(gate.keys(tb::Outcome::kSuccess), floats);
        auto t1 = Clock::now();
        ti[kStream] = Seconds(t0, t1);
        g_sink = g_sink + gate.SearchSuccess(q, kDim, kPos, all, &scratch)->front().similarity;
        t0 = Clock::now();
        ti[kSucc] = Seconds(t1, t0);
        g_sink = g_sink + gate.SearchSuccess(q, kDim, kPos, task_filter, &scratch)->front().similarity;
        t1 = Clock::now();
        ti[kSuccTask] = Seconds(t0, t1);
        g_sink = g_sink + StreamSum(gate.keys(tb::Outcome::kFailure), floats);
        t0 = Clock::now();
        ti[kStreamFail] = Seconds(t1, t0);
        g_sink = g_sink + gate.SearchFailure(q, kDim, kNeg, all, std::nullopt, &scratch)->front().similarity;
        t1 = Clock::now();
        ti[kFail] = Seconds(t0, t1);
        g_sink = g_sink + gate.SearchFailure(q, kDim, kNeg, all, band, &scratch)->front().similarity;
        t0 = Clock::now();
        ti[kFailBand] = Seconds(t1, t0);
        for (int v = 0; v < kVariants; ++v) {
          times[v].push_back(ti[v]);
          ratios[v].push_back(ti[v] / ti[v < kStreamFail ? kStream : kStreamFail]);
        }
      }
    };
    interleaved(t, ratio);  // screened (the default)
    gate.SetScreening(false);
    interleaved(plain_t, plain_ratio);
    gate.SetScreening(true);
    const Stats stream = Summarize(t[kStream]);
    const Stats stream_fail = Summarize(t[kStreamFail]);
    const Stats succ = Summarize(t[kSucc]);
    const Stats fail = Summarize(t[kFail]);
    const Stats fail_band = Summarize(t[kFailBand]);
    const Stats succ_task = Summarize(t[kSuccTask]);

    // Naive scan (fewer repetitions: it is slow) and a correctness spot check.
    std::vector<double> tn;
    bool agree = true;
    for (int i = 0; i < std::max(3, reps / 10); ++i) {
      const float* q = queries.data() + (i % 64) * kDim;
      const auto t0 = Clock::now();
      const auto naive = NaiveSuccess(gate, q, kPos);
      tn.push_back(Seconds(t0, Clock::now()));
      auto r = gate.SearchSuccess(q, kDim, kPos, all, &scratch);
      agree = agree && r->size() == naive.size();
      for (std::size_t j = 0; agree && j < naive.size(); ++j) {
        agree = (*r)[j].trace_id == naive[j].trace && (*r)[j].step == naive[j].step &&
                std::fabs((*r)[j].similarity - naive[j].sim) < 1e-5f;
      }
    }
    const Stats naive = Summarize(tn);

    std::printf("\nN = %lld anchors per outcome (%.1f MB keys each)\n", static_cast<long long>(n),
                bytes / 1e6);
    std::printf("  memory: gate holds %.1f MB for %.1f MB raw keys (x%.3f); VmRSS %+.1f MB (x%.3f)\n",
                static_cast<double>(gate.MemoryBytes()) / 1e6, raw / 1e6,
                static_cast<double>(gate.MemoryBytes()) / raw,
                static_cast<double>(rss1 - rss0) * 1024.0 / 1e6,
                static_cast<double>(rss1 - rss0) * 1024.0 / raw);
    auto line = [&](const char* name, const Stats& st, int v) {
      std::printf("  %-32s median %8.3f ms  p99 %8.3f ms  %6.2f GB/s  x%.2f stream  x%.3f naive\n",
                  name, st.median * 1e3, st.p99 * 1e3, bytes / st.median / 1e9,
                  v >= 0 ? Summarize(ratio[v]).median : st.median / stream.median,
                  st.median / naive.median);
    };
    std::printf("  (GB/s = key bytes of the matrix / time; x stream = median per-repetition ratio to the\n"
                "   stream over the same matrix, run just before)\n");
    line("stream sum, success keys", stream, kStream);
    line("gate success K+=16", succ, kSucc);
    line("gate success, 1 of 4 tasks, r<=1", succ_task, kSuccTask);
    line("stream sum, failure keys", stream_fail, kStreamFail);
    line("gate failure K-=8", fail, kFail);
    line("gate failure, band 0.5+-0.15", fail_band, kFailBand);
    line("naive loop + full sort", naive, -1);
    auto plain_line = [&](const char* name, int v) {
      const Stats st = Summarize(plain_t[v]);
      const double screened_ratio = Summarize(ratio[v]).median;
      const double plain_ratio_v = Summarize(plain_ratio[v]).median;
      std::printf("  %-32s median %8.3f ms  p99 %8.3f ms  %6.2f GB/s  x%.2f stream  "
                  "screened/unscreened x%.3f\n",
                  name, st.median * 1e3, st.p99 * 1e3, bytes / st.median / 1e9, plain_ratio_v,
                  screened_ratio / plain_ratio_v);
    };
    std::printf("  unscreened (SetScreening(false)), each again against its own stream run:\n");
    plain_line("gate success K+=16, unscreened", kSucc);
    plain_line("success 1 of 4 tasks, unscreened", kSuccTask);
    plain_line("gate failure K-=8, unscreened", kFail);
    plain_line("failure band, unscreened", kFailBand);
    std::printf("  naive == gate on %zu queries: %s\n", tn.size(), agree ? "yes" : "NO");
    const double ns_per_row = succ.median / static_cast<double>(n) * 1e9;
    const double stream_ns_per_row = stream.median / static_cast<double>(n) * 1e9;
    if (base_ns_per_row == 0.0) base_ns_per_row = ns_per_row;
    std::printf("  linearity: success %.1f ns/anchor (x%.2f of N=%lld's); stream %.1f ns/anchor\n",
                ns_per_row, ns_per_row / base_ns_per_row, static_cast<long long>(sizes.front()),
                stream_ns_per_row);

    // One repetition of one variant (kernel and screen path set by the caller): Q = 1, 4, 16
    // back to back, each after the 64 MB read; the times go to tq[0..2], and the Q = 16
    // result is compared with the repetition's first variant's (`ref16`).
    auto TimeQ1To16 = [&](const float* q, std::vector<double> (&tq)[3], bool first_variant,
                          std::vector<std::vector<tb::GateHit>>* ref16, bool* same) {
      const int nqs[] = {1, 4, 16};
      for (int a = 0; a < 3; ++a) {
        g_sink = g_sink + StreamSum(flush.data(), flush.size());
        const auto t0 = Clock::now();
        auto r = gate.SearchSuccessBatch(q, nqs[a], kDim, kPos, all, &scratch);
        tq[a].push_back(Seconds(t0, Clock::now()));
        g_sink = g_sink + (*r)[0].front().similarity;
        if (nqs[a] == 16) {
          if (first_variant) *ref16 = *r;
          *same = *same && *r == *ref16;
        }
      }
    };

    // Batched success, OLD (GateKernel::kLegacy) and NEW (kBlocked, with the dispatch's
    // kernel and with the portable one forced) side by side: per repetition every variant
    // runs Q = 1, 4, 16 back to back, so all see the same machine state; the ratio is the
    // median over repetitions of (Q = 16 time / 16) / (Q = 1 time) of the same variant.
    // Each timed search starts after a 64 MB read (`flush`).
    {
      struct Variant {
        const char* label;
        tb::GateKernel kernel;
        tb::screen::ScreenPath path;
        tb::ScreenFormat format;
      };
      const tb::screen::ScreenPath saved = tb::screen::screen_path();
      tb::screen::SetScreenPath(tb::screen::ScreenPath::kAuto);
      const std::string auto_name = std::string("Q=1: ") + tb::screen::ActiveBlockedKernel(1).name +
                                    ", Q>=" + std::to_string(tb::screen::kBf16MinQueries) + ": " +
                                    tb::screen::ActiveBlockedKernel(16).name;
      tb::screen::SetScreenPath(tb::screen::ScreenPath::kPortable);
      const std::string portable_name = tb::screen::ActiveBlockedKernel(16).name;
      // bf16 screen: variants 0-2 interleaved; then int8 screen (the copy rebuilt once):
      // variants 3-4 interleaved, each batch checked against the bf16 one's results.
      const Variant variants[] = {
          {"OLD legacy screen", tb::GateKernel::kLegacy, tb::screen::ScreenPath::kAuto,
           tb::ScreenFormat::kBf16},
          {"NEW blocked, dispatch", tb::GateKernel::kBlocked, tb::screen::ScreenPath::kAuto,
           tb::ScreenFormat::kBf16},
          {"NEW blocked, portable forced", tb::GateKernel::kBlocked, tb::screen::ScreenPath::kPortable,
           tb::ScreenFormat::kBf16},
          {"int8 screen, VNNI dispatch", tb::GateKernel::kBlocked, tb::screen::ScreenPath::kAuto,
           tb::ScreenFormat::kInt8},
          {"int8 screen, portable forced", tb::GateKernel::kBlocked, tb::screen::ScreenPath::kPortable,
           tb::ScreenFormat::kInt8},
      };
      constexpr int kNv = 5;
      std::vector<double> tq[kNv][3];
      std::vector<double> r16[kNv];
      std::vector<double> r4[kNv];
      bool same = true;
      const int breps = std::max(9, reps / 3);
      std::vector<std::vector<std::vector<tb::GateHit>>> refs(static_cast<std::size_t>(breps));
      for (const auto& [v0, nv] : {std::pair{0, 3}, std::pair{3, 2}}) {
        gate.SetScreenFormat(variants[v0].format);
        for (int i = 0; i < breps; ++i) {
          const float* q = queries.data() + (i % 4) * kDim;
          std::vector<std::vector<tb::GateHit>>& ref16 = refs[static_cast<std::size_t>(i)];
          // The order of the variants rotates per repetition, so that none always runs right
          // after another's largest batch (what that leaves in the caches differs).
          for (int vi = 0; vi < nv; ++vi) {
            const int v = v0 + (vi + i) % nv;
            gate.SetKernel(variants[v].kernel);
            tb::screen::SetScreenPath(variants[v].path);
            TimeQ1To16(q, tq[v], v0 == 0 && vi == 0, &ref16, &same);
            const std::size_t last = tq[v][0].size() - 1;
            r4[v].push_back(tq[v][1][last] / 4.0 / tq[v][0][last]);
            r16[v].push_back(tq[v][2][last] / 16.0 / tq[v][0][last]);
          }
        }
      }
      gate.SetScreenFormat(tb::ScreenFormat::kBf16);
      gate.SetKernel(tb::GateKernel::kBlocked);
      tb::screen::SetScreenPath(saved);
      std::printf("  batched success K+=16, screened, per query (median of %d repetitions; x = per-query "
                  "time / Q=1 time of the same variant)\n  NEW kernels: dispatch %s; portable forced: "
                  "%s\n", breps, auto_name.c_str(), portable_name.c_str());
      for (int v = 0; v < kNv; ++v) {
        const std::string label = variants[v].label;
        std::printf("    %-28s Q=1 %7.3f ms  Q=4 %7.3f ms (x%.3f)  Q=16 %7.3f ms (x%.3f)\n", label.c_str(),
                    Summarize(tq[v][0]).median * 1e3, Summarize(tq[v][1]).median * 1e3 / 4,
                    Summarize(r4[v]).median, Summarize(tq[v][2]).median * 1e3 / 16,
                    Summarize(r16[v]).median);
      }
      const double old16 = Summarize(r16[0]).median;
      const double new16 = Summarize(r16[1]).median;
      const double port16 = Summarize(r16[2]).median;
      std::printf("  target Q=16 per query <= x0.2 of Q=1:  OLD x%.3f  NEW x%.3f (%s)  NEW portable x%.3f "
                  "(%s)\n",
                  old16, new16, new16 <= 0.2 ? "met" : "NOT met", port16, port16 <= 0.2 ? "met" : "NOT met");
      const double int8_16 = Summarize(r16[3]).median;
      const double int8p_16 = Summarize(r16[4]).median;
      std::printf(
          "  target Q=16 per query <= x0.2 of Q=1, int8 screen: VNNI x%.3f (%s)  portable x%.3f (%s)\n",
          int8_16, int8_16 <= 0.2 ? "met" : "NOT met", int8p_16, int8p_16 <= 0.2 ? "met" : "NOT met");
      std::printf("  NEW Q=16 per query vs OLD Q=16 per query: x%.3f; NEW Q=1 vs OLD Q=1: x%.3f\n",
                  Summarize(tq[1][2]).median / Summarize(tq[0][2]).median,
                  Summarize(tq[1][0]).median / Summarize(tq[0][0]).median);
      std::printf(
          "  int8 screen (VNNI) vs bf16 NEW dispatch, per query (int8 ran after the bf16 variants): "
          "Q=1 x%.3f  Q=16 x%.3f\n",
          Summarize(tq[3][0]).median / Summarize(tq[1][0]).median,
          Summarize(tq[3][2]).median / Summarize(tq[1][2]).median);
      std::printf("  all five kernels equal on every Q=16 batch: %s\n", same ? "yes" : "NO");
    }
    {
      // Unscreened (the exact kernel): OLD (narrow clones, pairs of queries over 16-row
      // tiles) and NEW (AVX-512 tiles of 4 rows × 2 queries where the CPU has them; the
      // same bits), interleaved per repetition like the screened variants.
      gate.SetScreening(false);
      std::vector<double> tq[2][3];
      std::vector<double> r16[2];
      bool same = true;
      for (int i = 0; i < std::max(5, reps / 4); ++i) {
        const float* q = queries.data() + (i % 4) * kDim;
        std::vector<std::vector<tb::GateHit>> ref16;
        for (int vi = 0; vi < 2; ++vi) {
          const int v = (vi + i) % 2;
          gate.SetKernel(v == 0 ? tb::GateKernel::kLegacy : tb::GateKernel::kBlocked);
          TimeQ1To16(q, tq[v], vi == 0, &ref16, &same);
          r16[v].push_back(tq[v][2].back() / 16.0 / tq[v][0].back());
        }
      }
      gate.SetKernel(tb::GateKernel::kBlocked);
      gate.SetScreening(true);
      for (int v = 0; v < 2; ++v) {
        std::printf("  batched success, unscreened, %s Q=1 %7.3f ms  Q=4 %7.3f ms  Q=16 %7.3f ms per query "
                    "(x%.3f)\n",
                    v == 0 ? "OLD narrow kernel " : "NEW AVX-512 tiles ", Summarize(tq[v][0]).median * 1e3,
                    Summarize(tq[v][1]).median * 1e3 / 4, Summarize(tq[v][2]).median * 1e3 / 16,
                    Summarize(r16[v]).median);
      }
      std::printf("  unscreened OLD == NEW on every Q=16 batch: %s\n", same ? "yes" : "NO");
    }
    std::printf("  loadavg after N = %lld: %s\n", static_cast<long long>(n), LoadAvg().c_str());
    gate.Clear();
    gate.ShrinkToFit();
  }
  PaperLayout(rng, quick, PaperKeys::kRandom);
  PaperLayout(rng, quick, PaperKeys::kDemonstrations);
  return g_sink == 12345.0f ? 2 : 0;
}
