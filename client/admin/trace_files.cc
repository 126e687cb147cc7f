// Trace-file readers and writer of the admin CLI. See trace_files.h and docs/trace-files.md.
#include "client/admin/trace_files.h"

#include <algorithm>
#include <bit>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <set>
#include <system_error>
#include <utility>

#include <fcntl.h>
#include <hdf5.h>
#include <nlohmann/json.hpp>
#include <sys/stat.h>
#include <unistd.h>
#include <zip.h>

#include "common/finite.h"

namespace traceflow::admin {
namespace {

namespace fs = std::filesystem;
using json = nlohmann::json;

static_assert(std::endian::native == std::endian::little,
              "the .npy reader hands little-endian bytes out as native values");

std::string ErrnoMessage(int err) { return std::generic_category().message(err); }

std::string Quote(const std::string& s) { return "'" + s + "'"; }

// A value for an error message: shortest round-trip-ish form ("nan", "1e+300", "0.25").
std::string Num(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.9g", v);
  return buf;
}

// The file name a trace's metadata records: the last component of `path`.
std::string Basename(const std::string& path) {
  fs::path p(path);
  if (!p.has_filename()) p = p.parent_path();
  return p.filename().string();
}

// JSON text of `j`; invalid UTF-8 (a byte-string attribute) is replaced, never thrown.
std::string DumpJson(const json& j) { return j.dump(-1, ' ', false, json::error_handler_t::replace); }

// OK when `path` is a regular file; NOT_FOUND when nothing is there.
Status CheckRegularFile(const std::string& path) {
  std::error_code ec;
  const fs::file_status st = fs::status(path, ec);
  if (st.type() == fs::file_type::not_found) return Status::NotFound(path + ": no such file");
  if (ec) return Status::Unavailable(path + ": " + ec.message());
  if (st.type() != fs::file_type::regular) return Status::InvalidArgument(path + ": not a regular file");
  return Status::Ok();
}

// Runs `fn` with allocation failures (a corrupt file claiming terabytes) and any stray
// exception turned into a Status, so that none crosses the API.
template <typename Fn>
auto NoThrow(const std::string& path, Fn&& fn) -> decltype(fn()) {
  try {
    return fn();
  } catch (const std::bad_alloc&) {
    return Status::ResourceExhausted(path + ": out of memory");
  } catch (const std::exception& e) {
    return Status::Internal(path + ": " + e.what());
  }
}

// ---- float conversion shared by the readers -----------------------------------------

// Converts n values (float32 or float64 per `is_double`), `cols` per step, to float32.
// INVALID_ARGUMENT naming `where` and the step of the first NaN/Inf or out-of-range value.
Status ConvertToFloat(const void* src, bool is_double, std::size_t n, std::size_t cols,
                      const std::string& where, std::vector<float>* out) {
  if (cols == 0) cols = 1;
  auto bad = [&](std::size_t i, double v, const char* why) {
    std::string msg = where + ": " + why + " (" + Num(v) + ") at step " + std::to_string(i / cols);
    if (cols > 1) msg += ", column " + std::to_string(i % cols);
    return Status::InvalidArgument(std::move(msg));
  };
  out->resize(n);
  if (!is_double) {
    if (n > 0) std::memcpy(out->data(), src, n * sizeof(float));
    const std::size_t i = FirstNonFinite(out->data(), n);
    if (i != n) return bad(i, static_cast<double>((*out)[i]), "non-finite value");
    return Status::Ok();
  }
  const auto* d = static_cast<const double*>(src);
  constexpr double kMax = static_cast<double>(std::numeric_limits<float>::max());
  for (std::size_t i = 0; i < n; ++i) {
    if (!std::isfinite(d[i])) return bad(i, d[i], "non-finite value");
    if (std::fabs(d[i]) > kMax) return bad(i, d[i], "value out of float32 range");
    (*out)[i] = static_cast<float>(d[i]);
  }
  return Status::Ok();
}

// A float matrix as read: rows x cols values (a rank-1 dataset has cols = 1).
struct FloatRows {
  std::vector<float> values;
  std::int64_t rows = 0;
  std::int64_t cols = 0;
  int rank = 0;
};

// Which shapes a dataset or array may have.
enum class Want {
  kMatrix,          // L x d, d >= 1
  kVectorOrColumn,  // L or L x 1
  kVectorOrMatrix,  // L or L x c (gripper)
};

std::string ShapeText(const std::vector<std::int64_t>& dims) {
  if (dims.empty()) return "() (a scalar)";
  std::string s = "(";
  for (std::size_t i = 0; i < dims.size(); ++i) s += (i ? ", " : "") + std::to_string(dims[i]);
  return s + (dims.size() == 1 ? ",)" : ")");
}

Status CheckShape(const std::vector<std::int64_t>& dims, Want want, const std::string& where) {
  const std::size_t rank = dims.size();
  bool ok = false;
  const char* expected = "";
  switch (want) {
    case Want::kMatrix:
      ok = rank == 2 && dims[1] >= 1;
      expected = "L x d with d >= 1";
      break;
    case Want::kVectorOrColumn:
      ok = rank == 1 || (rank == 2 && dims[1] == 1);
      expected = "L or L x 1";
      break;
    case Want::kVectorOrMatrix:
      ok = rank == 1 || (rank == 2 && dims[1] >= 1);
      expected = "L or L x c";
      break;
  }
  if (ok) return Status::Ok();
  return Status::InvalidArgument(where + ": shape " + ShapeText(dims) + " (rank " + std::to_string(rank) +
                                 "); expected " + expected);
}

// Element count of `dims`, or nullopt on overflow.
std::optional<std::size_t> ElementCount(const std::vector<std::int64_t>& dims, std::size_t item_size) {
  std::size_t n = 1;
  for (const std::int64_t d : dims) {
    if (d < 0) return std::nullopt;
    const auto u = static_cast<std::size_t>(d);
    if (u != 0 && n > std::numeric_limits<std::size_t>::max() / item_size / u) return std::nullopt;
    n *= u;
  }
  return n;
}

// Takes column `column` of a gripper read as L or L x c.
Result<std::vector<float>> GripperColumn(const FloatRows& g, int column, const std::string& where) {
  if (g.rank == 1) {
    if (column != 0) {
      return Status::InvalidArgument(where + ": gripper column " + std::to_string(column) +
                                     " requested but the gripper is a vector (L values); use column 0");
    }
    return g.values;
  }
  if (column < 0 || column >= g.cols) {
    return Status::InvalidArgument(where + ": gripper column " + std::to_string(column) + " out of range (" +
                                   std::to_string(g.cols) + " columns)");
  }
  std::vector<float> out(static_cast<std::size_t>(g.rows));
  for (std::size_t r = 0; r < out.size(); ++r) {
    out[r] = g.values[r * static_cast<std::size_t>(g.cols) + static_cast<std::size_t>(column)];
  }
  return out;
}

Status CheckRows(const FloatRows& m, std::int64_t length, const std::string& where) {
  if (m.rows == length) return Status::Ok();
  return Status::InvalidArgument(where + ": " + std::to_string(m.rows) + " rows, but actions have " +
                                 std::to_string(length) + " steps");
}

// Parses a metadata_json value; it must be a JSON object.
Result<json> ParseMetadata(const std::string& text, const std::string& where) {
  json j = json::parse(text, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded()) return Status::InvalidArgument(where + ": not valid JSON");
  if (!j.is_object()) return Status::InvalidArgument(where + ": not a JSON object");
  return j;
}

// Dimensions that every trace of one file must share.
struct Dims {
  std::int64_t key_dim = 0;
  std::int64_t action_dim = 0;
  std::int64_t head_input_dim = 0;
};

Dims DimsOf(const bank::TraceData& t) {
  const auto per = [&](const std::vector<float>& v) {
    return t.length > 0 ? static_cast<std::int64_t>(v.size()) / t.length : 0;
  };
  return {per(t.keys), per(t.actions), per(t.head_inputs)};
}

// Records d's dimensions in `seen`; INVALID_ARGUMENT when one differs from an earlier
// trace's. A zero dimension (no keys, no head inputs) fits any other.
Status MergeDims(Dims* seen, const Dims& d, const std::string& where) {
  auto one = [&](const char* what, std::int64_t* s, std::int64_t v) {
    if (v == 0 || *s == v) return Status::Ok();
    if (*s == 0) {
      *s = v;
      return Status::Ok();
    }
    return Status::InvalidArgument(where + ": " + what + " dimension " + std::to_string(v) +
                                   " differs from an earlier trace's " + std::to_string(*s));
  };
  TF_RETURN_IF_ERROR(one("key", &seen->key_dim, d.key_dim));
  TF_RETURN_IF_ERROR(one("action", &seen->action_dim, d.action_dim));
  return one("head input", &seen->head_input_dim, d.head_input_dim);
}

// ---- HDF5 ------------------------------------------------------------------------------

// Owns one hid_t and closes it with the matching H5*close on every path.
class H5Id {
 public:
  using Closer = herr_t (*)(hid_t);
  H5Id() = default;
  H5Id(hid_t id, Closer close) : id_(id), close_(close) {}
  H5Id(H5Id&& o) noexcept : id_(std::exchange(o.id_, kInvalid)), close_(o.close_) {}
  H5Id& operator=(H5Id&& o) noexcept {
    if (this != &o) {
      Reset();
      id_ = std::exchange(o.id_, kInvalid);
      close_ = o.close_;
    }
    return *this;
  }
  H5Id(const H5Id&) = delete;
  H5Id& operator=(const H5Id&) = delete;
  ~H5Id() { Reset(); }

