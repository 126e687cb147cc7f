#include "bank/safetensors.h"

#include <fcntl.h>
#include <openssl/evp.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <bit>
#include <cerrno>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <limits>
#include <memory>
#include <set>
#include <string_view>
#include <system_error>
#include <tuple>
#include <utility>

#include <nlohmann/json.hpp>

namespace traceflow::bank {
namespace {

using json = nlohmann::json;

constexpr std::size_t kPrefixBytes = 8;
// The header's legitimate nesting is 3 (root, entry, shape); anything much deeper is an
// attack on the parser's stack, refused before parsing.
constexpr int kMaxJsonDepth = 16;

std::string ErrnoMessage(int err) { return std::error_code(err, std::generic_category()).message(); }

// ---- little-endian and float conversions ------------------------------------------------

std::uint64_t LoadLe(const std::uint8_t* p, int bytes) {
  std::uint64_t v = 0;
  for (int i = bytes - 1; i >= 0; --i) v = (v << 8) | p[i];
  return v;
}

void StoreLe(std::uint64_t v, int bytes, std::uint8_t* p) {
  for (int i = 0; i < bytes; ++i) {
    p[i] = static_cast<std::uint8_t>(v & 0xffu);
    v >>= 8;
  }
}

float HalfToFloat(std::uint16_t h) {
  const std::uint32_t sign = (static_cast<std::uint32_t>(h) & 0x8000u) << 16;
  const std::uint32_t exp = (h >> 10) & 0x1fu;
  const std::uint32_t mant = h & 0x3ffu;
  if (exp == 0) {
    // Zero or subnormal: mant * 2^-24, exact in float32.
    const float mag = std::ldexp(static_cast<float>(mant), -24);
    return sign != 0 ? -mag : mag;
  }
  if (exp == 31) return std::bit_cast<float>(sign | 0x7f800000u | (mant << 13));  // Inf/NaN
  return std::bit_cast<float>(sign | ((exp + 112u) << 23) | (mant << 13));
}

float BFloat16ToFloat(std::uint16_t b) {
  return std::bit_cast<float>(static_cast<std::uint32_t>(b) << 16);
}

// ---- dtypes ---------------------------------------------------------------------------

struct DtypeInfo {
  SafetensorsDtype dtype;
  std::size_t bytes;
};

// Returns the supported dtype, or an error distinguishing unsupported from unknown names.
Result<DtypeInfo> LookUpDtype(const std::string& name, const std::string& tensor) {
  if (name == "F32") return DtypeInfo{SafetensorsDtype::kF32, 4};
  if (name == "F16") return DtypeInfo{SafetensorsDtype::kF16, 2};
  if (name == "BF16") return DtypeInfo{SafetensorsDtype::kBF16, 2};
  if (name == "F64") return DtypeInfo{SafetensorsDtype::kF64, 8};
  static const std::set<std::string, std::less<>> kKnownOthers = {
      "BOOL", "U8",  "I8",  "I16", "U16", "I32",     "U32",     "I64",     "U64",
      "C64",  "F4",  "F6_E2M3", "F6_E3M2", "F8_E5M2", "F8_E4M3", "F8_E8M0"};
  if (kKnownOthers.count(name) != 0) {
    return Status::InvalidArgument("tensor '" + tensor + "': dtype " + name +
                                   " is not supported (only F32, F16, BF16, F64)");
  }
  return Status::InvalidArgument("tensor '" + tensor + "': unknown dtype '" + name + "'");
}

// ---- header parsing -------------------------------------------------------------------

// Maximum bracket nesting outside strings.
int JsonDepth(std::string_view s) {
  int depth = 0, max_depth = 0;
  bool in_string = false, escaped = false;
  for (char c : s) {
    if (in_string) {
      if (escaped) {
        escaped = false;
      } else if (c == '\\') {
        escaped = true;
      } else if (c == '"') {
        in_string = false;
      }
      continue;
    }
    if (c == '"') {
      in_string = true;
    } else if (c == '{' || c == '[') {
      max_depth = std::max(max_depth, ++depth);
    } else if (c == '}' || c == ']') {
      --depth;
    }
  }
  return max_depth;
}

// Parses the header JSON, refusing duplicate keys in any object (nlohmann would silently
// keep the last one, so two readers could disagree about what a file holds).
Result<json> ParseHeaderJson(std::string_view text) {
  if (text.empty() || text.front() != '{') {
    return Status::DataLoss("safetensors header does not start with '{'");
  }
  if (JsonDepth(text) > kMaxJsonDepth) {
    return Status::DataLoss("safetensors header nests deeper than " +
                            std::to_string(kMaxJsonDepth) + " levels");
  }
  std::vector<std::set<std::string>> open_objects;
  std::string duplicate;
  json::parser_callback_t callback = [&](int /*depth*/, json::parse_event_t event,
                                         json& parsed) {
    if (event == json::parse_event_t::object_start) {
      open_objects.emplace_back();
    } else if (event == json::parse_event_t::object_end) {
      if (!open_objects.empty()) open_objects.pop_back();
    } else if (event == json::parse_event_t::key && !open_objects.empty() &&
               parsed.is_string()) {
      const auto& key = parsed.get_ref<const std::string&>();
      if (!open_objects.back().insert(key).second && duplicate.empty()) duplicate = key;
    }
    return true;
  };
  json header;
  try {
    header = json::parse(text.begin(), text.end(), callback);
  } catch (const json::exception& e) {
    return Status::DataLoss(std::string("safetensors header is not valid JSON: ") + e.what());
  } catch (const std::exception& e) {
    return Status::Internal(std::string("parsing safetensors header: ") + e.what());
  }
  if (!duplicate.empty()) {
    return Status::DataLoss("safetensors header repeats the key '" + duplicate + "'");
  }
  if (!header.is_object()) return Status::DataLoss("safetensors header is not a JSON object");
  return header;
}

Result<std::uint64_t> ReadUnsigned(const json& v, const std::string& what) {
  if (!v.is_number_unsigned()) {
    return Status::DataLoss(what + " is not a non-negative integer: " + v.dump());
  }
  return v.get<std::uint64_t>();
}

struct Entry {
  std::string name;
  DtypeInfo dtype;
  std::vector<std::int64_t> shape;
  std::uint64_t count = 0;  // elements
  std::uint64_t begin = 0;
  std::uint64_t end = 0;
};

Result<Entry> ParseEntry(const std::string& name, const json& v, std::uint64_t buffer_size) {
  const std::string where = "tensor '" + name + "'";
  if (!v.is_object()) return Status::DataLoss(where + ": header entry is not an object");
  const auto dtype_it = v.find("dtype");
  const auto shape_it = v.find("shape");
  const auto offsets_it = v.find("data_offsets");
  if (dtype_it == v.end() || !dtype_it->is_string()) {
    return Status::DataLoss(where + ": missing or non-string \"dtype\"");
  }
  if (shape_it == v.end() || !shape_it->is_array()) {
    return Status::DataLoss(where + ": missing or non-array \"shape\"");
  }
  if (offsets_it == v.end() || !offsets_it->is_array() || offsets_it->size() != 2) {
    return Status::DataLoss(where + ": \"data_offsets\" is not a [begin, end] pair");
  }
  Entry e;
  e.name = name;
  TF_ASSIGN_OR_RETURN(e.dtype, LookUpDtype(dtype_it->get<std::string>(), name));
  e.count = 1;
  for (const json& d : *shape_it) {
    TF_ASSIGN_OR_RETURN(const std::uint64_t dim, ReadUnsigned(d, where + ": shape entry"));
    if (dim > static_cast<std::uint64_t>(std::numeric_limits<std::int64_t>::max()) ||
        (dim != 0 && e.count > std::numeric_limits<std::uint64_t>::max() / dim)) {
      return Status::DataLoss(where + ": shape " + shape_it->dump() + " overflows");
    }
    e.count *= dim;
    e.shape.push_back(static_cast<std::int64_t>(dim));
  }
  TF_ASSIGN_OR_RETURN(e.begin, ReadUnsigned((*offsets_it)[0], where + ": data_offsets begin"));
  TF_ASSIGN_OR_RETURN(e.end, ReadUnsigned((*offsets_it)[1], where + ": data_offsets end"));
  if (e.begin > e.end) {
    return Status::DataLoss(where + ": data_offsets [" + std::to_string(e.begin) + ", " +
                            std::to_string(e.end) + "] end before they begin");
  }
  if (e.end > buffer_size) {
    return Status::DataLoss(where + ": data_offsets [" + std::to_string(e.begin) + ", " +
                            std::to_string(e.end) + "] run past the " +
                            std::to_string(buffer_size) + "-byte data buffer");
  }
  if (e.count > std::numeric_limits<std::uint64_t>::max() / e.dtype.bytes ||
      e.count * e.dtype.bytes != e.end - e.begin) {
    return Status::DataLoss(where + ": shape " + shape_it->dump() + " of " +
                            SafetensorsDtypeName(e.dtype.dtype) + " needs " +
                            (e.count > std::numeric_limits<std::uint64_t>::max() / e.dtype.bytes
                                 ? std::string("more than 2^64")
                                 : std::to_string(e.count * e.dtype.bytes)) +
                            " bytes but data_offsets span " + std::to_string(e.end - e.begin));
  }
  return e;
}

// The reference rule: sorted by offset, tensors tile [0, buffer_size) exactly.
Status CheckLayout(std::vector<const Entry*> entries, std::uint64_t buffer_size) {
  std::sort(entries.begin(), entries.end(), [](const Entry* a, const Entry* b) {
    return std::tie(a->begin, a->end, a->name) < std::tie(b->begin, b->end, b->name);
  });
  std::uint64_t pos = 0;
  const Entry* prev = nullptr;
  for (const Entry* e : entries) {
    if (e->begin < pos) {
      return Status::DataLoss("tensors '" + prev->name + "' and '" + e->name +
                              "' overlap in the data buffer (bytes " +
                              std::to_string(e->begin) + ".." + std::to_string(pos) + ")");
    }
    if (e->begin > pos) {
      return Status::DataLoss("data buffer bytes " + std::to_string(pos) + ".." +
                              std::to_string(e->begin) + " before tensor '" + e->name +
                              "' belong to no tensor");
    }
    pos = e->end;
    prev = e;
  }
  if (pos != buffer_size) {
    return Status::DataLoss("data buffer holds " + std::to_string(buffer_size - pos) +
                            " trailing bytes that belong to no tensor");
  }
  return Status::Ok();
}

Result<std::map<std::string, std::string>> ParseMetadata(const json& v) {
  std::map<std::string, std::string> out;
  if (v.is_null()) return out;
  if (!v.is_object()) {
    return Status::InvalidArgument("safetensors __metadata__ is not an object");
  }
  for (const auto& [key, value] : v.items()) {
    if (!value.is_string()) {
      return Status::InvalidArgument("safetensors __metadata__ value for '" + key +
                                     "' is not a string: " + value.dump());
    }
    out.emplace(key, value.get<std::string>());
  }
  return out;
}

void ConvertValues(const Entry& e, const std::uint8_t* src, std::vector<float>& dst) {
  dst.resize(static_cast<std::size_t>(e.count));
  const std::size_t n = dst.size();
  switch (e.dtype.dtype) {
    case SafetensorsDtype::kF32:
      for (std::size_t i = 0; i < n; ++i) {
        dst[i] = std::bit_cast<float>(static_cast<std::uint32_t>(LoadLe(src + 4 * i, 4)));
      }
      break;
    case SafetensorsDtype::kF16:
      for (std::size_t i = 0; i < n; ++i) {
        dst[i] = HalfToFloat(static_cast<std::uint16_t>(LoadLe(src + 2 * i, 2)));
      }
      break;
    case SafetensorsDtype::kBF16:
      for (std::size_t i = 0; i < n; ++i) {
        dst[i] = BFloat16ToFloat(static_cast<std::uint16_t>(LoadLe(src + 2 * i, 2)));
      }
      break;
    case SafetensorsDtype::kF64:
      for (std::size_t i = 0; i < n; ++i) {
        const double d = std::bit_cast<double>(LoadLe(src + 8 * i, 8));
        // A finite double beyond float's range becomes an infinity (the cast would be UB).
        constexpr float kInf = std::numeric_limits<float>::infinity();
        if (std::isfinite(d) && std::fabs(d) > std::numeric_limits<float>::max()) {
          dst[i] = d > 0 ? kInf : -kInf;
        } else {
          dst[i] = static_cast<float>(d);
        }
      }
      break;
  }
}

// ---- files ------------------------------------------------------------------------------

class Fd {
 public:
  explicit Fd(int fd) : fd_(fd) {}
  Fd(const Fd&) = delete;
  Fd& operator=(const Fd&) = delete;
  ~Fd() {
    if (fd_ >= 0) ::close(fd_);
  }
  int get() const { return fd_; }

