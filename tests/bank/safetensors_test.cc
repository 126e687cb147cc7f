// Safetensors reader/writer and SHA-256 utilities. Files are built by hand here (u64 +
// JSON text + raw bytes) so the reader is checked against the format, not against the
// project's own writer.
#include "bank/safetensors.h"

#include <unistd.h>

#include <bit>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <string>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "tests/support/temp_dir.h"

namespace traceflow::bank {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;

static_assert(std::endian::native == std::endian::little, "the hand-built files assume a little-endian host");

std::string U64Le(std::uint64_t v) {
  std::string s(8, '\0');
  for (int i = 0; i < 8; ++i) s[static_cast<std::size_t>(i)] = static_cast<char>((v >> (8 * i)) & 0xffu);
  return s;
}

std::string FloatBytes(const std::vector<float>& v) {
  std::string s(v.size() * 4, '\0');
  std::memcpy(s.data(), v.data(), s.size());
  return s;
}

std::string U16Bytes(const std::vector<std::uint16_t>& v) {
  std::string s(v.size() * 2, '\0');
  std::memcpy(s.data(), v.data(), s.size());
  return s;
}

std::string MakeFile(const std::string& header, const std::string& data) {
  return U64Le(header.size()) + header + data;
}

Result<SafetensorsFile> Parse(const std::string& bytes) { return ParseSafetensors(bytes.data(), bytes.size()); }

std::string HexSha(const std::string& s) {
  Result<std::string> r = Sha256Bytes(s.data(), s.size());
  EXPECT_TRUE(r.ok()) << r.status().ToString();
  return r.ok() ? *r : std::string();
}

std::uint32_t Bits(float f) { return std::bit_cast<std::uint32_t>(f); }

using ::traceflow::testing::TempDir;

void WriteBytes(const std::string& path, const std::string& bytes) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  ASSERT_TRUE(f.good());
}

std::string ReadBytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>());
}

// ---- SHA-256 ----------------------------------------------------------------------------