  bool valid() const { return id_ >= 0; }
  hid_t get() const { return id_; }
  // Closes now; returns the closer's result (negative on failure).
  herr_t Close() {
    herr_t r = 0;
    if (id_ >= 0 && close_ != nullptr) r = close_(id_);
    id_ = kInvalid;
    return r;
  }
  void Reset() { (void)Close(); }

 private:
  static constexpr hid_t kInvalid = -1;
  hid_t id_ = kInvalid;
  Closer close_ = nullptr;
};

#ifndef H5_HAVE_THREADSAFE
std::mutex& Hdf5Mutex() {
  static std::mutex mu;
  return mu;
}
#endif

// Scope of one API call into HDF5: serializes calls where the library is not thread-safe
// and switches the library's error printing off (restored on exit) so that errors are
// reported only through Status. Declare it before any H5Id of the call.
class Hdf5Scope {
 public:
  Hdf5Scope() {
    if (H5Eget_auto2(H5E_DEFAULT, &old_func_, &old_data_) < 0) {
      old_func_ = nullptr;
      old_data_ = nullptr;
    }
    H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr);
  }
  ~Hdf5Scope() {
    H5Eclear2(H5E_DEFAULT);
    H5Eset_auto2(H5E_DEFAULT, old_func_, old_data_);
  }
  Hdf5Scope(const Hdf5Scope&) = delete;
  Hdf5Scope& operator=(const Hdf5Scope&) = delete;

