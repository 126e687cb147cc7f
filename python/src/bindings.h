// What the pybind11 sources of traceflow._core share: Status → TraceFlowError, the
// GuidanceConfig / ChunkShape conversions from the Python dataclasses, and float32 array
// helpers (numpy through the buffer protocol).
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cstddef>
#include <initializer_list>
#include <string>
#include <vector>

#include "common/status.h"
#include "guidance/guidance_config.h"

namespace traceflow::python {

namespace py = pybind11;

// A C-contiguous float32 array; other dtypes and layouts are converted (one copy).
using FloatArray = py::array_t<float, py::array::c_style | py::array::forcecast>;

// A C++ error on its way to Python: translated into traceflow.TraceFlowError(code, message).
struct StatusError {
  std::string code;     // gRPC code name, e.g. "INVALID_ARGUMENT"
  std::string message;  // the server's or the library's message
};

// Throws StatusError for a non-OK status.
void ThrowIfError(const Status& status);
[[noreturn]] void ThrowInvalid(const std::string& message);

// Reads a traceflow.GuidanceConfig (or any object with its attribute names) into the C++
// struct; INVALID_ARGUMENT for a missing attribute or an unknown mode.
guidance::GuidanceConfig GuidanceConfigFrom(py::handle config);
// The C++ struct as a dict of the dataclass's field names (mode as "bounded" / "direct").
py::dict GuidanceConfigDict(const guidance::GuidanceConfig& config);
guidance::ChunkShape ChunkShapeFrom(py::handle shape);

// Converts `obj` to a float32 array of exactly `shape` (-1: any size) or raises
// INVALID_ARGUMENT naming `what`.
FloatArray ShapedArray(py::handle obj, const std::vector<py::ssize_t>& shape, const char* what);
// A new float32 numpy array of `shape`, filled from `data`.
py::array_t<float> NewArray(const float* data, const std::vector<py::ssize_t>& shape);
// A numpy view of `data` (owned by `base`, which the array keeps alive); read-only.
py::array_t<float> ViewArray(const std::vector<float>& data, const std::vector<py::ssize_t>& shape,
                             py::handle base);

void BindGuidance(py::module_& m);
void BindFusedStep(py::module_& m);
void BindClient(py::module_& m);
void BindSidecar(py::module_& m);
void BindPacking(py::module_& m);

}  // namespace traceflow::python
