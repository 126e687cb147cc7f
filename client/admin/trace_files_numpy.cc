// NumPy trace files: .npz archives and directories of .npy files. See trace_files.h and
// docs/trace-files.md.
#include <algorithm>
#include <bit>
#include <cerrno>
#include <map>
#include <memory>
#include <set>
#include <string_view>
#include <utility>

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>
#include <zip.h>

#include "client/admin/trace_file_util.h"

namespace traceflow::admin {
namespace {

using namespace file_util;  // NOLINT

static_assert(std::endian::native == std::endian::little,
              "the .npy reader hands little-endian bytes out as native values");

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

}  // namespace

namespace file_util {
Result<std::vector<bank::TraceData>> ReadNpzFile(const std::string& path, const NumpyImportOptions& options,
                                                 const ImportProgressFn& progress) {
  return ReadNpz(path, options, progress);
}
Result<std::vector<bank::TraceData>> ReadNpyDirectory(const std::string& path, const NumpyImportOptions& options,
                                                      const ImportProgressFn& progress) {
  return ReadNpyDir(path, options, progress);
}
}  // namespace file_util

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

}  // namespace traceflow::admin
