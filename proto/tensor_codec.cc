#include "proto/tensor_codec.h"

#include <bit>
#include <cstring>

#include "common/finite.h"

namespace traceflow::proto {
namespace {

static_assert(std::endian::native == std::endian::little || std::endian::native == std::endian::big);

void CopyToLittleEndian(const float* values, std::size_t count, std::string* out) {
  out->resize(count * sizeof(float));
  if constexpr (std::endian::native == std::endian::little) {
    if (count > 0) std::memcpy(out->data(), values, count * sizeof(float));
  } else {
    for (std::size_t i = 0; i < count; ++i) {
      std::uint32_t bits;
      std::memcpy(&bits, values + i, 4);
      bits = __builtin_bswap32(bits);
      std::memcpy(out->data() + 4 * i, &bits, 4);
    }
  }
}

}  // namespace

std::string ShapeString(const std::vector<std::int64_t>& shape) {
  std::string s = "[";
  for (std::size_t i = 0; i < shape.size(); ++i) s += (i ? ", " : "") + std::to_string(shape[i]);
  return s + "]";
}

void EncodeTensor(const float* values, std::size_t count, std::initializer_list<std::int64_t> shape,
                  v1::Tensor* out) {
  out->Clear();
  for (std::int64_t d : shape) out->add_shape(d);
  out->set_dtype(v1::FLOAT32);
  CopyToLittleEndian(values, count, out->mutable_data());
}

void EncodeTensor(const std::vector<float>& values, const std::vector<std::int64_t>& shape, v1::Tensor* out) {
  out->Clear();
  for (std::int64_t d : shape) out->add_shape(d);
  out->set_dtype(v1::FLOAT32);
  CopyToLittleEndian(values.data(), values.size(), out->mutable_data());
}

Result<DecodedTensor> DecodeTensor(const v1::Tensor& t, const std::string& what, std::int64_t max_elements) {
  if (t.dtype() != v1::FLOAT32) {
    return Status::InvalidArgument(what + ": unknown dtype " + std::to_string(t.dtype()) + " (only FLOAT32)");
  }
  DecodedTensor out;
  std::int64_t count = 1;
  for (std::int64_t d : t.shape()) {
    if (d < 0) return Status::InvalidArgument(what + ": negative dimension in shape");
    if (d > 0 && count > max_elements / d) {
      return Status::InvalidArgument(what + ": more than " + std::to_string(max_elements) + " elements");
    }
    count *= d;
    out.shape.push_back(d);
  }
  if (t.shape_size() == 0) count = t.data().empty() ? 0 : 1;  // a scalar has shape []
  if (static_cast<std::uint64_t>(count) * 4 != t.data().size()) {
    return Status::InvalidArgument(what + ": shape " + ShapeString(out.shape) + " needs " + std::to_string(count * 4) +
                                   " bytes of float32, the tensor has " + std::to_string(t.data().size()));
  }
  out.values.resize(static_cast<std::size_t>(count));
  if (count > 0) {
    std::memcpy(out.values.data(), t.data().data(), t.data().size());
    if constexpr (std::endian::native == std::endian::big) {
      for (float& v : out.values) {
        std::uint32_t bits;
        std::memcpy(&bits, &v, 4);
        bits = __builtin_bswap32(bits);
        std::memcpy(&v, &bits, 4);
      }
    }
  }
  TF_RETURN_IF_ERROR(CheckFinite(out.values.data(), out.values.size(), what));
  return out;
}

Result<DecodedTensor> DecodeTensorShaped(const v1::Tensor& t, const std::string& what,
                                         const std::vector<std::int64_t>& expected, std::int64_t max_elements) {
  TF_ASSIGN_OR_RETURN(DecodedTensor out, DecodeTensor(t, what, max_elements));
  bool match = out.shape.size() == expected.size();
  for (std::size_t i = 0; match && i < expected.size(); ++i) {
    match = expected[i] < 0 || expected[i] == out.shape[i];
  }
  if (!match) {
    return Status::InvalidArgument(what + ": shape " + ShapeString(out.shape) + ", expected " +
                                   ShapeString(expected) + " (-1 = any)");
  }
  return out;
}

}  // namespace traceflow::proto
