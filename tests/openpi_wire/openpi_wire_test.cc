// The openpi wire codec against bytes written by Python's msgpack with openpi's
// msgpack_numpy layout, and its refusals (object dtypes, size mismatches, limits, NaN).
#include "proto/openpi/openpi_wire.h"

#include <cmath>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

#include <gtest/gtest.h>

namespace traceflow::openpi {
namespace {

// Fixtures made once with /usr/bin/python3 (the commands are above each array).
// msgpack.packb({"prompt": "pack", "observation/state": np.array([[1.5, -2, .25], [3, 4, 5]], np.float32), "n": 7,
//   "neg": -3, "flag": True, "none": None, "pi": 3.25, "img": np.arange(6, dtype=np.uint8).reshape(1, 2, 3),
//   "list": [1, "a", 2.5], "scalar": np.float32(0.5), "idx": np.int64(42), "f8": np.array([1.0, 2.0])},
//   default=openpi msgpack_numpy.pack_array)  (python3-msgpack 1.0.3, numpy 1.24)
constexpr unsigned char kPythonObservation[] = {
    0x8c, 0xa6, 0x70, 0x72, 0x6f, 0x6d, 0x70, 0x74, 0xa4, 0x70, 0x61, 0x63, 0x6b, 0xb1, 0x6f, 0x62,
    0x73, 0x65, 0x72, 0x76, 0x61, 0x74, 0x69, 0x6f, 0x6e, 0x2f, 0x73, 0x74, 0x61, 0x74, 0x65, 0x84,
    0xc4, 0x0b, 0x5f, 0x5f, 0x6e, 0x64, 0x61, 0x72, 0x72, 0x61, 0x79, 0x5f, 0x5f, 0xc3, 0xc4, 0x04,
    0x64, 0x61, 0x74, 0x61, 0xc4, 0x18, 0x00, 0x00, 0xc0, 0x3f, 0x00, 0x00, 0x00, 0xc0, 0x00, 0x00,
    0x80, 0x3e, 0x00, 0x00, 0x40, 0x40, 0x00, 0x00, 0x80, 0x40, 0x00, 0x00, 0xa0, 0x40, 0xc4, 0x05,
    0x64, 0x74, 0x79, 0x70, 0x65, 0xa3, 0x3c, 0x66, 0x34, 0xc4, 0x05, 0x73, 0x68, 0x61, 0x70, 0x65,
    0x92, 0x02, 0x03, 0xa1, 0x6e, 0x07, 0xa3, 0x6e, 0x65, 0x67, 0xfd, 0xa4, 0x66, 0x6c, 0x61, 0x67,
    0xc3, 0xa4, 0x6e, 0x6f, 0x6e, 0x65, 0xc0, 0xa2, 0x70, 0x69, 0xcb, 0x40, 0x0a, 0x00, 0x00, 0x00,
    0x00, 0x00, 0x00, 0xa3, 0x69, 0x6d, 0x67, 0x84, 0xc4, 0x0b, 0x5f, 0x5f, 0x6e, 0x64, 0x61, 0x72,
    0x72, 0x61, 0x79, 0x5f, 0x5f, 0xc3, 0xc4, 0x04, 0x64, 0x61, 0x74, 0x61, 0xc4, 0x06, 0x00, 0x01,
    0x02, 0x03, 0x04, 0x05, 0xc4, 0x05, 0x64, 0x74, 0x79, 0x70, 0x65, 0xa3, 0x7c, 0x75, 0x31, 0xc4,
    0x05, 0x73, 0x68, 0x61, 0x70, 0x65, 0x93, 0x01, 0x02, 0x03, 0xa4, 0x6c, 0x69, 0x73, 0x74, 0x93,
    0x01, 0xa1, 0x61, 0xcb, 0x40, 0x04, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0xa6, 0x73, 0x63, 0x61,
    0x6c, 0x61, 0x72, 0x83, 0xc4, 0x0d, 0x5f, 0x5f, 0x6e, 0x70, 0x67, 0x65, 0x6e, 0x65, 0x72, 0x69,
    0x63, 0x5f, 0x5f, 0xc3, 0xc4, 0x04, 0x64, 0x61, 0x74, 0x61, 0xcb, 0x3f, 0xe0, 0x00, 0x00, 0x00,
    0x00, 0x00, 0x00, 0xc4, 0x05, 0x64, 0x74, 0x79, 0x70, 0x65, 0xa3, 0x3c, 0x66, 0x34, 0xa3, 0x69,
    0x64, 0x78, 0x83, 0xc4, 0x0d, 0x5f, 0x5f, 0x6e, 0x70, 0x67, 0x65, 0x6e, 0x65, 0x72, 0x69, 0x63,
    0x5f, 0x5f, 0xc3, 0xc4, 0x04, 0x64, 0x61, 0x74, 0x61, 0x2a, 0xc4, 0x05, 0x64, 0x74, 0x79, 0x70,
    0x65, 0xa3, 0x3c, 0x69, 0x38, 0xa2, 0x66, 0x38, 0x84, 0xc4, 0x0b, 0x5f, 0x5f, 0x6e, 0x64, 0x61,
    0x72, 0x72, 0x61, 0x79, 0x5f, 0x5f, 0xc3, 0xc4, 0x04, 0x64, 0x61, 0x74, 0x61, 0xc4, 0x10, 0x00,
    0x00, 0x00, 0x00, 0x00, 0x00, 0xf0, 0x3f, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x40, 0xc4,
    0x05, 0x64, 0x74, 0x79, 0x70, 0x65, 0xa3, 0x3c, 0x66, 0x38, 0xc4, 0x05, 0x73, 0x68, 0x61, 0x70,
    0x65, 0x91, 0x02,
};
// msgpack.packb({"actions": np.array([[1, 2], [3, 4]], np.float32), "k": -200, "t": 1.5}, default=pack_array)
constexpr unsigned char kPythonReply[] = {
    0x83, 0xa7, 0x61, 0x63, 0x74, 0x69, 0x6f, 0x6e, 0x73, 0x84, 0xc4, 0x0b, 0x5f, 0x5f, 0x6e, 0x64,
    0x61, 0x72, 0x72, 0x61, 0x79, 0x5f, 0x5f, 0xc3, 0xc4, 0x04, 0x64, 0x61, 0x74, 0x61, 0xc4, 0x10,
    0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0x40, 0x00, 0x00, 0x40, 0x40, 0x00, 0x00, 0x80, 0x40,
    0xc4, 0x05, 0x64, 0x74, 0x79, 0x70, 0x65, 0xa3, 0x3c, 0x66, 0x34, 0xc4, 0x05, 0x73, 0x68, 0x61,
    0x70, 0x65, 0x92, 0x02, 0x02, 0xa1, 0x6b, 0xd1, 0xff, 0x38, 0xa1, 0x74, 0xcb, 0x3f, 0xf8, 0x00,
    0x00, 0x00, 0x00, 0x00, 0x00,
};
// msgpack.packb({"x": {b"__ndarray__": True, b"data": bytes(8), b"dtype": "|O", b"shape": [1]}}) (an object array)
constexpr unsigned char kPythonObjectArray[] = {
    0x81, 0xa1, 0x78, 0x84, 0xc4, 0x0b, 0x5f, 0x5f, 0x6e, 0x64, 0x61, 0x72, 0x72, 0x61, 0x79, 0x5f,
    0x5f, 0xc3, 0xc4, 0x04, 0x64, 0x61, 0x74, 0x61, 0xc4, 0x08, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
    0x00, 0x00, 0xc4, 0x05, 0x64, 0x74, 0x79, 0x70, 0x65, 0xa2, 0x7c, 0x4f, 0xc4, 0x05, 0x73, 0x68,
    0x61, 0x70, 0x65, 0x91, 0x01,
};

template <std::size_t N>
std::string_view Bytes(const unsigned char (&a)[N]) {
  return {reinterpret_cast<const char*>(a), N};
}

TEST(OpenpiWire, DecodesPythonObservation) {
  Result<Value> r = DecodeValue(Bytes(kPythonObservation));
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  const Value& v = *r;
  ASSERT_TRUE(v.is_map());
  EXPECT_EQ(v.keys().size(), 12u);
  EXPECT_EQ(ToString(*v.Find("prompt")).value(), "pack");
  EXPECT_EQ(ToInt(*v.Find("n")).value(), 7);
  EXPECT_EQ(ToInt(*v.Find("neg")).value(), -3);
  EXPECT_TRUE(v.Find("flag")->as_bool());
  EXPECT_TRUE(v.Find("none")->is_nil());
  EXPECT_DOUBLE_EQ(v.Find("pi")->as_float(), 3.25);

  Result<FloatMatrix> state = ToFloatMatrix(*v.Find("observation/state"), Finite::kRequire, "state", 2, 3);
  ASSERT_TRUE(state.ok()) << state.status().ToString();
  EXPECT_EQ(state->data, (std::vector<float>{1.5f, -2.0f, 0.25f, 3.0f, 4.0f, 5.0f}));

  const NdArray& img = v.Find("img")->as_array();
  EXPECT_EQ(img.dtype, DType::kUInt8);
  EXPECT_EQ(img.shape, (std::vector<std::int64_t>{1, 2, 3}));
  EXPECT_EQ(ToFloat32(img, Finite::kRequire).value(), (std::vector<float>{0, 1, 2, 3, 4, 5}));

  const Value& list = *v.Find("list");
  ASSERT_EQ(list.kind(), Value::Kind::kList);
  ASSERT_EQ(list.items().size(), 3u);
  EXPECT_EQ(list.items()[1].as_string(), "a");

  // numpy scalars decode to 0-d arrays of their dtype.
  EXPECT_EQ(v.Find("scalar")->as_array().dtype, DType::kFloat32);
  EXPECT_EQ(ToFloatVector(*v.Find("scalar"), Finite::kRequire, "scalar", 1).value(), std::vector<float>{0.5f});
  EXPECT_EQ(ToInt(*v.Find("idx")).value(), 42);
  EXPECT_EQ(ToFloatVector(*v.Find("f8"), Finite::kRequire).value(), (std::vector<float>{1.0f, 2.0f}));
}

TEST(OpenpiWire, EncodesExactlyWhatPythonEncodes) {
  const float actions[] = {1, 2, 3, 4};
  Value reply = Value::Map();
  reply.Set("actions", Value::Array(NdArray::Float32({2, 2}, actions)));
  reply.Set("k", Value::Int(-200));
  reply.Set("t", Value::Float(1.5));
  EXPECT_EQ(EncodeValue(reply), std::string(Bytes(kPythonReply)));
}

TEST(OpenpiWire, RoundTripsEveryKind) {
  const float m[] = {0.5f, -1.0f, 2.0f, 4.0f, 8.0f, 16.0f};
  Value v = Value::Map();
  v.Set("nil", Value::Nil())
      .Set("t", Value::Bool(true))
      .Set("big", Value::Int(std::numeric_limits<std::int64_t>::min()))
      .Set("f", Value::Float(-0.125))
      .Set("s", Value::String("héllo"))
      .Set("b", Value::Bytes(std::string("\0\1\2", 3)))
      .Set("a", Value::Array(NdArray::Float32({3, 2}, m)))
      .Set("l", Value::List({Value::Int(1), Value::List({Value::String("x")})}));
  Value inner = Value::Map();
  inner.Set("version", Value::Int(1));
  v.Set("m", std::move(inner));
  Result<Value> back = DecodeValue(EncodeValue(v));
  ASSERT_TRUE(back.ok()) << back.status().ToString();
  EXPECT_EQ(back->keys(), v.keys());
  EXPECT_TRUE(back->Find("nil")->is_nil());
  EXPECT_EQ(back->Find("big")->as_int(), std::numeric_limits<std::int64_t>::min());
  EXPECT_EQ(back->Find("s")->as_string(), "héllo");
  EXPECT_EQ(back->Find("b")->kind(), Value::Kind::kBytes);
  EXPECT_EQ(back->Find("b")->as_string(), std::string("\0\1\2", 3));
  Result<FloatMatrix> a = ToFloatMatrix(*back->Find("a"), Finite::kRequire, "a", 3, 2);
  ASSERT_TRUE(a.ok());
  EXPECT_EQ(a->data, std::vector<float>(m, m + 6));
  EXPECT_EQ(back->Find("l")->items()[1].items()[0].as_string(), "x");
  EXPECT_EQ(ToInt(*back->Find("m")->Find("version")).value(), 1);
}

TEST(OpenpiWire, RefusesObjectArrays) {
  Result<Value> r = DecodeValue(Bytes(kPythonObjectArray));
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument);
  EXPECT_NE(r.status().message().find("object"), std::string::npos) << r.status().message();
}

// Builds {"x": <ndarray map>} by hand (keys as str, dtype and shape as given).
std::string ArrayMessage(const std::string& dtype, const std::vector<std::int64_t>& shape, std::size_t bytes) {
  Value m = Value::Map();
  m.Set("__ndarray__", Value::Bool(true));
  m.Set("data", Value::Bytes(std::string(bytes, '\0')));
  m.Set("dtype", Value::String(dtype));
  std::vector<Value> dims;
  for (std::int64_t d : shape) dims.push_back(Value::Int(d));
  m.Set("shape", Value::List(std::move(dims)));
  Value outer = Value::Map();
  outer.Set("x", std::move(m));
  return EncodeValue(outer);
}

TEST(OpenpiWire, ValidatesShapeAgainstData) {
  // Keys as str (not bin) are accepted too.
  Result<Value> ok = DecodeValue(ArrayMessage("<f4", {2, 3}, 24));
  ASSERT_TRUE(ok.ok()) << ok.status().ToString();
  EXPECT_EQ(ok->Find("x")->as_array().shape, (std::vector<std::int64_t>{2, 3}));

  for (const auto& bad : {ArrayMessage("<f4", {2, 3}, 20), ArrayMessage("<f4", {2, -3}, 24),
                          ArrayMessage(">f4", {2, 3}, 24), ArrayMessage("<c8", {3}, 24),
                          ArrayMessage("<U1", {6}, 24), ArrayMessage("<f2", {12}, 24),
                          ArrayMessage("<f4", {1 << 30, 1 << 30, 1 << 30}, 24)}) {
    Result<Value> r = DecodeValue(bad);
    EXPECT_FALSE(r.ok());
    EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument) << r.status().ToString();
  }
  // A zero-row matrix is valid (n_exec 0 executed actions).
  Result<Value> empty = DecodeValue(ArrayMessage("<f4", {0, 3}, 0));
  ASSERT_TRUE(empty.ok());
  Result<FloatMatrix> m = ToFloatMatrix(*empty->Find("x"), Finite::kRequire, "x", -1, 3);
  ASSERT_TRUE(m.ok());
  EXPECT_EQ(m->rows, 0);
}