TEST(Sha256Test, KnownVectors) {
  EXPECT_EQ(HexSha(""), "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
  EXPECT_EQ(HexSha("abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
  EXPECT_EQ(HexSha("abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq"),
            "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");
  EXPECT_EQ(HexSha(std::string(1000000, 'a')),
            "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
}

TEST(Sha256Test, FileHashStreamsAndSeesEveryByte) {
  TempDir dir;
  WriteBytes(dir.File("abc"), "abc");
  Result<std::string> abc = Sha256File(dir.File("abc"));
  ASSERT_TRUE(abc.ok()) << abc.status().ToString();
  EXPECT_EQ(*abc, "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");

  WriteBytes(dir.File("empty"), "");
  Result<std::string> empty = Sha256File(dir.File("empty"));
  ASSERT_TRUE(empty.ok());
  EXPECT_EQ(*empty, "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");

  // 1 000 000 x 'a' spans a chunk boundary only if chunks were smaller; 3 MiB + 5 does.
  WriteBytes(dir.File("million"), std::string(1000000, 'a'));
  EXPECT_EQ(*Sha256File(dir.File("million")),
            "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
  std::string big(3 * (1u << 20) + 5, '\0');
  for (std::size_t i = 0; i < big.size(); ++i) big[i] = static_cast<char>((i * 131u + 7u) & 0xffu);
  WriteBytes(dir.File("big"), big);
  const std::string big_sha = *Sha256File(dir.File("big"));
  EXPECT_EQ(big_sha, HexSha(big));
  big[2 * (1u << 20) + 17] ^= 0x01;  // one bit in the third chunk
  WriteBytes(dir.File("big"), big);
  EXPECT_NE(*Sha256File(dir.File("big")), big_sha);
  EXPECT_EQ(*Sha256File(dir.File("big")), HexSha(big));

  EXPECT_EQ(Sha256File(dir.File("missing")).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(Sha256File(dir.path().string()).status().code(), StatusCode::kInvalidArgument);
}

// ---- reader -----------------------------------------------------------------------------

TEST(SafetensorsReadTest, ParsesHandBuiltFile) {
  const std::string header =
      R"({"w":{"dtype":"F32","shape":[2,3],"data_offsets":[8,32]},)"
      R"("b":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
      R"("__metadata__":{"traceflow.arch":"mlp3","format":"pt"}})";
  const std::string bytes =
      MakeFile(header, FloatBytes({0.5f, -1.25f}) + FloatBytes({1, 2, 3, 4, 5, -6.5f}));
  Result<SafetensorsFile> f = Parse(bytes);
  ASSERT_TRUE(f.ok()) << f.status().ToString();
  ASSERT_EQ(f->tensors.size(), 2u);
  EXPECT_EQ(f->tensors.at("w").shape, (std::vector<std::int64_t>{2, 3}));
  EXPECT_EQ(f->tensors.at("w").values, (std::vector<float>{1, 2, 3, 4, 5, -6.5f}));
  EXPECT_EQ(f->tensors.at("b").values, (std::vector<float>{0.5f, -1.25f}));
  EXPECT_EQ(f->tensors.at("w").stored_dtype, SafetensorsDtype::kF32);
  EXPECT_EQ(f->metadata.size(), 2u);
  EXPECT_EQ(f->metadata.at("traceflow.arch"), "mlp3");
  EXPECT_EQ(f->sha256, HexSha(bytes));
}

TEST(SafetensorsReadTest, ConvertsHalfBFloat16AndDouble) {
  // F16: 1, -2, 65504 (max), 2^-24 (smallest subnormal), 0x3555 = 0.333251953125, -0,
  // 2^-14 (smallest normal), +Inf.
  const std::vector<std::uint16_t> f16 = {0x3C00, 0xC000, 0x7BFF, 0x0001, 0x3555, 0x8000, 0x0400, 0x7C00};
  // BF16: 1, -3, 3.140625, 2^-133 (subnormal bf16 0x0001 = 2^-133).
  const std::vector<std::uint16_t> bf16 = {0x3F80, 0xC040, 0x4049, 0x0001};
  const std::vector<double> f64 = {3.5, -0.1, 1e300};
  std::string f64_bytes(f64.size() * 8, '\0');
  std::memcpy(f64_bytes.data(), f64.data(), f64_bytes.size());
  const std::string header =
      R"({"h":{"dtype":"F16","shape":[8],"data_offsets":[0,16]},)"
      R"("g":{"dtype":"BF16","shape":[2,2],"data_offsets":[16,24]},)"
      R"("d":{"dtype":"F64","shape":[3],"data_offsets":[24,48]}})";
  Result<SafetensorsFile> f = Parse(MakeFile(header, U16Bytes(f16) + U16Bytes(bf16) + f64_bytes));
  ASSERT_TRUE(f.ok()) << f.status().ToString();
  const auto& h = f->tensors.at("h").values;
  EXPECT_EQ(f->tensors.at("h").stored_dtype, SafetensorsDtype::kF16);
  EXPECT_EQ(h[0], 1.0f);
  EXPECT_EQ(h[1], -2.0f);
  EXPECT_EQ(h[2], 65504.0f);
  EXPECT_EQ(h[3], std::ldexp(1.0f, -24));
  EXPECT_EQ(h[4], 0.333251953125f);
  EXPECT_EQ(Bits(h[5]), 0x80000000u);
  EXPECT_EQ(h[6], std::ldexp(1.0f, -14));
  EXPECT_EQ(h[7], std::numeric_limits<float>::infinity());
  const auto& g = f->tensors.at("g").values;
  EXPECT_EQ(f->tensors.at("g").stored_dtype, SafetensorsDtype::kBF16);
  EXPECT_EQ(g, (std::vector<float>{1.0f, -3.0f, 3.140625f, std::ldexp(1.0f, -133)}));
  const auto& d = f->tensors.at("d").values;
  EXPECT_EQ(d[0], 3.5f);
  EXPECT_EQ(d[1], -0.1f);
  EXPECT_EQ(d[2], std::numeric_limits<float>::infinity());  // beyond float: Inf, never UB
}

TEST(SafetensorsReadTest, AcceptsPaddingScalarsEmptyTensorsAndNullMetadata) {
  const std::string header =
      R"({"s":{"dtype":"F32","shape":[],"data_offsets":[0,4]},)"
      R"("e":{"dtype":"F32","shape":[0,5],"data_offsets":[4,4]},"__metadata__":null})"
      "       ";
  Result<SafetensorsFile> f = Parse(MakeFile(header, FloatBytes({7.0f})));
  ASSERT_TRUE(f.ok()) << f.status().ToString();
  EXPECT_TRUE(f->tensors.at("s").shape.empty());
  EXPECT_EQ(f->tensors.at("s").values, std::vector<float>{7.0f});
  EXPECT_TRUE(f->tensors.at("e").values.empty());
  EXPECT_TRUE(f->metadata.empty());

  Result<SafetensorsFile> none = Parse(MakeFile("{}", ""));
  ASSERT_TRUE(none.ok()) << none.status().ToString();
  EXPECT_TRUE(none->tensors.empty());
}

struct BadFile {
  const char* what;
  std::string bytes;
  StatusCode code;
  const char* message_part;
};

TEST(SafetensorsReadTest, RejectsCorruptOrUnsupportedFiles) {
  const std::string two = FloatBytes({1, 2});
  const std::string four = FloatBytes({1, 2, 3, 4});
  const std::string good_header = R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})";
  const std::vector<BadFile> cases = {
      {"shorter than the length prefix", std::string("\x05\x00\x00", 3), StatusCode::kDataLoss, "shorter"},
      {"header length past the file", U64Le(good_header.size() + 20) + good_header + two,
       StatusCode::kDataLoss, "runs past"},
      {"header length absurdly big", U64Le(std::uint64_t{1} << 62) + good_header + two, StatusCode::kDataLoss,
       "exceeds the limit"},
      {"header not an object", MakeFile(R"(["a"])", ""), StatusCode::kDataLoss, "'{'"},
      {"malformed JSON", MakeFile(R"({"a":{"dtype":"F32",)", ""), StatusCode::kDataLoss, "not valid JSON"},
      {"trailing garbage after JSON", MakeFile(good_header + "x", two), StatusCode::kDataLoss, "not valid JSON"},
      {"deep nesting", MakeFile("{\"a\":" + std::string(100, '[') + std::string(100, ']') + "}", ""),
       StatusCode::kDataLoss, "nests deeper"},
      {"duplicate tensor", MakeFile(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                                    R"("a":{"dtype":"F32","shape":[2],"data_offsets":[8,16]}})", four),
       StatusCode::kDataLoss, "repeats the key 'a'"},
      {"offsets out of range", MakeFile(R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}})", two),
       StatusCode::kDataLoss, "tensor 'a': data_offsets [0, 16] run past"},
      {"offsets reversed", MakeFile(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[8,0]}})", two),
       StatusCode::kDataLoss, "tensor 'a'"},
      {"negative offset", MakeFile(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[-8,0]}})", two),
       StatusCode::kDataLoss, "tensor 'a'"},
      {"overlapping tensors", MakeFile(R"({"a":{"dtype":"F32","shape":[3],"data_offsets":[0,12]},)"
                                       R"("b":{"dtype":"F32","shape":[2],"data_offsets":[8,16]}})", four),
       StatusCode::kDataLoss, "'a' and 'b' overlap"},
      {"same bytes twice", MakeFile(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                                    R"("b":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})", two),
       StatusCode::kDataLoss, "overlap"},
      {"hole in the buffer", MakeFile(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[8,16]}})", four),
       StatusCode::kDataLoss, "belong to no tensor"},
      {"trailing bytes", MakeFile(good_header, four), StatusCode::kDataLoss, "trailing bytes"},
      {"shape/size mismatch", MakeFile(R"({"a":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}})", two),
       StatusCode::kDataLoss, "tensor 'a': shape [3] of F32 needs 12 bytes but data_offsets span 8"},
      {"shape overflow", MakeFile(R"({"a":{"dtype":"F32","shape":[4294967296,4294967296],"data_offsets":[0,8]}})",
                                  two),
       StatusCode::kDataLoss, "tensor 'a'"},
      {"negative dimension", MakeFile(R"({"a":{"dtype":"F32","shape":[-2],"data_offsets":[0,8]}})", two),
       StatusCode::kDataLoss, "tensor 'a': shape entry"},
      {"fractional dimension", MakeFile(R"({"a":{"dtype":"F32","shape":[2.0],"data_offsets":[0,8]}})", two),
       StatusCode::kDataLoss, "tensor 'a'"},
      {"missing dtype", MakeFile(R"({"a":{"shape":[2],"data_offsets":[0,8]}})", two), StatusCode::kDataLoss,
       "tensor 'a': missing or non-string \"dtype\""},
      {"missing offsets", MakeFile(R"({"a":{"dtype":"F32","shape":[2]}})", two), StatusCode::kDataLoss,
       "tensor 'a'"},
      {"entry not an object", MakeFile(R"({"a":[1,2]})", ""), StatusCode::kDataLoss, "tensor 'a'"},
      {"unknown dtype", MakeFile(R"({"a":{"dtype":"F33","shape":[2],"data_offsets":[0,8]}})", two),
       StatusCode::kInvalidArgument, "tensor 'a': unknown dtype 'F33'"},
      {"unsupported dtype", MakeFile(R"({"a":{"dtype":"I32","shape":[2],"data_offsets":[0,8]}})", two),
       StatusCode::kInvalidArgument, "tensor 'a': dtype I32 is not supported"},
      {"metadata not strings", MakeFile(R"({"__metadata__":{"k":3}})", ""), StatusCode::kInvalidArgument,
       "'k' is not a string"},
  };
  for (const BadFile& c : cases) {
    Result<SafetensorsFile> f = Parse(c.bytes);
    ASSERT_FALSE(f.ok()) << c.what;
    EXPECT_EQ(f.status().code(), c.code) << c.what << ": " << f.status().ToString();
    EXPECT_THAT(f.status().message(), HasSubstr(c.message_part)) << c.what;
  }
}