 private:
  int fd_;
};

// Opens a regular file for reading; returns the descriptor or an error naming the path.
Result<int> OpenRegularFile(const std::string& path) {
  int fd;
  do {
    fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  } while (fd < 0 && errno == EINTR);
  if (fd < 0) {
    const int err = errno;
    if (err == ENOENT) return Status::NotFound("no such file: " + path);
    return Status::Unavailable("cannot open " + path + ": " + ErrnoMessage(err));
  }
  struct stat st {};
  if (::fstat(fd, &st) != 0) {
    const int err = errno;
    ::close(fd);
    return Status::Unavailable("cannot stat " + path + ": " + ErrnoMessage(err));
  }
  if (!S_ISREG(st.st_mode)) {
    ::close(fd);
    return Status::InvalidArgument(path + " is not a regular file");
  }
  return fd;
}

// Reads up to `max` bytes; returns how many were read (fewer only at end of file).
Result<std::size_t> ReadUpTo(int fd, std::uint8_t* buf, std::size_t max, const std::string& path) {
  std::size_t got = 0;
  while (got < max) {
    const ssize_t n = ::read(fd, buf + got, max - got);
    if (n < 0) {
      if (errno == EINTR) continue;
      return Status::Unavailable("reading " + path + ": " + ErrnoMessage(errno));
    }
    if (n == 0) break;
    got += static_cast<std::size_t>(n);
  }
  return got;
}

Status WriteAll(int fd, const std::uint8_t* data, std::size_t n, const std::string& path) {
  std::size_t done = 0;
  while (done < n) {
    const ssize_t w = ::write(fd, data + done, n - done);
    if (w < 0) {
      if (errno == EINTR) continue;
      return Status::Unavailable("writing " + path + ": " + ErrnoMessage(errno));
    }
    done += static_cast<std::size_t>(w);
  }
  return Status::Ok();
}

std::string HexLower(const unsigned char* d, std::size_t n) {
  static constexpr char kHex[] = "0123456789abcdef";
  std::string out(2 * n, '0');
  for (std::size_t i = 0; i < n; ++i) {
    out[2 * i] = kHex[d[i] >> 4];
    out[2 * i + 1] = kHex[d[i] & 0xfu];
  }
  return out;
}

struct MdCtxFree {
  void operator()(EVP_MD_CTX* c) const { EVP_MD_CTX_free(c); }
};
using MdCtx = std::unique_ptr<EVP_MD_CTX, MdCtxFree>;

Result<MdCtx> NewSha256() {
  MdCtx ctx(EVP_MD_CTX_new());
  if (!ctx || EVP_DigestInit_ex(ctx.get(), EVP_sha256(), nullptr) != 1) {
    return Status::Internal("OpenSSL: cannot initialize SHA-256");
  }
  return ctx;
}

Result<std::string> FinishSha256(EVP_MD_CTX* ctx) {
  unsigned char md[EVP_MAX_MD_SIZE];
  unsigned int len = 0;
  if (EVP_DigestFinal_ex(ctx, md, &len) != 1 || len != 32) {
    return Status::Internal("OpenSSL: SHA-256 finalization failed");
  }
  return HexLower(md, len);
}

}  // namespace

const char* SafetensorsDtypeName(SafetensorsDtype dtype) {
  switch (dtype) {
    case SafetensorsDtype::kF32: return "F32";
    case SafetensorsDtype::kF16: return "F16";
    case SafetensorsDtype::kBF16: return "BF16";
    case SafetensorsDtype::kF64: return "F64";
  }
  return "?";
}

Result<SafetensorsFile> ParseSafetensors(const void* data, std::size_t size) {
  const auto* bytes = static_cast<const std::uint8_t*>(data);
  if (size < kPrefixBytes) {
    return Status::DataLoss("safetensors file is " + std::to_string(size) +
                            " bytes, shorter than its 8-byte header length");
  }
  const std::uint64_t header_len = LoadLe(bytes, 8);
  if (header_len > kSafetensorsMaxHeaderBytes) {
    return Status::DataLoss("safetensors header length " + std::to_string(header_len) +
                            " exceeds the limit of " +
                            std::to_string(kSafetensorsMaxHeaderBytes) + " bytes");
  }
  if (header_len > size - kPrefixBytes) {
    return Status::DataLoss("safetensors header length " + std::to_string(header_len) +
                            " runs past the end of the " + std::to_string(size) +
                            "-byte file (truncated?)");
  }
  const std::string_view header_text(reinterpret_cast<const char*>(bytes + kPrefixBytes),
                                     static_cast<std::size_t>(header_len));
  TF_ASSIGN_OR_RETURN(const json header, ParseHeaderJson(header_text));

  const std::uint8_t* buffer = bytes + kPrefixBytes + header_len;
  const std::uint64_t buffer_size = size - kPrefixBytes - header_len;
  SafetensorsFile file;
  std::vector<Entry> entries;
  entries.reserve(header.size());
  for (const auto& [name, value] : header.items()) {
    if (name == "__metadata__") {
      TF_ASSIGN_OR_RETURN(file.metadata, ParseMetadata(value));
      continue;
    }
    TF_ASSIGN_OR_RETURN(Entry e, ParseEntry(name, value, buffer_size));
    entries.push_back(std::move(e));
  }
  std::vector<const Entry*> ptrs;
  ptrs.reserve(entries.size());
  for (const Entry& e : entries) ptrs.push_back(&e);
  TF_RETURN_IF_ERROR(CheckLayout(std::move(ptrs), buffer_size));

  for (const Entry& e : entries) {
    FloatTensor t;
    t.shape = e.shape;
    t.stored_dtype = e.dtype.dtype;
    ConvertValues(e, buffer + e.begin, t.values);
    file.tensors.emplace(e.name, std::move(t));
  }
  TF_ASSIGN_OR_RETURN(file.sha256, Sha256Bytes(data, size));
  return file;
}

Result<SafetensorsFile> ReadSafetensors(const std::string& path) {
  TF_ASSIGN_OR_RETURN(const int raw_fd, OpenRegularFile(path));
  Fd fd(raw_fd);
  struct stat st {};
  if (::fstat(fd.get(), &st) != 0) {
    return Status::Unavailable("cannot stat " + path + ": " + ErrnoMessage(errno));
  }
  std::vector<std::uint8_t> bytes(static_cast<std::size_t>(st.st_size));
  TF_ASSIGN_OR_RETURN(const std::size_t got, ReadUpTo(fd.get(), bytes.data(), bytes.size(), path));
  bytes.resize(got);
  Result<SafetensorsFile> file = ParseSafetensors(bytes.data(), bytes.size());
  if (!file.ok()) return file.status().WithContext(path);
  return file;
}

Result<std::vector<std::uint8_t>> SerializeSafetensors(
    const std::map<std::string, FloatTensor>& tensors,
    const std::map<std::string, std::string>& metadata) {
  json header = json::object();
  std::uint64_t offset = 0;
  for (const auto& [name, t] : tensors) {
    const std::string where = "tensor '" + name + "'";
    if (name.empty()) return Status::InvalidArgument("a tensor has an empty name");
    if (name == "__metadata__") {
      return Status::InvalidArgument("\"__metadata__\" is reserved and cannot name a tensor");
    }
    std::uint64_t count = 1;
    json shape = json::array();
    for (const std::int64_t d : t.shape) {
      if (d < 0) return Status::InvalidArgument(where + ": negative dimension " + std::to_string(d));
      const auto ud = static_cast<std::uint64_t>(d);
      if (ud != 0 && count > std::numeric_limits<std::uint64_t>::max() / ud) {
        return Status::InvalidArgument(where + ": shape overflows");
      }
      count *= ud;
      shape.push_back(ud);
    }
    if (count != t.values.size()) {
      return Status::InvalidArgument(where + ": shape " + shape.dump() + " holds " +
                                     std::to_string(count) + " values but " +
                                     std::to_string(t.values.size()) + " were given");
    }
    const std::uint64_t end = offset + 4 * count;
    header[name] = {{"dtype", "F32"}, {"shape", std::move(shape)}, {"data_offsets", {offset, end}}};
    offset = end;
  }
  if (!metadata.empty()) header["__metadata__"] = metadata;

  std::string text;
  try {
    text = header.dump(-1, ' ', false, json::error_handler_t::strict);
  } catch (const json::exception& e) {
    return Status::InvalidArgument(std::string("a tensor name or metadata string is not valid UTF-8: ") +
                                   e.what());
  }
  text.append((8 - text.size() % 8) % 8, ' ');
  if (text.size() > kSafetensorsMaxHeaderBytes) {
    return Status::InvalidArgument("safetensors header would be " + std::to_string(text.size()) +
                                   " bytes, over the limit");
  }

  std::vector<std::uint8_t> out(kPrefixBytes + text.size() + static_cast<std::size_t>(offset));
  StoreLe(text.size(), 8, out.data());
  std::memcpy(out.data() + kPrefixBytes, text.data(), text.size());
  std::uint8_t* p = out.data() + kPrefixBytes + text.size();
  for (const auto& [name, t] : tensors) {
    for (const float v : t.values) {
      StoreLe(std::bit_cast<std::uint32_t>(v), 4, p);
      p += 4;
    }
  }
  return out;
}

Status WriteSafetensors(const std::string& path,
                        const std::map<std::string, FloatTensor>& tensors,
                        const std::map<std::string, std::string>& metadata) {
  TF_ASSIGN_OR_RETURN(const std::vector<std::uint8_t> bytes, SerializeSafetensors(tensors, metadata));
  std::string tmp = path + ".tmp-XXXXXX";
  const int raw_fd = ::mkstemp(tmp.data());
  if (raw_fd < 0) {
    return Status::Unavailable("cannot create a temporary file next to " + path + ": " +
                               ErrnoMessage(errno));
  }
  Status st = [&]() -> Status {
    Fd fd(raw_fd);
    if (::fchmod(fd.get(), 0644) != 0) {
      return Status::Unavailable("chmod " + tmp + ": " + ErrnoMessage(errno));
    }
    TF_RETURN_IF_ERROR(WriteAll(fd.get(), bytes.data(), bytes.size(), tmp));
    if (::fsync(fd.get()) != 0) return Status::Unavailable("fsync " + tmp + ": " + ErrnoMessage(errno));
    return Status::Ok();
  }();
  if (st.ok() && ::rename(tmp.c_str(), path.c_str()) != 0) {
    st = Status::Unavailable("rename " + tmp + " -> " + path + ": " + ErrnoMessage(errno));
  }
  if (!st.ok()) {
    ::unlink(tmp.c_str());
    return st;
  }
  // Make the rename itself durable; a failure here leaves a complete file, so it is ignored.
  std::filesystem::path dir = std::filesystem::path(path).parent_path();
  if (dir.empty()) dir = ".";
  const int dir_fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dir_fd >= 0) {
    (void)::fsync(dir_fd);
    ::close(dir_fd);
  }
  return Status::Ok();
}

