#include "bench/loadgen/driver.h"

#include <thread>
#include <vector>

namespace traceflow::loadgen {

std::optional<std::uint64_t> OpenSession(Connection& conn, const LoadContext& lc, int trace) {
  v1::OpenSessionRequest req;
  req.set_bank(lc.bank);
  req.set_task(TaskName(trace, lc.o->tasks));
  v1::OpenSessionReply rep;
  if (!CallOk(conn, "OpenSession", req, &rep, 5000, milliseconds(5000))) return std::nullopt;
  return rep.session_id();
}

// One session: a robot that follows a stored success trace (its state near, not on, that
// trace) at a fixed rate; at the trace's end it starts a new rollout (a new session).
// With `health_only` it sends empty Health calls at the same cadence instead: the transport
// floor under the same pacing (idle threads wake up for every call, as they do for Retrieve).

// One session: a robot that follows a stored success trace (its state near, not on, that
// trace) at a fixed rate; at the trace's end it starts a new rollout (a new session).
// With `health_only` it sends empty Health calls at the same cadence instead: the transport
// floor under the same pacing (idle threads wake up for every call, as they do for Retrieve).
void RunHealthSession(const LoadContext& lc, int index, double rate_hz, Clock::time_point start,
                      Clock::time_point end, Samples* out) {
  Connection conn(*lc.ctx, lc.endpoint);
  Rng pick(lc.o->seed * 7919u + static_cast<std::uint64_t>(index));
  const auto period = duration_cast<Clock::duration>(duration<double>(1.0 / rate_hz));
  const auto phase = duration_cast<Clock::duration>(period * (static_cast<double>(pick.Next() % 1000) / 1000.0));
  const std::string payload = v1::HealthRequest().SerializeAsString();
  for (std::int64_t k = 0;; ++k) {
    const auto t_send = start + phase + k * period;
    if (t_send >= end) break;
    std::this_thread::sleep_until(t_send);
    ++out->sent;
    const Reply r = conn.Call("Health", payload, lc.o->deadline_ms, milliseconds(lc.o->deadline_ms));
    if (!r.answered) {
      ++out->timeouts;
    } else if (r.code != 0) {
      out->errors[CodeName(r.code)]++;
    } else {
      ++out->ok;
      out->rtt_us.push_back(r.rtt_us);
      out->compute_us.push_back(0);
      out->server_us.push_back(static_cast<double>(r.server_time_us));
      out->overhead_us.push_back(r.rtt_us);
      out->wire_us.push_back(r.rtt_us - static_cast<double>(r.server_time_us));
    }
  }
}

// With `health_out`, every other tick sends an empty Health instead of a Retrieve and records
// it there: the A/B pair for the transport overhead, under the same pacing and the same
// machine noise.

// With `health_out`, every other tick sends an empty Health instead of a Retrieve and records
// it there: the A/B pair for the transport overhead, under the same pacing and the same
// machine noise.
void RunSession(const LoadContext& lc, int index, double rate_hz, Clock::time_point start, Clock::time_point end,
                Samples* out, Samples* health_out) {
  const Options& o = *lc.o;
  Connection conn(*lc.ctx, lc.endpoint);
  Rng pick(o.seed * 7919u + static_cast<std::uint64_t>(index));
  auto next_trace = [&]() {
    for (int tries = 0; tries < 1000; ++tries) {
      const int t = static_cast<int>(pick.Next() % static_cast<std::uint64_t>(lc.n_traces));
      if (!IsFailure(t, lc.failures, lc.n_traces)) return t;
    }
    return 0;
  };
  int trace = next_trace();
  auto session = OpenSession(conn, lc, trace);
  if (!session) {
    out->errors["OPEN_SESSION"]++;
    return;
  }
  std::vector<float> base, dir, token(static_cast<std::size_t>(o.key_dim));
  lc.km.Base(trace, &base, &dir);
  int step = 0;
  const auto period = duration_cast<Clock::duration>(duration<double>(1.0 / rate_hz));
  // Sessions start at spread phases, as independent robots would.
  const auto phase = duration_cast<Clock::duration>(period * (static_cast<double>(pick.Next() % 1000) / 1000.0));
  v1::RetrieveRequest req;
  req.set_k_pos(static_cast<std::uint32_t>(o.k_pos));
  req.set_k_neg(static_cast<std::uint32_t>(o.k_neg));
  req.set_horizon(static_cast<std::uint32_t>(o.horizon));
  req.set_scope(v1::SCOPE_SAME_TASK);
  std::string payload;
  const std::string health_payload = v1::HealthRequest().SerializeAsString();
  v1::RetrieveReply rep;
  std::uint64_t queries = 0;
  for (std::int64_t k = 0;; ++k) {
    const auto t_send = start + phase + k * period;
    if (t_send >= end) break;
    std::this_thread::sleep_until(t_send);
    if (health_out != nullptr && (k % 2) == 1) {
      ++health_out->sent;
      const Reply h = conn.Call("Health", health_payload, o.deadline_ms, milliseconds(o.deadline_ms));
      if (!h.answered) {
        ++health_out->timeouts;
      } else if (h.code != 0) {
        health_out->errors[CodeName(h.code)]++;
      } else {
        ++health_out->ok;
        health_out->rtt_us.push_back(h.rtt_us);
        health_out->compute_us.push_back(0);
        health_out->server_us.push_back(static_cast<double>(h.server_time_us));
        health_out->overhead_us.push_back(h.rtt_us);
        health_out->wire_us.push_back(h.rtt_us - static_cast<double>(h.server_time_us));
      }
      continue;
    }
    lc.km.Key(base, dir, step, o.seed ^ (static_cast<std::uint64_t>(index) << 40) ^ queries, static_cast<float>(o.query_noise),
              token.data());
    req.set_session_id(*session);
    req.set_n_exec(static_cast<std::uint32_t>(queries == 0 ? 0 : o.n_exec));
    SetTensor(req.mutable_token(), {o.key_dim}, token.size(),
              [&](float* dst) { std::memcpy(dst, token.data(), token.size() * sizeof(float)); });
    req.SerializeToString(&payload);
    ++out->sent;
    const Reply r = conn.Call("Retrieve", payload, o.deadline_ms, milliseconds(o.deadline_ms));
    ++queries;
    if (!r.answered) {
      ++out->timeouts;
    } else if (r.code != 0) {
      out->errors[CodeName(r.code)]++;
    } else if (!rep.ParseFromString(r.payload)) {
      out->errors["UNPARSABLE_REPLY"]++;
    } else {
      ++out->ok;
      const double compute = static_cast<double>(rep.compute_us());
      out->rtt_us.push_back(r.rtt_us);
      out->compute_us.push_back(compute);
      out->AddComputeAt(queries - 1, compute);
      out->server_us.push_back(static_cast<double>(r.server_time_us));
      out->overhead_us.push_back(r.rtt_us - compute);
      out->wire_us.push_back(r.rtt_us - static_cast<double>(r.server_time_us));
    }
    // A reply later than the next tick means the control loop skipped ticks: resume at the
    // first tick still ahead.
    auto skip_past_ticks = [&](bool count) {
      const auto now = Clock::now();
      if (now <= start + phase + (k + 1) * period) return;
      const std::int64_t due = (now - (start + phase)) / period;  // the last tick already due
      if (count) out->late_ticks += static_cast<std::uint64_t>(due - k);
      k = due;
    };
    skip_past_ticks(true);
    step += o.n_exec;
    if (step >= o.steps) {  // the rollout ended: the next one is a new session (not timed)
      v1::CloseSessionRequest close;
      close.set_session_id(*session);
      v1::CloseSessionReply closed;
      CallOk(conn, "CloseSession", close, &closed, 5000, milliseconds(5000));
      trace = next_trace();
      session = OpenSession(conn, lc, trace);
      if (!session) {
        out->errors["OPEN_SESSION"]++;
        return;
      }
      lc.km.Base(trace, &base, &dir);
      step = 0;
      queries = 0;
      ++out->reopens;
      skip_past_ticks(false);
    }
  }
  v1::CloseSessionRequest close;
  close.set_session_id(*session);
  v1::CloseSessionReply closed;
  conn.Call("CloseSession", close.SerializeAsString(), 5000, milliseconds(2000));
}

Level RunLevel(const LoadContext& lc, int sessions, double rate_hz, double duration_s, bool health_only,
               Samples* health_ab) {
  Level level;
  level.sessions = sessions;
  level.rate_hz = rate_hz;
  level.duration_s = duration_s;
  std::vector<Samples> per(static_cast<std::size_t>(sessions));
  std::vector<std::thread> threads;
  // Sessions open before the timed window starts.
  const auto start = Clock::now() + milliseconds(300 + 5 * sessions);
  const auto end = start + duration_cast<Clock::duration>(duration<double>(duration_s));
  for (int i = 0; i < sessions; ++i) {
    Samples* out = &per[static_cast<std::size_t>(i)];
    if (health_only) {
      threads.emplace_back(RunHealthSession, std::cref(lc), i + 1000 * sessions, rate_hz, start, end, out);
    } else {
      threads.emplace_back(RunSession, std::cref(lc), i + 1000 * sessions, rate_hz, start, end, out,
                           i == 0 ? health_ab : nullptr);
    }
  }
  for (auto& t : threads) t.join();
  for (const auto& s : per) level.s.Merge(s);
  level.loadavg = LoadAverage();
  // Let late replies and the server's queue drain before the next level starts.
  std::this_thread::sleep_for(duration<double>(lc.o->settle_s));
  return level;
}

std::optional<Floor> MeasureHealth(Connection& conn, int calls) {
  const std::string payload = v1::HealthRequest().SerializeAsString();
  std::vector<double> rtt;
  rtt.reserve(static_cast<std::size_t>(calls));
  for (int i = 0; i < calls; ++i) {
    const Reply r = conn.Call("Health", payload, 1000, milliseconds(2000));
    if (!r.answered || r.code != 0) {
      std::fprintf(stderr, "loadgen: Health failed: %s\n", CodeName(r.answered ? r.code : -1).c_str());
      return std::nullopt;
    }
    rtt.push_back(r.rtt_us);
  }
  Floor f;
  f.n = calls;
  f.p50_us = Percentile(rtt, 0.50);
  f.p99_us = Percentile(rtt, 0.99);
  double sum = 0;
  for (double v : rtt) sum += v;
  f.mean_us = sum / static_cast<double>(rtt.size());
  return f;
}

}  // namespace traceflow::loadgen