TEST(OpenpiWire, RejectsNonFiniteWhenAsked) {
  const float nan_row[] = {1.0f, std::nanf(""), 2.0f};
  const float inf_row[] = {1.0f, std::numeric_limits<float>::infinity(), 2.0f};
  for (const float* row : {nan_row, inf_row}) {
    Result<Value> v = DecodeValue(EncodeValue(Value::Array(NdArray::Float32({1, 3}, row))));
    ASSERT_TRUE(v.ok());
    Result<FloatMatrix> strict = ToFloatMatrix(*v, Finite::kRequire, "traceflow/executed_actions");
    ASSERT_FALSE(strict.ok());
    EXPECT_EQ(strict.status().code(), StatusCode::kInvalidArgument);
    EXPECT_NE(strict.status().message().find("traceflow/executed_actions"), std::string::npos);
    EXPECT_TRUE(ToFloatMatrix(*v, Finite::kAllow).ok());
  }
  // float64 beyond float32's range is Inf after conversion: refused too.
  NdArray big;
  big.dtype = DType::kFloat64;
  big.shape = {1};
  const double huge = 1e300;
  big.data.assign(reinterpret_cast<const char*>(&huge), sizeof(huge));
  EXPECT_FALSE(ToFloat32(big, Finite::kRequire).ok());
  // Lists of numbers work as matrices; a NaN inside is refused.
  Value rows = Value::List({Value::List({Value::Float(1), Value::Int(2)}), Value::List({Value::Float(NAN), Value::Int(0)})});
  EXPECT_FALSE(ToFloatMatrix(rows, Finite::kRequire).ok());
  Result<FloatMatrix> lm = ToFloatMatrix(rows, Finite::kAllow, "rows", 2, 2);
  ASSERT_TRUE(lm.ok());
  EXPECT_EQ(lm->data[1], 2.0f);
}

