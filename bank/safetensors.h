// Safetensors reader and writer, and SHA-256 fingerprints of byte strings and files.
//
// The format (https://github.com/huggingface/safetensors): an 8-byte little-endian u64 N,
// N bytes of UTF-8 JSON header {"name": {"dtype", "shape", "data_offsets": [b, e]}, ...,
// "__metadata__": {string: string}}, then the data buffer, which the tensors must cover
// exactly, contiguously and without overlap (the reference implementation's rule).
// Values are always handed out as float32: F32 as stored, F16/BF16/F64 converted.
// All functions are free functions on values: safe to call from several threads at once
// (concurrent writers of the same path race; the last rename wins, neither file is torn).
#pragma once

#include <cstddef>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "common/status.h"

namespace traceflow::bank {

// Element types the reader converts to float32. Other safetensors dtypes (I8..U64, BOOL,
// F8_*) are refused with INVALID_ARGUMENT: the retrieval head has no use for them.
enum class SafetensorsDtype : std::uint8_t { kF32 = 0, kF16 = 1, kBF16 = 2, kF64 = 3 };

// The safetensors spelling of a dtype ("F32", "F16", "BF16", "F64").
const char* SafetensorsDtypeName(SafetensorsDtype dtype);

// One tensor: row-major float32 values with their shape (a scalar has shape {}).
struct FloatTensor {
  std::vector<std::int64_t> shape;
  std::vector<float> values;  // prod(shape) values, row-major
  // Reader: the dtype the file stored (values were converted from it). Writer: ignored,
  // always written as F32.
  SafetensorsDtype stored_dtype = SafetensorsDtype::kF32;
};

// A parsed file. Maps are ordered by name, so iteration order is deterministic.
struct SafetensorsFile {
  std::map<std::string, FloatTensor> tensors;
  std::map<std::string, std::string> metadata;  // "__metadata__"; empty when absent
  std::string sha256;  // lowercase hex SHA-256 of exactly the bytes that were parsed
};

// Largest header accepted and written (the reference implementation's limit).
inline constexpr std::uint64_t kSafetensorsMaxHeaderBytes = 100'000'000;

// Parses a whole file image. Values may be NaN or infinite (the format allows them;
// callers such as the retrieval head decide). Errors:
//  DATA_LOSS        the container is corrupt: short file, header length beyond the file or
//                   over the limit, header not a JSON object, malformed tensor entry,
//                   duplicate key, offsets out of range / overlapping / leaving holes,
//                   byte size != prod(shape) * dtype size. Messages name the tensor.
//  INVALID_ARGUMENT well-formed but unsupported: unknown or unsupported dtype, metadata
//                   that is not a string -> string map.
Result<SafetensorsFile> ParseSafetensors(const void* data, std::size_t size);

// Reads and parses `path`; `sha256` is the fingerprint of the bytes read (one read, so
// the fingerprint always describes the tensors returned). NOT_FOUND when the file does
// not exist, INVALID_ARGUMENT when it is not a regular file, UNAVAILABLE on I/O errors,
// otherwise as ParseSafetensors.
Result<SafetensorsFile> ReadSafetensors(const std::string& path);

// Serializes tensors (as F32) and metadata into a file image that ParseSafetensors and
// Python's safetensors accept. Deterministic: the same input gives the same bytes (hence
// the same fingerprint). Data are laid out in name order; the header is padded with
// spaces to a multiple of 8 bytes so the data start 8-byte aligned. INVALID_ARGUMENT on an
// empty name, the reserved name "__metadata__", a negative dimension, values.size() !=
// prod(shape), invalid UTF-8, or a header over the limit.
Result<std::vector<std::uint8_t>> SerializeSafetensors(
    const std::map<std::string, FloatTensor>& tensors,
    const std::map<std::string, std::string>& metadata);

// Serializes as above and writes atomically: a temporary file in the same directory is
// written, fsynced and renamed over `path` (mode 0644). On error `path` is untouched and
// no temporary file remains. UNAVAILABLE on I/O errors.
Status WriteSafetensors(const std::string& path,
                        const std::map<std::string, FloatTensor>& tensors,
                        const std::map<std::string, std::string>& metadata);

// Lowercase hex SHA-256 (64 characters) of n bytes, via OpenSSL EVP. INTERNAL only if
// OpenSSL itself fails.
Result<std::string> Sha256Bytes(const void* data, std::size_t n);

// SHA-256 over bytes given piece by piece (OpenSSL EVP). INTERNAL only if OpenSSL fails.
class Sha256Stream {
 public:
  static Result<Sha256Stream> Start();
  Sha256Stream(Sha256Stream&&) noexcept;
  ~Sha256Stream();
  Status Update(const void* data, std::size_t n);
  // Lowercase hex digest; the stream is finished afterwards.
  Result<std::string> Finish();

 private:
  explicit Sha256Stream(void* ctx) : ctx_(ctx) {}
  void* ctx_;  // EVP_MD_CTX
};

// Lowercase hex SHA-256 of a file's bytes, streamed in 1 MiB chunks. NOT_FOUND,
// INVALID_ARGUMENT (not a regular file) or UNAVAILABLE as ReadSafetensors.
Result<std::string> Sha256File(const std::string& path);

}  // namespace traceflow::bank