TEST(SafetensorsReadTest, RejectsEveryTruncation) {
  const std::string header = R"({"a":{"dtype":"F32","shape":[3],"data_offsets":[0,12]}})";
  const std::string bytes = MakeFile(header, FloatBytes({1, 2, 3}));
  ASSERT_TRUE(Parse(bytes).ok());
  for (std::size_t len = 0; len < bytes.size(); ++len) {
    Result<SafetensorsFile> f = Parse(bytes.substr(0, len));
    ASSERT_FALSE(f.ok()) << "prefix of " << len << " bytes";
    EXPECT_EQ(f.status().code(), StatusCode::kDataLoss) << len << ": " << f.status().ToString();
  }
}

TEST(SafetensorsReadTest, ReadsFilesAndNamesThePath) {
  TempDir dir;
  const std::string bytes =
      MakeFile(R"({"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}})", FloatBytes({2.5f}));
  WriteBytes(dir.File("ok.safetensors"), bytes);
  Result<SafetensorsFile> f = ReadSafetensors(dir.File("ok.safetensors"));
  ASSERT_TRUE(f.ok()) << f.status().ToString();
  EXPECT_EQ(f->tensors.at("a").values, std::vector<float>{2.5f});
  EXPECT_EQ(f->sha256, *Sha256File(dir.File("ok.safetensors")));

  WriteBytes(dir.File("cut.safetensors"), bytes.substr(0, bytes.size() - 1));
  Result<SafetensorsFile> cut = ReadSafetensors(dir.File("cut.safetensors"));
  EXPECT_EQ(cut.status().code(), StatusCode::kDataLoss);
  EXPECT_THAT(cut.status().message(), HasSubstr("cut.safetensors"));
  EXPECT_EQ(ReadSafetensors(dir.File("nope")).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(ReadSafetensors(dir.path().string()).status().code(), StatusCode::kInvalidArgument);
}

