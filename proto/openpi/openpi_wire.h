// The openpi serving wire format (SPEC §11, docs/policy-server.md): msgpack values with
// numpy arrays as openpi's msgpack_numpy maps. Used by the policy server and by the robot
// bridge; depends on msgpack-cxx and common/ only (no sidecar, no bank).
//
// A Value is nil, bool, int, float, string, bytes, ndarray, list, or map with string keys.
// On the wire an ndarray is {"__ndarray__": true, "data": <bin>, "dtype": "<f4", "shape":
// [..]}; a numpy scalar is {"__npgeneric__": true, "data": <item>, "dtype": "<f4"}. openpi
// packs these marker keys as msgpack *bin* (Python bytes): EncodeValue does the same, so an
// unmodified openpi client (which tests `b"__ndarray__" in obj`) decodes our arrays, and
// DecodeValue accepts map keys as str or bin. Object, void, string and complex dtypes are
// refused; only little-endian (or one-byte) dtypes are accepted.
//
// NaN/Inf: the codec carries any float bit pattern as it came; the float32 getters below
// reject non-finite values when the caller passes Finite::kRequire.
//
// Thread safety: values are plain data; the free functions are pure and may run
// concurrently.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "common/status.h"

namespace traceflow::openpi {

// numpy dtypes the wire carries (their numpy str: "|b1", "|i1", "<i2", ..., "<f8").
enum class DType { kBool, kInt8, kUInt8, kInt16, kUInt16, kInt32, kUInt32, kInt64, kUInt64, kFloat32, kFloat64 };

// Bytes per element.
std::size_t DTypeSize(DType dtype);
// numpy's dtype.str ("<f4", "|u1", ...).
std::string_view DTypeName(DType dtype);
// Parses a numpy dtype str. INVALID_ARGUMENT for object ("|O"), void, strings, complex,
// float16, big-endian multi-byte types, or anything else unknown.
Result<DType> ParseDType(std::string_view name);

// A dense row-major array; data holds exactly product(shape) * DTypeSize(dtype) bytes.
struct NdArray {
  DType dtype = DType::kFloat32;
  std::vector<std::int64_t> shape;
  std::string data;

  // Elements (product of the shape; 1 for a 0-d array).
  std::int64_t size() const;
  // A float32 array of `shape` copied from `values` (product(shape) floats).
  static NdArray Float32(std::vector<std::int64_t> shape, const float* values);
};

class Value {
 public:
  enum class Kind { kNil, kBool, kInt, kFloat, kString, kBytes, kArray, kList, kMap };

  Value() = default;  // nil
  static Value Nil() { return Value(); }
  static Value Bool(bool b);
  static Value Int(std::int64_t i);
  static Value Float(double f);
  static Value String(std::string s);
  static Value Bytes(std::string b);
  static Value Array(NdArray a);
  static Value List(std::vector<Value> items = {});
  static Value Map();  // empty map; fill with Set

  Kind kind() const { return kind_; }
  bool is_nil() const { return kind_ == Kind::kNil; }
  bool is_map() const { return kind_ == Kind::kMap; }

  // Accessors; precondition: the matching kind.
  bool as_bool() const { return bool_; }
  std::int64_t as_int() const { return int_; }
  double as_float() const { return float_; }
  const std::string& as_string() const { return string_; }  // kString and kBytes
  const NdArray& as_array() const { return array_; }
  NdArray& mutable_array() { return array_; }
  const std::vector<Value>& items() const { return items_; }  // kList elements, kMap values
  std::vector<Value>& mutable_items() { return items_; }
  const std::vector<std::string>& keys() const { return keys_; }  // kMap keys, in wire order

  // Map access: the value under `key`, or nullptr (also when this is not a map).
  const Value* Find(std::string_view key) const;
  Value* Find(std::string_view key);
  // Sets `key` (replacing an existing entry); precondition: is_map(). Returns *this.
  Value& Set(std::string key, Value value);
  // Removes `key` if present; returns whether it was.
  bool Erase(std::string_view key);

  // "nil", "bool", "int", "float", "string", "bytes", "ndarray", "list", "map".
  static std::string_view KindName(Kind kind);

 private:
  Kind kind_ = Kind::kNil;
  bool bool_ = false;
  std::int64_t int_ = 0;
  double float_ = 0.0;
  std::string string_;
  NdArray array_;
  std::vector<std::string> keys_;
  std::vector<Value> items_;
};

// Bounds on what DecodeValue accepts (a peer must not make the server allocate without end).
struct DecodeLimits {
  std::size_t max_bytes = 64u << 20;        // the whole message
  std::size_t max_depth = 32;               // nesting of lists and maps
  std::size_t max_container = 1u << 20;     // entries of one list or map
  std::size_t max_string = 1u << 20;        // bytes of one string
  std::size_t max_binary = 64u << 20;       // bytes of one bin (array data)
  std::size_t max_array_dims = 8;           // dimensions of one ndarray
};

// Serializes `value` to msgpack: floats always as float64, whole ones too (SPEC §11), ints
// in their smallest form, ndarray and numpy-scalar marker keys as bin like openpi's
// msgpack_numpy.
std::string EncodeValue(const Value& value);
// Parses one msgpack message. INVALID_ARGUMENT for malformed or truncated input, trailing
// bytes, limits exceeded, non-string map keys, duplicate keys, an ndarray map whose dtype is
// refused or whose data size does not match its shape, ints beyond int64, or msgpack ext
// types. Numpy scalars ({"__npgeneric__": ...}) decode to a 0-d NdArray.
Result<Value> DecodeValue(std::string_view bytes, const DecodeLimits& limits = {});

// Whether the float getters accept NaN/Inf.
enum class Finite { kAllow, kRequire };

// A float32 matrix, row-major.
struct FloatMatrix {
  std::int64_t rows = 0;
  std::int64_t cols = 0;
  std::vector<float> data;
};

// The values of a numeric ndarray (bool and ints convert exactly where float32 can, floats
// round to float32) in row-major order. INVALID_ARGUMENT with `what` in the message for
// non-finite values under kRequire (including float64 values beyond float32's range).
Result<std::vector<float>> ToFloat32(const NdArray& array, Finite finite, std::string_view what = "array");
// `value` as a 2-D float32 matrix: a 2-D ndarray, or a list of equal-length lists of
// numbers. `rows`/`cols` >= 0 demand that size (-1: any). A 1-D ndarray counts as one row
// only when `allow_vector_as_row`. INVALID_ARGUMENT naming `what` otherwise.
Result<FloatMatrix> ToFloatMatrix(const Value& value, Finite finite, std::string_view what = "array",
                                  std::int64_t rows = -1, std::int64_t cols = -1,
                                  bool allow_vector_as_row = false);
// `value` as a flat float32 vector (an ndarray of any shape, a list of numbers, or a single
// number / 0-d array as one element); `size` >= 0 demands that many elements.
Result<std::vector<float>> ToFloatVector(const Value& value, Finite finite, std::string_view what = "array",
                                         std::int64_t size = -1);
// `value` as an integer: an int, a whole float, or a one-element integer ndarray (numpy
// scalar). INVALID_ARGUMENT otherwise.
Result<std::int64_t> ToInt(const Value& value, std::string_view what = "value");
// `value` as a string (str or bytes). INVALID_ARGUMENT otherwise.
Result<std::string> ToString(const Value& value, std::string_view what = "value");

}  // namespace traceflow::openpi