 private:
#ifndef H5_HAVE_THREADSAFE
  std::lock_guard<std::mutex> lock_{Hdf5Mutex()};
#endif
  H5E_auto2_t old_func_ = nullptr;
  void* old_data_ = nullptr;
};

// " (outermost: innermost)" descriptions of the current HDF5 error stack, then clears it.
std::string Hdf5Detail() {
  struct Walk {
    std::string first, last;
  } walk;
  H5Ewalk2(
      H5E_DEFAULT, H5E_WALK_DOWNWARD,
      [](unsigned n, const H5E_error2_t* err, void* data) -> herr_t {
        auto* w = static_cast<Walk*>(data);
        const std::string desc = err->desc != nullptr ? err->desc : "";
        if (n == 0) w->first = desc;
        w->last = desc;
        return 0;
      },
      &walk);
  H5Eclear2(H5E_DEFAULT);
  if (walk.first.empty()) return "";
  if (walk.last.empty() || walk.last == walk.first) return " (" + walk.first + ")";
  return " (" + walk.first + ": " + walk.last + ")";
}

Status Hdf5Failure(StatusCode code, const std::string& msg) { return Status(code, msg + Hdf5Detail()); }

// True when `path` (relative to `loc`, '/'-separated) names an existing object.
Result<bool> ObjectExists(hid_t loc, const std::string& path, const std::string& where) {
  std::string prefix = path.starts_with('/') ? "/" : "";
  std::size_t pos = 0;
  while (pos <= path.size()) {
    std::size_t next = path.find('/', pos);
    if (next == std::string::npos) next = path.size();
    const std::string part = path.substr(pos, next - pos);
    pos = next + 1;
    if (part.empty()) continue;
    if (!prefix.empty() && prefix.back() != '/') prefix += '/';
    prefix += part;
    const htri_t link = H5Lexists(loc, prefix.c_str(), H5P_DEFAULT);
    if (link < 0) return Hdf5Failure(StatusCode::kInvalidArgument, where + ": bad path " + Quote(path));
    if (link == 0) return false;
    const htri_t obj = H5Oexists_by_name(loc, prefix.c_str(), H5P_DEFAULT);
    if (obj <= 0) {  // a dangling soft or external link
      H5Eclear2(H5E_DEFAULT);
      return false;
    }
  }
  return !prefix.empty() && prefix != "/";
}

// Opens object `path` under `loc`, which must be of type `type` (H5I_GROUP, H5I_DATASET).
// NOT_FOUND naming `what` when absent.
Result<H5Id> OpenObject(hid_t loc, const std::string& path, H5I_type_t type, const std::string& what) {
  TF_ASSIGN_OR_RETURN(const bool exists, ObjectExists(loc, path, what));
  if (!exists) return Status::NotFound(what + " not found");
  H5Id obj(H5Oopen(loc, path.c_str(), H5P_DEFAULT), H5Oclose);
  if (!obj.valid()) return Hdf5Failure(StatusCode::kInvalidArgument, what + ": cannot open");
  if (H5Iget_type(obj.get()) != type) {
    return Status::InvalidArgument(what + " is not a " + (type == H5I_GROUP ? "group" : "dataset"));
  }
  return obj;
}

// Opens `path` read-only. NOT_FOUND if missing; INVALID_ARGUMENT if not HDF5.
Result<H5Id> OpenHdf5File(const std::string& path) {
  TF_RETURN_IF_ERROR(CheckRegularFile(path));
#if H5_VERSION_GE(1, 12, 0)
  const htri_t is_hdf5 = H5Fis_accessible(path.c_str(), H5P_DEFAULT);
#else
  const htri_t is_hdf5 = H5Fis_hdf5(path.c_str());
#endif
  if (is_hdf5 == 0) return Status::InvalidArgument(path + ": not an HDF5 file");
  if (is_hdf5 < 0) {
    if (::access(path.c_str(), R_OK) != 0) {
      return Status::PermissionDenied(path + ": cannot read: " + ErrnoMessage(errno));
    }
    return Hdf5Failure(StatusCode::kInvalidArgument, path + ": not a readable HDF5 file");
  }
  H5Id file(H5Fopen(path.c_str(), H5F_ACC_RDONLY, H5P_DEFAULT), H5Fclose);
  if (!file.valid()) return Hdf5Failure(StatusCode::kUnavailable, path + ": cannot open the HDF5 file");
  return file;
}

// Opens attribute `name` of `obj` holding exactly one value; nullopt-like invalid id when
// absent.
Result<H5Id> OpenScalarAttr(hid_t obj, const char* name, const std::string& what) {
  const htri_t exists = H5Aexists(obj, name);
  if (exists < 0) return Hdf5Failure(StatusCode::kInvalidArgument, what + ": cannot check the attribute");
  if (exists == 0) return H5Id();
  H5Id attr(H5Aopen(obj, name, H5P_DEFAULT), H5Aclose);
  if (!attr.valid()) return Hdf5Failure(StatusCode::kInvalidArgument, what + ": cannot open");
  H5Id space(H5Aget_space(attr.get()), H5Sclose);
  const hssize_t n = space.valid() ? H5Sget_simple_extent_npoints(space.get()) : -1;
  if (n != 1) {
    return Status::InvalidArgument(what + " holds " + std::to_string(n) + " values; expected one");
  }
  return attr;
}

// The string attribute `name` of `obj` (variable- or fixed-length); nullopt when absent.
Result<std::optional<std::string>> ReadStringAttr(hid_t obj, const char* name, const std::string& where) {
  const std::string what = where + ": attribute " + Quote(name);
  TF_ASSIGN_OR_RETURN(H5Id attr, OpenScalarAttr(obj, name, what));
  if (!attr.valid()) return std::optional<std::string>();
  H5Id type(H5Aget_type(attr.get()), H5Tclose);
  if (!type.valid()) return Hdf5Failure(StatusCode::kInvalidArgument, what + ": no type");
  if (H5Tget_class(type.get()) != H5T_STRING) return Status::InvalidArgument(what + " is not a string");
  const htri_t is_vlen = H5Tis_variable_str(type.get());
  if (is_vlen < 0) return Hdf5Failure(StatusCode::kInvalidArgument, what + ": bad string type");
  if (is_vlen > 0) {
    H5Id mem(H5Tcopy(H5T_C_S1), H5Tclose);
    if (!mem.valid() || H5Tset_size(mem.get(), H5T_VARIABLE) < 0 ||
        H5Tset_cset(mem.get(), H5Tget_cset(type.get())) < 0) {
      return Hdf5Failure(StatusCode::kInternal, what + ": cannot build a string type");
    }
    char* p = nullptr;
    if (H5Aread(attr.get(), mem.get(), &p) < 0) {
      return Hdf5Failure(StatusCode::kInvalidArgument, what + ": cannot read");
    }
    std::string s = p != nullptr ? std::string(p) : std::string();
    if (p != nullptr) H5free_memory(p);
    return std::optional<std::string>(std::move(s));
  }
  const std::size_t size = H5Tget_size(type.get());
  if (size == 0) return Hdf5Failure(StatusCode::kInvalidArgument, what + ": bad string size");
  std::string buf(size, '\0');
  if (H5Aread(attr.get(), type.get(), buf.data()) < 0) {
    return Hdf5Failure(StatusCode::kInvalidArgument, what + ": cannot read");
  }
  if (const std::size_t nul = buf.find('\0'); nul != std::string::npos) buf.resize(nul);
  if (H5Tget_strpad(type.get()) == H5T_STR_SPACEPAD) {
    while (!buf.empty() && buf.back() == ' ') buf.pop_back();
  }
  return std::optional<std::string>(std::move(buf));
}

// The integer or boolean (h5py: an enum over int8) attribute `name`; nullopt when absent.
Result<std::optional<std::int64_t>> ReadIntAttr(hid_t obj, const char* name, const std::string& where) {
  const std::string what = where + ": attribute " + Quote(name);
  TF_ASSIGN_OR_RETURN(H5Id attr, OpenScalarAttr(obj, name, what));
  if (!attr.valid()) return std::optional<std::int64_t>();
  H5Id type(H5Aget_type(attr.get()), H5Tclose);
  if (!type.valid()) return Hdf5Failure(StatusCode::kInvalidArgument, what + ": no type");
  const H5T_class_t cls = H5Tget_class(type.get());
  if (cls == H5T_INTEGER) {
    long long v = 0;
    if (H5Aread(attr.get(), H5T_NATIVE_LLONG, &v) < 0) {
      return Hdf5Failure(StatusCode::kInvalidArgument, what + ": cannot read");
    }
    return std::optional<std::int64_t>(v);
  }
  if (cls == H5T_ENUM) {
    // Read the enum's native image and interpret its integer bytes: HDF5 converts between
    // enums by member name, not from an enum to a plain integer.
    H5Id base(H5Tget_super(type.get()), H5Tclose);
    H5Id mem(H5Tget_native_type(type.get(), H5T_DIR_DEFAULT), H5Tclose);
    if (!base.valid() || !mem.valid()) {
      return Hdf5Failure(StatusCode::kInvalidArgument, what + ": bad enum type");
    }
    const std::size_t size = H5Tget_size(mem.get());
    if (size == 0 || size > 8) return Status::InvalidArgument(what + ": enum of unsupported size");
    unsigned char bytes[8] = {};
    if (H5Aread(attr.get(), mem.get(), bytes) < 0) {
      return Hdf5Failure(StatusCode::kInvalidArgument, what + ": cannot read");
    }
    std::uint64_t u = 0;
    std::memcpy(&u, bytes, size);
    std::int64_t v = static_cast<std::int64_t>(u);
    if (H5Tget_sign(base.get()) == H5T_SGN_2 && size < 8 && (u >> (8 * size - 1)) != 0) {
      v = static_cast<std::int64_t>(u | (~std::uint64_t{0} << (8 * size)));
    }
    return std::optional<std::int64_t>(v);
  }
  return Status::InvalidArgument(what + " is neither an integer nor a boolean");
}

const char* TypeClassName(H5T_class_t cls) {
  switch (cls) {
    case H5T_INTEGER:
      return "integer";
    case H5T_FLOAT:
      return "float";
    case H5T_STRING:
      return "string";
    case H5T_BITFIELD:
      return "bitfield";
    case H5T_OPAQUE:
      return "opaque";
    case H5T_COMPOUND:
      return "compound";
    case H5T_REFERENCE:
      return "reference";
    case H5T_ENUM:
      return "enum (bool)";
    case H5T_VLEN:
      return "variable-length";
    case H5T_ARRAY:
      return "array";
    default:
      return "unknown";
  }
}

// Reads float32/float64 dataset `name` of `demo` with a shape `want` allows.
Result<FloatRows> ReadFloatDataset(hid_t demo, const std::string& name, Want want, const std::string& where) {
  const std::string what = where + ": dataset " + Quote(name);
  TF_ASSIGN_OR_RETURN(H5Id ds, OpenObject(demo, name, H5I_DATASET, what));
  H5Id type(H5Dget_type(ds.get()), H5Tclose);
  if (!type.valid()) return Hdf5Failure(StatusCode::kInvalidArgument, what + ": no type");
  const H5T_class_t cls = H5Tget_class(type.get());
  const std::size_t size = H5Tget_size(type.get());
  if (cls != H5T_FLOAT || (size != 4 && size != 8)) {
    return Status::InvalidArgument(what + ": type " + TypeClassName(cls) + " of " + std::to_string(size * 8) +
                                   " bits; expected float32 or float64");
  }
  H5Id space(H5Dget_space(ds.get()), H5Sclose);
  if (!space.valid()) return Hdf5Failure(StatusCode::kInvalidArgument, what + ": no dataspace");
  const int rank = H5Sget_simple_extent_ndims(space.get());
  if (rank < 0 || rank > 32) return Hdf5Failure(StatusCode::kInvalidArgument, what + ": bad dataspace");
  std::vector<hsize_t> hdims(static_cast<std::size_t>(rank));
  if (rank > 0 && H5Sget_simple_extent_dims(space.get(), hdims.data(), nullptr) < 0) {
    return Hdf5Failure(StatusCode::kInvalidArgument, what + ": bad dataspace");
  }
  std::vector<std::int64_t> dims;
  for (const hsize_t d : hdims) {
    if (d > static_cast<hsize_t>(std::numeric_limits<std::int64_t>::max())) {
      return Status::InvalidArgument(what + ": dimension too large");
    }
    dims.push_back(static_cast<std::int64_t>(d));
  }
  TF_RETURN_IF_ERROR(CheckShape(dims, want, what));
  const std::optional<std::size_t> n = ElementCount(dims, size);
  if (!n) return Status::InvalidArgument(what + ": shape " + ShapeText(dims) + " too large");
  FloatRows out;
  out.rank = rank;
  out.rows = dims[0];
  out.cols = rank == 2 ? dims[1] : 1;
  const bool is_double = size == 8;
  std::vector<unsigned char> raw(*n * size);
  if (*n > 0 && H5Dread(ds.get(), is_double ? H5T_NATIVE_DOUBLE : H5T_NATIVE_FLOAT, H5S_ALL, H5S_ALL,
                        H5P_DEFAULT, raw.data()) < 0) {
    return Hdf5Failure(StatusCode::kDataLoss, what + ": cannot read");
  }
  TF_RETURN_IF_ERROR(
      ConvertToFloat(raw.data(), is_double, *n, static_cast<std::size_t>(out.cols), what, &out.values));
  return out;
}

// The group's fallback task: its "task" attribute, else LIBERO's problem_info JSON
// "language_instruction". A malformed problem_info is reported only when it is needed.
struct GroupTask {
  std::optional<std::string> task;
  Status error;
};

Result<GroupTask> ReadGroupTask(hid_t group, const std::string& where) {
  GroupTask out;
  TF_ASSIGN_OR_RETURN(std::optional<std::string> task, ReadStringAttr(group, "task", where));
  if (task && !task->empty()) {
    out.task = std::move(task);
    return out;
  }
  TF_ASSIGN_OR_RETURN(const std::optional<std::string> info, ReadStringAttr(group, "problem_info", where));
  if (!info) return out;
  const json j = json::parse(*info, nullptr, /*allow_exceptions=*/false);
  const auto it = j.is_object() ? j.find("language_instruction") : j.end();
  if (j.is_object() && it != j.end() && it->is_string() && !it->get<std::string>().empty()) {
    out.task = it->get<std::string>();
  } else {
    out.error = Status::InvalidArgument(where +
                                        ": attribute 'problem_info' is not a JSON object with a string "
                                        "\"language_instruction\"");
  }
  return out;
}

Result<bank::TraceData> ReadHdf5Demo(hid_t top, const std::string& path, const std::string& demo_name,
                                     const GroupTask& group_task, const Hdf5ImportOptions& o,
                                     bool* gripper_found) {
  const std::string where = path + ": demo " + Quote(demo_name);
  TF_ASSIGN_OR_RETURN(
      H5Id demo, OpenObject(top, demo_name, H5I_GROUP, path + ": demo " + Quote(o.group + "/" + demo_name)));
  TF_ASSIGN_OR_RETURN(FloatRows actions, ReadFloatDataset(demo.get(), o.actions, Want::kMatrix, where));
  const std::int64_t length = actions.rows;
  if (length < 1) return Status::InvalidArgument(where + ": dataset " + Quote(o.actions) + " has no steps");

  bank::TraceData t;
  t.length = length;
  t.actions = std::move(actions.values);
  bool have_inputs = false;
  // A named keys / head-inputs dataset that is absent is fine while the other is present.
  auto read_optional_matrix = [&](const std::string& name, std::vector<float>* dst) -> Status {
    if (name.empty()) return Status::Ok();
    TF_ASSIGN_OR_RETURN(const bool exists, ObjectExists(demo.get(), name, where));
    if (!exists) return Status::Ok();
    const std::string what = where + ": dataset " + Quote(name);
    TF_ASSIGN_OR_RETURN(FloatRows m, ReadFloatDataset(demo.get(), name, Want::kMatrix, where));
    TF_RETURN_IF_ERROR(CheckRows(m, length, what));
    *dst = std::move(m.values);
    have_inputs = true;
    return Status::Ok();
  };
  TF_RETURN_IF_ERROR(read_optional_matrix(o.keys, &t.keys));
  TF_RETURN_IF_ERROR(read_optional_matrix(o.head_inputs, &t.head_inputs));
  if (!have_inputs) {
    std::string names;
    if (!o.keys.empty()) names += "keys dataset " + Quote(o.keys);
    if (!o.head_inputs.empty()) {
      names += std::string(names.empty() ? "" : " nor ") + "head inputs dataset " + Quote(o.head_inputs);
    }
    return Status::NotFound(where + ": neither " + names + " found");
  }
  // A demo without the named gripper has none (a bank mixes traces with and without); the
  // caller reports a name that no demo has.
  TF_ASSIGN_OR_RETURN(const bool has_gripper,
                      o.gripper.empty() ? Result<bool>(false) : ObjectExists(demo.get(), o.gripper, where));
  if (has_gripper) {
    *gripper_found = true;
    TF_ASSIGN_OR_RETURN(const FloatRows g,
                        ReadFloatDataset(demo.get(), o.gripper, Want::kVectorOrMatrix, where));
    const std::string what = where + ": dataset " + Quote(o.gripper);
    TF_RETURN_IF_ERROR(CheckRows(g, length, what));
    TF_ASSIGN_OR_RETURN(t.gripper, GripperColumn(g, o.gripper_column, what));
  }
  if (!o.progress.empty()) {
    TF_ASSIGN_OR_RETURN(FloatRows p, ReadFloatDataset(demo.get(), o.progress, Want::kVectorOrColumn, where));
    TF_RETURN_IF_ERROR(CheckRows(p, length, where + ": dataset " + Quote(o.progress)));
    t.progress = std::move(p.values);
  }

  TF_ASSIGN_OR_RETURN(const std::optional<std::string> task, ReadStringAttr(demo.get(), "task", where));
  if (task && !task->empty()) {
    t.task = *task;
  } else if (group_task.task) {
    t.task = *group_task.task;
  } else if (!group_task.error.ok()) {
    return group_task.error;
  } else if (!o.task.empty()) {
    t.task = o.task;
  } else {
    return Status::InvalidArgument(where + ": no task name: no 'task' attribute on the demo or on group " +
                                   Quote(o.group) + ", no LIBERO 'problem_info', and no fallback task given");
  }

  TF_ASSIGN_OR_RETURN(const std::optional<std::int64_t> success, ReadIntAttr(demo.get(), "success", where));
  t.outcome = success ? (*success != 0 ? bank::Outcome::kSuccess : bank::Outcome::kFailure) : o.outcome;
  t.source = o.source;

  json meta = json::object();
  TF_ASSIGN_OR_RETURN(const std::optional<std::string> meta_text,
                      ReadStringAttr(demo.get(), "metadata_json", where));
  if (meta_text) {
    TF_ASSIGN_OR_RETURN(meta, ParseMetadata(*meta_text, where + ": attribute 'metadata_json'"));
  }
  meta["source_file"] = Basename(path);
  meta["demo"] = demo_name;
  t.metadata_json = DumpJson(meta);
  return t;
}

// Demo subgroups of the open group `top`, in natural order.
Result<std::vector<std::string>> ListDemos(hid_t top, const std::string& where) {
  H5G_info_t info;
  if (H5Gget_info(top, &info) < 0) return Hdf5Failure(StatusCode::kInvalidArgument, where + ": cannot list");
  std::vector<std::string> names;
  for (hsize_t i = 0; i < info.nlinks; ++i) {
    const ssize_t len = H5Lget_name_by_idx(top, ".", H5_INDEX_NAME, H5_ITER_INC, i, nullptr, 0, H5P_DEFAULT);
    if (len < 0) return Hdf5Failure(StatusCode::kInvalidArgument, where + ": cannot list");
    std::string name(static_cast<std::size_t>(len) + 1, '\0');
    if (H5Lget_name_by_idx(top, ".", H5_INDEX_NAME, H5_ITER_INC, i, name.data(), name.size(), H5P_DEFAULT) <
        0) {
      return Hdf5Failure(StatusCode::kInvalidArgument, where + ": cannot list");
    }
    name.resize(static_cast<std::size_t>(len));
    if (H5Oexists_by_name(top, name.c_str(), H5P_DEFAULT) <= 0) {  // dangling link: not a demo
      H5Eclear2(H5E_DEFAULT);
      continue;
    }
    H5Id obj(H5Oopen(top, name.c_str(), H5P_DEFAULT), H5Oclose);
    if (!obj.valid()) {
      return Hdf5Failure(StatusCode::kInvalidArgument, where + ": cannot open " + Quote(name));
    }
    if (H5Iget_type(obj.get()) == H5I_GROUP) names.push_back(std::move(name));
  }
  std::sort(names.begin(), names.end(), NaturalLess);
  return names;
}

Result<std::vector<bank::TraceData>> ReadHdf5TracesImpl(const std::string& path, const Hdf5ImportOptions& o,
                                                        const ImportProgressFn& progress) {
  if (o.actions.empty()) return Status::InvalidArgument(path + ": no actions dataset named");
  if (o.keys.empty() && o.head_inputs.empty()) {
    return Status::InvalidArgument(path + ": neither a keys nor a head inputs dataset named");
  }
  if (o.group.empty()) return Status::InvalidArgument(path + ": no group named");
  Hdf5Scope scope;
  TF_ASSIGN_OR_RETURN(H5Id file, OpenHdf5File(path));
  const std::string group_where = path + ": group " + Quote(o.group);
  TF_ASSIGN_OR_RETURN(H5Id top, OpenObject(file.get(), o.group, H5I_GROUP, group_where));
  TF_ASSIGN_OR_RETURN(const GroupTask group_task, ReadGroupTask(top.get(), group_where));

  std::vector<std::string> demos;
  if (o.demos.empty()) {
    TF_ASSIGN_OR_RETURN(demos, ListDemos(top.get(), group_where));
  } else {
    std::set<std::string> seen;
    for (const std::string& d : o.demos) {
      if (!seen.insert(d).second) {
        return Status::InvalidArgument(path + ": demo " + Quote(d) + " listed twice");
      }
    }
    demos = o.demos;
  }
  if (o.max_demos > 0 && demos.size() > o.max_demos) demos.resize(o.max_demos);

  std::vector<bank::TraceData> traces;
  traces.reserve(demos.size());
  Dims dims;
  bool gripper_found = false;
  for (std::size_t i = 0; i < demos.size(); ++i) {
    TF_ASSIGN_OR_RETURN(bank::TraceData t,
                        ReadHdf5Demo(top.get(), path, demos[i], group_task, o, &gripper_found));
    TF_RETURN_IF_ERROR(MergeDims(&dims, DimsOf(t), path + ": demo " + Quote(demos[i])));
    traces.push_back(std::move(t));
    if (progress) progress(i + 1, demos.size());
  }
  if (!o.gripper.empty() && !demos.empty() && !gripper_found) {
    return Status::NotFound(path + ": gripper dataset " + Quote(o.gripper) + " found in no demo of group " +
                            Quote(o.group));
  }
  return traces;
}

// ---- HDF5 export -------------------------------------------------------------------------

Status WriteStringAttr(hid_t obj, const char* name, const std::string& value, const std::string& where) {
  H5Id type(H5Tcopy(H5T_C_S1), H5Tclose);
  H5Id space(H5Screate(H5S_SCALAR), H5Sclose);
  if (!type.valid() || !space.valid() || H5Tset_size(type.get(), H5T_VARIABLE) < 0 ||
      H5Tset_cset(type.get(), H5T_CSET_UTF8) < 0) {
    return Hdf5Failure(StatusCode::kInternal, where + ": cannot build a string type");
  }
  H5Id attr(H5Acreate2(obj, name, type.get(), space.get(), H5P_DEFAULT, H5P_DEFAULT), H5Aclose);
  const char* p = value.c_str();
  if (!attr.valid() || H5Awrite(attr.get(), type.get(), &p) < 0) {
    return Hdf5Failure(StatusCode::kUnavailable, where + ": cannot write attribute " + Quote(name));
  }
  return Status::Ok();
}

Status WriteIntAttr(hid_t obj, const char* name, std::int64_t value, const std::string& where) {
  H5Id space(H5Screate(H5S_SCALAR), H5Sclose);
  H5Id attr(H5Acreate2(obj, name, H5T_STD_I64LE, space.get(), H5P_DEFAULT, H5P_DEFAULT), H5Aclose);
  const long long v = value;
  if (!attr.valid() || H5Awrite(attr.get(), H5T_NATIVE_LLONG, &v) < 0) {
    return Hdf5Failure(StatusCode::kUnavailable, where + ": cannot write attribute " + Quote(name));
  }
  return Status::Ok();
}

Status WriteFloatDataset(hid_t loc, const std::string& name, const std::vector<float>& values,
                         std::vector<hsize_t> dims, hid_t lcpl, const std::string& where) {
  H5Id space(H5Screate_simple(static_cast<int>(dims.size()), dims.data(), nullptr), H5Sclose);
  H5Id ds(H5Dcreate2(loc, name.c_str(), H5T_IEEE_F32LE, space.get(), lcpl, H5P_DEFAULT, H5P_DEFAULT),
          H5Dclose);
  if (!space.valid() || !ds.valid() ||
      H5Dwrite(ds.get(), H5T_NATIVE_FLOAT, H5S_ALL, H5S_ALL, H5P_DEFAULT, values.data()) < 0) {
    return Hdf5Failure(StatusCode::kUnavailable, where + ": cannot write dataset " + Quote(name));
  }
  return Status::Ok();
}

// INVALID_ARGUMENT unless the arrays of trace `i` fit its length; sets its dims.
Status CheckExportTrace(const bank::StoredTrace& st, std::size_t i, Dims* dims) {
  const bank::TraceData& t = st.data;
  const std::string where =
      "trace " + std::to_string(i) + " (id " + std::to_string(st.trace_id) + ", task " + Quote(t.task) + ")";
  if (t.length < 1) return Status::InvalidArgument(where + ": length " + std::to_string(t.length) + " < 1");
  const auto len = static_cast<std::size_t>(t.length);
  auto rows_of = [&](const std::vector<float>& v, const char* what, bool required) -> Status {
    if (v.size() % len != 0 || (required && v.empty())) {
      return Status::InvalidArgument(where + ": " + std::to_string(v.size()) + " " + what +
                                     " values do not fill " + std::to_string(len) + " rows");
    }
    return CheckFinite(v.data(), v.size(), where + ": " + what);
  };
  TF_RETURN_IF_ERROR(rows_of(t.actions, "action", true));
  TF_RETURN_IF_ERROR(rows_of(t.keys, "key", t.head_inputs.empty()));
  TF_RETURN_IF_ERROR(rows_of(t.head_inputs, "head input", false));
  if (!t.progress.empty() && t.progress.size() != len) {
    return Status::InvalidArgument(where + ": " + std::to_string(t.progress.size()) +
                                   " progress values for " + std::to_string(len) + " steps");
  }
  TF_RETURN_IF_ERROR(CheckFinite(t.progress.data(), t.progress.size(), where + ": progress"));
  if (!t.gripper.empty() && t.gripper.size() != len) {
    return Status::InvalidArgument(where + ": " + std::to_string(t.gripper.size()) + " gripper values for " +
                                   std::to_string(len) + " steps");
  }
  TF_RETURN_IF_ERROR(CheckFinite(t.gripper.data(), t.gripper.size(), where + ": gripper"));
  TF_RETURN_IF_ERROR(ParseMetadata(t.metadata_json, where + ": metadata_json").status());
  *dims = DimsOf(t);
  return Status::Ok();
}

Status WriteHdf5File(const std::string& file_path, const std::string& label,
                     const std::vector<bank::StoredTrace>& traces, const Hdf5ExportOptions& o) {
  Hdf5Scope scope;
  H5Id file(H5Fcreate(file_path.c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, H5P_DEFAULT), H5Fclose);
  if (!file.valid()) return Hdf5Failure(StatusCode::kUnavailable, label + ": cannot create " + file_path);
  H5Id lcpl(H5Pcreate(H5P_LINK_CREATE), H5Pclose);
  if (!lcpl.valid() || H5Pset_create_intermediate_group(lcpl.get(), 1) < 0 ||
      H5Pset_char_encoding(lcpl.get(), H5T_CSET_UTF8) < 0) {
    return Hdf5Failure(StatusCode::kInternal, label + ": cannot build link properties");
  }
  const std::string top_where = label + ": group " + Quote(o.group);
  H5Id top(H5Gcreate2(file.get(), o.group.c_str(), lcpl.get(), H5P_DEFAULT, H5P_DEFAULT), H5Gclose);
  if (!top.valid()) return Hdf5Failure(StatusCode::kUnavailable, top_where + ": cannot create");
  TF_RETURN_IF_ERROR(WriteStringAttr(top.get(), "traceflow_export", kHdf5ExportVersion, top_where));
  std::int64_t total = 0;
  for (std::size_t i = 0; i < traces.size(); ++i) {
    const bank::StoredTrace& st = traces[i];
    const bank::TraceData& t = st.data;
    const std::string name = "demo_" + std::to_string(i);
    const std::string where = label + ": demo " + Quote(name);
    H5Id demo(H5Gcreate2(top.get(), name.c_str(), lcpl.get(), H5P_DEFAULT, H5P_DEFAULT), H5Gclose);
    if (!demo.valid()) return Hdf5Failure(StatusCode::kUnavailable, where + ": cannot create");
    const auto len = static_cast<hsize_t>(t.length);
    const hsize_t per_step = static_cast<hsize_t>(t.length);
    TF_RETURN_IF_ERROR(WriteFloatDataset(demo.get(), "actions", t.actions, {len, t.actions.size() / per_step},
                                         lcpl.get(), where));
    if (!t.keys.empty()) {
      TF_RETURN_IF_ERROR(WriteFloatDataset(demo.get(), "obs/traceflow_keys", t.keys,
                                           {len, t.keys.size() / per_step}, lcpl.get(), where));
    }
    if (!t.head_inputs.empty()) {
      TF_RETURN_IF_ERROR(WriteFloatDataset(demo.get(), "obs/head_inputs", t.head_inputs,
                                           {len, t.head_inputs.size() / per_step}, lcpl.get(), where));
    }
    std::vector<float> progress = t.progress;
    if (progress.empty()) {  // the round-0 rule, as the store applies it
      progress.resize(static_cast<std::size_t>(t.length));
      for (std::size_t s = 0; s < progress.size(); ++s) {
        progress[s] = t.length > 1
                          ? static_cast<float>(static_cast<double>(s) / static_cast<double>(t.length - 1))
                          : 0.0f;
      }
    }
    TF_RETURN_IF_ERROR(WriteFloatDataset(demo.get(), "progress", progress, {len}, lcpl.get(), where));
    if (!t.gripper.empty()) {
      TF_RETURN_IF_ERROR(WriteFloatDataset(demo.get(), "gripper", t.gripper, {len}, lcpl.get(), where));
    }
    TF_RETURN_IF_ERROR(WriteStringAttr(demo.get(), "task", t.task, where));
    TF_RETURN_IF_ERROR(
        WriteIntAttr(demo.get(), "success", t.outcome == bank::Outcome::kSuccess ? 1 : 0, where));
    TF_RETURN_IF_ERROR(WriteStringAttr(demo.get(), "metadata_json", t.metadata_json, where));
    TF_RETURN_IF_ERROR(WriteIntAttr(demo.get(), "trace_id", st.trace_id, where));
    TF_RETURN_IF_ERROR(WriteIntAttr(demo.get(), "round", st.round, where));
    TF_RETURN_IF_ERROR(WriteStringAttr(demo.get(), "source",
                                       t.source == bank::Source::kRollout ? "rollout" : "train", where));
    TF_RETURN_IF_ERROR(WriteIntAttr(demo.get(), "num_samples", t.length, where));
    total += t.length;
  }
  TF_RETURN_IF_ERROR(WriteIntAttr(top.get(), "total", total, top_where));
  top.Reset();
  if (H5Fflush(file.get(), H5F_SCOPE_GLOBAL) < 0 || file.Close() < 0) {
    return Hdf5Failure(StatusCode::kUnavailable, label + ": cannot finish " + file_path);
  }
  return Status::Ok();
}

Status WriteHdf5TracesImpl(const std::string& path, const std::vector<bank::StoredTrace>& traces,
                           const Hdf5ExportOptions& o) {
  if (o.group.empty() || o.group == "/") return Status::InvalidArgument(path + ": no group named");
  Dims dims;
  for (std::size_t i = 0; i < traces.size(); ++i) {
    Dims d;
    TF_RETURN_IF_ERROR(CheckExportTrace(traces[i], i, &d).WithContext(path));
    TF_RETURN_IF_ERROR(MergeDims(&dims, d, path + ": trace " + std::to_string(i)));
  }
  std::error_code ec;
  if (!o.overwrite && fs::symlink_status(path, ec).type() != fs::file_type::not_found && !ec) {
    return Status::AlreadyExists(path + ": exists (set overwrite to replace it)");
  }
  std::string tmp = path + ".tmp-XXXXXX";
  const int fd = ::mkstemp(tmp.data());
  if (fd < 0) {
    const int err = errno;
    const std::string msg = "cannot create a temporary file next to " + path + ": " + ErrnoMessage(err);
    return err == ENOENT ? Status::NotFound(msg) : Status::Unavailable(msg);
  }
  const int chmod_rc = ::fchmod(fd, 0644);
  ::close(fd);
  Status st = chmod_rc == 0 ? WriteHdf5File(tmp, path, traces, o)
                            : Status::Unavailable("chmod " + tmp + ": " + ErrnoMessage(errno));
  if (st.ok()) {  // make the data durable before the name points at it
    const int rfd = ::open(tmp.c_str(), O_RDONLY | O_CLOEXEC);
    if (rfd < 0 || ::fsync(rfd) != 0) st = Status::Unavailable("fsync " + tmp + ": " + ErrnoMessage(errno));
    if (rfd >= 0) ::close(rfd);
  }
  if (st.ok()) {
    if (o.overwrite) {
      if (::rename(tmp.c_str(), path.c_str()) != 0) {
        st = Status::Unavailable("rename " + tmp + " -> " + path + ": " + ErrnoMessage(errno));
      }
    } else if (::link(tmp.c_str(), path.c_str()) != 0) {  // fails if path appeared meanwhile
      st = errno == EEXIST ? Status::AlreadyExists(path + ": exists (set overwrite to replace it)")
                           : Status::Unavailable("link " + tmp + " -> " + path + ": " + ErrnoMessage(errno));
    }
  }
  ::unlink(tmp.c_str());
  if (!st.ok()) return st;
  fs::path dir = fs::path(path).parent_path();
  if (dir.empty()) dir = ".";
  const int dir_fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dir_fd >= 0) {  // make the new name durable; a failure leaves a complete file
    (void)::fsync(dir_fd);
    ::close(dir_fd);
  }
  return Status::Ok();
}

