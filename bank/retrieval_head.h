// The frozen retrieval head (SPEC §8): maps a VLM state (S input) or the states at frame
// offsets [-20, -10, 0] (T input) to a unit retrieval token z,
//   z = normalize(fc3(GELU(fc2(GELU(fc1(u)))))).
// Weights come from a safetensors file whose SHA-256 is the head's fingerprint; a bank
// accepts raw inputs only through the head with its fingerprint, or tokens naming it.
//
// Threads: a loaded RetrievalHead is immutable. Apply and ApplyBatch are const, keep no
// scratch in the object (temporaries live on the caller's stack or heap) and may run
// concurrently from any number of threads. HeadInputHistory is per session and not
// thread-safe: one owner pushes and builds. The free functions are pure.
//
// File format, metadata keys and conventions: docs/retrieval-head.md.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <string_view>
#include <vector>

#include <Eigen/Core>

#include "bank/safetensors.h"
#include "common/status.h"

namespace traceflow::bank {

// What the head reads: one state (S), or states at several frame offsets (T).
enum class HeadInputKind : std::uint8_t { kS = 0, kT = 1 };

// GELU variant: erf = PyTorch's exact nn.GELU() (default), tanh = GELU(approximate="tanh").
enum class GeluVariant : std::uint8_t { kErf = 0, kTanh = 1 };

// Metadata keys of a head file (all values are strings, as safetensors requires).
inline constexpr char kHeadMetaArch[] = "traceflow.arch";                 // "mlp3" (required)
inline constexpr char kHeadMetaInput[] = "traceflow.input";               // "S" or "T" (required)
inline constexpr char kHeadMetaGelu[] = "traceflow.gelu";                 // "erf" (default) or "tanh"
inline constexpr char kHeadMetaStateDim[] = "traceflow.state_dim";        // decimal, optional
inline constexpr char kHeadMetaFrameOffsets[] = "traceflow.frame_offsets";  // T only, "[-20,-10,0]"

// The paper's T-input frame offsets, relative to the current frame.
inline constexpr std::array<int, 3> kDefaultFrameOffsets = {-20, -10, 0};

// The architecture of a loaded head, from its metadata and tensor shapes.
struct HeadArch {
  HeadInputKind input = HeadInputKind::kS;
  // Loaded heads: S {0}; T strictly increasing, all <= 0. When writing (HeadMetadata,
  // HeadInputHistory::ForHead) empty means the kind's default: {0} or {-20, -10, 0}.
  std::vector<int> frame_offsets;
  GeluVariant gelu = GeluVariant::kErf;
  int state_dim = 0;   // floats per VLM state
  int in_dim = 0;      // state_dim * frame_offsets.size() (= fc1.weight columns)
  int hidden_dim = 0;  // fc1.weight rows
  int out_dim = 0;     // fc3.weight rows = token dimension
};

// The metadata map describing `arch` (in_dim/hidden_dim/out_dim come from the tensors and
// are not written). Use with WriteSafetensors and tensors fc1..fc3 to make a head file.
std::map<std::string, std::string> HeadMetadata(const HeadArch& arch);

class RetrievalHead {
 public:
  // Reads, fingerprints and validates a head file. INVALID_ARGUMENT (naming the tensor or
  // key) when: arch is not "mlp3"; input/gelu/offsets/state_dim are missing or malformed;
  // an unknown "traceflow.*" key is present; fc1..fc3 weight/bias are missing, extra
  // tensors are present, or shapes disagree with each other or with the metadata
  // (in = state_dim for S, len(offsets) * state_dim for T); a weight is NaN or infinite.
  // Container errors as ReadSafetensors (NOT_FOUND, DATA_LOSS, ...).
  static Result<RetrievalHead> Load(const std::string& path);

  // Builds a head from a parsed file; its fingerprint is file.sha256.
  static Result<RetrievalHead> FromFile(const SafetensorsFile& file);

  // Architecture, from metadata and shapes.
  const HeadArch& arch() const { return arch_; }
  // Floats per input row (in_dim).
  int input_dim() const { return arch_.in_dim; }
  // Floats per output token (out_dim).
  int output_dim() const { return arch_.out_dim; }
  // Lowercase hex SHA-256 of the head file's bytes.
  const std::string& fingerprint() const { return fingerprint_; }

