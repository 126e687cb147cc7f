// WriteFileAtomically: a small text file (an endpoint, a port) written through a temporary
// file and a rename, so that a reader polling for it never sees half of it. Used by the
// server's --endpoint-file and --metrics-port-file and the inspector's --port-file.
#pragma once

#include <filesystem>
#include <fstream>
#include <string>
#include <system_error>

#include "common/status.h"

namespace traceflow {

// UNAVAILABLE when the temporary file cannot be written or renamed onto `path`.
inline Status WriteFileAtomically(const std::string& path, const std::string& text) {
  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp, std::ios::trunc);
    out << text;
    if (!out.flush()) return Status::Unavailable("cannot write " + tmp);
  }
  std::error_code ec;
  std::filesystem::rename(tmp, path, ec);  // atomic on one filesystem
  if (ec) return Status::Unavailable("cannot rename " + tmp + " to " + path + ": " + ec.message());
  return Status::Ok();
}

}  // namespace traceflow