// ---- numpy -----------------------------------------------------------------------------

// A minimal reader of the Python dict literal in a .npy header.
class NpyHeaderParser {
 public:
  explicit NpyHeaderParser(std::string_view text) : s_(text) {}

  struct Value {
    enum class Kind { kString, kBool, kTuple, kOther } kind = Kind::kOther;
    std::string str;
    bool b = false;
    std::vector<std::int64_t> ints;
  };

  // Parses {'key': value, ...}; false on a syntax error.
  bool Parse(std::map<std::string, Value>* out) {
    Skip();
    if (!Eat('{')) return false;
    while (true) {
      Skip();
      if (Eat('}')) break;
      std::string key;
      if (!String(&key)) return false;
      Skip();
      if (!Eat(':')) return false;
      Skip();
      Value v;
      if (!ParseValue(&v)) return false;
      (*out)[key] = std::move(v);
      Skip();
      if (Eat(',')) continue;
      Skip();
      if (Eat('}')) break;
      return false;
    }
    Skip();
    return pos_ == s_.size();
  }

 private:
  void Skip() {
    while (pos_ < s_.size() &&
           (s_[pos_] == ' ' || s_[pos_] == '\n' || s_[pos_] == '\t' || s_[pos_] == '\r')) {
      ++pos_;
    }
  }
  bool Eat(char c) {
    if (pos_ < s_.size() && s_[pos_] == c) {
      ++pos_;
      return true;
    }
    return false;
  }
  bool String(std::string* out) {
    if (pos_ >= s_.size() || (s_[pos_] != '\'' && s_[pos_] != '"')) return false;
    const char q = s_[pos_++];
    while (pos_ < s_.size() && s_[pos_] != q) {
      if (s_[pos_] == '\\') return false;  // never in numpy's headers
      out->push_back(s_[pos_++]);
    }
    return Eat(q);
  }
  bool Word(std::string_view w) {
    if (s_.substr(pos_, w.size()) != w) return false;
    pos_ += w.size();
    return true;
  }
  bool ParseValue(Value* v) {
    if (pos_ >= s_.size()) return false;
    const char c = s_[pos_];
    if (c == '\'' || c == '"') {
      v->kind = Value::Kind::kString;
      return String(&v->str);
    }
    if (Word("True")) {
      v->kind = Value::Kind::kBool;
      v->b = true;
      return true;
    }
    if (Word("False")) {
      v->kind = Value::Kind::kBool;
      v->b = false;
      return true;
    }
    if (c == '(') {
      ++pos_;
      v->kind = Value::Kind::kTuple;
      while (true) {
        Skip();
        if (Eat(')')) return true;
        std::int64_t n = 0;
        bool any = false;
        while (pos_ < s_.size() && s_[pos_] >= '0' && s_[pos_] <= '9') {
          if (n > (std::numeric_limits<std::int64_t>::max() - 9) / 10) return false;
          n = n * 10 + (s_[pos_++] - '0');
          any = true;
        }
        if (!any) return false;
        Eat('L');  // Python 2 longs
        v->ints.push_back(n);
        Skip();
        if (Eat(',')) continue;
        Skip();
        if (Eat(')')) return true;
        return false;
      }
    }
    if (c == '[') {  // a structured dtype's descr: skip the balanced list
      int depth = 0;
      while (pos_ < s_.size()) {
        const char d = s_[pos_++];
        if (d == '[') ++depth;
        if (d == ']' && --depth == 0) return true;
      }
      return false;
    }
    return false;
  }