// ---- writer -----------------------------------------------------------------------------

std::map<std::string, FloatTensor> SampleTensors() {
  std::map<std::string, FloatTensor> t;
  t["fc1.weight"].shape = {2, 3};
  t["fc1.weight"].values = {1.5f, -0.0f, std::numeric_limits<float>::denorm_min(),
                            std::numeric_limits<float>::max(), -1e-30f, 0.1f};
  t["fc1.bias"].shape = {2};
  t["fc1.bias"].values = {std::nanf(""), -std::numeric_limits<float>::infinity()};
  t["scalar"].shape = {};
  t["scalar"].values = {42.0f};
  t["empty"].shape = {0};
  t["ünïcode"].shape = {1};
  t["ünïcode"].values = {3.0f};
  return t;
}

TEST(SafetensorsWriteTest, RoundTripIsBitExact) {
  TempDir dir;
  const auto tensors = SampleTensors();
  const std::map<std::string, std::string> meta = {{"traceflow.arch", "mlp3"}, {"note", "quote \" and \\"}};
  const std::string path = dir.File("rt.safetensors");
  ASSERT_TRUE(WriteSafetensors(path, tensors, meta).ok());

  Result<SafetensorsFile> f = ReadSafetensors(path);
  ASSERT_TRUE(f.ok()) << f.status().ToString();
  EXPECT_EQ(f->metadata, meta);
  ASSERT_EQ(f->tensors.size(), tensors.size());
  for (const auto& [name, t] : tensors) {
    const FloatTensor& got = f->tensors.at(name);
    EXPECT_EQ(got.shape, t.shape) << name;
    ASSERT_EQ(got.values.size(), t.values.size()) << name;
    for (std::size_t i = 0; i < t.values.size(); ++i) {
      EXPECT_EQ(Bits(got.values[i]), Bits(t.values[i])) << name << "[" << i << "]";
    }
  }
  EXPECT_EQ(f->sha256, *Sha256File(path));

  // The layout other readers rely on: u64 length, a '{'-first header padded to 8 bytes,
  // F32 entries whose offsets tile the buffer in name order.
  const std::string bytes = ReadBytes(path);
  std::uint64_t n = 0;
  std::memcpy(&n, bytes.data(), 8);
  EXPECT_EQ(n % 8, 0u);
  ASSERT_LE(8 + n, bytes.size());
  EXPECT_EQ(bytes[8], '{');
  const auto header = nlohmann::json::parse(bytes.substr(8, n));
  std::uint64_t pos = 0;
  for (const auto& [name, t] : tensors) {
    const auto& e = header.at(name);
    EXPECT_EQ(e.at("dtype"), "F32");
    EXPECT_EQ(e.at("data_offsets").at(0).get<std::uint64_t>(), pos) << name;
    pos += 4 * t.values.size();
    EXPECT_EQ(e.at("data_offsets").at(1).get<std::uint64_t>(), pos) << name;
  }
  EXPECT_EQ(8 + n + pos, bytes.size());
  EXPECT_EQ(header.at("__metadata__").at("note"), "quote \" and \\");
}

