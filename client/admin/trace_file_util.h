// Helpers shared by the trace-file readers and writer (trace_files_hdf5.cc,
// trace_files_numpy.cc, trace_files.cc): messages, float conversion with finiteness
// checks, shape rules, metadata parsing, and the per-format entry points that
// ReadTraceFile dispatches to. Internal to client/admin/; the interface is trace_files.h.
#pragma once

#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <limits>
#include <optional>
#include <string>
#include <system_error>
#include <vector>

#include <nlohmann/json.hpp>

#include "client/admin/trace_files.h"
#include "common/finite.h"

namespace traceflow::admin::file_util {

namespace fs = std::filesystem;
using json = nlohmann::json;

inline std::string ErrnoMessage(int err) { return std::generic_category().message(err); }

inline std::string Quote(const std::string& s) { return "'" + s + "'"; }

// A value for an error message: shortest round-trip-ish form ("nan", "1e+300", "0.25").
inline std::string Num(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.9g", v);
  return buf;
}

// The file name a trace's metadata records: the last component of `path`.
inline std::string Basename(const std::string& path) {
  fs::path p(path);
  if (!p.has_filename()) p = p.parent_path();
  return p.filename().string();
}

// JSON text of `j`; invalid UTF-8 (a byte-string attribute) is replaced, never thrown.
inline std::string DumpJson(const json& j) { return j.dump(-1, ' ', false, json::error_handler_t::replace); }

// OK when `path` is a regular file; NOT_FOUND when nothing is there.
inline Status CheckRegularFile(const std::string& path) {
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
inline Status ConvertToFloat(const void* src, bool is_double, std::size_t n, std::size_t cols,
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

inline std::string ShapeText(const std::vector<std::int64_t>& dims) {
  if (dims.empty()) return "() (a scalar)";
  std::string s = "(";
  for (std::size_t i = 0; i < dims.size(); ++i) s += (i ? ", " : "") + std::to_string(dims[i]);
  return s + (dims.size() == 1 ? ",)" : ")");
}

inline Status CheckShape(const std::vector<std::int64_t>& dims, Want want, const std::string& where) {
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
inline std::optional<std::size_t> ElementCount(const std::vector<std::int64_t>& dims, std::size_t item_size) {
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
inline Result<std::vector<float>> GripperColumn(const FloatRows& g, int column, const std::string& where) {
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

inline Status CheckRows(const FloatRows& m, std::int64_t length, const std::string& where) {
  if (m.rows == length) return Status::Ok();
  return Status::InvalidArgument(where + ": " + std::to_string(m.rows) + " rows, but actions have " +
                                 std::to_string(length) + " steps");
}

// Parses a metadata_json value; it must be a JSON object.
inline Result<json> ParseMetadata(const std::string& text, const std::string& where) {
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

inline Dims DimsOf(const bank::TraceData& t) {
  const auto per = [&](const std::vector<float>& v) {
    return t.length > 0 ? static_cast<std::int64_t>(v.size()) / t.length : 0;
  };
  return {per(t.keys), per(t.actions), per(t.head_inputs)};
}

// Records d's dimensions in `seen`; INVALID_ARGUMENT when one differs from an earlier
// trace's. A zero dimension (no keys, no head inputs) fits any other.
inline Status MergeDims(Dims* seen, const Dims& d, const std::string& where) {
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

// The format readers behind ReadTraceFile (each without the NoThrow wrapper: the caller
// has one).
Result<std::vector<bank::TraceData>> ReadHdf5File(const std::string& path, const Hdf5ImportOptions& options,
                                                  const ImportProgressFn& progress);
Result<std::vector<bank::TraceData>> ReadNpzFile(const std::string& path, const NumpyImportOptions& options,
                                                 const ImportProgressFn& progress);
Result<std::vector<bank::TraceData>> ReadNpyDirectory(const std::string& path, const NumpyImportOptions& options,
                                                      const ImportProgressFn& progress);

}  // namespace traceflow::admin::file_util