  std::string_view s_;
  std::size_t pos_ = 0;
};

const char* NpyDtypeName(NpyDtype d) {
  switch (d) {
    case NpyDtype::kF4:
      return "float32";
    case NpyDtype::kF8:
      return "float64";
    case NpyDtype::kI4:
      return "int32";
    case NpyDtype::kI8:
      return "int64";
    case NpyDtype::kBool:
      return "bool";
    case NpyDtype::kUnicode:
      return "unicode string";
  }
  return "unknown";
}

// Parses the header of `bytes`, then moves the data to the front of `bytes` (no copy of a
// second buffer) and hands them to the array.
Result<NpyArray> ParseNpyOwned(std::vector<std::uint8_t> bytes, const std::string& name) {
  const std::size_t size = bytes.size();
  const std::uint8_t* d = bytes.data();
  static constexpr std::uint8_t kMagic[6] = {0x93, 'N', 'U', 'M', 'P', 'Y'};
  if (size < 10 || std::memcmp(d, kMagic, 6) != 0) {
    return Status::InvalidArgument(name + ": not a .npy array (bad magic)");
  }
  const int major = d[6];
  const int minor = d[7];
  std::size_t header_len = 0;
  std::size_t header_start = 0;
  if (major == 1) {
    header_len = static_cast<std::size_t>(d[8]) | (static_cast<std::size_t>(d[9]) << 8);
    header_start = 10;
  } else if (major == 2 || major == 3) {
    if (size < 12) return Status::InvalidArgument(name + ": truncated .npy header");
    header_len = 0;
    for (int i = 0; i < 4; ++i) header_len |= static_cast<std::size_t>(d[8 + i]) << (8 * i);
    header_start = 12;
  } else {
    return Status::InvalidArgument(name + ": unsupported .npy format version " + std::to_string(major) + "." +
                                   std::to_string(minor));
  }
  if (header_len > size - header_start) return Status::InvalidArgument(name + ": truncated .npy header");
  const std::string_view header(reinterpret_cast<const char*>(d + header_start), header_len);
  std::map<std::string, NpyHeaderParser::Value> fields;
  if (!NpyHeaderParser(header).Parse(&fields)) {
    return Status::InvalidArgument(name + ": malformed .npy header: " + std::string(header));
  }
  using Kind = NpyHeaderParser::Value::Kind;
  const auto descr = fields.find("descr");
  const auto fortran = fields.find("fortran_order");
  const auto shape = fields.find("shape");
  if (descr == fields.end() || fortran == fields.end() || shape == fields.end() ||
      fortran->second.kind != Kind::kBool || shape->second.kind != Kind::kTuple) {
    return Status::InvalidArgument(
        name + ": .npy header lacks descr, fortran_order or shape: " + std::string(header));
  }
  if (descr->second.kind != Kind::kString) {
    return Status::InvalidArgument(name + ": structured dtypes are not supported");
  }
  if (fortran->second.b) {
    return Status::InvalidArgument(name +
                                   ": fortran_order arrays are not supported; save a C-order array "
                                   "(np.ascontiguousarray)");
  }
  NpyArray arr;
  const std::string& dt = descr->second.str;
  if (!dt.empty() && dt[0] == '>') {
    return Status::InvalidArgument(name + ": big-endian dtype " + Quote(dt) +
                                   " is not supported; save it little-endian (arr.astype('<" + dt.substr(1) +
                                   "'))");
  }
  if (dt == "<f4") {
    arr.dtype = NpyDtype::kF4, arr.item_size = 4;
  } else if (dt == "<f8") {
    arr.dtype = NpyDtype::kF8, arr.item_size = 8;
  } else if (dt == "<i4") {
    arr.dtype = NpyDtype::kI4, arr.item_size = 4;
  } else if (dt == "<i8") {
    arr.dtype = NpyDtype::kI8, arr.item_size = 8;
  } else if (dt == "|b1") {
    arr.dtype = NpyDtype::kBool, arr.item_size = 1;
  } else if (dt.size() > 2 && dt.starts_with("<U") &&
             std::all_of(dt.begin() + 2, dt.end(), [](char c) { return c >= '0' && c <= '9'; }) &&
             dt.size() < 12) {
    arr.dtype = NpyDtype::kUnicode;
    arr.item_size = 4 * static_cast<std::size_t>(std::stoull(dt.substr(2)));
  } else {
    return Status::InvalidArgument(name + ": unsupported dtype " + Quote(dt) +
                                   " (supported: '<f4', '<f8', '<i4', '<i8', '|b1', '<U<n>')");
  }
  arr.shape = shape->second.ints;
  const std::optional<std::size_t> n = ElementCount(arr.shape, std::max<std::size_t>(arr.item_size, 1));
  if (!n) return Status::InvalidArgument(name + ": shape " + ShapeText(arr.shape) + " too large");
  const std::size_t need = *n * arr.item_size;
  const std::size_t data_start = header_start + header_len;
  const std::size_t have = size - data_start;
  if (have != need) {
    return Status::InvalidArgument(name + ": data of shape " + ShapeText(arr.shape) + " and dtype " +
                                   Quote(dt) + " need " + std::to_string(need) + " bytes but " +
                                   std::to_string(have) + " follow the header (" +
                                   (have < need ? "truncated" : "trailing bytes") + ")");
  }
  bytes.erase(bytes.begin(), bytes.begin() + static_cast<std::ptrdiff_t>(data_start));
  arr.data = std::move(bytes);
  return arr;
}

