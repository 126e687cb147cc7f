#include "bank/retrieval_head.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstring>
#include <limits>
#include <utility>

#include <nlohmann/json.hpp>

#include "common/finite.h"

namespace traceflow::bank {
namespace {

using json = nlohmann::json;

constexpr int kMaxFrameLookback = 100000;
constexpr std::size_t kMaxFrameOffsets = 64;
// Rows per block in ApplyBatch: bounds the temporaries at 2 x kBlockRows x hidden floats.
constexpr std::size_t kBlockRows = 256;

std::string ShapeString(const std::vector<std::int64_t>& shape) {
  std::string s = "[";
  for (std::size_t i = 0; i < shape.size(); ++i) {
    if (i > 0) s += ", ";
    s += std::to_string(shape[i]);
  }
  return s + "]";
}

std::string OffsetsString(const std::vector<int>& offsets) {
  std::string s = "[";
  for (std::size_t i = 0; i < offsets.size(); ++i) {
    if (i > 0) s += ",";
    s += std::to_string(offsets[i]);
  }
  return s + "]";
}

Status CheckOffsets(const std::vector<int>& offsets) {
  if (offsets.empty() || offsets.size() > kMaxFrameOffsets) {
    return Status::InvalidArgument("frame offsets must hold 1 to " +
                                   std::to_string(kMaxFrameOffsets) + " entries, got " +
                                   std::to_string(offsets.size()));
  }
  for (std::size_t i = 0; i < offsets.size(); ++i) {
    if (offsets[i] > 0 || offsets[i] < -kMaxFrameLookback) {
      return Status::InvalidArgument("frame offsets " + OffsetsString(offsets) +
                                     ": each must lie in [-" + std::to_string(kMaxFrameLookback) +
                                     ", 0] (the head reads only past and current frames)");
    }
    if (i > 0 && offsets[i] <= offsets[i - 1]) {
      return Status::InvalidArgument("frame offsets " + OffsetsString(offsets) +
                                     " are not strictly increasing");
    }
  }
  return Status::Ok();
}

Result<std::vector<int>> ParseOffsets(const std::string& text) {
  const std::string where = std::string("metadata ") + kHeadMetaFrameOffsets + " = '" + text + "'";
  json v;
  try {
    v = json::parse(text);
  } catch (const json::exception& e) {
    return Status::InvalidArgument(where + " is not a JSON array: " + e.what());
  }
  if (!v.is_array()) return Status::InvalidArgument(where + " is not a JSON array");
  std::vector<int> out;
  for (const json& x : v) {
    // Unsigned JSON numbers are >= 0 and only 0 is allowed; this also keeps huge values
    // from wrapping when read as int64.
    const bool ok = x.is_number_unsigned()
                        ? x.get<std::uint64_t>() == 0
                        : x.is_number_integer() && x.get<std::int64_t>() >= -kMaxFrameLookback &&
                              x.get<std::int64_t>() <= 0;
    if (!ok) {
      return Status::InvalidArgument(where + ": entries must be integers in [-" +
                                     std::to_string(kMaxFrameLookback) + ", 0]");
    }
    out.push_back(static_cast<int>(x.get<std::int64_t>()));
  }
  Status st = CheckOffsets(out);
  if (!st.ok()) return st.WithContext(where);
  return out;
}

Result<int> ParsePositiveInt(const std::string& key, const std::string& text) {
  int v = 0;
  const char* end = text.data() + text.size();
  const auto [ptr, ec] = std::from_chars(text.data(), end, v);
  if (ec != std::errc() || ptr != end || v <= 0) {
    return Status::InvalidArgument("metadata " + key + " = '" + text +
                                   "' is not a positive decimal integer");
  }
  return v;
}

// Metadata -> architecture (dims filled in later from the tensors).
Result<HeadArch> ParseArchMetadata(const std::map<std::string, std::string>& meta,
                                   int* declared_state_dim) {
  static const char* const kKnown[] = {kHeadMetaArch, kHeadMetaInput, kHeadMetaGelu,
                                       kHeadMetaStateDim, kHeadMetaFrameOffsets};
  for (const auto& [key, value] : meta) {
    if (key.rfind("traceflow.", 0) != 0) continue;  // foreign keys ("format": "pt") are ignored
    if (std::none_of(std::begin(kKnown), std::end(kKnown),
                     [&](const char* k) { return key == k; })) {
      return Status::InvalidArgument("unknown head metadata key '" + key +
                                     "' (a newer head format?)");
    }
  }
  const auto get = [&](const char* key) -> const std::string* {
    const auto it = meta.find(key);
    return it == meta.end() ? nullptr : &it->second;
  };
  HeadArch arch;
  const std::string* a = get(kHeadMetaArch);
  if (a == nullptr) {
    return Status::InvalidArgument(std::string("head metadata lacks ") + kHeadMetaArch +
                                   " (expected \"mlp3\")");
  }
  if (*a != "mlp3") {
    return Status::InvalidArgument(std::string("metadata ") + kHeadMetaArch + " = '" + *a +
                                   "': only \"mlp3\" is supported");
  }
  const std::string* in = get(kHeadMetaInput);
  if (in == nullptr) {
    return Status::InvalidArgument(std::string("head metadata lacks ") + kHeadMetaInput +
                                   " (\"S\" or \"T\")");
  }
  if (*in == "S") {
    arch.input = HeadInputKind::kS;
  } else if (*in == "T") {
    arch.input = HeadInputKind::kT;
  } else {
    return Status::InvalidArgument(std::string("metadata ") + kHeadMetaInput + " = '" + *in +
                                   "': expected \"S\" or \"T\"");
  }
  const std::string* offsets = get(kHeadMetaFrameOffsets);
  if (arch.input == HeadInputKind::kS) {
    if (offsets != nullptr) {
      return Status::InvalidArgument(std::string("metadata ") + kHeadMetaFrameOffsets +
                                     " is given but the head takes S input (one state)");
    }
    arch.frame_offsets = {0};
  } else if (offsets == nullptr) {
    arch.frame_offsets.assign(kDefaultFrameOffsets.begin(), kDefaultFrameOffsets.end());
  } else {
    TF_ASSIGN_OR_RETURN(arch.frame_offsets, ParseOffsets(*offsets));
  }
  const std::string* gelu = get(kHeadMetaGelu);
  if (gelu == nullptr || *gelu == "erf") {
    arch.gelu = GeluVariant::kErf;
  } else if (*gelu == "tanh") {
    arch.gelu = GeluVariant::kTanh;
  } else {
    return Status::InvalidArgument(std::string("metadata ") + kHeadMetaGelu + " = '" + *gelu +
                                   "': expected \"erf\" or \"tanh\"");
  }
  *declared_state_dim = 0;
  if (const std::string* sd = get(kHeadMetaStateDim)) {
    TF_ASSIGN_OR_RETURN(*declared_state_dim, ParsePositiveInt(kHeadMetaStateDim, *sd));
  }
  return arch;
}

// Finds `name` with the expected rank; dims < 0 in `expected` are free and returned.
Result<const FloatTensor*> FindTensor(const SafetensorsFile& file, const std::string& name,
                                      const std::vector<std::int64_t>& expected) {
  const auto it = file.tensors.find(name);
  if (it == file.tensors.end()) {
    return Status::InvalidArgument("head file lacks tensor '" + name + "'");
  }
  const FloatTensor& t = it->second;
  bool match = t.shape.size() == expected.size();
  for (std::size_t i = 0; match && i < expected.size(); ++i) {
    if (expected[i] >= 0 ? t.shape[i] != expected[i] : t.shape[i] <= 0) match = false;
  }
  if (!match) {
    std::string want = "[";
    for (std::size_t i = 0; i < expected.size(); ++i) {
      if (i > 0) want += ", ";
      want += expected[i] >= 0 ? std::to_string(expected[i]) : std::string("n>0");
    }
    want += "]";
    return Status::InvalidArgument("tensor '" + name + "' has shape " + ShapeString(t.shape) +
                                   ", expected " + want);
  }
  if (t.shape.size() == 2 &&
      (t.shape[0] > std::numeric_limits<int>::max() || t.shape[1] > std::numeric_limits<int>::max())) {
    return Status::InvalidArgument("tensor '" + name + "' is too large");
  }
  TF_RETURN_IF_ERROR(CheckFinite(t.values.data(), t.values.size(), "tensor '" + name + "'"));
  return &t;
}

inline float GeluErf(float x) { return 0.5f * x * (1.0f + std::erf(x * 0.70710678118654752f)); }

inline float GeluTanh(float x) {
  const float inner = 0.79788456080286536f * (x + 0.044715f * x * x * x);
  return 0.5f * x * (1.0f + std::tanh(inner));
}

template <typename Derived>
void ApplyGelu(GeluVariant variant, Eigen::DenseBase<Derived>& m) {
  float* p = m.derived().data();
  const Eigen::Index n = m.size();
  if (variant == GeluVariant::kErf) {
    for (Eigen::Index i = 0; i < n; ++i) p[i] = GeluErf(p[i]);
  } else {
    for (Eigen::Index i = 0; i < n; ++i) p[i] = GeluTanh(p[i]);
  }
}

std::vector<int> TOffsetsOrDefault(const std::vector<int>& offsets) {
  if (!offsets.empty()) return offsets;
  return {kDefaultFrameOffsets.begin(), kDefaultFrameOffsets.end()};
}

std::string FingerprintOrNone(const std::string& fp) { return fp.empty() ? "(none)" : "'" + fp + "'"; }

}  // namespace

std::map<std::string, std::string> HeadMetadata(const HeadArch& arch) {
  std::map<std::string, std::string> meta;
  meta[kHeadMetaArch] = "mlp3";
  meta[kHeadMetaInput] = arch.input == HeadInputKind::kS ? "S" : "T";
  meta[kHeadMetaGelu] = arch.gelu == GeluVariant::kErf ? "erf" : "tanh";
  if (arch.state_dim > 0) meta[kHeadMetaStateDim] = std::to_string(arch.state_dim);
  if (arch.input == HeadInputKind::kT) {
    meta[kHeadMetaFrameOffsets] = OffsetsString(TOffsetsOrDefault(arch.frame_offsets));
  }
  return meta;
}

// ---- RetrievalHead ----------------------------------------------------------------------

Result<RetrievalHead> RetrievalHead::Load(const std::string& path) {
  TF_ASSIGN_OR_RETURN(const SafetensorsFile file, ReadSafetensors(path));
  Result<RetrievalHead> head = FromFile(file);
  if (!head.ok()) return head.status().WithContext(path);
  return head;
}

Result<RetrievalHead> RetrievalHead::FromFile(const SafetensorsFile& file) {
  int declared_state_dim = 0;
  TF_ASSIGN_OR_RETURN(HeadArch arch, ParseArchMetadata(file.metadata, &declared_state_dim));

  static const char* const kNames[] = {"fc1.weight", "fc1.bias", "fc2.weight",
                                       "fc2.bias",   "fc3.weight", "fc3.bias"};
  for (const auto& [name, t] : file.tensors) {
    if (std::none_of(std::begin(kNames), std::end(kNames),
                     [&](const char* n) { return name == n; })) {
      return Status::InvalidArgument("head file holds unexpected tensor '" + name +
                                     "' (an mlp3 head has exactly fc1..fc3 weight and bias)");
    }
  }
  TF_ASSIGN_OR_RETURN(const FloatTensor* w1, FindTensor(file, "fc1.weight", {-1, -1}));
  const std::int64_t hidden = w1->shape[0];
  const std::int64_t in = w1->shape[1];
  TF_ASSIGN_OR_RETURN(const FloatTensor* b1, FindTensor(file, "fc1.bias", {hidden}));
  TF_ASSIGN_OR_RETURN(const FloatTensor* w2, FindTensor(file, "fc2.weight", {hidden, hidden}));
  TF_ASSIGN_OR_RETURN(const FloatTensor* b2, FindTensor(file, "fc2.bias", {hidden}));
  TF_ASSIGN_OR_RETURN(const FloatTensor* w3, FindTensor(file, "fc3.weight", {-1, hidden}));
  const std::int64_t out = w3->shape[0];
  TF_ASSIGN_OR_RETURN(const FloatTensor* b3, FindTensor(file, "fc3.bias", {out}));

  const auto frames = static_cast<std::int64_t>(arch.frame_offsets.size());
  const char* kind = arch.input == HeadInputKind::kS ? "S" : "T";
  if (in % frames != 0) {
    return Status::InvalidArgument("fc1.weight has " + std::to_string(in) + " input columns, not a multiple of the " +
                                   std::to_string(frames) + " frames " +
                                   OffsetsString(arch.frame_offsets) + " of a " + kind + "-input head");
  }
  const std::int64_t state_dim = in / frames;
  if (declared_state_dim != 0 && declared_state_dim != state_dim) {
    return Status::InvalidArgument(
        std::string("metadata ") + kHeadMetaStateDim + " = " + std::to_string(declared_state_dim) +
        " disagrees with fc1.weight: " + std::to_string(in) + " input columns = " +
        std::to_string(frames) + " frame(s) x " + std::to_string(state_dim) + " for a " + kind +
        "-input head");
  }
  arch.state_dim = static_cast<int>(state_dim);
  arch.in_dim = static_cast<int>(in);
  arch.hidden_dim = static_cast<int>(hidden);
  arch.out_dim = static_cast<int>(out);

  RetrievalHead head;
  head.arch_ = std::move(arch);
  head.fingerprint_ = file.sha256;
  head.w1_ = Eigen::Map<const RowMatrix>(w1->values.data(), hidden, in);
  head.w2_ = Eigen::Map<const RowMatrix>(w2->values.data(), hidden, hidden);
  head.w3_ = Eigen::Map<const RowMatrix>(w3->values.data(), out, hidden);
  head.b1_ = Eigen::Map<const Eigen::VectorXf>(b1->values.data(), hidden);
  head.b2_ = Eigen::Map<const Eigen::VectorXf>(b2->values.data(), hidden);
  head.b3_ = Eigen::Map<const Eigen::VectorXf>(b3->values.data(), out);
  return head;
}

Status RetrievalHead::NormalizeRow(const float* raw, float* out, std::int64_t row) const {
  const std::string where = row < 0 ? std::string("head output") : "head output row " + std::to_string(row);
  double sum_sq = 0.0;  // double: float squares of tiny or huge outputs under/overflow
  for (int i = 0; i < arch_.out_dim; ++i) {
    if (!std::isfinite(raw[i])) {
      return Status::InvalidArgument(where + " overflowed float32 (input magnitude too large)");
    }
    sum_sq += static_cast<double>(raw[i]) * static_cast<double>(raw[i]);
  }
  if (sum_sq == 0.0) {
    return Status::FailedPrecondition(where + " has zero norm: cannot normalize");
  }
  const double inv = 1.0 / std::sqrt(sum_sq);
  for (int i = 0; i < arch_.out_dim; ++i) {
    out[i] = static_cast<float>(static_cast<double>(raw[i]) * inv);
  }
  return Status::Ok();
}

Status RetrievalHead::Apply(const float* input, float* out_unit) const {
  TF_RETURN_IF_ERROR(CheckFinite(input, static_cast<std::size_t>(arch_.in_dim), "head input"));
  const Eigen::Map<const Eigen::VectorXf> x(input, arch_.in_dim);
  Eigen::VectorXf h1 = w1_ * x + b1_;
  ApplyGelu(arch_.gelu, h1);
  Eigen::VectorXf h2 = w2_ * h1 + b2_;
  ApplyGelu(arch_.gelu, h2);
  const Eigen::VectorXf y = w3_ * h2 + b3_;
  return NormalizeRow(y.data(), out_unit, -1);
}

Status RetrievalHead::ApplyBatch(const float* inputs, std::size_t n, float* out) const {
  const auto in = static_cast<std::size_t>(arch_.in_dim);
  const auto od = static_cast<std::size_t>(arch_.out_dim);
  if (n == 0) return Status::Ok();
  if (n > std::numeric_limits<std::size_t>::max() / std::max(in, od)) {
    return Status::InvalidArgument("head batch of " + std::to_string(n) + " rows is too large");
  }
  const std::size_t bad = FirstNonFinite(inputs, n * in);
  if (bad != n * in) {
    return Status::InvalidArgument("head input row " + std::to_string(bad / in) +
                                   " holds a non-finite value (" + std::to_string(inputs[bad]) +
                                   ") at column " + std::to_string(bad % in));
  }
  RowMatrix h1, h2, y;
  for (std::size_t r0 = 0; r0 < n; r0 += kBlockRows) {
    const auto rows = static_cast<Eigen::Index>(std::min(kBlockRows, n - r0));
    const Eigen::Map<const RowMatrix> x(inputs + r0 * in, rows, arch_.in_dim);
    h1.noalias() = x * w1_.transpose();
    h1.rowwise() += b1_.transpose();
    ApplyGelu(arch_.gelu, h1);
    h2.noalias() = h1 * w2_.transpose();
    h2.rowwise() += b2_.transpose();
    ApplyGelu(arch_.gelu, h2);
    y.noalias() = h2 * w3_.transpose();
    y.rowwise() += b3_.transpose();
    for (Eigen::Index r = 0; r < rows; ++r) {
      TF_RETURN_IF_ERROR(NormalizeRow(y.data() + r * arch_.out_dim, out + (r0 + static_cast<std::size_t>(r)) * od,
                                      static_cast<std::int64_t>(r0) + r));
    }
  }
  return Status::Ok();
}

// ---- HeadInputHistory -------------------------------------------------------------------

Result<HeadInputHistory> HeadInputHistory::Create(int state_dim, std::vector<int> frame_offsets) {
  if (state_dim <= 0) {
    return Status::InvalidArgument("head input history: state_dim must be positive, got " +
                                   std::to_string(state_dim));
  }
  TF_RETURN_IF_ERROR(CheckOffsets(frame_offsets).WithContext("head input history"));
  HeadInputHistory h;
  h.state_dim_ = state_dim;
  h.capacity_ = 1 - frame_offsets.front();  // offsets ascend, so front() is the most negative
  h.offsets_ = std::move(frame_offsets);
  h.ring_.assign(static_cast<std::size_t>(h.capacity_) * static_cast<std::size_t>(state_dim), 0.0f);
  return h;
}

Result<HeadInputHistory> HeadInputHistory::ForHead(const HeadArch& arch) {
  return Create(arch.state_dim,
                arch.input == HeadInputKind::kS ? std::vector<int>{0} : TOffsetsOrDefault(arch.frame_offsets));
}

Status HeadInputHistory::Push(const float* state) {
  const auto sd = static_cast<std::size_t>(state_dim_);
  TF_RETURN_IF_ERROR(CheckFinite(state, sd, "VLM state"));
  const auto slot = static_cast<std::size_t>(frames_ % capacity_);
  std::memcpy(ring_.data() + slot * sd, state, sd * sizeof(float));
  ++frames_;
  return Status::Ok();
}

Status HeadInputHistory::BuildInput(float* out) const {
  if (frames_ == 0) {
    return Status::FailedPrecondition("head input history is empty: push a state first");
  }
  const auto sd = static_cast<std::size_t>(state_dim_);
  const std::int64_t current = frames_ - 1;
  for (std::size_t k = 0; k < offsets_.size(); ++k) {
    // Before the episode's start: the first frame. It is still in slot 0, because
    // current < capacity_ - 1 means frame 0 has not been overwritten yet.
    const std::int64_t frame = std::max<std::int64_t>(current + offsets_[k], 0);
    const auto slot = static_cast<std::size_t>(frame % capacity_);
    std::memcpy(out + k * sd, ring_.data() + slot * sd, sd * sizeof(float));
  }
  return Status::Ok();
}

// ---- fingerprints -----------------------------------------------------------------------

bool IsValidFingerprint(std::string_view fp) {
  return fp.size() == 64 && std::all_of(fp.begin(), fp.end(), [](char c) {
           return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f');
         });
}

Status CheckFingerprint(const std::string& bank_fingerprint, const std::string& token_fingerprint) {
  if (!token_fingerprint.empty() && !IsValidFingerprint(token_fingerprint)) {
    return Status::InvalidArgument("token fingerprint '" + token_fingerprint +
                                   "' is not a lowercase hex SHA-256");
  }
  if (!bank_fingerprint.empty() && !IsValidFingerprint(bank_fingerprint)) {
    return Status::FailedPrecondition("bank head fingerprint '" + bank_fingerprint +
                                      "' is malformed");
  }
  if (bank_fingerprint != token_fingerprint) {
    return Status::FailedPrecondition(
        "token was made by retrieval head " + FingerprintOrNone(token_fingerprint) +
        " but the bank's keys were made by head " + FingerprintOrNone(bank_fingerprint));
  }
  return Status::Ok();
}

Status CheckRawInputHead(const std::string& bank_fingerprint, const RetrievalHead* head) {
  if (bank_fingerprint.empty()) {
    return Status::FailedPrecondition(
        "bank has no retrieval head: it accepts tokens only, not raw head inputs");
  }
  if (head == nullptr) {
    return Status::FailedPrecondition("retrieval head '" + bank_fingerprint +
                                      "' of the bank is not loaded: cannot apply it to a raw input");
  }
  if (head->fingerprint() != bank_fingerprint) {
    return Status::FailedPrecondition("loaded retrieval head '" + head->fingerprint() +
                                      "' differs from the bank's head '" + bank_fingerprint + "'");
  }
  return Status::Ok();
}

}  // namespace traceflow::bank
