// inspect_bench: the inspector's pages against a real tracebank-server holding a bank of
// 10^5 episodes (issue 27: every page < 200 ms). It builds the bank in a temporary SQLite
// file through TraceStore (synchronous off while building: the figures are reads),
// starts the server on it, and times Inspector::Handle, the page a browser would get,
// through ReadOnlyBank over loopback. Beside each paged page it times the way the
// inspector read before paging (one ListEpisodes of the whole bank), in the same run.
//
//   build/ci/bench/inspect_bench [--episodes N] [--repeats R] [--steps-every K]
//
// Prints one line per page: p50 / p90 / max ms over R views, the page's bytes.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <random>
#include <string>
#include <vector>

#include "bank/trace_store.h"
#include "client/inspect/bank_reader.h"
#include "client/inspect/inspector.h"
#include "common/process/child_process.h"

namespace {

using namespace traceflow;
using Clock = std::chrono::steady_clock;

constexpr int kKeyDim = 16, kActionDim = 7, kRounds = 5, kStepLength = 60;

struct Flags {
  std::int64_t episodes = 100000;
  int repeats = 20;
  std::int64_t steps_every = 1000;  // one episode in this many records kStepLength steps
};

std::vector<float> UnitKeys(std::mt19937& rng, std::int64_t n) {
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::vector<float> k(static_cast<std::size_t>(n * kKeyDim));
  for (std::int64_t i = 0; i < n; ++i) {
    double sq = 0;
    for (int c = 0; c < kKeyDim; ++c) sq += std::pow(k[static_cast<std::size_t>(i * kKeyDim + c)] = normal(rng), 2);
    for (int c = 0; c < kKeyDim; ++c) k[static_cast<std::size_t>(i * kKeyDim + c)] /= static_cast<float>(std::sqrt(sq));
  }
  return k;
}

std::vector<float> Actions(std::mt19937& rng, std::int64_t n) {
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::vector<float> a(static_cast<std::size_t>(n * kActionDim));
  for (float& x : a) x = normal(rng);
  return a;
}

bank::TraceData Trace(std::mt19937& rng, bool success) {
  bank::TraceData t;
  t.task = "pick";
  t.outcome = success ? bank::Outcome::kSuccess : bank::Outcome::kFailure;
  t.length = 100;
  t.keys = UnitKeys(rng, t.length);
  t.actions = Actions(rng, t.length);
  for (std::int64_t j = 0; j < t.length; ++j) t.progress.push_back(static_cast<float>(j) / 99.0f);
  return t;
}

// The bank: 40 round-0 traces, kRounds rounds, `episodes` episodes spread over the rounds
// (labeled, 60 % successes; the last round's also recording), one in steps_every with steps.
Result<std::int64_t> Build(const std::string& path, const Flags& f) {
  bank::TraceStoreOptions o;
  o.synchronous = bank::Synchronous::kOff;
  TF_ASSIGN_OR_RETURN(auto store, bank::TraceStore::Open(path, o));
  bank::BankInfo b;
  b.name = "b";
  b.key_dim = kKeyDim;
  b.action_dim = kActionDim;
  b.anchor_stride = 5;
  TF_RETURN_IF_ERROR(store->CreateBank(b));
  std::mt19937 rng(7);
  std::vector<bank::TraceData> round0;
  for (int i = 0; i < 40; ++i) round0.push_back(Trace(rng, i % 4 != 0));
  TF_RETURN_IF_ERROR(store->ImportTraces("b", round0).status());
  std::int64_t with_steps = 0;
  const std::int64_t per_round = f.episodes / kRounds;
  for (int r = 0; r < kRounds; ++r) {
    for (std::int64_t i = 0; i < per_round; ++i) {
      TF_ASSIGN_OR_RETURN(std::int64_t id, store->CreateEpisode("b", "pick", r, 1));
      if (i % f.steps_every == 0) {
        bank::EpisodeSteps s;
        s.count = kStepLength;
        s.keys = UnitKeys(rng, kStepLength);
        s.actions = Actions(rng, kStepLength);
        TF_RETURN_IF_ERROR(store->AppendEpisodeSteps(id, s).status());
        with_steps = id;
      }
      if (r == kRounds - 1 && i % 10 == 0) continue;  // still recording
      TF_RETURN_IF_ERROR(store->FinishEpisode(id, i % 5 < 3 ? bank::Outcome::kSuccess : bank::Outcome::kFailure, "",
                                              false, {std::nullopt, i % 97 == 0, ""})
                             .status());
    }
    if (r + 1 < kRounds) TF_RETURN_IF_ERROR(store->CommitRound("b", {Trace(rng, true)}).status());
  }
  return with_steps;
}

struct Figures {
  double p50 = 0, p90 = 0, max = 0;
  std::size_t bytes = 0;
  int status = 0;
};

Figures Time(inspect::Inspector& inspector, const std::string& path, const inspect::Params& params, int repeats) {
  std::vector<double> ms;
  Figures fig;
  for (int i = 0; i < repeats; ++i) {
    const auto t0 = Clock::now();
    inspect::Response r = inspector.Handle("GET", path, params);
    ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
    fig.bytes = r.html.size();
    fig.status = r.status;
  }
  std::sort(ms.begin(), ms.end());
  fig.p50 = ms[ms.size() / 2];
  fig.p90 = ms[std::min(ms.size() - 1, ms.size() * 9 / 10)];
  fig.max = ms.back();
  return fig;
}

// The whole list in one call, as the inspector read every bank page before paging.
Figures TimeWholeList(inspect::BankReader& reader, int repeats) {
  std::vector<double> ms;
  Figures fig;
  for (int i = 0; i < repeats; ++i) {
    v1::ListEpisodesRequest req;
    req.set_bank("b");
    const auto t0 = Clock::now();
    auto reply = reader.ListEpisodes(req);
    ms.push_back(std::chrono::duration<double, std::milli>(Clock::now() - t0).count());
    fig.status = reply.ok() ? 200 : 500;
    if (reply.ok()) fig.bytes = reply->ByteSizeLong();
  }
  std::sort(ms.begin(), ms.end());
  fig.p50 = ms[ms.size() / 2];
  fig.p90 = ms[std::min(ms.size() - 1, ms.size() * 9 / 10)];
  fig.max = ms.back();
  return fig;
}

void Print(const std::string& what, const Figures& f) {
  std::printf("  %-58s %8.2f %8.2f %8.2f %9zu  %d\n", what.c_str(), f.p50, f.p90, f.max, f.bytes, f.status);
}

int Run(const Flags& f) {
  const std::string dir = (std::filesystem::temp_directory_path() / ("inspect_bench." + std::to_string(::getpid()))).string();
  std::filesystem::create_directories(dir);
  const std::string db = dir + "/bank.db";
  const auto t0 = Clock::now();
  auto built = Build(db, f);
  if (!built.ok()) {
    std::fprintf(stderr, "inspect_bench: building the bank: %s\n", built.status().ToString().c_str());
    return 1;
  }
  std::printf("bank: %lld episodes over %d rounds, built in %.1f s (%s)\n", static_cast<long long>(f.episodes),
              kRounds, std::chrono::duration<double>(Clock::now() - t0).count(), db.c_str());

  process::ChildProcess server;
  process::SpawnOptions so;
  so.argv = {TRACEFLOW_SERVER_BINARY, "--db", db, "--bind", "tcp://127.0.0.1:*", "--endpoint-file", dir + "/endpoint",
             "--log-level", "warn"};
  so.log_path = dir + "/server.log";
  if (Status s = server.Start(so); !s.ok()) {
    std::fprintf(stderr, "inspect_bench: starting the server: %s\n", s.ToString().c_str());
    return 1;
  }
  auto endpoint = process::WaitForLine(server, dir + "/endpoint", std::chrono::seconds(60));
  if (!endpoint.ok()) {
    std::fprintf(stderr, "inspect_bench: the server did not start: %s\n%s\n", endpoint.status().ToString().c_str(),
                 process::FileTail(dir + "/server.log").c_str());
    return 1;
  }
  client::ClientOptions co;
  co.endpoint = *endpoint;
  co.deadline = std::chrono::milliseconds(10000);
  auto reader = inspect::ReadOnlyBank::Create(co);
  if (!reader.ok()) {
    std::fprintf(stderr, "inspect_bench: %s\n", reader.status().ToString().c_str());
    return 1;
  }
  inspect::Inspector inspector(reader->get(), {50, *endpoint});
  const std::string id = std::to_string(*built);
  const std::int64_t pages = (f.episodes + 49) / 50;
  // Warm the server's caches and connections once.
  (void)inspector.Handle("GET", "/banks/b", {});

  std::printf("page (%d views each)                                            p50 ms   p90 ms   max ms     bytes  status\n",
              f.repeats);
  Print("/ (banks)", Time(inspector, "/", {}, f.repeats));
  Print("/banks/b (rounds, TSR per round: counts only)", Time(inspector, "/banks/b", {}, f.repeats));
  Print("/banks/b/episodes (page 1)", Time(inspector, "/banks/b/episodes", {}, f.repeats));
  Print("/banks/b/episodes?page=" + std::to_string(pages) + " (the last page)",
        Time(inspector, "/banks/b/episodes", {{"page", std::to_string(pages)}}, f.repeats));
  Print("/banks/b/episodes?state=labeled&round=3&page=100",
        Time(inspector, "/banks/b/episodes", {{"state", "labeled"}, {"round", "3"}, {"page", "100"}}, f.repeats));
  Print("/banks/b/episodes/" + id + " (with " + std::to_string(kStepLength) + " recorded steps)",
        Time(inspector, "/banks/b/episodes/" + id, {}, f.repeats));
  Print("/banks/b/episodes/" + id + "/explain?step=10",
        Time(inspector, "/banks/b/episodes/" + id + "/explain", {{"step", "10"}}, f.repeats));
  Print("/live", Time(inspector, "/live", {}, f.repeats));
  Print("before paging: one ListEpisodes of the whole bank (no page)", TimeWholeList(**reader, std::max(3, f.repeats / 4)));
  (void)server.Stop(std::chrono::seconds(10));
  std::filesystem::remove_all(dir);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  Flags f;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    auto value = [&](const char* name) -> std::int64_t {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "inspect_bench: %s needs a value\n", name);
        std::exit(2);
      }
      return std::atoll(argv[++i]);
    };
    if (a == "--episodes") f.episodes = value("--episodes");
    else if (a == "--repeats") f.repeats = static_cast<int>(value("--repeats"));
    else if (a == "--steps-every") f.steps_every = value("--steps-every");
    else if (a == "--help" || a == "-h") {
      std::printf("usage: inspect_bench [--episodes N (100000)] [--repeats R (20)] [--steps-every K (1000)]\n");
      return 0;
    } else {
      std::fprintf(stderr, "inspect_bench: unknown argument %s (see --help)\n", a.c_str());
      return 2;
    }
  }
  if (f.episodes < kRounds || f.repeats < 1 || f.steps_every < 1) {
    std::fprintf(stderr, "inspect_bench: --episodes >= %d, --repeats >= 1, --steps-every >= 1\n", kRounds);
    return 2;
  }
  return Run(f);
}
