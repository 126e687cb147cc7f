// traceflow._core.Sidecar: the C++ sidecar (docs/sidecar.md) for Python policy runtimes.
// retrieve() + commit_chunk() split a query for frameworks with their own Euler loop;
// query() runs the C++ loop around a Python velocity callable. Every call that may wait on
// the bank releases the GIL; query() takes it back only while calling the velocity.
#include <pybind11/functional.h>
#include <pybind11/stl.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <vector>

#include "guidance/sidecar/sidecar.h"
#include "python/src/bindings.h"

namespace traceflow::python {
namespace {

using sidecar::QueryDiagnostics;
using sidecar::QueryInput;
using sidecar::RetrievalResult;
using sidecar::Sidecar;

// The sidecar serves one thread; the mutex makes Python threads sharing one take turns.
struct PySidecar {
  std::optional<Sidecar> sidecar;
  std::mutex mu;
};

// The caller's query input, converted while the GIL is held (the arrays outlive the call).
struct Input {
  FloatArray token, head, executed, state;
  QueryInput in;
};

// The robot state as a flat float32 array; an empty array when none is given.
FloatArray StateArray(py::handle state) {
  if (state.is_none()) return FloatArray();
  FloatArray a = FloatArray::ensure(state);
  if (!a) PyErr_Clear();
  if (!a) ThrowInvalid("state: not convertible to a float32 array");
  if (a.ndim() != 1) ThrowInvalid("state must be one-dimensional (the robot's state vector), got " +
                                  std::to_string(a.ndim()) + " dimensions");
  return a;
}

// Refuses a key of the wrong size before it is converted (an oversized array costs no copy):
// the size of an array or a sequence is read without touching its elements.
void PreCheckKeySize(PySidecar& self, py::handle key, bool token) {
  if (key.is_none()) return;
  py::ssize_t n = -1;
  if (py::isinstance<py::array>(key)) {
    n = py::reinterpret_borrow<py::array>(key).size();
  } else if (PySequence_Check(key.ptr()) && !py::isinstance<py::str>(key) && !py::isinstance<py::bytes>(key)) {
    n = PySequence_Size(key.ptr());
    if (n < 0) {
      PyErr_Clear();
      return;  // the conversion says what is wrong
    }
  }
  if (n < 0) return;
  Status s;
  {
    py::gil_scoped_release release;  // the lock may be held by a call waiting on the bank
    std::lock_guard<std::mutex> lock(self.mu);
    s = self.sidecar->CheckKeySize(token, static_cast<std::size_t>(n));
  }
  ThrowIfError(s);
}

Input MakeInput(PySidecar& self, py::handle token, py::handle head_input, int n_exec, py::handle executed_actions,
                py::handle state) {
  const Sidecar& s = *self.sidecar;
  PreCheckKeySize(self, token, true);
  PreCheckKeySize(self, head_input, false);
  Input x;
  if (!token.is_none()) {
    x.token = ShapedArray(token, {-1}, "token");
    x.in.token = x.token.data();
    x.in.token_size = static_cast<std::size_t>(x.token.size());
  }
  if (!head_input.is_none()) {
    FloatArray h = FloatArray::ensure(head_input);
    if (!h) PyErr_Clear();
    if (!h) ThrowInvalid("head_input: not convertible to a float32 array");
    x.head = h;
    x.in.head_input = x.head.data();
    x.in.head_input_size = static_cast<std::size_t>(x.head.size());
  }
  x.in.n_exec = n_exec;
  if (!executed_actions.is_none()) {
    x.executed = ShapedArray(executed_actions, {n_exec, s.config().shape.robot_dim}, "executed_actions");
    x.in.executed_actions = x.executed.data();
  }
  if (!state.is_none()) {
    x.state = StateArray(state);
    x.in.state = x.state.data();
    x.in.state_size = static_cast<std::size_t>(x.state.size());
  }
  return x;
}

void FillDiagnostics(const QueryDiagnostics& d, py::dict& out) {
  out["guided"] = d.guided;
  out["reason"] = std::string(sidecar::UnguidedReasonName(d.reason));
  out["status_code"] = std::string(StatusCodeName(d.retrieval_status.code()));
  out["status"] = d.retrieval_status.message();
  out["retrieval_latency_us"] = d.retrieval_latency.count();
  out["total_latency_us"] = d.total_latency.count();
  out["server_compute_us"] = d.server_compute_us;
  out["success_count"] = d.success_count;
  out["failure_count"] = d.failure_count;
  out["progress_estimate"] = d.progress_estimate ? py::object(py::float_(*d.progress_estimate)) : py::object(py::none());
  out["round"] = d.round;
  out["n_exec_sent"] = d.n_exec_sent;
  out["success_progress"] = d.success_progress;
  // The guided steps in a few figures (guidance::SummarizeSteps; docs/evaluation.md, "Diagnostics").
  const guidance::StepSummary s = guidance::SummarizeSteps(d.steps);
  py::dict summary;
  summary["active_steps"] = s.active_steps;
  summary["cap_binding_share"] = s.active_steps > 0 ? static_cast<double>(s.capped_steps) / s.active_steps : 0.0;
  summary["g_over_v"] = s.g_over_v;
  summary["effective_success_windows"] = s.eff_pos;
  summary["success_similarity"] = s.similarity;
  summary["cap_scale"] = s.cap_scale;
  out["guidance_summary"] = summary;
}

// One retrieval's result; its numpy arrays are read-only views that keep this object alive.
struct PyRetrieval {
  RetrievalResult r;
  guidance::ChunkShape shape;
  float temperature = 0.0f;
};

py::dict Counters(const sidecar::SidecarCounters& c) {
  py::dict d, by_reason;
  d["queries"] = c.queries;
  d["guided"] = c.guided;
  d["misses"] = c.misses();
  for (int i = 1; i < sidecar::kUnguidedReasonCount; ++i) {
    by_reason[py::str(std::string(sidecar::UnguidedReasonName(static_cast<sidecar::UnguidedReason>(i))))] =
        c.unguided[static_cast<std::size_t>(i)];
  }
  d["unguided"] = by_reason;
  d["sessions_opened"] = c.sessions_opened;
  d["sessions_moved"] = c.sessions_moved;
  d["max_retrieval_latency_us"] = c.max_retrieval_latency.count();
  d["steps_recorded"] = c.steps_recorded;
  d["record_failures"] = c.record_failures;
  d["episodes_abandoned"] = c.episodes_abandoned;
  d["breaker_trips"] = c.breaker_trips;
  d["breaker_skips"] = c.breaker_skips;
  return d;
}

std::unique_ptr<PySidecar> Make(Result<sidecar::SidecarConfig> config) {
  ThrowIfError(config.status());
  auto s = Sidecar::Create(std::move(config).value());
  ThrowIfError(s.status());
  auto out = std::make_unique<PySidecar>();
  out->sidecar.emplace(std::move(s).value());
  return out;
}

}  // namespace

void BindSidecar(py::module_& m) {
  py::class_<PyRetrieval>(m, "RetrievalResult", "The retrieval half of one query (Sidecar.retrieve).")
      .def_property_readonly("guided", [](const PyRetrieval& p) { return p.r.diagnostics.guided; })
      .def_property_readonly("reason", [](const PyRetrieval& p) {
        return std::string(sidecar::UnguidedReasonName(p.r.diagnostics.reason));
      })
      .def_property_readonly("status_code", [](const PyRetrieval& p) {
        return std::string(StatusCodeName(p.r.diagnostics.retrieval_status.code()));
      })
      .def_property_readonly("status", [](const PyRetrieval& p) { return p.r.diagnostics.retrieval_status.message(); })
      .def_property_readonly("success_count", [](const PyRetrieval& p) { return p.r.diagnostics.success_count; })
      .def_property_readonly("failure_count", [](const PyRetrieval& p) { return p.r.diagnostics.failure_count; })
      .def_property_readonly("progress_estimate", [](const PyRetrieval& p) { return p.r.diagnostics.progress_estimate; })
      .def_property_readonly("round", [](const PyRetrieval& p) { return p.r.diagnostics.round; })
      .def_property_readonly("n_exec_sent", [](const PyRetrieval& p) { return p.r.diagnostics.n_exec_sent; })
      .def_property_readonly("retrieval_latency_us",
                             [](const PyRetrieval& p) { return p.r.diagnostics.retrieval_latency.count(); })
      .def_property_readonly("total_latency_us", [](const PyRetrieval& p) { return p.r.diagnostics.total_latency.count(); })
      .def_property_readonly("server_compute_us", [](const PyRetrieval& p) { return p.r.diagnostics.server_compute_us; })
      .def_property_readonly("temperature", [](const PyRetrieval& p) { return p.temperature; })
      .def_property_readonly("success_windows", [](py::object self) {
        const auto& p = self.cast<const PyRetrieval&>();
        return ViewArray(p.r.success_windows, {p.r.diagnostics.success_count, p.shape.horizon, p.shape.dim}, self);
      })
      .def_property_readonly("failure_windows", [](py::object self) {
        const auto& p = self.cast<const PyRetrieval&>();
        return ViewArray(p.r.failure_windows, {p.r.diagnostics.failure_count, p.shape.horizon, p.shape.dim}, self);
      })
      .def_property_readonly("success_similarities", [](py::object self) {
        const auto& p = self.cast<const PyRetrieval&>();
        return ViewArray(p.r.success_similarities, {p.r.diagnostics.success_count}, self);
      })
      .def_property_readonly("success_log_weights", [](py::object self) {
        const auto& p = self.cast<const PyRetrieval&>();
        return ViewArray(p.r.success_log_weights, {p.r.diagnostics.success_count}, self);
      })
      .def_property_readonly("failure_log_weights", [](py::object self) {
        const auto& p = self.cast<const PyRetrieval&>();
        return ViewArray(p.r.failure_log_weights, {p.r.diagnostics.failure_count}, self);
      })
      .def_property_readonly("token", [](py::object self) {
        const auto& p = self.cast<const PyRetrieval&>();
        return ViewArray(p.r.diagnostics.token, {static_cast<py::ssize_t>(p.r.diagnostics.token.size())}, self);
      })
      .def("diagnostics", [](const PyRetrieval& p) {
        py::dict d;
        FillDiagnostics(p.r.diagnostics, d);
        return d;
      })
      .def("__repr__", [](const PyRetrieval& p) {
        return "RetrievalResult(guided=" + std::string(p.r.diagnostics.guided ? "True" : "False") + ", reason='" +
               std::string(sidecar::UnguidedReasonName(p.r.diagnostics.reason)) + "', success_count=" +
               std::to_string(p.r.diagnostics.success_count) + ", failure_count=" +
               std::to_string(p.r.diagnostics.failure_count) + ")";
      });

  py::class_<PySidecar>(m, "Sidecar")
      .def_static(
          "from_config", [](const std::string& path) { return Make(sidecar::LoadSidecarConfig(path)); },
          py::arg("path"))
      .def_static(
          "from_json",
          [](const std::string& text, const std::string& base_dir) {
            return Make(sidecar::ParseSidecarConfig(text, base_dir));
          },
          py::arg("text"), py::arg("base_dir") = ".")
      .def(
          "begin_episode",
          [](PySidecar& self, const std::string& task, bool open_session) {
            Status s;
            {
              py::gil_scoped_release release;
              std::lock_guard<std::mutex> lock(self.mu);
              s = self.sidecar->BeginEpisode(task, open_session);
            }
            ThrowIfError(s);
          },
          py::arg("task") = "", py::arg("open_session") = true)
      .def(
          "end_episode",
          [](PySidecar& self, int final_n_exec, py::handle executed_actions, py::handle deadline_ms) {
            if (final_n_exec < 0) ThrowInvalid("final_n_exec must be >= 0, got " + std::to_string(final_n_exec));
            std::optional<std::chrono::milliseconds> budget;
            if (!deadline_ms.is_none()) {
              const double ms = deadline_ms.cast<double>();
              if (!std::isfinite(ms) || ms < 1.0) ThrowInvalid("deadline_ms must be a finite number >= 1");
              budget = std::chrono::milliseconds(static_cast<std::int64_t>(std::min(ms, 3.6e6)));
            }
            FloatArray executed;  // a default array is empty, not null: `rows` says whether one was given
            const float* rows = nullptr;
            if (!executed_actions.is_none()) {
              executed = ShapedArray(executed_actions, {final_n_exec, self.sidecar->config().shape.robot_dim},
                                     "executed_actions");
              rows = executed.data();
            }
            Status s;
            {
              py::gil_scoped_release release;
              std::lock_guard<std::mutex> lock(self.mu);
              s = self.sidecar->EndEpisode(final_n_exec, rows, budget);
            }
            ThrowIfError(s);
          },
          py::arg("final_n_exec") = 0, py::arg("executed_actions") = py::none(), py::arg("deadline_ms") = py::none())
      .def(
          "label_episode",
          [](PySidecar& self, bool success, const std::string& metadata_json) {
            Status s;
            {
              py::gil_scoped_release release;
              std::lock_guard<std::mutex> lock(self.mu);
              s = self.sidecar->LabelEpisode(success, metadata_json);
            }
            ThrowIfError(s);
          },
          py::arg("success"), py::arg("metadata_json") = "")
      .def(
          "retrieve",
          [](PySidecar& self, py::handle token, py::handle head_input, int n_exec, py::handle executed_actions,
             py::handle state) {
            Input x = MakeInput(self, token, head_input, n_exec, executed_actions, state);
            auto out = std::make_unique<PyRetrieval>();
            out->shape = self.sidecar->config().shape;
            out->temperature = self.sidecar->config().guidance.temperature;
            Status s;
            {
              py::gil_scoped_release release;
              std::lock_guard<std::mutex> lock(self.mu);
              s = self.sidecar->Retrieve(x.in, &out->r);
            }
            ThrowIfError(s);
            return out;
          },
          py::arg("token") = py::none(), py::arg("head_input") = py::none(), py::arg("n_exec") = 0,
          py::arg("executed_actions") = py::none(), py::arg("state") = py::none())
      .def(
          "check_input",
          [](PySidecar& self, py::handle token, py::handle head_input, int n_exec, py::handle executed_actions,
             py::handle state) {
            Input x = MakeInput(self, token, head_input, n_exec, executed_actions, state);
            Status s;
            {
              py::gil_scoped_release release;
              std::lock_guard<std::mutex> lock(self.mu);
              s = self.sidecar->CheckInput(x.in);
            }
            ThrowIfError(s);
          },
          py::arg("token") = py::none(), py::arg("head_input") = py::none(), py::arg("n_exec") = 0,
          py::arg("executed_actions") = py::none(), py::arg("state") = py::none())
      .def(
          "_cpp_retrieve_loop",
          [](PySidecar& self, py::handle token, int n) {
            // Benchmark helper (python/bench/retrieve_bench.py): n Retrieve calls timed in C++,
            // to compare with the same calls made through retrieve() from Python.
            Input x = MakeInput(self, token, py::none(), 0, py::none(), py::none());
            std::vector<double> us;
            Status failed = Status::Ok();
            {
              py::gil_scoped_release release;
              std::lock_guard<std::mutex> lock(self.mu);
              RetrievalResult r;
              for (int i = 0; i < n && failed.ok(); ++i) {
                const auto t0 = std::chrono::steady_clock::now();
                failed = self.sidecar->Retrieve(x.in, &r);
                const auto t1 = std::chrono::steady_clock::now();
                us.push_back(std::chrono::duration<double, std::micro>(t1 - t0).count());
              }
            }
            ThrowIfError(failed);
            return us;
          },
          py::arg("token"), py::arg("n"))
      .def(
          "commit_chunk",
          [](PySidecar& self, py::handle chunk) {
            const auto& shape = self.sidecar->config().shape;
            FloatArray c = ShapedArray(chunk, {shape.horizon, shape.dim}, "chunk");
            std::lock_guard<std::mutex> lock(self.mu);  // no network: the GIL stays
            ThrowIfError(self.sidecar->CommitChunk(c.data()));
          },
          py::arg("chunk"))
      .def(
          "query",
          [](PySidecar& self, py::function velocity_fn, py::handle noise, py::handle token, py::handle head_input,
             int n_exec, py::handle executed_actions, py::handle state) {
            const guidance::ChunkShape shape = self.sidecar->config().shape;
            const py::ssize_t h = shape.horizon, d = shape.dim;
            FloatArray n = ShapedArray(noise, {h, d}, "noise");
            Input x = MakeInput(self, token, head_input, n_exec, executed_actions, state);
            py::array_t<float> chunk({h, d});
            float* chunk_data = chunk.mutable_data();
            bool python_raised = false;
            std::string bad_velocity;
            // Called from the sampler with the GIL released: takes it for the Python call only.
            guidance::VelocityFn velocity = [&](const float* a_t, float t, float* v) -> Status {
              py::gil_scoped_acquire acquire;
              try {
                py::object out = velocity_fn(NewArray(a_t, {h, d}), t);
                FloatArray va = FloatArray::ensure(out);
                if (!va || va.ndim() != 2 || va.shape(0) != h || va.shape(1) != d) {
                  bad_velocity = "velocity_fn must return a float array of shape (" + std::to_string(h) + ", " +
                                 std::to_string(d) + ")";
                  PyErr_Clear();
                  return Status::InvalidArgument(bad_velocity);
                }
                std::copy(va.data(), va.data() + va.size(), v);
                return Status::Ok();
              } catch (py::error_already_set& e) {
                e.restore();  // re-raised below, once the sampler has returned
                python_raised = true;
                return Status(StatusCode::kCancelled, "velocity_fn raised");
              }
            };
            QueryDiagnostics diag;
            Status s;
            {
              py::gil_scoped_release release;
              std::lock_guard<std::mutex> lock(self.mu);
              s = self.sidecar->Query(x.in, velocity, n.data(), chunk_data, &diag);
            }
            if (python_raised) throw py::error_already_set();
            ThrowIfError(s);
            py::dict info;
            FillDiagnostics(diag, info);
            py::list steps;
            for (const auto& r : diag.steps) {
              py::dict st;
              st["t"] = r.t;
              st["lambda"] = r.lambda;
              st["v_norm"] = r.v_norm;
              st["g_norm"] = r.g_norm;
              st["g_pos_norm"] = r.g_pos_norm;
              st["g_neg_norm"] = r.g_neg_norm;
              st["cap_pos"] = r.cap_pos;
              st["cap_neg"] = r.cap_neg;
              st["cap_total"] = r.cap_total;
              st["eff_pos"] = r.eff_pos;
              st["eff_neg"] = r.eff_neg;
              st["similarity"] = r.similarity;
              st["cap_scale"] = r.cap_scale;
              steps.append(st);
            }
            info["steps"] = steps;
            return py::make_tuple(chunk, info);
          },
          py::arg("velocity_fn"), py::arg("noise"), py::arg("token") = py::none(), py::arg("head_input") = py::none(),
          py::arg("n_exec") = 0, py::arg("executed_actions") = py::none(), py::arg("state") = py::none())
      .def(
          "normalize",
          [](PySidecar& self, py::handle actions, py::handle state) {
            const auto& shape = self.sidecar->config().shape;
            FloatArray a = ShapedArray(actions, {-1, shape.robot_dim}, "actions");
            const FloatArray st = StateArray(state);
            py::array_t<float> out({a.shape(0), static_cast<py::ssize_t>(shape.dim)});
            std::fill(out.mutable_data(), out.mutable_data() + out.size(), 0.0f);
            ThrowIfError(guidance::MapToModel(self.sidecar->action_transform(), self.sidecar->normalizer(), a.data(),
                                              static_cast<std::size_t>(a.shape(0)), out.mutable_data(),
                                              state.is_none() ? nullptr : st.data(), state.is_none() ? 0 : static_cast<std::size_t>(st.size()),
                                              0, static_cast<std::size_t>(shape.dim)));
            return out;
          },
          py::arg("actions"), py::arg("state") = py::none(),
          "Robot units (n, d_robot) -> the action transforms (relative to `state`) -> normalized, padded (n, d).")
      .def(
          "unnormalize",
          [](PySidecar& self, py::handle chunk, py::handle state) {
            const auto& shape = self.sidecar->config().shape;
            FloatArray a = ShapedArray(chunk, {-1, shape.dim}, "chunk");
            const FloatArray st = StateArray(state);
            py::array_t<float> out({a.shape(0), static_cast<py::ssize_t>(shape.robot_dim)});
            ThrowIfError(guidance::MapToRobot(self.sidecar->action_transform(), self.sidecar->normalizer(), a.data(),
                                              static_cast<std::size_t>(a.shape(0)), out.mutable_data(),
                                              state.is_none() ? nullptr : st.data(), state.is_none() ? 0 : static_cast<std::size_t>(st.size()),
                                              static_cast<std::size_t>(shape.dim), 0));
            return out;
          },
          py::arg("chunk"), py::arg("state") = py::none(),
          "Normalized (n, d) -> unnormalized -> the inverse action transforms (with `state`) -> robot units "
          "(n, d_robot).")
      .def("counters",
           [](PySidecar& self) {
             std::lock_guard<std::mutex> lock(self.mu);
             return Counters(self.sidecar->counters());
           })
      .def_property_readonly("episode_id", [](PySidecar& self) { return self.sidecar->episode_id(); })
      .def_property_readonly("recorded_steps", [](PySidecar& self) { return self.sidecar->recorded_steps(); })
      .def_property_readonly("buffered_steps", [](PySidecar& self) { return self.sidecar->buffered_steps(); })
      .def_property_readonly("session_id", [](PySidecar& self) { return self.sidecar->session_id(); })
      .def_property_readonly("shape",
                             [](PySidecar& self) {
                               const auto& s = self.sidecar->config().shape;
                               return py::make_tuple(s.horizon, s.dim, s.robot_dim);
                             })
      .def_property_readonly("guidance_config",
                             [](PySidecar& self) { return GuidanceConfigDict(self.sidecar->config().guidance); })
      .def_property_readonly("deadline_ms",
                             [](PySidecar& self) { return self.sidecar->config().deadline.count(); })
      .def_property_readonly("bank", [](PySidecar& self) { return self.sidecar->config().bank; })
      .def_property_readonly("task", [](PySidecar& self) { return self.sidecar->config().task; })
      .def_property_readonly("action_transforms",
                             [](PySidecar& self) {
                               const auto& c = self.sidecar->config().action_transforms;
                               py::dict d;
                               d["sign_flip"] = c.sign_flip;
                               d["aloha_gripper"] = c.aloha_gripper;
                               d["delta_mask"] = c.delta_mask;
                               d["needs_state"] = self.sidecar->action_transform().needs_state();
                               d["state_size"] = self.sidecar->action_transform().state_size();
                               return d;
                             })
      .def_property_readonly("normalization", [](PySidecar& self) {
        return std::string(guidance::NormalizationKindName(self.sidecar->config().normalization));
      });
}

}  // namespace traceflow::python
