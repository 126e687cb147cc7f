// HDF5 trace files (robomimic / LIBERO layout): reader and writer. See trace_files.h and
// docs/trace-files.md.
#include <algorithm>
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <utility>

#include <fcntl.h>
#include <hdf5.h>
#include <sys/stat.h>
#include <unistd.h>

#include "client/admin/trace_file_util.h"

namespace traceflow::admin {
namespace {

using namespace file_util;  // NOLINT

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
    if (o.progress) o.progress(i + 1, traces.size());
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

}  // namespace

namespace file_util {
Result<std::vector<bank::TraceData>> ReadHdf5File(const std::string& path, const Hdf5ImportOptions& options,
                                                  const ImportProgressFn& progress) {
  return ReadHdf5TracesImpl(path, options, progress);
}
}  // namespace file_util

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

}  // namespace traceflow::admin