Result<std::string> Sha256Bytes(const void* data, std::size_t n) {
  TF_ASSIGN_OR_RETURN(MdCtx ctx, NewSha256());
  if (n > 0 && EVP_DigestUpdate(ctx.get(), data, n) != 1) {
    return Status::Internal("OpenSSL: SHA-256 update failed");
  }
  return FinishSha256(ctx.get());
}

Result<Sha256Stream> Sha256Stream::Start() {
  TF_ASSIGN_OR_RETURN(MdCtx ctx, NewSha256());
  return Sha256Stream(ctx.release());
}

Sha256Stream::Sha256Stream(Sha256Stream&& other) noexcept : ctx_(std::exchange(other.ctx_, nullptr)) {}

Sha256Stream::~Sha256Stream() { MdCtx(static_cast<EVP_MD_CTX*>(ctx_)); }

Status Sha256Stream::Update(const void* data, std::size_t n) {
  if (ctx_ == nullptr) return Status::FailedPrecondition("SHA-256 stream already finished");
  if (n > 0 && EVP_DigestUpdate(static_cast<EVP_MD_CTX*>(ctx_), data, n) != 1) {
    return Status::Internal("OpenSSL: SHA-256 update failed");
  }
  return Status::Ok();
}

Result<std::string> Sha256Stream::Finish() {
  if (ctx_ == nullptr) return Status::FailedPrecondition("SHA-256 stream already finished");
  MdCtx ctx(static_cast<EVP_MD_CTX*>(std::exchange(ctx_, nullptr)));
  return FinishSha256(ctx.get());
}

Result<std::string> Sha256File(const std::string& path) {
  TF_ASSIGN_OR_RETURN(const int raw_fd, OpenRegularFile(path));
  Fd fd(raw_fd);
  TF_ASSIGN_OR_RETURN(MdCtx ctx, NewSha256());
  std::vector<std::uint8_t> buf(std::size_t{1} << 20);
  while (true) {
    TF_ASSIGN_OR_RETURN(const std::size_t got, ReadUpTo(fd.get(), buf.data(), buf.size(), path));
    if (got > 0 && EVP_DigestUpdate(ctx.get(), buf.data(), got) != 1) {
      return Status::Internal("OpenSSL: SHA-256 update failed");
    }
    if (got < buf.size()) break;
  }
  return FinishSha256(ctx.get());
}

}  // namespace traceflow::bank
