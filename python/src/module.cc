// traceflow._core: the extension module behind the `traceflow` package (docs/python.md).
// Thin bindings: the C++ client, sidecar and guidance field do the work; errors leave as
// traceflow.TraceFlowError(code, message); calls that may wait on the network release the GIL.
#include <pybind11/stl.h>

#include <string>

#include "guidance/guidance_field.h"
#include "python/src/bindings.h"

namespace traceflow::python {

void ThrowIfError(const Status& status) {
  if (!status.ok()) throw StatusError{std::string(StatusCodeName(status.code())), status.message()};
}

void ThrowInvalid(const std::string& message) { throw StatusError{"INVALID_ARGUMENT", message}; }

namespace {

template <typename T>
T Attr(py::handle obj, const char* name, const char* what) {
  if (!py::hasattr(obj, name)) ThrowInvalid(std::string(what) + ": missing attribute '" + name + "'");
  try {
    return obj.attr(name).cast<T>();
  } catch (const py::cast_error&) {
    ThrowInvalid(std::string(what) + ": attribute '" + name + "' has the wrong type");
  }
}

}  // namespace

guidance::GuidanceConfig GuidanceConfigFrom(py::handle c) {
  const char* what = "GuidanceConfig";
  guidance::GuidanceConfig g;
  g.steps = Attr<int>(c, "steps", what);
  g.k_pos = Attr<int>(c, "k_pos", what);
  g.k_neg = Attr<int>(c, "k_neg", what);
  g.sigma_pos = Attr<float>(c, "sigma_pos", what);
  g.sigma_neg = Attr<float>(c, "sigma_neg", what);
  g.lambda_max = Attr<float>(c, "lambda_max", what);
  g.beta_neg = Attr<float>(c, "beta_neg", what);
  g.t_cut = Attr<float>(c, "t_cut", what);
  g.c_pos = Attr<float>(c, "c_pos", what);
  g.c_neg = Attr<float>(c, "c_neg", what);
  g.c_total = Attr<float>(c, "c_total", what);
  g.temperature = Attr<float>(c, "temperature", what);
  auto mode = guidance::ParseGuidanceMode(Attr<std::string>(c, "mode", what));
  ThrowIfError(mode.status());
  g.mode = *mode;
  return g;
}

py::dict GuidanceConfigDict(const guidance::GuidanceConfig& g) {
  py::dict d;
  d["steps"] = g.steps;
  d["k_pos"] = g.k_pos;
  d["k_neg"] = g.k_neg;
  d["sigma_pos"] = g.sigma_pos;
  d["sigma_neg"] = g.sigma_neg;
  d["lambda_max"] = g.lambda_max;
  d["beta_neg"] = g.beta_neg;
  d["t_cut"] = g.t_cut;
  d["c_pos"] = g.c_pos;
  d["c_neg"] = g.c_neg;
  d["c_total"] = g.c_total;
  d["temperature"] = g.temperature;
  d["mode"] = std::string(guidance::GuidanceModeName(g.mode));
  return d;
}

guidance::ChunkShape ChunkShapeFrom(py::handle s) {
  const char* what = "ChunkShape";
  return guidance::ChunkShape{Attr<int>(s, "horizon", what), Attr<int>(s, "dim", what),
                              Attr<int>(s, "robot_dim", what)};
}

FloatArray ShapedArray(py::handle obj, const std::vector<py::ssize_t>& shape, const char* what) {
  FloatArray a;
  try {
    a = FloatArray::ensure(obj);
  } catch (const py::error_already_set&) {
    a = FloatArray();
  }
  if (!a) PyErr_Clear();
  if (!a) ThrowInvalid(std::string(what) + ": not convertible to a float32 array");
  bool ok = a.ndim() == static_cast<py::ssize_t>(shape.size());
  for (std::size_t i = 0; ok && i < shape.size(); ++i) {
    ok = shape[i] < 0 || a.shape(static_cast<py::ssize_t>(i)) == shape[i];
  }
  if (!ok) {
    auto dims = [](auto n, auto at) {
      std::string s = "(";
      for (decltype(n) i = 0; i < n; ++i) s += (i ? ", " : "") + (at(i) < 0 ? std::string("*") : std::to_string(at(i)));
      return s + ")";
    };
    const auto n = static_cast<py::ssize_t>(shape.size());
    ThrowInvalid(std::string(what) + ": shape " + dims(a.ndim(), [&](py::ssize_t i) { return a.shape(i); }) +
                 ", expected " + dims(n, [&](py::ssize_t i) { return shape[static_cast<std::size_t>(i)]; }));
  }
  return a;
}

py::array_t<float> NewArray(const float* data, const std::vector<py::ssize_t>& shape) {
  py::array_t<float> out(shape);
  std::copy(data, data + out.size(), out.mutable_data());
  return out;
}

py::array_t<float> ViewArray(const std::vector<float>& data, const std::vector<py::ssize_t>& shape,
                             py::handle base) {
  py::array_t<float> out(shape, data.data(), base);
  py::detail::array_proxy(out.ptr())->flags &= ~py::detail::npy_api::NPY_ARRAY_WRITEABLE_;
  return out;
}

namespace {

py::dict StepRecordDict(const guidance::StepRecord& r) {
  py::dict d;
  d["t"] = r.t;
  d["lambda"] = r.lambda;
  d["v_norm"] = r.v_norm;
  d["g_pos_norm"] = r.g_pos_norm;
  d["g_neg_norm"] = r.g_neg_norm;
  d["g_norm"] = r.g_norm;
  d["g_pos_raw_norm"] = r.g_pos_raw_norm;
  d["g_neg_raw_norm"] = r.g_neg_raw_norm;
  d["cap_pos"] = r.cap_pos;
  d["cap_neg"] = r.cap_neg;
  d["cap_total"] = r.cap_total;
  d["eff_pos"] = r.eff_pos;
  d["eff_neg"] = r.eff_neg;
  d["similarity"] = r.similarity;
  d["cap_scale"] = r.cap_scale;
  return d;
}

// GuidanceField plus the config and shape it was built with (for argument checks).
struct PyGuidanceField {
  guidance::GuidanceField field;
  guidance::ChunkShape shape;