// The float values of `a` (float32 or float64) for shape rules `want`.
Result<FloatRows> NpyFloatRows(const NpyArray& a, Want want, const std::string& what) {
  if (a.dtype != NpyDtype::kF4 && a.dtype != NpyDtype::kF8) {
    return Status::InvalidArgument(what + ": dtype " + NpyDtypeName(a.dtype) +
                                   "; expected float32 or float64");
  }
  TF_RETURN_IF_ERROR(CheckShape(a.shape, want, what));
  FloatRows out;
  out.rank = static_cast<int>(a.shape.size());
  out.rows = a.shape[0];
  out.cols = out.rank == 2 ? a.shape[1] : 1;
  TF_RETURN_IF_ERROR(ConvertToFloat(a.data.data(), a.dtype == NpyDtype::kF8, a.data.size() / a.item_size,
                                    static_cast<std::size_t>(out.cols), what, &out.values));
  return out;
}

Status CheckOneElement(const NpyArray& a, const std::string& what) {
  if (a.data.size() == a.item_size && (a.shape.empty() || ElementCount(a.shape, 1) == std::size_t{1})) {
    return Status::Ok();
  }
  return Status::InvalidArgument(what + ": shape " + ShapeText(a.shape) + "; expected a single value (0-d)");
}

Result<bool> NpyBool(const NpyArray& a, const std::string& what) {
  TF_RETURN_IF_ERROR(CheckOneElement(a, what));
  switch (a.dtype) {
    case NpyDtype::kBool:
      return a.data[0] != 0;
    case NpyDtype::kI4: {
      std::int32_t v;
      std::memcpy(&v, a.data.data(), 4);
      return v != 0;
    }
    case NpyDtype::kI8: {
      std::int64_t v;
      std::memcpy(&v, a.data.data(), 8);
      return v != 0;
    }
    default:
      return Status::InvalidArgument(what + ": dtype " + NpyDtypeName(a.dtype) + "; expected bool or int");
  }
}

