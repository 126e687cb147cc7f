#include "proto/openpi/openpi_wire.h"

#include <cmath>
#include <cstring>
#include <exception>
#include <limits>
#include <type_traits>

#include <msgpack.hpp>

namespace traceflow::openpi {

namespace {

constexpr std::string_view kNdArrayKey = "__ndarray__";
constexpr std::string_view kNpGenericKey = "__npgeneric__";

// msgpack-cxx's packer writes into any stream with write(const char*, size_t).
struct StringSink {
  std::string* out;
  void write(const char* data, std::size_t size) { out->append(data, size); }
};
using Packer = msgpack::packer<StringSink>;

void PackStr(Packer& pk, std::string_view s) {
  pk.pack_str(static_cast<std::uint32_t>(s.size()));
  pk.pack_str_body(s.data(), static_cast<std::uint32_t>(s.size()));
}

// openpi's msgpack_numpy writes its marker and field keys as Python bytes (msgpack bin).
void PackBinKey(Packer& pk, std::string_view s) {
  pk.pack_bin(static_cast<std::uint32_t>(s.size()));
  pk.pack_bin_body(s.data(), static_cast<std::uint32_t>(s.size()));
}

// Always the 9-byte float64 form (SPEC §11: floats are msgpack floats). msgpack-cxx 4.x's
// pack_double writes whole numbers (0.0, 10.0) as msgpack ints, which Python then reads
// back as int.
void PackFloat64(StringSink& sink, double d) {
  std::uint64_t bits = 0;
  std::memcpy(&bits, &d, sizeof(bits));
  char buf[9];
  buf[0] = static_cast<char>(0xcbu);
  for (int i = 0; i < 8; ++i) buf[1 + i] = static_cast<char>((bits >> (56 - 8 * i)) & 0xffu);
  sink.write(buf, sizeof(buf));
}

void Pack(Packer& pk, StringSink& sink, const Value& v) {
  switch (v.kind()) {
    case Value::Kind::kNil: pk.pack_nil(); return;
    case Value::Kind::kBool: v.as_bool() ? pk.pack_true() : pk.pack_false(); return;
    case Value::Kind::kInt: pk.pack_int64(v.as_int()); return;
    case Value::Kind::kFloat: PackFloat64(sink, v.as_float()); return;
    case Value::Kind::kString: PackStr(pk, v.as_string()); return;
    case Value::Kind::kBytes:
      pk.pack_bin(static_cast<std::uint32_t>(v.as_string().size()));
      pk.pack_bin_body(v.as_string().data(), static_cast<std::uint32_t>(v.as_string().size()));
      return;
    case Value::Kind::kArray: {
      const NdArray& a = v.as_array();
      pk.pack_map(4);
      PackBinKey(pk, kNdArrayKey);
      pk.pack_true();
      PackBinKey(pk, "data");
      pk.pack_bin(static_cast<std::uint32_t>(a.data.size()));
      pk.pack_bin_body(a.data.data(), static_cast<std::uint32_t>(a.data.size()));
      PackBinKey(pk, "dtype");
      PackStr(pk, DTypeName(a.dtype));
      PackBinKey(pk, "shape");
      pk.pack_array(static_cast<std::uint32_t>(a.shape.size()));
      for (std::int64_t d : a.shape) pk.pack_int64(d);
      return;
    }
    case Value::Kind::kList:
      pk.pack_array(static_cast<std::uint32_t>(v.items().size()));
      for (const Value& item : v.items()) Pack(pk, sink, item);
      return;
    case Value::Kind::kMap:
      pk.pack_map(static_cast<std::uint32_t>(v.items().size()));
      for (std::size_t i = 0; i < v.items().size(); ++i) {
        PackStr(pk, v.keys()[i]);
        Pack(pk, sink, v.items()[i]);
      }
      return;
  }
}

// Element i of `a` as double (ints convert exactly up to 2^53).
double ElementAsDouble(const NdArray& a, std::size_t i) {
  const char* p = a.data.data() + i * DTypeSize(a.dtype);
  auto read = [p](auto zero) {
    decltype(zero) x;
    std::memcpy(&x, p, sizeof(x));
    return static_cast<double>(x);
  };
  switch (a.dtype) {
    case DType::kBool: return *p != 0 ? 1.0 : 0.0;
    case DType::kInt8: return read(std::int8_t{});
    case DType::kUInt8: return read(std::uint8_t{});
    case DType::kInt16: return read(std::int16_t{});
    case DType::kUInt16: return read(std::uint16_t{});
    case DType::kInt32: return read(std::int32_t{});
    case DType::kUInt32: return read(std::uint32_t{});
    case DType::kInt64: return read(std::int64_t{});
    case DType::kUInt64: return read(std::uint64_t{});
    case DType::kFloat32: return read(float{});
    case DType::kFloat64: return read(double{});
  }
  return 0.0;
}

bool IsIntegerDType(DType d) { return d != DType::kFloat32 && d != DType::kFloat64; }

// Writes `x` as one element of `dtype` (numpy scalars); INVALID_ARGUMENT when it does not fit.
template <typename T>
Status StoreAs(double x, std::string* out) {
  if constexpr (std::is_integral_v<T>) {
    if (!(x >= static_cast<double>(std::numeric_limits<T>::min()) &&
          x <= static_cast<double>(std::numeric_limits<T>::max())) ||
        x != std::floor(x)) {
      return Status::InvalidArgument("numpy scalar value out of range of its dtype");
    }
  }
  const T v = static_cast<T>(x);
  out->append(reinterpret_cast<const char*>(&v), sizeof(v));
  return Status::Ok();
}

Status StoreScalar(DType dtype, double x, std::string* out) {
  switch (dtype) {
    case DType::kBool: out->push_back(x != 0.0 ? 1 : 0); return Status::Ok();
    case DType::kInt8: return StoreAs<std::int8_t>(x, out);
    case DType::kUInt8: return StoreAs<std::uint8_t>(x, out);
    case DType::kInt16: return StoreAs<std::int16_t>(x, out);
    case DType::kUInt16: return StoreAs<std::uint16_t>(x, out);
    case DType::kInt32: return StoreAs<std::int32_t>(x, out);
    case DType::kUInt32: return StoreAs<std::uint32_t>(x, out);
    case DType::kInt64: return StoreAs<std::int64_t>(x, out);
    case DType::kUInt64: return StoreAs<std::uint64_t>(x, out);
    case DType::kFloat32: return StoreAs<float>(x, out);
    case DType::kFloat64: return StoreAs<double>(x, out);
  }
  return Status::InvalidArgument("unknown dtype");
}

class Decoder {
 public:
  explicit Decoder(const DecodeLimits& limits) : limits_(limits) {}