TEST(SafetensorsWriteTest, DeterministicAtomicAndCleansUp) {
  TempDir dir;
  const std::string path = dir.File("head.safetensors");
  const auto tensors = SampleTensors();
  ASSERT_TRUE(WriteSafetensors(path, tensors, {}).ok());
  const std::string first = *Sha256File(path);
  Result<std::vector<std::uint8_t>> mem = SerializeSafetensors(tensors, {});
  ASSERT_TRUE(mem.ok());
  EXPECT_EQ(*Sha256Bytes(mem->data(), mem->size()), first);

  ASSERT_TRUE(WriteSafetensors(path, tensors, {}).ok());
  EXPECT_EQ(*Sha256File(path), first);  // same input, same bytes, same fingerprint

  auto changed = tensors;
  changed["scalar"].values[0] = 43.0f;
  ASSERT_TRUE(WriteSafetensors(path, changed, {}).ok());  // replaces the existing file
  EXPECT_NE(*Sha256File(path), first);
  EXPECT_EQ(ReadSafetensors(path)->tensors.at("scalar").values[0], 43.0f);

  std::vector<std::string> names;
  for (const auto& entry : fs::directory_iterator(dir.path())) names.push_back(entry.path().filename());
  EXPECT_EQ(names, std::vector<std::string>{"head.safetensors"});  // no temporary left

  const Status missing_dir = WriteSafetensors(dir.File("no/such/dir/x.safetensors"), tensors, {});
  EXPECT_EQ(missing_dir.code(), StatusCode::kUnavailable) << missing_dir.ToString();
  EXPECT_FALSE(fs::exists(dir.path() / "no"));
}

TEST(SafetensorsWriteTest, RejectsBadInput) {
  TempDir dir;
  const std::string path = dir.File("bad.safetensors");
  std::map<std::string, FloatTensor> t;
  t["a"].shape = {2, 2};
  t["a"].values = {1, 2, 3};
  Status st = WriteSafetensors(path, t, {});
  EXPECT_EQ(st.code(), StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("tensor 'a'"));

  t["a"].shape = {-3};
  EXPECT_EQ(WriteSafetensors(path, t, {}).code(), StatusCode::kInvalidArgument);

  std::map<std::string, FloatTensor> reserved;
  reserved["__metadata__"].shape = {0};
  EXPECT_EQ(WriteSafetensors(path, reserved, {}).code(), StatusCode::kInvalidArgument);

  std::map<std::string, FloatTensor> unnamed;
  unnamed[""].shape = {0};
  EXPECT_EQ(WriteSafetensors(path, unnamed, {}).code(), StatusCode::kInvalidArgument);

  EXPECT_EQ(WriteSafetensors(path, {}, {{"bad", std::string("\xff\xfe", 2)}}).code(),
            StatusCode::kInvalidArgument);
  EXPECT_FALSE(fs::exists(path));
}

}  // namespace
}  // namespace traceflow::bank
