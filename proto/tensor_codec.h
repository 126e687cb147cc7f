// Conversions between traceflow.v1.Tensor and contiguous float32 arrays, shared by the
// server and the client. Tensors carry little-endian float32 data with an explicit shape
// (SPEC §9). Decoding checks the shape against the byte size and, where asked, the
// expected shape, and rejects NaN/Inf; it never trusts the sender.
// Pure functions: safe to call from several threads at once.
#pragma once

#include <cstdint>
#include <initializer_list>
#include <string>
#include <vector>

#include "common/status.h"
#include "traceflow/v1/tensor.pb.h"

namespace traceflow::proto {

// Writes `values` with `shape` into `out` (prod(shape) must equal values.size()).
void EncodeTensor(const float* values, std::size_t count, std::initializer_list<std::int64_t> shape,
                  v1::Tensor* out);
void EncodeTensor(const std::vector<float>& values, const std::vector<std::int64_t>& shape, v1::Tensor* out);

// A decoded tensor: its shape and values.
struct DecodedTensor {
  std::vector<std::int64_t> shape;
  std::vector<float> values;
};

// Decodes `t`. INVALID_ARGUMENT (naming `what`) when the dtype is unknown, a dimension is
// negative, prod(shape)·4 differs from the data size, the element count exceeds
// `max_elements`, or a value is NaN/Inf.
Result<DecodedTensor> DecodeTensor(const v1::Tensor& t, const std::string& what,
                                   std::int64_t max_elements = std::int64_t{1} << 28);

// As DecodeTensor, and the shape must be `expected` (-1 = any size in that dimension).
Result<DecodedTensor> DecodeTensorShaped(const v1::Tensor& t, const std::string& what,
                                         const std::vector<std::int64_t>& expected,
                                         std::int64_t max_elements = std::int64_t{1} << 28);

// "[2, 3]".
std::string ShapeString(const std::vector<std::int64_t>& shape);

}  // namespace traceflow::proto