  // Maps input_dim() floats to output_dim() floats of unit L2 norm (float32 math).
  // INVALID_ARGUMENT if an input is NaN/Inf or the output overflows float32;
  // FAILED_PRECONDITION if the output has zero norm (cannot normalize). No NaN is ever
  // written as a result; on error `out_unit` is unspecified.
  Status Apply(const float* input, float* out_unit) const;

  // Row-major batch: n x input_dim() in, n x output_dim() out; rows are processed in
  // blocks with one matrix product per layer. Same errors as Apply, naming the row;
  // inputs are all checked before any math. On error `out` is unspecified.
  Status ApplyBatch(const float* inputs, std::size_t n, float* out) const;

 private:
  using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

  RetrievalHead() = default;
  // Normalizes one raw output row into `out`; `row` names the row in errors (-1: none).
  Status NormalizeRow(const float* raw, float* out, std::int64_t row) const;

  HeadArch arch_;
  std::string fingerprint_;
  RowMatrix w1_, w2_, w3_;  // PyTorch layout: [out_features, in_features]
  Eigen::VectorXf b1_, b2_, b3_;
};

// Per-session history of VLM states that builds the head input at each frame.
// Push one state per frame of the episode (every control frame, not only query frames).
// Frame offsets reaching before the episode's start read its FIRST frame. Memory is
// bounded: only the last max|offset| + 1 states are kept (the first frame is still among
// them whenever an offset reaches before the start).
class HeadInputHistory {
 public:
  // state_dim > 0; offsets non-empty, strictly increasing, each in [-100000, 0].
  // INVALID_ARGUMENT otherwise.
  static Result<HeadInputHistory> Create(int state_dim, std::vector<int> frame_offsets);
  // A history for a head's input (S: offsets {0}).
  static Result<HeadInputHistory> ForHead(const HeadArch& arch);

  // Appends the current frame's state (state_dim floats). INVALID_ARGUMENT on NaN/Inf;
  // the history is then unchanged.
  Status Push(const float* state);

  // Writes input_dim() floats: the states at each offset from the latest pushed frame,
  // concatenated in offset order. FAILED_PRECONDITION before the first Push.
  Status BuildInput(float* out) const;

  // Starts a new episode (forgets every state).
  void Reset() { frames_ = 0; }

  // Frames pushed since the episode began.
  std::int64_t frames() const { return frames_; }
  int state_dim() const { return state_dim_; }
  const std::vector<int>& frame_offsets() const { return offsets_; }
  // Floats written by BuildInput: state_dim * frame_offsets().size().
  std::size_t input_dim() const { return static_cast<std::size_t>(state_dim_) * offsets_.size(); }
  // States held in memory at most (max|offset| + 1).
  std::size_t capacity_states() const { return static_cast<std::size_t>(capacity_); }

 private:
  HeadInputHistory() = default;

  int state_dim_ = 0;
  std::vector<int> offsets_;
  int capacity_ = 1;               // ring slots
  std::vector<float> ring_;        // capacity_ x state_dim_; frame f lives in slot f % capacity_
  std::int64_t frames_ = 0;
};

// True when `fp` is a lowercase hex SHA-256 (64 characters of [0-9a-f]).
bool IsValidFingerprint(std::string_view fp);

// Whether a bank whose keys were made by head `bank_fingerprint` ("" = no head: keys came
// from elsewhere) accepts a token made by head `token_fingerprint`. Exact match only; ""
// matches only "". INVALID_ARGUMENT when the token's fingerprint is non-empty and not a
// valid fingerprint; FAILED_PRECONDITION naming both when they differ (or the bank's own
// fingerprint is malformed): the token comes from another head and retrying cannot help.
Status CheckFingerprint(const std::string& bank_fingerprint,
                        const std::string& token_fingerprint);

// Whether a bank can accept a raw head input, applying `head` (nullptr = none loaded).
// FAILED_PRECONDITION when the bank has no head fingerprint (it accepts only tokens),
// when no head is loaded, or when the loaded head's fingerprint differs from the bank's.
Status CheckRawInputHead(const std::string& bank_fingerprint, const RetrievalHead* head);

}  // namespace traceflow::bank