  Result<Value> Convert(const msgpack::object& o, std::size_t depth) {
    if (depth > limits_.max_depth) return Status::InvalidArgument("msgpack message nested too deeply");
    switch (o.type) {
      case msgpack::type::NIL: return Value::Nil();
      case msgpack::type::BOOLEAN: return Value::Bool(o.via.boolean);
      case msgpack::type::POSITIVE_INTEGER:
        if (o.via.u64 > static_cast<std::uint64_t>(std::numeric_limits<std::int64_t>::max())) {
          return Status::InvalidArgument("msgpack integer beyond int64");
        }
        return Value::Int(static_cast<std::int64_t>(o.via.u64));
      case msgpack::type::NEGATIVE_INTEGER: return Value::Int(o.via.i64);
      case msgpack::type::FLOAT32:
      case msgpack::type::FLOAT64: return Value::Float(o.via.f64);
      case msgpack::type::STR:
        if (o.via.str.size > limits_.max_string) return Status::InvalidArgument("msgpack string too long");
        return Value::String(std::string(o.via.str.ptr, o.via.str.size));
      case msgpack::type::BIN:
        if (o.via.bin.size > limits_.max_binary) return Status::InvalidArgument("msgpack bin too long");
        return Value::Bytes(std::string(o.via.bin.ptr, o.via.bin.size));
      case msgpack::type::ARRAY: {
        if (o.via.array.size > limits_.max_container) return Status::InvalidArgument("msgpack list too long");
        std::vector<Value> items;
        items.reserve(o.via.array.size);
        for (std::uint32_t i = 0; i < o.via.array.size; ++i) {
          TF_ASSIGN_OR_RETURN(Value item, Convert(o.via.array.ptr[i], depth + 1));
          items.push_back(std::move(item));
        }
        return Value::List(std::move(items));
      }
      case msgpack::type::MAP: return ConvertMap(o, depth);
      default: return Status::InvalidArgument("msgpack ext types are not part of the openpi wire format");
    }
  }