TEST(OpenpiWire, ChecksMatrixShape) {
  const float m[] = {1, 2, 3, 4, 5, 6};
  const Value v = Value::Array(NdArray::Float32({2, 3}, m));
  EXPECT_FALSE(ToFloatMatrix(v, Finite::kRequire, "a", 3, -1).ok());
  EXPECT_FALSE(ToFloatMatrix(v, Finite::kRequire, "a", -1, 2).ok());
  const Value vec = Value::Array(NdArray::Float32({6}, m));
  EXPECT_FALSE(ToFloatMatrix(vec, Finite::kRequire).ok());
  Result<FloatMatrix> row = ToFloatMatrix(vec, Finite::kRequire, "a", 1, 6, /*allow_vector_as_row=*/true);
  ASSERT_TRUE(row.ok());
  EXPECT_EQ(row->cols, 6);
  EXPECT_FALSE(ToFloatMatrix(Value::String("x"), Finite::kRequire).ok());
  EXPECT_FALSE(ToFloatVector(v, Finite::kRequire, "a", 5).ok());
}

TEST(OpenpiWire, RefusesMalformedAndOversizedInput) {
  const std::string good(Bytes(kPythonReply));
  // Truncated at every length.
  for (std::size_t n = 0; n < good.size(); ++n) {
    EXPECT_FALSE(DecodeValue(good.substr(0, n)).ok()) << n;
  }
  EXPECT_FALSE(DecodeValue(good + "\xc0").ok());  // trailing bytes
  // Non-string keys.
  const char int_key[] = {'\x81', '\x01', '\x02'};
  EXPECT_FALSE(DecodeValue(std::string_view(int_key, sizeof(int_key))).ok());
  // Duplicate keys.
  const char dup[] = {'\x82', '\xa1', 'a', '\x01', '\xa1', 'a', '\x02'};
  EXPECT_FALSE(DecodeValue(std::string_view(dup, sizeof(dup))).ok());
  // Ext types.
  const char ext[] = {'\xd4', '\x01', '\x00'};
  EXPECT_FALSE(DecodeValue(std::string_view(ext, sizeof(ext))).ok());
  // uint64 beyond int64.
  const char u64[] = {'\xcf', '\xff', '\xff', '\xff', '\xff', '\xff', '\xff', '\xff', '\xff'};
  EXPECT_FALSE(DecodeValue(std::string_view(u64, sizeof(u64))).ok());
  // Size limit.
  DecodeLimits small;
  small.max_bytes = 16;
  EXPECT_EQ(DecodeValue(good, small).status().code(), StatusCode::kInvalidArgument);
  // A list header claiming 2^32-1 entries (with no bodies) must not allocate them.
  const char huge_list[] = {'\xdd', '\xff', '\xff', '\xff', '\xff'};
  EXPECT_FALSE(DecodeValue(std::string_view(huge_list, sizeof(huge_list))).ok());
  // Nesting depth.
  std::string deep(100, '\x91');
  deep += '\xc0';
  EXPECT_FALSE(DecodeValue(deep).ok());
  DecodeLimits deep_ok;
  deep_ok.max_depth = 200;
  EXPECT_TRUE(DecodeValue(deep, deep_ok).ok());
}

