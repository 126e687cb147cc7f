// Trace files of the admin CLI: ReadTraceFile picks the format (by extension, else by the
// file's first bytes) and calls its reader (trace_files_hdf5.cc, trace_files_numpy.cc).
// See trace_files.h and docs/trace-files.md.
#include "client/admin/trace_files.h"

#include <algorithm>
#include <cctype>
#include <cerrno>

#include <fcntl.h>
#include <unistd.h>

#include "client/admin/trace_file_util.h"

namespace traceflow::admin {
namespace {

using namespace file_util;  // NOLINT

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

Result<std::vector<bank::TraceData>> ReadTraceFile(const std::string& path, const TraceFileOptions& options,
                                                   const ImportProgressFn& progress) {
  return NoThrow(path, [&]() -> Result<std::vector<bank::TraceData>> {
    std::error_code ec;
    const fs::file_status st = fs::status(path, ec);
    if (st.type() == fs::file_type::not_found) return Status::NotFound(path + ": no such file or directory");
    if (ec) return Status::Unavailable(path + ": " + ec.message());
    if (st.type() == fs::file_type::directory) return file_util::ReadNpyDirectory(path, options.numpy, progress);
    const std::string ext = LowerExtension(path);
    if (ext == ".h5" || ext == ".hdf5" || ext == ".hdf") {
      return file_util::ReadHdf5File(path, options.hdf5, progress);
    }
    if (ext == ".npz") return file_util::ReadNpzFile(path, options.numpy, progress);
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
      return file_util::ReadHdf5File(path, options.hdf5, progress);
    }
    if (head.size() >= 4 && head[0] == 'P' && head[1] == 'K' && (head[2] == 3 || head[2] == 5)) {
      return file_util::ReadNpzFile(path, options.numpy, progress);
    }
    return Status::InvalidArgument(path +
                                   ": unknown trace file type (expected .h5/.hdf5/.hdf, .npz, or a "
                                   "directory of .npy files)");
  });
}

}  // namespace traceflow::admin