 private:
  Result<Value> ConvertMap(const msgpack::object& o, std::size_t depth) {
    if (o.via.map.size > limits_.max_container) return Status::InvalidArgument("msgpack map too large");
    Value map = Value::Map();
    for (std::uint32_t i = 0; i < o.via.map.size; ++i) {
      const msgpack::object& k = o.via.map.ptr[i].key;
      std::string key;
      if (k.type == msgpack::type::STR) {
        key.assign(k.via.str.ptr, k.via.str.size);
      } else if (k.type == msgpack::type::BIN) {
        key.assign(k.via.bin.ptr, k.via.bin.size);
      } else {
        return Status::InvalidArgument("msgpack map key is not a string");
      }
      if (key.size() > limits_.max_string) return Status::InvalidArgument("msgpack map key too long");
      if (map.Find(key) != nullptr) return Status::InvalidArgument("duplicate map key '" + key + "'");
      TF_ASSIGN_OR_RETURN(Value item, Convert(o.via.map.ptr[i].val, depth + 1));
      map.Set(std::move(key), std::move(item));
    }
    if (map.Find(kNdArrayKey) != nullptr) return ToNdArray(map);
    if (map.Find(kNpGenericKey) != nullptr) return ToNpGeneric(map);
    return map;
  }

  static Result<DType> FieldDType(const Value& map, std::string_view what) {
    const Value* dtype = map.Find("dtype");
    if (dtype == nullptr || (dtype->kind() != Value::Kind::kString && dtype->kind() != Value::Kind::kBytes)) {
      return Status::InvalidArgument(std::string(what) + " without a string 'dtype'");
    }
    Result<DType> parsed = ParseDType(dtype->as_string());
    if (!parsed.ok()) return parsed.status().WithContext(what);
    return parsed;
  }

  Result<Value> ToNdArray(const Value& map) const {
    TF_ASSIGN_OR_RETURN(const DType dtype, FieldDType(map, "ndarray"));
    const Value* data = map.Find("data");
    const Value* shape = map.Find("shape");
    if (data == nullptr || (data->kind() != Value::Kind::kBytes && data->kind() != Value::Kind::kString)) {
      return Status::InvalidArgument("ndarray without bytes 'data'");
    }
    if (shape == nullptr || shape->kind() != Value::Kind::kList) {
      return Status::InvalidArgument("ndarray without a list 'shape'");
    }
    if (shape->items().size() > limits_.max_array_dims) return Status::InvalidArgument("ndarray has too many dimensions");
    NdArray a;
    a.dtype = dtype;
    std::uint64_t elements = 1;
    for (const Value& d : shape->items()) {
      if (d.kind() != Value::Kind::kInt || d.as_int() < 0) {
        return Status::InvalidArgument("ndarray shape entries must be non-negative ints");
      }
      const auto dim = static_cast<std::uint64_t>(d.as_int());
      if (dim != 0 && elements > limits_.max_binary / dim) return Status::InvalidArgument("ndarray shape too large");
      elements *= dim;
      a.shape.push_back(d.as_int());
    }
    const std::uint64_t expected = elements * DTypeSize(dtype);
    if (expected != data->as_string().size()) {
      return Status::InvalidArgument("ndarray data has " + std::to_string(data->as_string().size()) +
                                     " bytes, its shape and dtype need " + std::to_string(expected));
    }
    a.data = data->as_string();
    return Value::Array(std::move(a));
  }