  py::tuple Compute(py::handle a_t, float t, py::handle v, bool with_record) {
    const py::ssize_t h = shape.horizon, d = shape.dim;
    FloatArray a = ShapedArray(a_t, {h, d}, "a_t");
    FloatArray vv = ShapedArray(v, {h, d}, "v");
    py::array_t<float> g({h, d});
    guidance::StepRecord record;
    ThrowIfError(field.Compute(a.data(), t, vv.data(), g.mutable_data(), with_record ? &record : nullptr));
    return py::make_tuple(g, with_record ? py::object(StepRecordDict(record)) : py::object(py::none()));
  }
};

PyGuidanceField MakeField(py::handle config, py::handle shape_obj, py::handle success_windows,
                          py::handle success_similarities, py::handle failure_windows) {
  const guidance::GuidanceConfig cfg = GuidanceConfigFrom(config);
  const guidance::ChunkShape shape = ChunkShapeFrom(shape_obj);
  ThrowIfError(shape.Validate());
  const py::ssize_t h = shape.horizon, d = shape.dim;
  FloatArray sw, ss, fw;
  std::size_t kp = 0, kn = 0;
  if (!success_windows.is_none()) {
    sw = ShapedArray(success_windows, {-1, h, d}, "success_windows");
    kp = static_cast<std::size_t>(sw.shape(0));
  }
  if (kp > 0) {
    if (success_similarities.is_none()) ThrowInvalid("success_similarities: needed with success_windows");
    ss = ShapedArray(success_similarities, {static_cast<py::ssize_t>(kp)}, "success_similarities");
  }
  if (!failure_windows.is_none()) {
    fw = ShapedArray(failure_windows, {-1, h, d}, "failure_windows");
    kn = static_cast<std::size_t>(fw.shape(0));
  }
  auto field = guidance::GuidanceField::Create(cfg, shape, {kp ? sw.data() : nullptr, kp ? ss.data() : nullptr, kp},
                                               {kn ? fw.data() : nullptr, nullptr, kn});
  ThrowIfError(field.status());
  return PyGuidanceField{std::move(field).value(), shape};
}

}  // namespace

void BindGuidance(py::module_& m) {
  m.def("_validate_guidance_config", [](py::handle c) { ThrowIfError(GuidanceConfigFrom(c).Validate()); });
  m.def("_lambda", [](py::handle c, float t) { return GuidanceConfigFrom(c).Lambda(t); });
  m.def("_default_guidance_config", []() { return GuidanceConfigDict(guidance::GuidanceConfig{}); });

  py::class_<PyGuidanceField>(m, "GuidanceField",
                              "The C++ guidance field g(A_t, t, v) of one query (SPEC §2). Windows are "
                              "normalized and padded: (K, H, d) float32.")
      .def(py::init(&MakeField), py::arg("config"), py::arg("shape"), py::arg("success_windows") = py::none(),
           py::arg("success_similarities") = py::none(), py::arg("failure_windows") = py::none())
      .def(
          "guidance",
          [](PyGuidanceField& f, py::handle a_t, float t, py::handle v) {
            py::tuple out = f.Compute(a_t, t, v, false);
            return py::object(out[0]);
          },
          py::arg("a_t"), py::arg("t"), py::arg("v"), "g (H, d) float32 at A_t (H, d), solver time t, base velocity v.")
      .def(
          "guidance_record",
          [](PyGuidanceField& f, py::handle a_t, float t, py::handle v) { return f.Compute(a_t, t, v, true); },
          py::arg("a_t"), py::arg("t"), py::arg("v"), "(g, step record dict).")
      .def_property_readonly("success_count", [](const PyGuidanceField& f) { return f.field.success_density().count(); })
      .def_property_readonly("failure_count", [](const PyGuidanceField& f) { return f.field.failure_density().count(); });
}

}  // namespace traceflow::python

PYBIND11_MODULE(_core, m) {
  namespace py = pybind11;
  using traceflow::python::StatusError;
  m.doc() = "TraceFlow C++ core: Client, Sidecar, GuidanceField, PackingVlmEncoder (see docs/python.md)";
  // traceflow.TraceFlowError lives in pure Python (traceflow/errors.py) so that it can be
  // caught, pickled and subclassed like any Python exception.
  static py::handle error_type = py::object(py::module_::import("traceflow.errors").attr("TraceFlowError")).release();
  py::register_exception_translator([](std::exception_ptr p) {
    try {
      if (p) std::rethrow_exception(p);
    } catch (const StatusError& e) {
      py::object err = py::handle(error_type)(e.code, e.message);
      PyErr_SetObject(error_type.ptr(), err.ptr());
    }
  });
  traceflow::python::BindGuidance(m);
  traceflow::python::BindFusedStep(m);
  traceflow::python::BindClient(m);
  traceflow::python::BindSidecar(m);
  traceflow::python::BindPacking(m);
}
