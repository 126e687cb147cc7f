#include "bench/loadgen/report.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <thread>

namespace traceflow::loadgen {

double Percentile(std::vector<double> v, double q) {
  if (v.empty()) return std::nan("");
  std::sort(v.begin(), v.end());
  const auto rank = static_cast<std::size_t>(std::ceil(q * static_cast<double>(v.size())));
  return v[std::min(v.size() - 1, rank == 0 ? 0 : rank - 1)];
}

double LoadAverage() {
  double v = 0;
  if (FILE* f = std::fopen("/proc/loadavg", "r")) {
    if (std::fscanf(f, "%lf", &v) != 1) v = 0;
    std::fclose(f);
  }
  return v;
}

std::string ErrorsString(const Samples& s) {
  std::string out;
  for (const auto& [k, v] : s.errors) out += (out.empty() ? "" : ",") + k + "=" + std::to_string(v);
  return out.empty() ? "-" : out;
}

void PrintLevelHeader() {
  std::printf("%8s %7s %8s %8s %6s %6s %5s %4s %7s %7s %7s %7s %9s %9s %8s %5s  %s\n", "sessions", "rate/s",
              "total/s", "achieved", "sent", "ok", "t/o", "late", "p50 ms", "p90 ms", "p99 ms", "max ms", "compute50",
              "compute99", "overhd50", "load", "errors");
}

// Engine compute by the query's place in its rollout (1-based query numbers).

// Engine compute by the query's place in its rollout (1-based query numbers).
void PrintComputeByPlace(const Level& l) {
  std::printf("compute by place in the rollout, %d session%s (query: p50/p99 ms):", l.sessions,
              l.sessions == 1 ? "" : "s");
  const auto& by = l.s.compute_by_place;
  for (std::size_t b = 0; b < by.size(); ++b) {
    if (by[b].empty()) continue;
    const std::uint64_t first = b * Samples::kRolloutBucket + 1, last = first + Samples::kRolloutBucket - 1;
    std::printf(" %llu-%llu: %.2f/%.2f", static_cast<unsigned long long>(first), static_cast<unsigned long long>(last),
                Percentile(by[b], 0.5) / 1e3, Percentile(by[b], 0.99) / 1e3);
  }
  std::printf("\n");
}

void PrintLevel(const Level& l) {
  const auto& s = l.s;
  const double ms = 1e-3;
  std::printf("%8d %7.1f %8.1f %8.1f %6llu %6llu %5llu %4llu %7.2f %7.2f %7.2f %7.2f %9.2f %9.2f %8.3f %5.2f  %s\n",
              l.sessions, l.rate_hz, l.rate_hz * l.sessions, static_cast<double>(s.ok) / l.duration_s,
              static_cast<unsigned long long>(s.sent), static_cast<unsigned long long>(s.ok),
              static_cast<unsigned long long>(s.timeouts), static_cast<unsigned long long>(s.late_ticks),
              Percentile(s.rtt_us, 0.5) * ms, Percentile(s.rtt_us, 0.9) * ms, Percentile(s.rtt_us, 0.99) * ms,
              Percentile(s.rtt_us, 1.0) * ms, Percentile(s.compute_us, 0.5) * ms, Percentile(s.compute_us, 0.99) * ms,
              Percentile(s.overhead_us, 0.5) * ms, l.loadavg, ErrorsString(s).c_str());
  std::fflush(stdout);
}

std::string Shell(const char* cmd) {
  std::string out;
  if (FILE* p = ::popen(cmd, "r")) {
    std::array<char, 256> buf{};
    while (std::fgets(buf.data(), static_cast<int>(buf.size()), p)) out += buf.data();
    ::pclose(p);
  }
  while (!out.empty() && (out.back() == '\n' || out.back() == ' ')) out.pop_back();
  return out;
}

void PrintMachine() {
  std::printf("machine: nproc=%u, cpu=\"%s\", loadavg=\"%s\", mem=%s\n", std::thread::hardware_concurrency(),
              Shell("grep -m1 'model name' /proc/cpuinfo | sed 's/.*: //'").c_str(),
              Shell("cut -d' ' -f1-3 /proc/loadavg").c_str(),
              Shell("awk '/MemTotal/ {printf \"%.1f GiB\", $2/1048576}' /proc/meminfo").c_str());
}

// The watchdog ends a run that overruns --max-seconds, server included.

}  // namespace traceflow::loadgen