// A 0-d '<U<n>' array as UTF-8 (numpy pads with NUL code points).
Result<std::string> NpyString(const NpyArray& a, const std::string& what) {
  if (a.dtype != NpyDtype::kUnicode) {
    return Status::InvalidArgument(what + ": dtype " + NpyDtypeName(a.dtype) + "; expected a '<U' string");
  }
  if (a.item_size == 0) return std::string();
  TF_RETURN_IF_ERROR(CheckOneElement(a, what));
  std::string out;
  for (std::size_t i = 0; i + 4 <= a.data.size(); i += 4) {
    std::uint32_t c;
    std::memcpy(&c, a.data.data() + i, 4);
    if (c == 0) break;
    if (c > 0x10FFFF || (c >= 0xD800 && c <= 0xDFFF)) {
      return Status::InvalidArgument(what + ": invalid code point " + std::to_string(c));
    }
    if (c < 0x80) {
      out.push_back(static_cast<char>(c));
    } else if (c < 0x800) {
      out.push_back(static_cast<char>(0xC0 | (c >> 6)));
      out.push_back(static_cast<char>(0x80 | (c & 0x3F)));
    } else if (c < 0x10000) {
      out.push_back(static_cast<char>(0xE0 | (c >> 12)));
      out.push_back(static_cast<char>(0x80 | ((c >> 6) & 0x3F)));
      out.push_back(static_cast<char>(0x80 | (c & 0x3F)));
    } else {
      out.push_back(static_cast<char>(0xF0 | (c >> 18)));
      out.push_back(static_cast<char>(0x80 | ((c >> 12) & 0x3F)));
      out.push_back(static_cast<char>(0x80 | ((c >> 6) & 0x3F)));
      out.push_back(static_cast<char>(0x80 | (c & 0x3F)));
    }
  }
  return out;
}

constexpr const char* kNumpyArrays[] = {"actions",  "keys",    "head_inputs", "gripper",
                                        "progress", "success", "task",        "metadata_json"};

bool IsNumpyArrayName(std::string_view name) {
  return std::any_of(std::begin(kNumpyArrays), std::end(kNumpyArrays),
                     [&](const char* n) { return name == n; });
}

using NpyArrays = std::map<std::string, NpyArray>;

// Builds one trace from its arrays. `where` names the file (and trace); `label(name)`
// names an array in errors.
Result<bank::TraceData> BuildNumpyTrace(const NpyArrays& arrays, const std::string& where,
                                        const std::function<std::string(const std::string&)>& label,
                                        const std::string& source_file, const std::string* demo,
                                        const NumpyImportOptions& o) {
  const auto find = [&](const char* n) -> const NpyArray* {
    const auto it = arrays.find(n);
    return it == arrays.end() ? nullptr : &it->second;
  };
  const NpyArray* actions = find("actions");
  if (actions == nullptr) return Status::NotFound(label("actions") + " not found");
  TF_ASSIGN_OR_RETURN(FloatRows a, NpyFloatRows(*actions, Want::kMatrix, label("actions")));
  if (a.rows < 1) return Status::InvalidArgument(label("actions") + " has no steps");
  bank::TraceData t;
  t.length = a.rows;
  t.actions = std::move(a.values);
  const NpyArray* keys = find("keys");
  const NpyArray* head = find("head_inputs");
  if (keys == nullptr && head == nullptr) {
    return Status::NotFound(where + ": neither " + label("keys") + " nor " + label("head_inputs") + " found");
  }
  auto matrix = [&](const NpyArray* arr, const char* n, std::vector<float>* dst) -> Status {
    if (arr == nullptr) return Status::Ok();
    TF_ASSIGN_OR_RETURN(FloatRows m, NpyFloatRows(*arr, Want::kMatrix, label(n)));
    TF_RETURN_IF_ERROR(CheckRows(m, t.length, label(n)));
    *dst = std::move(m.values);
    return Status::Ok();
  };
  TF_RETURN_IF_ERROR(matrix(keys, "keys", &t.keys));
  TF_RETURN_IF_ERROR(matrix(head, "head_inputs", &t.head_inputs));
  auto vector = [&](const char* n, std::vector<float>* dst) -> Status {
    const NpyArray* arr = find(n);
    if (arr == nullptr) return Status::Ok();
    TF_ASSIGN_OR_RETURN(FloatRows m, NpyFloatRows(*arr, Want::kVectorOrColumn, label(n)));
    TF_RETURN_IF_ERROR(CheckRows(m, t.length, label(n)));
    *dst = std::move(m.values);
    return Status::Ok();
  };
  TF_RETURN_IF_ERROR(vector("gripper", &t.gripper));
  TF_RETURN_IF_ERROR(vector("progress", &t.progress));

  t.outcome = o.outcome;
  if (const NpyArray* s = find("success")) {
    TF_ASSIGN_OR_RETURN(const bool ok, NpyBool(*s, label("success")));
    t.outcome = ok ? bank::Outcome::kSuccess : bank::Outcome::kFailure;
  }
  if (const NpyArray* task = find("task")) {
    TF_ASSIGN_OR_RETURN(t.task, NpyString(*task, label("task")));
  }
  if (t.task.empty()) t.task = o.task;
  if (t.task.empty()) {
    return Status::InvalidArgument(where + ": no task name: no " + label("task") +
                                   " and no fallback task given");
  }
  t.source = o.source;
  json meta = json::object();
  if (const NpyArray* m = find("metadata_json")) {
    TF_ASSIGN_OR_RETURN(const std::string text, NpyString(*m, label("metadata_json")));
    TF_ASSIGN_OR_RETURN(meta, ParseMetadata(text, label("metadata_json")));
  }
  meta["source_file"] = source_file;
  if (demo != nullptr) meta["demo"] = *demo;
  t.metadata_json = DumpJson(meta);
  return t;
}

// Closes a zip archive opened read-only, discarding (never writing) it.
struct ZipDiscard {
  void operator()(zip_t* z) const { zip_discard(z); }
};

Result<std::vector<bank::TraceData>> ReadNpz(const std::string& path, const NumpyImportOptions& o,
                                             const ImportProgressFn& progress) {
  TF_RETURN_IF_ERROR(CheckRegularFile(path));
  int err = 0;
  std::unique_ptr<zip_t, ZipDiscard> z(zip_open(path.c_str(), ZIP_RDONLY, &err));
  if (!z) {
    zip_error_t ze;
    zip_error_init_with_code(&ze, err);
    const std::string msg = zip_error_strerror(&ze);
    zip_error_fini(&ze);
    if (err == ZIP_ER_NOENT) return Status::NotFound(path + ": no such file");
    if (err == ZIP_ER_NOZIP || err == ZIP_ER_INCONS) {
      return Status::InvalidArgument(path + ": not a valid .npz (zip) file: " + msg);
    }
    return Status::Unavailable(path + ": cannot open: " + msg);
  }
  // member name (without .npy) -> array, grouped by prefix ("" for a flat bundle)
  std::map<std::string, NpyArrays, bool (*)(const std::string&, const std::string&)> groups(NaturalLess);
  bool flat = false;
  bool prefixed = false;
  const zip_int64_t entries = zip_get_num_entries(z.get(), 0);
  for (zip_int64_t i = 0; i < entries; ++i) {
    const auto idx = static_cast<zip_uint64_t>(i);
    zip_stat_t st;
    zip_stat_init(&st);
    if (zip_stat_index(z.get(), idx, 0, &st) != 0 || (st.valid & ZIP_STAT_NAME) == 0 ||
        (st.valid & ZIP_STAT_SIZE) == 0) {
      return Status::InvalidArgument(path + ": corrupt zip entry " + std::to_string(i) + ": " +
                                     zip_strerror(z.get()));
    }
    std::string member = st.name;
    if (!member.ends_with(".npy")) continue;
    const std::string stem = member.substr(0, member.size() - 4);
    const std::size_t slash = stem.rfind('/');
    const std::string prefix = slash == std::string::npos ? "" : stem.substr(0, slash);
    const std::string array = slash == std::string::npos ? stem : stem.substr(slash + 1);
    if (!IsNumpyArrayName(array)) continue;
    (prefix.empty() ? flat : prefixed) = true;
    const std::string what = path + ": member " + Quote(member);
    if (st.size > std::numeric_limits<std::size_t>::max() / 2) {
      return Status::InvalidArgument(what + ": too large");
    }
    std::vector<std::uint8_t> bytes(static_cast<std::size_t>(st.size));
    zip_file_t* zf = zip_fopen_index(z.get(), idx, 0);
    if (zf == nullptr) {
      return Status::InvalidArgument(what + ": cannot read: " + zip_strerror(z.get()));
    }
    std::size_t got = 0;
    while (got < bytes.size()) {
      const zip_int64_t r = zip_fread(zf, bytes.data() + got, bytes.size() - got);
      if (r <= 0) break;
      got += static_cast<std::size_t>(r);
    }
    // One more read: a CRC mismatch is reported once the whole member has been read.
    std::uint8_t extra = 0;
    const zip_int64_t tail = got == bytes.size() ? zip_fread(zf, &extra, 1) : -1;
    const std::string zerr = zip_file_strerror(zf);
    zip_fclose(zf);
    if (got != bytes.size() || tail != 0) return Status::InvalidArgument(what + ": corrupt member: " + zerr);
    TF_ASSIGN_OR_RETURN(NpyArray arr, ParseNpyOwned(std::move(bytes), what));
    groups[prefix][array] = std::move(arr);
  }
  if (flat && prefixed) {
    return Status::InvalidArgument(path +
                                   ": mixes flat arrays (actions.npy) with prefixed ones "
                                   "(<name>/actions.npy)");
  }
  if (groups.empty()) {
    return Status::NotFound(path + ": no trace arrays (actions, keys, head_inputs, ...) in the bundle");
  }
  const std::string source_file = Basename(path);
  std::vector<bank::TraceData> traces;
  Dims dims;
  std::size_t done = 0;
  for (const auto& [prefix, arrays] : groups) {
    const std::string where = prefix.empty() ? path : path + ": trace " + Quote(prefix);
    auto label = [&](const std::string& n) { return where + ": array " + Quote(n); };
    TF_ASSIGN_OR_RETURN(bank::TraceData t, BuildNumpyTrace(arrays, where, label, source_file,
                                                           prefix.empty() ? nullptr : &prefix, o));
    TF_RETURN_IF_ERROR(MergeDims(&dims, DimsOf(t), where));
    traces.push_back(std::move(t));
    ++done;
    if (progress) progress(done, groups.size());
  }
  return traces;
}

