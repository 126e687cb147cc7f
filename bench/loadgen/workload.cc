#include "bench/loadgen/workload.h"

#include <algorithm>
#include <cstring>

namespace traceflow::loadgen {

void SetTensor(v1::Tensor* t, std::initializer_list<std::int64_t> shape, std::size_t count,
               const std::function<void(float*)>& fill) {
  t->clear_shape();
  for (auto d : shape) t->add_shape(d);
  t->set_dtype(v1::FLOAT32);
  std::string* data = t->mutable_data();
  data->resize(count * sizeof(float));
  std::vector<float> buf(count);
  fill(buf.data());
  std::memcpy(data->data(), buf.data(), data->size());  // little-endian host (x86-64, arm64)
}

bool IsFailure(int trace, int failures, int traces) {
  // Failures spread evenly over the trace indices (and so over the tasks).
  return failures > 0 && (static_cast<std::int64_t>(trace) * failures) % traces < failures;
}

std::string TaskName(int trace, int tasks) { return "task-" + std::to_string(trace % tasks); }

std::optional<BankShape> BuildBank(Connection& conn, const Options& o, const std::string& bank, const KeyModel& km,
                                   int n_traces) {
  BankShape shape;
  shape.traces = n_traces;
  v1::CreateBankRequest create;
  create.set_name(bank);
  create.set_key_dim(static_cast<std::uint32_t>(o.key_dim));
  create.set_action_dim(static_cast<std::uint32_t>(o.action_dim));
  create.set_anchor_stride(static_cast<std::uint32_t>(o.stride));
  v1::CreateBankReply created;
  if (!CallOk(conn, "CreateBank", create, &created, 10000, milliseconds(15000))) return std::nullopt;

  const std::size_t trace_bytes = static_cast<std::size_t>(o.steps) * static_cast<std::size_t>(o.key_dim) * 4;
  const int per_request =
      std::max<int>(1, static_cast<int>((static_cast<std::size_t>(o.import_batch_mb) << 20) / trace_bytes));
  const int failures = static_cast<int>(std::lround(o.failure_fraction * n_traces));
  shape.failures = 0;
  const auto t0 = Clock::now();
  std::vector<float> base, dir;
  for (int first = 0; first < n_traces; first += per_request) {
    v1::ImportTracesRequest req;
    req.set_bank(bank);
    const int last = std::min(n_traces, first + per_request);
    for (int t = first; t < last; ++t) {
      v1::Trace* tr = req.add_traces();
      tr->set_task(TaskName(t, o.tasks));
      const bool failure = IsFailure(t, failures, n_traces);
      shape.failures += failure ? 1 : 0;
      tr->set_success(!failure);
      km.Base(t, &base, &dir);
      SetTensor(tr->mutable_keys(), {o.steps, o.key_dim}, static_cast<std::size_t>(o.steps) * o.key_dim,
                [&](float* out) {
                  for (int s = 0; s < o.steps; ++s) {
                    km.Key(base, dir, s, km.StepSeed(t, s), 0.25f, out + static_cast<std::size_t>(s) * o.key_dim);
                  }
                });
      SetTensor(tr->mutable_actions(), {o.steps, o.action_dim}, static_cast<std::size_t>(o.steps) * o.action_dim,
                [&](float* out) {
                  for (int s = 0; s < o.steps; ++s) {
                    for (int j = 0; j < o.action_dim; ++j) {
                      out[static_cast<std::size_t>(s) * o.action_dim + j] =
                          std::sin(0.02f * static_cast<float>(s) * static_cast<float>(j + 1) + static_cast<float>(t));
                    }
                  }
                });
    }
    v1::ImportTracesReply rep;
    if (!CallOk(conn, "ImportTraces", req, &rep, 600000, milliseconds(600000))) return std::nullopt;
    if (rep.trace_ids_size() != last - first) {
      std::fprintf(stderr, "loadgen: ImportTraces returned %d ids for %d traces\n", rep.trace_ids_size(), last - first);
      return std::nullopt;
    }
    if ((first / per_request) % 10 == 0) {
      std::printf("  imported %d / %d traces (%.1f s)\n", last, n_traces,
                  duration<double>(Clock::now() - t0).count());
      std::fflush(stdout);
    }
  }
  shape.import_s = duration<double>(Clock::now() - t0).count();
  shape.anchors = static_cast<std::int64_t>(n_traces) * ((o.steps + o.stride - 1) / o.stride);
  shape.key_bytes = static_cast<double>(trace_bytes) * n_traces;
  shape.mb_per_s = shape.key_bytes / 1e6 / shape.import_s;
  return shape;
}

}  // namespace traceflow::loadgen