  static Result<Value> ToNpGeneric(const Value& map) {
    TF_ASSIGN_OR_RETURN(const DType dtype, FieldDType(map, "numpy scalar"));
    const Value* data = map.Find("data");
    double x = 0.0;
    if (data == nullptr) return Status::InvalidArgument("numpy scalar without 'data'");
    switch (data->kind()) {
      case Value::Kind::kBool: x = data->as_bool() ? 1.0 : 0.0; break;
      case Value::Kind::kInt: x = static_cast<double>(data->as_int()); break;
      case Value::Kind::kFloat: x = data->as_float(); break;
      default: return Status::InvalidArgument("numpy scalar 'data' is not a number");
    }
    if (IsIntegerDType(dtype) && data->kind() == Value::Kind::kFloat) {
      return Status::InvalidArgument("numpy scalar of an integer dtype carries a float");
    }
    NdArray a;
    a.dtype = dtype;
    TF_RETURN_IF_ERROR(StoreScalar(dtype, x, &a.data));
    return Value::Array(std::move(a));
  }

  const DecodeLimits& limits_;
};

// Keeps msgpack's str/bin objects pointing into the input (no copy into the zone): the
// input outlives the conversion.
bool ReferenceAll(msgpack::type::object_type, std::size_t, void*) { return true; }

std::string Named(std::string_view what, std::string_view msg) {
  std::string s(what);
  s += ": ";
  s += msg;
  return s;
}

}  // namespace

std::size_t DTypeSize(DType dtype) {
  switch (dtype) {
    case DType::kBool:
    case DType::kInt8:
    case DType::kUInt8: return 1;
    case DType::kInt16:
    case DType::kUInt16: return 2;
    case DType::kInt32:
    case DType::kUInt32:
    case DType::kFloat32: return 4;
    case DType::kInt64:
    case DType::kUInt64:
    case DType::kFloat64: return 8;
  }
  return 1;
}

std::string_view DTypeName(DType dtype) {
  switch (dtype) {
    case DType::kBool: return "|b1";
    case DType::kInt8: return "|i1";
    case DType::kUInt8: return "|u1";
    case DType::kInt16: return "<i2";
    case DType::kUInt16: return "<u2";
    case DType::kInt32: return "<i4";
    case DType::kUInt32: return "<u4";
    case DType::kInt64: return "<i8";
    case DType::kUInt64: return "<u8";
    case DType::kFloat32: return "<f4";
    case DType::kFloat64: return "<f8";
  }
  return "?";
}

Result<DType> ParseDType(std::string_view name) {
  if (name.size() >= 2) {
    const char order = name[0];
    const std::string_view code = name.substr(1);
    static constexpr DType kAll[] = {DType::kBool,   DType::kInt8,   DType::kUInt8,  DType::kInt16,
                                     DType::kUInt16, DType::kInt32,  DType::kUInt32, DType::kInt64,
                                     DType::kUInt64, DType::kFloat32, DType::kFloat64};
    for (DType d : kAll) {
      if (DTypeName(d).substr(1) != code) continue;
      // One-byte types carry '|' (or any order mark); wider ones must be little-endian.
      if (DTypeSize(d) == 1 || order == '<') return d;
      return Status::InvalidArgument("dtype '" + std::string(name) + "' is not little-endian");
    }
    if (code.find('O') != std::string_view::npos) {
      return Status::InvalidArgument("object arrays are refused (dtype '" + std::string(name) + "')");
    }
  }
  return Status::InvalidArgument("unsupported dtype '" + std::string(name) + "'");
}

std::int64_t NdArray::size() const {
  std::int64_t n = 1;
  for (std::int64_t d : shape) n *= d;
  return n;
}

NdArray NdArray::Float32(std::vector<std::int64_t> shape, const float* values) {
  NdArray a;
  a.dtype = DType::kFloat32;
  a.shape = std::move(shape);
  const auto n = static_cast<std::size_t>(a.size());
  if (n > 0) a.data.assign(reinterpret_cast<const char*>(values), n * sizeof(float));
  return a;
}

Value Value::Bool(bool b) {
  Value v;
  v.kind_ = Kind::kBool;
  v.bool_ = b;
  return v;
}
Value Value::Int(std::int64_t i) {
  Value v;
  v.kind_ = Kind::kInt;
  v.int_ = i;
  return v;
}
Value Value::Float(double f) {
  Value v;
  v.kind_ = Kind::kFloat;
  v.float_ = f;
  return v;
}
Value Value::String(std::string s) {
  Value v;
  v.kind_ = Kind::kString;
  v.string_ = std::move(s);
  return v;
}
Value Value::Bytes(std::string b) {
  Value v;
  v.kind_ = Kind::kBytes;
  v.string_ = std::move(b);
  return v;
}
Value Value::Array(NdArray a) {
  Value v;
  v.kind_ = Kind::kArray;
  v.array_ = std::move(a);
  return v;
}
Value Value::List(std::vector<Value> items) {
  Value v;
  v.kind_ = Kind::kList;
  v.items_ = std::move(items);
  return v;
}
Value Value::Map() {
  Value v;
  v.kind_ = Kind::kMap;
  return v;
}

const Value* Value::Find(std::string_view key) const {
  if (kind_ != Kind::kMap) return nullptr;
  for (std::size_t i = 0; i < keys_.size(); ++i) {
    if (keys_[i] == key) return &items_[i];
  }
  return nullptr;
}

Value* Value::Find(std::string_view key) {
  return const_cast<Value*>(static_cast<const Value*>(this)->Find(key));
}

Value& Value::Set(std::string key, Value value) {
  if (Value* existing = Find(key)) {
    *existing = std::move(value);
  } else {
    keys_.push_back(std::move(key));
    items_.push_back(std::move(value));
  }
  return *this;
}

bool Value::Erase(std::string_view key) {
  for (std::size_t i = 0; i < keys_.size(); ++i) {
    if (keys_[i] == key) {
      keys_.erase(keys_.begin() + static_cast<std::ptrdiff_t>(i));
      items_.erase(items_.begin() + static_cast<std::ptrdiff_t>(i));
      return true;
    }
  }
  return false;
}

std::string_view Value::KindName(Kind kind) {
  switch (kind) {
    case Kind::kNil: return "nil";
    case Kind::kBool: return "bool";
    case Kind::kInt: return "int";
    case Kind::kFloat: return "float";
    case Kind::kString: return "string";
    case Kind::kBytes: return "bytes";
    case Kind::kArray: return "ndarray";
    case Kind::kList: return "list";
    case Kind::kMap: return "map";
  }
  return "?";
}

std::string EncodeValue(const Value& value) {
  std::string out;
  StringSink sink{&out};
  Packer pk(sink);
  Pack(pk, sink, value);
  return out;
}

Result<Value> DecodeValue(std::string_view bytes, const DecodeLimits& limits) {
  if (bytes.size() > limits.max_bytes) {
    return Status::InvalidArgument("msgpack message of " + std::to_string(bytes.size()) + " bytes exceeds the limit of " +
                                   std::to_string(limits.max_bytes));
  }
  if (bytes.empty()) return Status::InvalidArgument("empty msgpack message");
  try {
    std::size_t offset = 0;
    // The ndarray map adds one level below the deepest container the caller allows.
    const msgpack::unpack_limit limit(limits.max_container, limits.max_container, limits.max_string,
                                      limits.max_binary, 0, limits.max_depth + 2);
    msgpack::object_handle handle =
        msgpack::unpack(bytes.data(), bytes.size(), offset, &ReferenceAll, nullptr, limit);
    if (offset != bytes.size()) {
      return Status::InvalidArgument("trailing bytes after the msgpack message (" +
                                     std::to_string(bytes.size() - offset) + ")");
    }
    Decoder decoder(limits);
    return decoder.Convert(handle.get(), 0);
  } catch (const msgpack::insufficient_bytes&) {
    return Status::InvalidArgument("truncated msgpack message");
  } catch (const std::bad_alloc&) {
    return Status::ResourceExhausted("out of memory decoding a msgpack message");
  } catch (const std::exception& e) {
    return Status::InvalidArgument(std::string("malformed msgpack message: ") + e.what());
  }
}

Result<std::vector<float>> ToFloat32(const NdArray& array, Finite finite, std::string_view what) {
  const auto n = static_cast<std::size_t>(array.size());
  std::vector<float> out(n);
  if (n == 0) {
    // nothing to copy (memcpy must not see the null pointer of an empty vector)
  } else if (array.dtype == DType::kFloat32) {
    std::memcpy(out.data(), array.data.data(), n * sizeof(float));
  } else {
    for (std::size_t i = 0; i < n; ++i) out[i] = static_cast<float>(ElementAsDouble(array, i));
  }
  if (finite == Finite::kRequire) {
    for (std::size_t i = 0; i < n; ++i) {
      if (!std::isfinite(out[i])) {
        return Status::InvalidArgument(Named(what, "non-finite value (NaN or Inf) at element " + std::to_string(i)));
      }
    }
  }
  return out;
}

namespace {

Result<float> NumberAsFloat(const Value& v, Finite finite, std::string_view what) {
  float x = 0.0f;
  if (v.kind() == Value::Kind::kFloat) {
    x = static_cast<float>(v.as_float());
  } else if (v.kind() == Value::Kind::kInt) {
    x = static_cast<float>(v.as_int());
  } else if (v.kind() == Value::Kind::kBool) {
    x = v.as_bool() ? 1.0f : 0.0f;
  } else {
    return Status::InvalidArgument(Named(what, "expected a number, got " + std::string(Value::KindName(v.kind()))));
  }
  if (finite == Finite::kRequire && !std::isfinite(x)) {
    return Status::InvalidArgument(Named(what, "non-finite value (NaN or Inf)"));
  }
  return x;
}

Status CheckSize(std::string_view what, std::string_view axis, std::int64_t want, std::int64_t got) {
  if (want >= 0 && want != got) {
    return Status::InvalidArgument(Named(what, "expected " + std::to_string(want) + " " + std::string(axis) +
                                                   ", got " + std::to_string(got)));
  }
  return Status::Ok();
}

}  // namespace

Result<FloatMatrix> ToFloatMatrix(const Value& value, Finite finite, std::string_view what, std::int64_t rows,
                                  std::int64_t cols, bool allow_vector_as_row) {
  FloatMatrix m;
  if (value.kind() == Value::Kind::kArray) {
    const NdArray& a = value.as_array();
    if (a.shape.size() == 2) {
      m.rows = a.shape[0];
      m.cols = a.shape[1];
    } else if (a.shape.size() == 1 && allow_vector_as_row) {
      m.rows = 1;
      m.cols = a.shape[0];
    } else {
      return Status::InvalidArgument(Named(what, "expected a 2-D array, got " + std::to_string(a.shape.size()) + "-D"));
    }
    TF_RETURN_IF_ERROR(CheckSize(what, "rows", rows, m.rows));
    TF_RETURN_IF_ERROR(CheckSize(what, "columns", cols, m.cols));
    TF_ASSIGN_OR_RETURN(m.data, ToFloat32(a, finite, what));
    return m;
  }
  if (value.kind() == Value::Kind::kList) {
    m.rows = static_cast<std::int64_t>(value.items().size());
    TF_RETURN_IF_ERROR(CheckSize(what, "rows", rows, m.rows));
    m.cols = cols;
    for (const Value& row : value.items()) {
      if (row.kind() != Value::Kind::kList) return Status::InvalidArgument(Named(what, "rows must be lists"));
      const auto n = static_cast<std::int64_t>(row.items().size());
      if (m.cols < 0) m.cols = n;
      TF_RETURN_IF_ERROR(CheckSize(what, "columns", m.cols, n));
      for (const Value& x : row.items()) {
        TF_ASSIGN_OR_RETURN(const float f, NumberAsFloat(x, finite, what));
        m.data.push_back(f);
      }
    }
    if (m.cols < 0) m.cols = 0;
    return m;
  }
  return Status::InvalidArgument(Named(what, "expected an array, got " + std::string(Value::KindName(value.kind()))));
}

Result<std::vector<float>> ToFloatVector(const Value& value, Finite finite, std::string_view what, std::int64_t size) {
  std::vector<float> out;
  if (value.kind() == Value::Kind::kArray) {
    TF_ASSIGN_OR_RETURN(out, ToFloat32(value.as_array(), finite, what));
  } else if (value.kind() == Value::Kind::kList) {
    for (const Value& x : value.items()) {
      TF_ASSIGN_OR_RETURN(const float f, NumberAsFloat(x, finite, what));
      out.push_back(f);
    }
  } else {
    TF_ASSIGN_OR_RETURN(const float f, NumberAsFloat(value, finite, what));
    out.push_back(f);
  }
  TF_RETURN_IF_ERROR(CheckSize(what, "elements", size, static_cast<std::int64_t>(out.size())));
  return out;
}

Result<std::int64_t> ToInt(const Value& value, std::string_view what) {
  switch (value.kind()) {
    case Value::Kind::kInt: return value.as_int();
    case Value::Kind::kFloat: {
      const double x = value.as_float();
      if (std::isfinite(x) && x == std::floor(x) && std::fabs(x) < 9.0e15) return static_cast<std::int64_t>(x);
      return Status::InvalidArgument(Named(what, "expected an integer"));
    }
    case Value::Kind::kArray: {
      const NdArray& a = value.as_array();
      if (a.size() != 1 || !IsIntegerDType(a.dtype) || a.dtype == DType::kBool) {
        return Status::InvalidArgument(Named(what, "expected an integer, got a non-integer or multi-element array"));
      }
      if (a.dtype == DType::kUInt64) {
        std::uint64_t u = 0;
        std::memcpy(&u, a.data.data(), sizeof(u));
        if (u > static_cast<std::uint64_t>(std::numeric_limits<std::int64_t>::max())) {
          return Status::InvalidArgument(Named(what, "integer beyond int64"));
        }
        return static_cast<std::int64_t>(u);
      }
      if (a.dtype == DType::kInt64) {
        std::int64_t i = 0;
        std::memcpy(&i, a.data.data(), sizeof(i));
        return i;
      }
      return static_cast<std::int64_t>(ElementAsDouble(a, 0));
    }
    default:
      return Status::InvalidArgument(Named(what, "expected an integer, got " + std::string(Value::KindName(value.kind()))));
  }
}

Result<std::string> ToString(const Value& value, std::string_view what) {
  if (value.kind() == Value::Kind::kString || value.kind() == Value::Kind::kBytes) return value.as_string();
  return Status::InvalidArgument(Named(what, "expected a string, got " + std::string(Value::KindName(value.kind()))));
}

}  // namespace traceflow::openpi
