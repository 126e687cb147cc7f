// Trace files for the admin CLI (`tracebank-admin import` / `export`, docs/trace-files.md):
// HDF5 in the robomimic/LIBERO layout, numpy .npz bundles and .npy directories, read into
// bank::TraceData (robot units, float32), and stored traces exported back to HDF5.
//
// Readers check what the file can tell: ranks, row counts, float types, finite values.
// They do not check unit-norm keys, progress in [0,1] or dimensions against a bank; that
// is TraceStore::ValidateTrace's job at import. NaN or infinite values are refused
// (INVALID_ARGUMENT naming the file, demo, dataset and step), never passed on.
//
// Thread safety: free functions on values, safe to call from several threads at once
// (HDF5 calls are serialized: by the library where it is built thread-safe, as Debian's
// is, by a mutex here otherwise). The HDF5 library's own error printing is switched off
// for the calling thread during each call; errors come back as Status values.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "bank/types.h"
#include "common/status.h"

namespace traceflow::admin {

// Called after each trace is read (import) or written (export): `done` of `total` traces.
using ImportProgressFn = std::function<void(std::size_t done, std::size_t total)>;

// Where the datasets of one demo live in an HDF5 file (paths relative to the demo group;
// "" = not read) and what to assume when the file does not say.
struct Hdf5ImportOptions {
  std::string group = "data";               // group holding one subgroup per demo
  std::string keys = "obs/traceflow_keys";  // L x key_dim retrieval keys; "" = none
  std::string head_inputs = "";             // L x head_input_dim raw head inputs, e.g. "obs/vlm_state"
  std::string actions = "actions";          // L x action_dim executed actions (required)
  std::string gripper = "";                 // L, or L x c of which column gripper_column is taken
  int gripper_column = 0;                   // column of an L x c gripper dataset
  std::string progress = "";                // L progress values; "" = step/(L-1) at import
  std::string task = "";                    // task name when the file names none
  bank::Outcome outcome = bank::Outcome::kSuccess;  // unless the demo's "success" attribute says
  bank::Source source = bank::Source::kTrain;
  std::vector<std::string> demos;  // demos to take, in this order; empty = all, in natural order
  std::size_t max_demos = 0;       // take at most this many (after `demos`); 0 = all
};

// Reads every demo of `options.group` (natural order: demo_2 before demo_10) into one
// TraceData each. A demo needs `actions` and at least one of `keys` / `head_inputs`; a
// named keys or head-inputs dataset that a demo lacks is skipped when the other is there.
// A named `progress` must be in every demo, a named `gripper` in at least one (a demo
// without it has none). Datasets must be float32 or float64 (converted to float32);
// traces may not disagree on a non-zero key, action or head-input dimension. Task: the
// demo's "task" attribute, else the group's, else the group's LIBERO "problem_info" JSON
// "language_instruction", else options.task. The demo's "success" attribute (int or bool)
// overrides options.outcome. Metadata: the demo's "metadata_json" attribute (a JSON
// object) with "source_file" (basename) and "demo" set to where the trace was read.
// NOT_FOUND: no such file, group, demo or dataset. INVALID_ARGUMENT: not an HDF5 file, a
// wrong type / rank / row count, a non-finite value, no task name, bad metadata.
// `progress`, if set, is called after each demo.
Result<std::vector<bank::TraceData>> ReadHdf5Traces(const std::string& path, const Hdf5ImportOptions& options,
                                                    const ImportProgressFn& progress = {});

// The demo subgroups of `group`, in natural order. Errors as ReadHdf5Traces.
Result<std::vector<std::string>> ListHdf5Demos(const std::string& path, const std::string& group = "data");

// The value of the export's "traceflow_export" attribute (on the top group).
inline constexpr const char* kHdf5ExportVersion = "traceflow-trace-files 1";

struct Hdf5ExportOptions {
  std::string group = "data";  // top group; demos are written as <group>/demo_<i>
  bool overwrite = false;      // replace an existing file at `path`
  ImportProgressFn progress;   // called after each trace is written; empty = not called
};

// Writes `traces` as <group>/demo_<i> (i = position in `traces`) holding float32 datasets
// actions (L x action_dim), obs/traceflow_keys (L x key_dim), progress (L; step/(L-1) if
// the trace has none), gripper (L, if any), obs/head_inputs (L x head_input_dim, if any),
// and attributes task, success (int 0/1), metadata_json, trace_id, round, source
// ("train"/"rollout"), num_samples (L); the top group gets "traceflow_export" =
// kHdf5ExportVersion and "total" (sum of L). ReadHdf5Traces with keys/progress/gripper/
// head_inputs set to those dataset names reads the same data back. Atomic: a temporary
// file in the same directory is written, fsynced and moved into place. ALREADY_EXISTS if
// `path` exists and !options.overwrite; INVALID_ARGUMENT if a trace's arrays do not fit
// its length or two traces disagree on a dimension; UNAVAILABLE on I/O errors.
Status WriteHdf5Traces(const std::string& path, const std::vector<bank::StoredTrace>& traces,
                       const Hdf5ExportOptions& options);

// What to assume when a numpy bundle does not say.
struct NumpyImportOptions {
  std::string task = "";                            // task name when a trace has no `task` array
  bank::Outcome outcome = bank::Outcome::kSuccess;  // unless a trace has a `success` array
  bank::Source source = bank::Source::kTrain;
};

// Reads numpy traces. `path` is either
//  - an .npz (np.savez or np.savez_compressed) holding arrays actions (L x action_dim),
//    keys (L x key_dim) and/or head_inputs (L x head_input_dim), optional gripper (L or
//    L x 1), progress (L or L x 1), success (0-d bool/int), task (0-d '<U' string) and
//    metadata_json (0-d '<U', a JSON object): one trace; or members "<name>/actions",
//    "<name>/keys", ...: one trace per <name>, in natural order;
//  - a directory of actions.npy, keys.npy, ...: one trace.
// Float arrays may be float32 or float64; other arrays are ignored. Metadata gets
// "source_file" (basename) and, for a prefixed npz, "demo" = <name>. Errors as
// ReadHdf5Traces, plus INVALID_ARGUMENT for a malformed .npy (see ParseNpy).
Result<std::vector<bank::TraceData>> ReadNumpyTraces(const std::string& path,
                                                     const NumpyImportOptions& options);

// Element types of the .npy reader.
enum class NpyDtype : std::uint8_t { kF4, kF8, kI4, kI8, kBool, kUnicode };

// One parsed .npy array, values as stored (little-endian, C order).
struct NpyArray {
  NpyDtype dtype = NpyDtype::kF4;
  std::size_t item_size = 4;        // bytes per element ('<U<n>': 4 * n)
  std::vector<std::int64_t> shape;  // {} for a 0-d array
  std::vector<std::uint8_t> data;   // prod(shape) * item_size bytes
};

// Parses a .npy image (format versions 1.0, 2.0 and 3.0). Accepted dtypes: '<f4', '<f8',
// '<i4', '<i8', '|b1', '<U<n>'. INVALID_ARGUMENT naming `name` for a bad magic or header,
// fortran_order True, a big-endian or other dtype, or a data size != prod(shape) *
// item_size (truncated or trailing bytes).
Result<NpyArray> ParseNpy(const void* data, std::size_t size, const std::string& name);

// Options of ReadTraceFile: the format-specific options of each reader.
struct TraceFileOptions {
  Hdf5ImportOptions hdf5;    // for .h5 / .hdf5 / .hdf and other HDF5 files
  NumpyImportOptions numpy;  // for .npz files and directories of .npy files
};

// Reads `path` with the reader its type calls for: a directory -> .npy directory; .h5,
// .hdf5, .hdf -> HDF5; .npz -> npz; another extension -> by magic bytes (HDF5 signature or
// zip). NOT_FOUND if `path` does not exist; INVALID_ARGUMENT if its type is unknown.
Result<std::vector<bank::TraceData>> ReadTraceFile(const std::string& path, const TraceFileOptions& options,
                                                   const ImportProgressFn& progress = {});

// Natural-order comparison: digit runs compare as numbers ("demo_2" < "demo_10").
bool NaturalLess(const std::string& a, const std::string& b);

}  // namespace traceflow::admin
