// traceflow._core.PackingVlmEncoder: the packing mock's VLM-state encoder
// (sim/packing_mock/vlm_features.h) for traceflow.packing, so that the Python packing policy
// keys its queries with the same head input as the C++ policy server's packing mock and the
// bridge's local trace files (docs/python.md, "The robot bridge against it").
#include <pybind11/stl.h>

#include <cmath>
#include <cstdint>
#include <string>

#include "python/src/bindings.h"
#include "sim/packing_mock/vlm_features.h"

namespace traceflow::python {
namespace {

mock::Vec2 Vec2From(py::handle obj, const char* what) {
  FloatArray a = ShapedArray(obj, {2}, what);
  return {static_cast<double>(a.data()[0]), static_cast<double>(a.data()[1])};
}

void CheckFinite(const mock::Observation& o) {
  bool ok = std::isfinite(o.ee.x) && std::isfinite(o.ee.y) && std::isfinite(o.gripper) && std::isfinite(o.box.x) &&
            std::isfinite(o.box.y) && std::isfinite(o.last_move.x) && std::isfinite(o.last_move.y);
  for (const mock::Vec2& f : o.fruit) ok = ok && std::isfinite(f.x) && std::isfinite(f.y);
  if (!ok) ThrowInvalid("PackingVlmEncoder.encode: the observation holds NaN or Inf");
}

struct PyPackingEncoder {
  mock::VlmStateEncoder encoder;

  py::array_t<float> Encode(py::handle ee, double gripper, int held, py::handle fruit, py::handle in_box,
                            py::handle box, py::handle last_move, int step, std::uint64_t noise_seed) const {
    mock::Observation o;
    o.ee = Vec2From(ee, "ee");
    o.gripper = gripper;
    if (held < -1 || held >= mock::kFruitCount) ThrowInvalid("held must be -1 (none) or a fruit index 0..2");
    o.held = held;
    FloatArray f = ShapedArray(fruit, {mock::kFruitCount, 2}, "fruit");
    FloatArray b = ShapedArray(in_box, {mock::kFruitCount}, "in_box");
    for (int i = 0; i < mock::kFruitCount; ++i) {
      o.fruit[static_cast<std::size_t>(i)] = {static_cast<double>(f.data()[2 * i]),
                                              static_cast<double>(f.data()[2 * i + 1])};
      if (!std::isfinite(b.data()[i])) ThrowInvalid("in_box holds NaN or Inf");
      o.in_box[static_cast<std::size_t>(i)] = b.data()[i] > 0.5f;
    }
    o.box = Vec2From(box, "box");
    o.last_move = Vec2From(last_move, "last_move");
    if (step < 0) ThrowInvalid("step must be >= 0");
    o.step = step;
    CheckFinite(o);
    py::array_t<float> state(encoder.state_dim());
    encoder.Encode(o, noise_seed, state.mutable_data());
    return state;
  }
};

PyPackingEncoder MakeEncoder(int state_dim, double obs_noise, std::uint64_t projection_seed) {
  mock::VlmFeatureConfig config;
  config.state_dim = state_dim;
  config.obs_noise = obs_noise;
  config.projection_seed = projection_seed;
  Result<mock::VlmStateEncoder> encoder = mock::VlmStateEncoder::Create(config);
  ThrowIfError(encoder.status());
  return PyPackingEncoder{std::move(encoder).value()};
}

}  // namespace

void BindPacking(py::module_& m) {
  const mock::VlmFeatureConfig defaults;
  py::class_<PyPackingEncoder>(m, "PackingVlmEncoder",
                               "The packing mock's VLM state (sim/packing_mock/vlm_features.h): fixed features "
                               "of the observation through a fixed random projection, plus observation noise.")
      .def(py::init(&MakeEncoder), py::arg("state_dim") = defaults.state_dim,
           py::arg("obs_noise") = defaults.obs_noise, py::arg("projection_seed") = defaults.projection_seed)
      .def_property_readonly("state_dim", [](const PyPackingEncoder& e) { return e.encoder.state_dim(); })
      .def_property_readonly("obs_noise", [](const PyPackingEncoder& e) { return e.encoder.config().obs_noise; })
      .def("encode", &PyPackingEncoder::Encode, py::arg("ee"), py::arg("gripper"), py::arg("held"),
           py::arg("fruit"), py::arg("in_box"), py::arg("box"), py::arg("last_move"), py::arg("step"),
           py::arg("noise_seed") = 0,
           "The state (state_dim,) float32 of one observation; the same noise_seed gives the same noise. "
           "INVALID_ARGUMENT on a wrong shape, NaN/Inf or held outside -1..2.");
}

}  // namespace traceflow::python