TEST(OpenpiWire, DTypeNames) {
  for (DType d : {DType::kBool, DType::kInt8, DType::kUInt8, DType::kInt16, DType::kUInt16, DType::kInt32,
                  DType::kUInt32, DType::kInt64, DType::kUInt64, DType::kFloat32, DType::kFloat64}) {
    Result<DType> parsed = ParseDType(DTypeName(d));
    ASSERT_TRUE(parsed.ok());
    EXPECT_EQ(*parsed, d);
  }
  EXPECT_EQ(ParseDType("|O").status().code(), StatusCode::kInvalidArgument);
  EXPECT_FALSE(ParseDType("<V8").ok());
  EXPECT_FALSE(ParseDType("").ok());
  EXPECT_TRUE(ParseDType(">u1").ok());  // byte order does not matter for one-byte types
}

TEST(OpenpiWire, IntegerAccessors) {
  EXPECT_EQ(ToInt(Value::Float(5.0)).value(), 5);
  EXPECT_FALSE(ToInt(Value::Float(5.5)).ok());
  EXPECT_FALSE(ToInt(Value::String("5")).ok());
  const float f = 1.0f;
  EXPECT_FALSE(ToInt(Value::Array(NdArray::Float32({1}, &f))).ok());
  EXPECT_FALSE(ToString(Value::Int(1)).ok());
}

}  // namespace
}  // namespace traceflow::openpi

