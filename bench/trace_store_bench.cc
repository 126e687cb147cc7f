// TraceStore throughput: import (steps/s, MB/s) under synchronous FULL and NORMAL, anchor
// streaming for the in-memory index, full trace reads, and a raw-SQLite prototype that
// compares one row per step with one row per block of steps.
//
//   trace_store_bench [--traces 200] [--steps 300] [--dim 1024] [--action-dim 14]
//                     [--stride 5] [--repeat 3] [--dir /tmp] [--no-layouts] [--no-store]
//
// Prints one line per measurement (median of --repeat runs). Every timed section starts
// after sync(2), so writeback of an earlier phase does not bleed into it; reads run on a
// warm OS page cache. Figures in docs/bank.md ("Store", "Figures").
#include <sqlite3.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <functional>
#include <random>
#include <string>
#include <vector>

#include "bank/trace_store.h"

namespace {

namespace fs = std::filesystem;
using traceflow::bank::AnchorRef;
using traceflow::bank::BankInfo;
using traceflow::bank::Outcome;
using traceflow::bank::Synchronous;
using traceflow::bank::TraceData;
using traceflow::bank::TraceStore;
using traceflow::bank::TraceStoreOptions;

struct Config {
  int traces = 200;
  int steps = 300;
  int dim = 1024;
  int action_dim = 14;
  int stride = 5;
  int repeat = 3;
  std::string dir = fs::temp_directory_path().string();
  bool layouts = true;
  bool store = true;
};

double Seconds(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

[[noreturn]] void Die(const std::string& what) {
  std::fprintf(stderr, "trace_store_bench: %s\n", what.c_str());
  std::exit(1);
}

void RemoveDb(const std::string& path) {
  for (const char* suffix : {"", "-wal", "-shm"}) fs::remove(path + suffix);
}

// A pool of distinct traces, reused cyclically (SQLite does not compress, so content is moot).
std::vector<TraceData> MakePool(const Config& c, int n) {
  std::mt19937 rng(7);
  std::normal_distribution<float> normal;
  std::vector<TraceData> pool(static_cast<std::size_t>(n));
  const auto kd = static_cast<std::size_t>(c.dim);
  const auto L = static_cast<std::size_t>(c.steps);
  for (TraceData& t : pool) {
    t.task = "task";
    t.length = c.steps;
    t.keys.resize(L * kd);
    for (std::size_t j = 0; j < L; ++j) {
      float* z = t.keys.data() + j * kd;
      double sq = 0.0;
      for (std::size_t i = 0; i < kd; ++i) {
        z[i] = normal(rng);
        sq += static_cast<double>(z[i]) * z[i];
      }
      const auto inv = static_cast<float>(1.0 / std::sqrt(sq));
      for (std::size_t i = 0; i < kd; ++i) z[i] *= inv;
    }
    t.actions.resize(L * static_cast<std::size_t>(c.action_dim));
    for (float& a : t.actions) a = normal(rng);
    t.gripper.assign(L, 0.5f);
  }
  return pool;
}

double PayloadMB(const Config& c) {
  return static_cast<double>(c.traces) * c.steps * (c.dim + c.action_dim + 2) * 4.0 / 1e6;
}

// ---- The real store ------------------------------------------------------------------

void BenchStore(const Config& c, const std::vector<TraceData>& pool, Synchronous sync) {
  const std::string path = c.dir + "/trace_store_bench.db";
  const double total_steps = static_cast<double>(c.traces) * c.steps;
  std::vector<double> import_s, anchor_s, matrix_s, read_s;
  double file_mb = 0.0;
  std::int64_t anchors = 0;
  for (int rep = 0; rep < c.repeat; ++rep) {
    RemoveDb(path);
    TraceStoreOptions o;
    o.synchronous = sync;
    {
      auto store = TraceStore::Open(path, o);
      if (!store.ok()) Die(store.status().ToString());
      BankInfo b;
      b.name = "bench";
      b.key_dim = c.dim;
      b.action_dim = c.action_dim;
      b.anchor_stride = c.stride;
      if (auto s = (*store)->CreateBank(b); !s.ok()) Die(s.ToString());
      std::vector<TraceData> batch;
      for (int i = 0; i < c.traces; ++i) {
        batch.push_back(pool[static_cast<std::size_t>(i) % pool.size()]);
        batch.back().outcome = i % 3 == 0 ? Outcome::kFailure : Outcome::kSuccess;
      }
      ::sync();
      const auto t0 = std::chrono::steady_clock::now();
      auto ids = (*store)->ImportTraces("bench", batch);
      if (!ids.ok()) Die(ids.status().ToString());
      import_s.push_back(Seconds(t0));
      if (auto s = (*store)->Checkpoint(); !s.ok()) Die(s.ToString());
    }
    file_mb = static_cast<double>(fs::file_size(path)) / 1e6;
    ::sync();
    // Anchor load on a fresh connection: (a) streaming alone, (b) as the index builds it,
    // sized from Stats and copied into one matrix per outcome.
    auto store = TraceStore::Open(path, o);
    if (!store.ok()) Die(store.status().ToString());
    double checksum = 0.0;
    const auto t1 = std::chrono::steady_clock::now();
    auto st = (*store)->ForEachAnchor("bench", traceflow::bank::kLatestRound,
                                      [&](Outcome, const float* key, const AnchorRef&) {
                                        checksum += static_cast<double>(key[0]);
                                        return traceflow::Status::Ok();
                                      });
    if (!st.ok()) Die(st.ToString());
    anchor_s.push_back(Seconds(t1));
    if (checksum == 12345.0) std::puts("");  // keep the loop observable
    const auto t3 = std::chrono::steady_clock::now();
    auto stats = (*store)->Stats("bench");
    if (!stats.ok()) Die(stats.status().ToString());
    std::vector<float> keys[2];
    std::vector<AnchorRef> refs[2];
    const std::int64_t n[2] = {stats->anchors.failure, stats->anchors.success};
    for (int k = 0; k < 2; ++k) {
      keys[k].reserve(static_cast<std::size_t>(n[k]) * static_cast<std::size_t>(c.dim));
      refs[k].reserve(static_cast<std::size_t>(n[k]));
    }
    st = (*store)->ForEachAnchor("bench", traceflow::bank::kLatestRound,
                                 [&](Outcome y, const float* key, const AnchorRef& ref) {
                                   const int k = y == Outcome::kSuccess ? 1 : 0;
                                   keys[k].insert(keys[k].end(), key, key + c.dim);
                                   refs[k].push_back(ref);
                                   return traceflow::Status::Ok();
                                 });
    if (!st.ok()) Die(st.ToString());
    matrix_s.push_back(Seconds(t3));
    anchors = static_cast<std::int64_t>(refs[0].size() + refs[1].size());
    auto listed = (*store)->ListTraces("bench");
    if (!listed.ok()) Die(listed.status().ToString());
    const auto t2 = std::chrono::steady_clock::now();
    for (const auto& s : *listed) {
      auto t = (*store)->ReadTrace(s.trace_id);
      if (!t.ok()) Die(t.status().ToString());
    }
    read_s.push_back(Seconds(t2));
  }
  RemoveDb(path);
  const double imp = Median(import_s), anc = Median(anchor_s), mat = Median(matrix_s), rd = Median(read_s);
  std::printf("store  sync=%-6s import  %7.3f s  %9.0f steps/s  %7.1f MB/s  (%d traces x %d steps, file %.0f MB)\n",
              traceflow::bank::SynchronousName(sync), imp, total_steps / imp, PayloadMB(c) / imp, c.traces, c.steps,
              file_mb);
  std::printf("store  sync=%-6s anchors %7.3f s  %9.0f anchors/s %6.1f MB/s  (%lld anchors, stride %d, stream only)\n",
              traceflow::bank::SynchronousName(sync), anc, static_cast<double>(anchors) / anc,
              static_cast<double>(anchors) * c.dim * 4.0 / 1e6 / anc, static_cast<long long>(anchors), c.stride);
  std::printf("store  sync=%-6s index   %7.3f s  %9.0f anchors/s %6.1f MB/s  (Stats + stream into reserved matrices)\n",
              traceflow::bank::SynchronousName(sync), mat, static_cast<double>(anchors) / mat,
              static_cast<double>(anchors) * c.dim * 4.0 / 1e6 / mat);
  std::printf("store  sync=%-6s read    %7.3f s  %9.0f steps/s  %7.1f MB/s  (ReadTrace of every trace)\n",
              traceflow::bank::SynchronousName(sync), rd, total_steps / rd, PayloadMB(c) / rd);
  std::fflush(stdout);
}

// ---- Raw-SQLite layout prototype --------------------------------------------------------

void Check(sqlite3* db, int rc, const char* what) {
  if (rc != SQLITE_OK && rc != SQLITE_DONE && rc != SQLITE_ROW) Die(std::string(what) + ": " + sqlite3_errmsg(db));
}

void Exec(sqlite3* db, const std::string& sql) { Check(db, sqlite3_exec(db, sql.c_str(), nullptr, nullptr, nullptr), sql.c_str()); }

// block == 1: the store's layout (one row per step). block > 1: one row per `block` steps,
// blobs concatenated; the anchor load then reads whole blocks.
void BenchLayout(const Config& c, const std::vector<TraceData>& pool, int block, Synchronous sync) {
  const std::string path = c.dir + "/trace_store_layout.db";
  const auto kd = static_cast<std::size_t>(c.dim);
  const auto ad = static_cast<std::size_t>(c.action_dim);
  std::vector<double> import_s, anchor_s;
  for (int rep = 0; rep < c.repeat; ++rep) {
    RemoveDb(path);
    sqlite3* db = nullptr;
    Check(db, sqlite3_open(path.c_str(), &db), "open");
    Exec(db, "PRAGMA journal_mode = WAL");
    Exec(db, std::string("PRAGMA synchronous = ") + traceflow::bank::SynchronousName(sync));
    Exec(db,
         "CREATE TABLE steps (trace_id INTEGER NOT NULL, step INTEGER NOT NULL, progress BLOB NOT NULL, "
         "gripper BLOB, key BLOB NOT NULL, action BLOB NOT NULL, PRIMARY KEY (trace_id, step))");
    sqlite3_stmt* ins = nullptr;
    Check(db, sqlite3_prepare_v2(db, "INSERT INTO steps VALUES (?1, ?2, ?3, ?4, ?5, ?6)", -1, &ins, nullptr),
          "prepare");
    std::vector<float> progress(static_cast<std::size_t>(c.steps));
    for (int j = 0; j < c.steps; ++j) progress[static_cast<std::size_t>(j)] = static_cast<float>(j) / static_cast<float>(c.steps - 1);
    ::sync();
    const auto t0 = std::chrono::steady_clock::now();
    for (int i = 0; i < c.traces; ++i) {
      const TraceData& t = pool[static_cast<std::size_t>(i) % pool.size()];
      Exec(db, "BEGIN IMMEDIATE");
      for (int j0 = 0; j0 < c.steps; j0 += block) {
        const auto n = static_cast<std::size_t>(std::min(block, c.steps - j0));
        const auto sj = static_cast<std::size_t>(j0);
        sqlite3_bind_int64(ins, 1, i + 1);
        sqlite3_bind_int64(ins, 2, j0);
        sqlite3_bind_blob(ins, 3, progress.data() + sj, static_cast<int>(n * 4), SQLITE_STATIC);
        sqlite3_bind_blob(ins, 4, t.gripper.data() + sj, static_cast<int>(n * 4), SQLITE_STATIC);
        sqlite3_bind_blob(ins, 5, t.keys.data() + sj * kd, static_cast<int>(n * kd * 4), SQLITE_STATIC);
        sqlite3_bind_blob(ins, 6, t.actions.data() + sj * ad, static_cast<int>(n * ad * 4), SQLITE_STATIC);
        Check(db, sqlite3_step(ins), "insert");
        sqlite3_reset(ins);
      }
      Exec(db, "COMMIT");
    }
    import_s.push_back(Seconds(t0));
    sqlite3_finalize(ins);
    Check(db, sqlite3_wal_checkpoint_v2(db, nullptr, SQLITE_CHECKPOINT_TRUNCATE, nullptr, nullptr), "checkpoint");
    sqlite3_close(db);

    // Anchor load: steps 0, D, 2D, ... of every trace, copied into one matrix.
    ::sync();
    Check(db, sqlite3_open(path.c_str(), &db), "open");
    sqlite3_stmt* sel = nullptr;
    const std::string sql = block == 1 ? "SELECT trace_id, step, key FROM steps WHERE step % ?1 = 0"
                                       : "SELECT trace_id, step, key FROM steps";
    Check(db, sqlite3_prepare_v2(db, sql.c_str(), -1, &sel, nullptr), "prepare");
    sqlite3_bind_int64(sel, 1, c.stride);
    std::vector<float> key(kd);
    double checksum = 0.0;
    const auto t1 = std::chrono::steady_clock::now();
    while (sqlite3_step(sel) == SQLITE_ROW) {
      const auto* blob = static_cast<const unsigned char*>(sqlite3_column_blob(sel, 2));
      const auto step0 = sqlite3_column_int64(sel, 1);
      const auto rows = static_cast<std::size_t>(sqlite3_column_bytes(sel, 2)) / (kd * 4);
      for (std::size_t r = 0; r < rows; ++r) {
        if ((step0 + static_cast<std::int64_t>(r)) % c.stride != 0) continue;
        std::memcpy(key.data(), blob + r * kd * 4, kd * 4);  // as the store hands it out
        checksum += static_cast<double>(key[0]);
      }
    }
    anchor_s.push_back(Seconds(t1));
    if (checksum == 12345.0) std::puts("");
    sqlite3_finalize(sel);
    sqlite3_close(db);
  }
  RemoveDb(path);
  const double imp = Median(import_s), anc = Median(anchor_s);
  const double total_steps = static_cast<double>(c.traces) * c.steps;
  std::printf("raw    sync=%-6s rows of %2d step%s import %7.3f s  %9.0f steps/s  %7.1f MB/s   anchors (stream) %6.3f s\n",
              traceflow::bank::SynchronousName(sync), block, block == 1 ? " " : "s", imp, total_steps / imp,
              PayloadMB(c) / imp, anc);
  std::fflush(stdout);
}

}  // namespace

int main(int argc, char** argv) {
  Config c;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--help" || a == "-h") {
      std::printf(
          "usage: trace_store_bench [--traces 200] [--steps 300] [--dim 1024] [--action-dim 14]\n"
          "                         [--stride 5] [--repeat 3] [--dir /tmp] [--no-layouts] [--no-store]\n"
          "  TraceStore import, anchor streaming and trace reads; one line per measurement\n"
          "  (median of --repeat runs). --no-layouts skips the raw-SQLite layout prototype,\n"
          "  --no-store the TraceStore sections.\n");
      return 0;
    }
    auto next = [&]() -> std::string {
      if (i + 1 >= argc) Die("missing value after " + a);
      return argv[++i];
    };
    if (a == "--traces") c.traces = std::stoi(next());
    else if (a == "--steps") c.steps = std::stoi(next());
    else if (a == "--dim") c.dim = std::stoi(next());
    else if (a == "--action-dim") c.action_dim = std::stoi(next());
    else if (a == "--stride") c.stride = std::stoi(next());
    else if (a == "--repeat") c.repeat = std::max(1, std::stoi(next()));
    else if (a == "--dir") c.dir = next();
    else if (a == "--no-layouts") c.layouts = false;
    else if (a == "--no-store") c.store = false;
    else Die("unknown flag " + a);
  }
  if (c.traces < 1 || c.steps < 2 || c.dim < 1 || c.action_dim < 1 || c.stride < 1) Die("sizes must be positive");
  std::printf("trace_store_bench: %d traces x %d steps, key_dim %d, action_dim %d, stride %d, median of %d, "
              "payload %.0f MB, SQLite %s, dir %s\n",
              c.traces, c.steps, c.dim, c.action_dim, c.stride, c.repeat, PayloadMB(c), sqlite3_libversion(),
              c.dir.c_str());
  const auto pool = MakePool(c, std::min(c.traces, 16));
  if (c.store) {
    for (Synchronous s : {Synchronous::kFull, Synchronous::kNormal}) BenchStore(c, pool, s);
  }
  if (c.layouts) {
    for (Synchronous s : {Synchronous::kFull, Synchronous::kNormal}) {
      for (int block : {1, c.stride, 16}) BenchLayout(c, pool, block, s);
    }
  }
  return 0;
}