Result<std::vector<std::uint8_t>> ReadWholeFile(const std::string& path) {
  TF_RETURN_IF_ERROR(CheckRegularFile(path));
  const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) return Status::Unavailable(path + ": cannot open: " + ErrnoMessage(errno));
  std::vector<std::uint8_t> out;
  std::uint8_t buf[1 << 16];
  while (true) {
    const ssize_t r = ::read(fd, buf, sizeof buf);
    if (r < 0 && errno == EINTR) continue;
    if (r < 0) {
      const int e = errno;
      ::close(fd);
      return Status::Unavailable(path + ": read: " + ErrnoMessage(e));
    }
    if (r == 0) break;
    out.insert(out.end(), buf, buf + r);
  }
  ::close(fd);
  return out;
}

Result<std::vector<bank::TraceData>> ReadNpyDir(const std::string& path, const NumpyImportOptions& o,
                                                const ImportProgressFn& progress) {
  NpyArrays arrays;
  std::error_code ec;
  fs::directory_iterator it(path, ec);
  if (ec) return Status::Unavailable(path + ": cannot list: " + ec.message());
  for (; it != fs::directory_iterator(); it.increment(ec)) {
    const fs::path p = it->path();
    if (p.extension() != ".npy" || !IsNumpyArrayName(p.stem().string())) continue;
    TF_ASSIGN_OR_RETURN(std::vector<std::uint8_t> bytes, ReadWholeFile(p.string()));
    TF_ASSIGN_OR_RETURN(NpyArray arr, ParseNpyOwned(std::move(bytes), p.string()));
    arrays[p.stem().string()] = std::move(arr);
  }
  if (ec) return Status::Unavailable(path + ": cannot list: " + ec.message());
  auto label = [&](const std::string& n) { return path + ": file " + Quote(n + ".npy"); };
  TF_ASSIGN_OR_RETURN(bank::TraceData t, BuildNumpyTrace(arrays, path, label, Basename(path), nullptr, o));
  std::vector<bank::TraceData> traces;
  traces.push_back(std::move(t));
  if (progress) progress(1, 1);
  return traces;
}

Result<std::vector<bank::TraceData>> ReadNumpyImpl(const std::string& path, const NumpyImportOptions& o,
                                                   const ImportProgressFn& progress) {
  std::error_code ec;
  const fs::file_status st = fs::status(path, ec);
  if (st.type() == fs::file_type::not_found) return Status::NotFound(path + ": no such file or directory");
  if (ec) return Status::Unavailable(path + ": " + ec.message());
  if (st.type() == fs::file_type::directory) return ReadNpyDir(path, o, progress);
  return ReadNpz(path, o, progress);
}

std::string LowerExtension(const std::string& path) {
  std::string ext = fs::path(path).extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return ext;
}

}  // namespace

bool NaturalLess(const std::string& a, const std::string& b) {
  std::size_t i = 0;
  std::size_t j = 0;
  const auto digit = [](char c) { return c >= '0' && c <= '9'; };
  while (i < a.size() && j < b.size()) {
    if (digit(a[i]) && digit(b[j])) {
      std::size_t ie = i;
      std::size_t je = j;
      while (ie < a.size() && digit(a[ie])) ++ie;
      while (je < b.size() && digit(b[je])) ++je;
      std::size_t is = i;
      std::size_t js = j;
      while (is + 1 < ie && a[is] == '0') ++is;  // compare without leading zeros
      while (js + 1 < je && b[js] == '0') ++js;
      if (ie - is != je - js) return ie - is < je - js;
      const int c = a.compare(is, ie - is, b, js, je - js);
      if (c != 0) return c < 0;
      i = ie;
      j = je;
    } else {
      if (a[i] != b[j]) return static_cast<unsigned char>(a[i]) < static_cast<unsigned char>(b[j]);
      ++i;
      ++j;
    }
  }
  if ((a.size() - i) != (b.size() - j)) return a.size() - i < b.size() - j;
  return a < b;  // equal up to leading zeros: any total order will do
}

Result<std::vector<bank::TraceData>> ReadHdf5Traces(const std::string& path, const Hdf5ImportOptions& options,
                                                    const ImportProgressFn& progress) {
  return NoThrow(path, [&] { return ReadHdf5TracesImpl(path, options, progress); });
}

Result<std::vector<std::string>> ListHdf5Demos(const std::string& path, const std::string& group) {
  return NoThrow(path, [&]() -> Result<std::vector<std::string>> {
    Hdf5Scope scope;
    TF_ASSIGN_OR_RETURN(H5Id file, OpenHdf5File(path));
    const std::string where = path + ": group " + Quote(group);
    TF_ASSIGN_OR_RETURN(H5Id top, OpenObject(file.get(), group, H5I_GROUP, where));
    return ListDemos(top.get(), where);
  });
}

Status WriteHdf5Traces(const std::string& path, const std::vector<bank::StoredTrace>& traces,
                       const Hdf5ExportOptions& options) {
  return NoThrow(path, [&] { return WriteHdf5TracesImpl(path, traces, options); });
}

Result<NpyArray> ParseNpy(const void* data, std::size_t size, const std::string& name) {
  return NoThrow(name, [&] {
    const auto* p = static_cast<const std::uint8_t*>(data);
    return ParseNpyOwned(std::vector<std::uint8_t>(p, p + size), name);
  });
}

Result<std::vector<bank::TraceData>> ReadNumpyTraces(const std::string& path,
                                                     const NumpyImportOptions& options) {
  return NoThrow(path, [&] { return ReadNumpyImpl(path, options, {}); });
}

Result<std::vector<bank::TraceData>> ReadTraceFile(const std::string& path, const TraceFileOptions& options,
                                                   const ImportProgressFn& progress) {
  return NoThrow(path, [&]() -> Result<std::vector<bank::TraceData>> {
    std::error_code ec;
    const fs::file_status st = fs::status(path, ec);
    if (st.type() == fs::file_type::not_found) return Status::NotFound(path + ": no such file or directory");
    if (ec) return Status::Unavailable(path + ": " + ec.message());
    if (st.type() == fs::file_type::directory) return ReadNpyDir(path, options.numpy, progress);
    const std::string ext = LowerExtension(path);
    if (ext == ".h5" || ext == ".hdf5" || ext == ".hdf") {
      return ReadHdf5TracesImpl(path, options.hdf5, progress);
    }
    if (ext == ".npz") return ReadNpz(path, options.numpy, progress);
    if (ext == ".npy") {
      return Status::InvalidArgument(path +
                                     ": a .npy file holds one array; pass the directory holding "
                                     "actions.npy, keys.npy, ...");
    }
    TF_RETURN_IF_ERROR(CheckRegularFile(path));
    TF_ASSIGN_OR_RETURN(const std::vector<std::uint8_t> head, [&]() -> Result<std::vector<std::uint8_t>> {
      const int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
      if (fd < 0) return Status::Unavailable(path + ": cannot open: " + ErrnoMessage(errno));
      std::vector<std::uint8_t> b(8);
      const ssize_t r = ::read(fd, b.data(), b.size());
      ::close(fd);
      b.resize(r > 0 ? static_cast<std::size_t>(r) : 0);
      return b;
    }());
    static constexpr std::uint8_t kHdf5Magic[8] = {0x89, 'H', 'D', 'F', '\r', '\n', 0x1a, '\n'};
    if (head.size() == 8 && std::memcmp(head.data(), kHdf5Magic, 8) == 0) {
      return ReadHdf5TracesImpl(path, options.hdf5, progress);
    }
    if (head.size() >= 4 && head[0] == 'P' && head[1] == 'K' && (head[2] == 3 || head[2] == 5)) {
      return ReadNpz(path, options.numpy, progress);
    }
    return Status::InvalidArgument(path +
                                   ": unknown trace file type (expected .h5/.hdf5/.hdf, .npz, or a "
                                   "directory of .npy files)");
  });
}

}  // namespace traceflow::admin