namespace traceflow::openpi {
namespace {

// SPEC §11: floats go out as msgpack float64 (0xcb) even when whole (retrieval_ms 0,
// progress 0, temperature 10); msgpack-cxx's pack_double would write those as ints.
TEST(OpenpiWire, WholeNumberFloatsStayFloats) {
  for (double x : {0.0, -0.0, 1.0, 10.0, -3.0, 1e15, 4294967296.0, 0.25}) {
    const std::string bytes = EncodeValue(Value::Float(x));
    ASSERT_EQ(bytes.size(), 9u) << x;
    EXPECT_EQ(static_cast<unsigned char>(bytes[0]), 0xcbu) << x;
    Result<Value> back = DecodeValue(bytes);
    ASSERT_TRUE(back.ok());
    ASSERT_EQ(back->kind(), Value::Kind::kFloat) << x;
    EXPECT_EQ(back->as_float(), x);
    EXPECT_EQ(std::signbit(back->as_float()), std::signbit(x));
  }
  // Inside a map too (the reply's traceflow fields), and NaN/Inf keep their bits.
  Value m = Value::Map();
  m.Set("retrieval_ms", Value::Float(0.0)).Set("nan", Value::Float(std::numeric_limits<double>::quiet_NaN()));
  Result<Value> back = DecodeValue(EncodeValue(m));
  ASSERT_TRUE(back.ok());
  EXPECT_EQ(back->Find("retrieval_ms")->kind(), Value::Kind::kFloat);
  EXPECT_TRUE(std::isnan(back->Find("nan")->as_float()));
}

}  // namespace
}  // namespace traceflow::openpi
