// Retrieval head (SPEC §8). Head files are built by hand here (u64 + JSON + raw floats),
// and every output is compared with an independent double-precision reference:
// plain loops, GELU from std::erf (or the tanh formula), then L2 normalization.
#include "bank/retrieval_head.h"

#include <unistd.h>

#include <bit>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <string>
#include <thread>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>

namespace traceflow::bank {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;

static_assert(std::endian::native == std::endian::little, "the hand-built files assume a little-endian host");

constexpr double kTol = 1e-5;

// ---- hand-built files -------------------------------------------------------------------

struct HandTensor {
  std::string name;
  std::vector<std::int64_t> shape;
  std::vector<float> values;
  bool as_f16 = false;  // store as IEEE half (values must be exactly representable)
};

std::uint16_t ExactHalfBits(float f) {
  // Only for values k / 64 with |k| < 2048 and k != 0: sign, exponent, 10-bit mantissa.
  if (f == 0.0f) return std::signbit(f) ? 0x8000 : 0;
  const std::uint32_t b = std::bit_cast<std::uint32_t>(f);
  const std::uint32_t sign = (b >> 16) & 0x8000u;
  const int exp = static_cast<int>((b >> 23) & 0xffu) - 127 + 15;
  const std::uint32_t mant = (b >> 13) & 0x3ffu;
  EXPECT_EQ(b & 0x1fffu, 0u) << f << " is not exact in F16";
  EXPECT_GT(exp, 0);
  return static_cast<std::uint16_t>(sign | (static_cast<std::uint32_t>(exp) << 10) | mant);
}

std::string HandFile(const std::vector<HandTensor>& tensors, const std::string& metadata_members) {
  std::string header = "{";
  std::string data;
  for (const HandTensor& t : tensors) {
    const std::size_t begin = data.size();
    if (t.as_f16) {
      for (float v : t.values) {
        const std::uint16_t h = ExactHalfBits(v);
        data.append(reinterpret_cast<const char*>(&h), 2);
      }
    } else {
      data.append(reinterpret_cast<const char*>(t.values.data()), t.values.size() * 4);
    }
    std::string shape;
    for (std::size_t i = 0; i < t.shape.size(); ++i) shape += (i ? "," : "") + std::to_string(t.shape[i]);
    header += "\"" + t.name + "\":{\"dtype\":\"" + (t.as_f16 ? "F16" : "F32") + "\",\"shape\":[" + shape +
              "],\"data_offsets\":[" + std::to_string(begin) + "," + std::to_string(data.size()) + "]},";
  }
  header += "\"__metadata__\":{" + metadata_members + "}}";
  std::string out(8, '\0');
  const std::uint64_t n = header.size();
  std::memcpy(out.data(), &n, 8);
  return out + header + data;
}

// Deterministic pseudo-random values in [-scale, scale].
std::vector<float> Fill(std::size_t n, std::uint32_t seed, float scale) {
  std::vector<float> v(n);
  std::uint32_t s = seed * 2654435761u + 12345u;
  for (float& x : v) {
    s = s * 1664525u + 1013904223u;
    x = scale * (static_cast<float>(s >> 8) / static_cast<float>(1u << 24) * 2.0f - 1.0f);
  }
  return v;
}

struct Weights {
  int in = 0, hidden = 0, out = 0;
  std::vector<float> w1, b1, w2, b2, w3, b3;
};

Weights MakeWeights(int in, int hidden, int out, std::uint32_t seed) {
  Weights w;
  w.in = in;
  w.hidden = hidden;
  w.out = out;
  const auto n = [](int a, int b) { return static_cast<std::size_t>(a) * static_cast<std::size_t>(b); };
  w.w1 = Fill(n(hidden, in), seed + 1, 1.2f);
  w.b1 = Fill(n(hidden, 1), seed + 2, 0.5f);
  w.w2 = Fill(n(hidden, hidden), seed + 3, 1.0f);
  w.b2 = Fill(n(hidden, 1), seed + 4, 0.5f);
  w.w3 = Fill(n(out, hidden), seed + 5, 1.0f);
  w.b3 = Fill(n(out, 1), seed + 6, 0.3f);
  return w;
}

std::vector<HandTensor> Tensors(const Weights& w, bool as_f16 = false) {
  return {{"fc1.weight", {w.hidden, w.in}, w.w1, as_f16}, {"fc1.bias", {w.hidden}, w.b1, as_f16},
          {"fc2.weight", {w.hidden, w.hidden}, w.w2, as_f16}, {"fc2.bias", {w.hidden}, w.b2, as_f16},
          {"fc3.weight", {w.out, w.hidden}, w.w3, as_f16},    {"fc3.bias", {w.out}, w.b3, as_f16}};
}

Result<RetrievalHead> LoadBytes(const std::string& bytes) {
  Result<SafetensorsFile> f = ParseSafetensors(bytes.data(), bytes.size());
  if (!f.ok()) return f.status();
  return RetrievalHead::FromFile(*f);
}

// ---- independent reference ----------------------------------------------------------------

double GeluRef(double x, bool tanh_variant) {
  if (tanh_variant) {
    const double pi = std::acos(-1.0);
    return 0.5 * x * (1.0 + std::tanh(std::sqrt(2.0 / pi) * (x + 0.044715 * x * x * x)));
  }
  return 0.5 * x * (1.0 + std::erf(x / std::sqrt(2.0)));
}

std::vector<double> Layer(const std::vector<float>& w, const std::vector<float>& b, const std::vector<double>& x,
                          int rows) {
  const std::size_t cols = x.size();
  std::vector<double> y(static_cast<std::size_t>(rows));
  for (std::size_t r = 0; r < y.size(); ++r) {
    double acc = b[r];
    for (std::size_t c = 0; c < cols; ++c) acc += static_cast<double>(w[r * cols + c]) * x[c];
    y[r] = acc;
  }
  return y;
}

std::vector<double> Reference(const Weights& w, const std::vector<float>& input, bool tanh_variant = false) {
  std::vector<double> x(input.begin(), input.end());
  std::vector<double> h = Layer(w.w1, w.b1, x, w.hidden);
  for (double& v : h) v = GeluRef(v, tanh_variant);
  std::vector<double> h2 = Layer(w.w2, w.b2, h, w.hidden);
  for (double& v : h2) v = GeluRef(v, tanh_variant);
  std::vector<double> y = Layer(w.w3, w.b3, h2, w.out);
  double norm = 0;
  for (double v : y) norm += v * v;
  norm = std::sqrt(norm);
  for (double& v : y) v /= norm;
  return y;
}

void ExpectNear(const std::vector<float>& got, const std::vector<double>& want, double tol, const std::string& what) {
  ASSERT_EQ(got.size(), want.size()) << what;
  for (std::size_t i = 0; i < got.size(); ++i) EXPECT_NEAR(got[i], want[i], tol) << what << " [" << i << "]";
}

std::vector<float> ApplyOk(const RetrievalHead& head, const std::vector<float>& input) {
  std::vector<float> out(static_cast<std::size_t>(head.output_dim()));
  const Status st = head.Apply(input.data(), out.data());
  EXPECT_TRUE(st.ok()) << st.ToString();
  return out;
}

const std::string kMetaS = R"("traceflow.arch":"mlp3","traceflow.input":"S")";
const std::string kMetaT =
    R"("traceflow.arch":"mlp3","traceflow.input":"T","traceflow.frame_offsets":"[-20,-10,0]","traceflow.state_dim":"3")";

// ---- forward pass ---------------------------------------------------------------------------

TEST(RetrievalHeadTest, SInputMatchesReference) {
  const Weights w = MakeWeights(6, 5, 4, 1);
  Result<RetrievalHead> head = LoadBytes(HandFile(Tensors(w), kMetaS + R"(,"format":"pt")"));
  ASSERT_TRUE(head.ok()) << head.status().ToString();
  EXPECT_EQ(head->input_dim(), 6);
  EXPECT_EQ(head->output_dim(), 4);
  EXPECT_EQ(head->arch().hidden_dim, 5);
  EXPECT_EQ(head->arch().state_dim, 6);
  EXPECT_EQ(head->arch().input, HeadInputKind::kS);
  EXPECT_EQ(head->arch().gelu, GeluVariant::kErf);
  for (std::uint32_t seed = 10; seed < 20; ++seed) {
    const std::vector<float> x = Fill(6, seed, 2.5f);
    const std::vector<float> z = ApplyOk(*head, x);
    ExpectNear(z, Reference(w, x), kTol, "seed " + std::to_string(seed));
    double norm = 0;
    for (float v : z) norm += static_cast<double>(v) * v;
    EXPECT_NEAR(norm, 1.0, 1e-6);
  }
}

TEST(RetrievalHeadTest, TanhVariantIsHonored) {
  const Weights w = MakeWeights(6, 5, 4, 2);
  Result<RetrievalHead> erf_head = LoadBytes(HandFile(Tensors(w), kMetaS + R"(,"traceflow.gelu":"erf")"));
  Result<RetrievalHead> tanh_head = LoadBytes(HandFile(Tensors(w), kMetaS + R"(,"traceflow.gelu":"tanh")"));
  ASSERT_TRUE(erf_head.ok() && tanh_head.ok());
  EXPECT_EQ(tanh_head->arch().gelu, GeluVariant::kTanh);
  double max_gap = 0;  // how far apart the variants are: the test must be able to tell
  for (std::uint32_t seed = 30; seed < 40; ++seed) {
    const std::vector<float> x = Fill(6, seed, 3.0f);
    const std::vector<double> ref_erf = Reference(w, x, false);
    const std::vector<double> ref_tanh = Reference(w, x, true);
    ExpectNear(ApplyOk(*erf_head, x), ref_erf, kTol, "erf");
    ExpectNear(ApplyOk(*tanh_head, x), ref_tanh, kTol, "tanh");
    for (std::size_t i = 0; i < ref_erf.size(); ++i) max_gap = std::max(max_gap, std::fabs(ref_erf[i] - ref_tanh[i]));
  }
  EXPECT_GT(max_gap, 5 * kTol);
}

TEST(RetrievalHeadTest, F16WeightsConvertExactly) {
  Weights w = MakeWeights(4, 3, 2, 3);
  for (auto* v : {&w.w1, &w.b1, &w.w2, &w.b2, &w.w3, &w.b3}) {
    for (float& x : *v) x = std::round(x * 64.0f) / 64.0f;  // exact in F16
    for (float& x : *v) if (x == 0.0f) x = 1.0f / 64.0f;
  }
  Result<RetrievalHead> f32 = LoadBytes(HandFile(Tensors(w, false), kMetaS));
  Result<RetrievalHead> f16 = LoadBytes(HandFile(Tensors(w, true), kMetaS));
  ASSERT_TRUE(f32.ok() && f16.ok()) << f16.status().ToString();
  const std::vector<float> x = {0.5f, -1.0f, 2.0f, 0.25f};
  const std::vector<float> a = ApplyOk(*f32, x);
  EXPECT_EQ(ApplyOk(*f16, x), a);
  ExpectNear(a, Reference(w, x), kTol, "f16");
  EXPECT_NE(f32->fingerprint(), f16->fingerprint());
}

TEST(RetrievalHeadTest, BatchMatchesSingleAndReference) {
  const Weights w = MakeWeights(7, 9, 5, 4);
  Result<RetrievalHead> head = LoadBytes(HandFile(Tensors(w), kMetaS));
  ASSERT_TRUE(head.ok());
  const std::size_t n = 300;  // more than one internal block of rows
  const std::vector<float> inputs = Fill(n * 7, 99, 2.0f);
  std::vector<float> out(n * 5, std::nanf(""));
  ASSERT_TRUE(head->ApplyBatch(inputs.data(), n, out.data()).ok());
  for (std::size_t r = 0; r < n; r += 7) {
    const std::vector<float> x(inputs.begin() + static_cast<std::ptrdiff_t>(r * 7),
                               inputs.begin() + static_cast<std::ptrdiff_t>(r * 7 + 7));
    const std::vector<float> row(out.begin() + static_cast<std::ptrdiff_t>(r * 5),
                                 out.begin() + static_cast<std::ptrdiff_t>(r * 5 + 5));
    ExpectNear(row, Reference(w, x), kTol, "row " + std::to_string(r));
    const std::vector<float> single = ApplyOk(*head, x);
    for (std::size_t i = 0; i < 5; ++i) EXPECT_NEAR(row[i], single[i], 1e-6);
  }
  for (float v : out) ASSERT_TRUE(std::isfinite(v));
  EXPECT_TRUE(head->ApplyBatch(nullptr, 0, nullptr).ok());
}

TEST(RetrievalHeadTest, RejectsNonFiniteInputAndUnnormalizableOutput) {
  const Weights w = MakeWeights(6, 5, 4, 5);
  Result<RetrievalHead> head = LoadBytes(HandFile(Tensors(w), kMetaS));
  ASSERT_TRUE(head.ok());
  std::vector<float> x = Fill(6, 1, 1.0f), out(4);
  x[3] = std::nanf("");
  Status st = head->Apply(x.data(), out.data());
  EXPECT_EQ(st.code(), StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("index 3"));
  x[3] = -std::numeric_limits<float>::infinity();
  EXPECT_EQ(head->Apply(x.data(), out.data()).code(), StatusCode::kInvalidArgument);

  std::vector<float> batch = Fill(4 * 6, 2, 1.0f), bout(4 * 4);
  batch[2 * 6 + 1] = std::numeric_limits<float>::infinity();
  st = head->ApplyBatch(batch.data(), 4, bout.data());
  EXPECT_EQ(st.code(), StatusCode::kInvalidArgument);
  EXPECT_THAT(st.message(), HasSubstr("row 2"));

  // Finite but huge input: the float32 forward pass overflows; refused, never NaN.
  const std::vector<float> huge(6, std::numeric_limits<float>::max());
  st = head->Apply(huge.data(), out.data());
  EXPECT_EQ(st.code(), StatusCode::kInvalidArgument) << st.ToString();
  EXPECT_THAT(st.message(), HasSubstr("overflowed"));

  // fc3 = 0 and its bias = 0: every output is the zero vector.
  Weights zero = w;
  std::fill(zero.w3.begin(), zero.w3.end(), 0.0f);
  std::fill(zero.b3.begin(), zero.b3.end(), 0.0f);
  Result<RetrievalHead> zhead = LoadBytes(HandFile(Tensors(zero), kMetaS));
  ASSERT_TRUE(zhead.ok());
  const std::vector<float> ok_in = Fill(6, 3, 1.0f);
  st = zhead->Apply(ok_in.data(), out.data());
  EXPECT_EQ(st.code(), StatusCode::kFailedPrecondition);
  EXPECT_THAT(st.message(), HasSubstr("cannot normalize"));
  std::vector<float> zb(3 * 4);
  st = zhead->ApplyBatch(Fill(3 * 6, 4, 1.0f).data(), 3, zb.data());
  EXPECT_EQ(st.code(), StatusCode::kFailedPrecondition);
  EXPECT_THAT(st.message(), HasSubstr("row 0"));
}

TEST(RetrievalHeadTest, ConcurrentApplyIsDeterministic) {
  const Weights w = MakeWeights(16, 32, 8, 6);
  Result<RetrievalHead> head = LoadBytes(HandFile(Tensors(w), kMetaS));
  ASSERT_TRUE(head.ok());
  const std::vector<float> inputs = Fill(50 * 16, 7, 1.5f);
  std::vector<float> expected(50 * 8);
  for (std::size_t r = 0; r < 50; ++r) ASSERT_TRUE(head->Apply(&inputs[r * 16], &expected[r * 8]).ok());
  std::vector<std::vector<float>> results(4, std::vector<float>(50 * 8));
  std::vector<std::thread> threads;
  for (std::size_t t = 0; t < 4; ++t) {
    threads.emplace_back([&, t] {
      for (int rep = 0; rep < 20; ++rep) {
        for (std::size_t r = 0; r < 50; ++r) {
          if (!head->Apply(&inputs[r * 16], &results[t][r * 8]).ok()) return;
        }
      }
    });
  }
  for (auto& th : threads) th.join();
  for (const auto& res : results) EXPECT_EQ(res, expected);
}

// ---- T input ------------------------------------------------------------------------------

std::vector<float> State(int frame) {
  return {std::sin(0.3f * static_cast<float>(frame)) + 0.05f * static_cast<float>(frame),
          std::cos(0.7f * static_cast<float>(frame)) - 0.5f, 0.1f * static_cast<float>(frame % 7) - 0.3f};
}

// The T input at `frame`, built independently: states at frame-20, frame-10, frame, with
// frames before the episode's start replaced by frame 0.
std::vector<float> ExpectedTInput(int frame) {
  std::vector<float> x;
  for (int offset : {-20, -10, 0}) {
    const std::vector<float> s = State(frame + offset < 0 ? 0 : frame + offset);
    x.insert(x.end(), s.begin(), s.end());
  }
  return x;
}

TEST(RetrievalHeadTest, TInputHistoryAtEpisodeStartAndLater) {
  const Weights w = MakeWeights(9, 6, 4, 8);
  Result<RetrievalHead> head = LoadBytes(HandFile(Tensors(w), kMetaT));
  ASSERT_TRUE(head.ok()) << head.status().ToString();
  EXPECT_EQ(head->arch().input, HeadInputKind::kT);
  EXPECT_EQ(head->arch().frame_offsets, (std::vector<int>{-20, -10, 0}));
  EXPECT_EQ(head->arch().state_dim, 3);
  Result<HeadInputHistory> hist = HeadInputHistory::ForHead(head->arch());
  ASSERT_TRUE(hist.ok());
  EXPECT_EQ(hist->input_dim(), 9u);
  EXPECT_EQ(hist->capacity_states(), 21u);  // bounded: last 21 states only

  std::vector<float> built(9);
  EXPECT_EQ(hist->BuildInput(built.data()).code(), StatusCode::kFailedPrecondition);

  for (int frame = 0; frame <= 45; ++frame) {
    ASSERT_TRUE(hist->Push(State(frame).data()).ok());
    ASSERT_EQ(hist->frames(), frame + 1);
    ASSERT_TRUE(hist->BuildInput(built.data()).ok());
    const std::vector<float> want = ExpectedTInput(frame);
    ASSERT_EQ(built, want) << "frame " << frame;
    ExpectNear(ApplyOk(*head, built), Reference(w, want), kTol, "frame " + std::to_string(frame));
  }
  // Spot checks of the rule itself, stated by hand.
  ASSERT_TRUE(hist->BuildInput(built.data()).ok());  // frame 45: 25, 35, 45
  EXPECT_EQ(std::vector<float>(built.begin(), built.begin() + 3), State(25));
  EXPECT_EQ(std::vector<float>(built.begin() + 3, built.begin() + 6), State(35));
  EXPECT_EQ(ExpectedTInput(0), (std::vector<float>{State(0)[0], State(0)[1], State(0)[2], State(0)[0], State(0)[1],
                                                   State(0)[2], State(0)[0], State(0)[1], State(0)[2]}));

  // A rejected state changes nothing.
  std::vector<float> bad = State(99);
  bad[1] = std::nanf("");
  EXPECT_EQ(hist->Push(bad.data()).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(hist->frames(), 46);

  // A new episode repeats ITS first frame, not the old episode's.
  hist->Reset();
  EXPECT_EQ(hist->BuildInput(built.data()).code(), StatusCode::kFailedPrecondition);
  ASSERT_TRUE(hist->Push(State(100).data()).ok());
  ASSERT_TRUE(hist->Push(State(101).data()).ok());
  ASSERT_TRUE(hist->BuildInput(built.data()).ok());
  const std::vector<float> s100 = State(100), s101 = State(101);
  std::vector<float> want = s100;
  want.insert(want.end(), s100.begin(), s100.end());
  want.insert(want.end(), s101.begin(), s101.end());
  EXPECT_EQ(built, want);
}

TEST(RetrievalHeadTest, HistoryValidatesItsConfiguration) {
  EXPECT_EQ(HeadInputHistory::Create(0, {0}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(HeadInputHistory::Create(3, {}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(HeadInputHistory::Create(3, {-10, 5}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(HeadInputHistory::Create(3, {0, -10}).status().code(), StatusCode::kInvalidArgument);
  Result<HeadInputHistory> s = HeadInputHistory::Create(2, {0});
  ASSERT_TRUE(s.ok());
  EXPECT_EQ(s->capacity_states(), 1u);
  const float a[2] = {1, 2}, b[2] = {3, 4};
  float out[2];
  ASSERT_TRUE(s->Push(a).ok());
  ASSERT_TRUE(s->Push(b).ok());
  ASSERT_TRUE(s->BuildInput(out).ok());
  EXPECT_EQ(out[0], 3);
  EXPECT_EQ(out[1], 4);
}

TEST(RetrievalHeadTest, WriterMadeHeadWithCustomOffsets) {
  // The demo's path: HeadMetadata + WriteSafetensors, then Load.
  const Weights w = MakeWeights(8, 6, 3, 9);
  HeadArch arch;
  arch.input = HeadInputKind::kT;
  arch.frame_offsets = {-5, 0};
  arch.gelu = GeluVariant::kTanh;
  arch.state_dim = 4;
  std::map<std::string, FloatTensor> tensors;
  for (const HandTensor& t : Tensors(w)) tensors[t.name] = FloatTensor{t.shape, t.values, SafetensorsDtype::kF32};
  const fs::path path = fs::temp_directory_path() / ("tf_head_" + std::to_string(::getpid()) + ".safetensors");
  ASSERT_TRUE(WriteSafetensors(path.string(), tensors, HeadMetadata(arch)).ok());
  Result<RetrievalHead> head = RetrievalHead::Load(path.string());
  ASSERT_TRUE(head.ok()) << head.status().ToString();
  EXPECT_EQ(head->fingerprint(), *Sha256File(path.string()));
  fs::remove(path);
  EXPECT_EQ(head->arch().frame_offsets, (std::vector<int>{-5, 0}));
  EXPECT_EQ(head->arch().gelu, GeluVariant::kTanh);
  EXPECT_EQ(head->arch().state_dim, 4);

  Result<HeadInputHistory> hist = HeadInputHistory::ForHead(head->arch());
  ASSERT_TRUE(hist.ok());
  EXPECT_EQ(hist->capacity_states(), 6u);
  std::vector<std::vector<float>> states;
  std::vector<float> built(8);
  for (int f = 0; f < 12; ++f) {
    states.push_back(Fill(4, 200 + static_cast<std::uint32_t>(f), 1.0f));
    ASSERT_TRUE(hist->Push(states.back().data()).ok());
  }
  ASSERT_TRUE(hist->BuildInput(built.data()).ok());
  std::vector<float> want = states[6];
  want.insert(want.end(), states[11].begin(), states[11].end());
  EXPECT_EQ(built, want);
  ExpectNear(ApplyOk(*head, built), Reference(w, want, /*tanh_variant=*/true), kTol, "custom T");
}

TEST(RetrievalHeadTest, HeadMetadataWritesTheDefaults) {
  HeadArch t;
  t.input = HeadInputKind::kT;
  t.state_dim = 3;
  const std::map<std::string, std::string> m = HeadMetadata(t);
  EXPECT_EQ(m, (std::map<std::string, std::string>{{"traceflow.arch", "mlp3"},
                                                    {"traceflow.input", "T"},
                                                    {"traceflow.gelu", "erf"},
                                                    {"traceflow.state_dim", "3"},
                                                    {"traceflow.frame_offsets", "[-20,-10,0]"}}));
  const std::map<std::string, std::string> ms = HeadMetadata(HeadArch{});
  EXPECT_EQ(ms, (std::map<std::string, std::string>{
                    {"traceflow.arch", "mlp3"}, {"traceflow.input", "S"}, {"traceflow.gelu", "erf"}}));

  std::string members;
  for (const auto& [k, v] : m) members += (members.empty() ? "" : ",") + ("\"" + k + "\":\"" + v + "\"");
  Result<RetrievalHead> head = LoadBytes(HandFile(Tensors(MakeWeights(9, 4, 2, 15)), members));
  ASSERT_TRUE(head.ok()) << head.status().ToString();
  EXPECT_EQ(head->arch().frame_offsets, (std::vector<int>{-20, -10, 0}));
  Result<HeadInputHistory> hist = HeadInputHistory::ForHead(t);  // empty offsets: the default
  ASSERT_TRUE(hist.ok());
  EXPECT_EQ(hist->frame_offsets(), (std::vector<int>{-20, -10, 0}));
}

// ---- loading ------------------------------------------------------------------------------

TEST(RetrievalHeadTest, FingerprintIsSha256OfTheFileBytes) {
  const Weights w = MakeWeights(6, 5, 4, 10);
  std::string bytes = HandFile(Tensors(w), kMetaS);
  const fs::path path = fs::temp_directory_path() / ("tf_head_fp_" + std::to_string(::getpid()) + ".safetensors");
  {
    std::ofstream f(path, std::ios::binary);
    f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  }
  Result<RetrievalHead> head = RetrievalHead::Load(path.string());
  ASSERT_TRUE(head.ok()) << head.status().ToString();
  EXPECT_EQ(head->fingerprint(), *Sha256Bytes(bytes.data(), bytes.size()));
  EXPECT_EQ(head->fingerprint(), *Sha256File(path.string()));
  EXPECT_TRUE(IsValidFingerprint(head->fingerprint()));

  // Flip the lowest mantissa bit of the last weight: still a valid head, another fingerprint.
  bytes[bytes.size() - 4] = static_cast<char>(bytes[bytes.size() - 4] ^ 0x01);
  Result<RetrievalHead> changed = LoadBytes(bytes);
  ASSERT_TRUE(changed.ok()) << changed.status().ToString();
  EXPECT_NE(changed->fingerprint(), head->fingerprint());
  EXPECT_EQ(changed->fingerprint(), *Sha256Bytes(bytes.data(), bytes.size()));
  fs::remove(path);

  EXPECT_EQ(RetrievalHead::Load(path.string()).status().code(), StatusCode::kNotFound);
}

struct BadHead {
  const char* what;
  std::string bytes;
  const char* message_part;
};

TEST(RetrievalHeadTest, RejectsInconsistentOrPoisonedHeads) {
  const Weights s = MakeWeights(6, 5, 4, 11);  // S head: in 6
  const Weights t = MakeWeights(9, 5, 4, 12);  // T head: in 9 = 3 x 3
  const Weights u = MakeWeights(7, 5, 4, 14);  // in 7: no whole number of states for T
  const auto without = [](std::vector<HandTensor> v, const std::string& name) {
    std::erase_if(v, [&](const HandTensor& x) { return x.name == name; });
    return v;
  };
  const auto with_shape = [](std::vector<HandTensor> v, const std::string& name, std::vector<std::int64_t> shape,
                             std::size_t count) {
    for (HandTensor& x : v) {
      if (x.name == name) {
        x.shape = std::move(shape);
        x.values = Fill(count, 5, 0.5f);
      }
    }
    return v;
  };
  const auto poisoned = [](std::vector<HandTensor> v, const std::string& name, float value) {
    for (HandTensor& x : v) {
      if (x.name == name) x.values[1] = value;
    }
    return v;
  };
  std::vector<HandTensor> extra = Tensors(s);
  extra.push_back({"fc4.weight", {1}, {1.0f}});
  const std::string base = R"("traceflow.arch":"mlp3")";
  const std::vector<BadHead> cases = {
      {"missing tensor", HandFile(without(Tensors(s), "fc2.bias"), kMetaS), "lacks tensor 'fc2.bias'"},
      {"missing fc1.weight", HandFile(without(Tensors(s), "fc1.weight"), kMetaS), "'fc1.weight'"},
      {"extra tensor", HandFile(extra, kMetaS), "unexpected tensor 'fc4.weight'"},
      {"fc2 not square", HandFile(with_shape(Tensors(s), "fc2.weight", {5, 4}, 20), kMetaS),
       "tensor 'fc2.weight' has shape [5, 4], expected [5, 5]"},
      {"fc1 bias wrong", HandFile(with_shape(Tensors(s), "fc1.bias", {4}, 4), kMetaS), "tensor 'fc1.bias'"},
      {"fc3 hidden wrong", HandFile(with_shape(Tensors(s), "fc3.weight", {4, 6}, 24), kMetaS), "'fc3.weight'"},
      {"fc3 bias wrong", HandFile(with_shape(Tensors(s), "fc3.bias", {3}, 3), kMetaS), "'fc3.bias'"},
      {"fc1 rank 1", HandFile(with_shape(Tensors(s), "fc1.weight", {30}, 30), kMetaS), "'fc1.weight'"},
      {"no arch", HandFile(Tensors(s), R"("traceflow.input":"S")"), "lacks traceflow.arch"},
      {"wrong arch", HandFile(Tensors(s), R"("traceflow.arch":"mlp4","traceflow.input":"S")"), "mlp4"},
      {"no input", HandFile(Tensors(s), base), "lacks traceflow.input"},
      {"bad input", HandFile(Tensors(s), base + R"(,"traceflow.input":"X")"), "'X'"},
      {"bad gelu", HandFile(Tensors(s), kMetaS + R"(,"traceflow.gelu":"relu")"), "'relu'"},
      {"unknown traceflow key", HandFile(Tensors(s), kMetaS + R"(,"traceflow.norm":"l1")"), "'traceflow.norm'"},
      {"S state_dim disagrees", HandFile(Tensors(s), kMetaS + R"(,"traceflow.state_dim":"5")"),
       "traceflow.state_dim = 5 disagrees with fc1.weight"},
      {"bad state_dim", HandFile(Tensors(s), kMetaS + R"(,"traceflow.state_dim":"6x")"), "'6x'"},
      {"offsets with S", HandFile(Tensors(s), kMetaS + R"(,"traceflow.frame_offsets":"[0]")"), "S input"},
      {"T state_dim disagrees",
       HandFile(Tensors(t), base + R"(,"traceflow.input":"T","traceflow.state_dim":"4")"),
       "traceflow.state_dim = 4 disagrees"},
      {"T in not a multiple", HandFile(Tensors(u), base + R"(,"traceflow.input":"T")"), "not a multiple of the 3"},
      {"positive offset", HandFile(Tensors(t), base + R"(,"traceflow.input":"T","traceflow.frame_offsets":"[-10,0,10]")"),
       "[-10,0,10]"},
      {"offsets not increasing",
       HandFile(Tensors(t), base + R"(,"traceflow.input":"T","traceflow.frame_offsets":"[0,-10,-20]")"),
       "not strictly increasing"},
      {"offsets not JSON", HandFile(Tensors(t), base + R"(,"traceflow.input":"T","traceflow.frame_offsets":"-20,-10")"),
       "frame_offsets"},
      {"huge offset", HandFile(Tensors(t), base + R"(,"traceflow.input":"T","traceflow.frame_offsets":"[-1,18446744073709551615,0]")"),
       "frame_offsets"},
      {"NaN weight", HandFile(poisoned(Tensors(s), "fc2.weight", std::nanf("")), kMetaS),
       "tensor 'fc2.weight' holds a non-finite value"},
      {"Inf bias", HandFile(poisoned(Tensors(s), "fc3.bias", std::numeric_limits<float>::infinity()), kMetaS),
       "tensor 'fc3.bias' holds a non-finite value"},
  };
  for (const BadHead& c : cases) {
    Result<RetrievalHead> h = LoadBytes(c.bytes);
    ASSERT_FALSE(h.ok()) << c.what;
    EXPECT_EQ(h.status().code(), StatusCode::kInvalidArgument) << c.what << ": " << h.status().ToString();
    EXPECT_THAT(h.status().message(), HasSubstr(c.message_part)) << c.what;
  }
  // The good versions of the same files load: the failures above come from the one change.
  EXPECT_TRUE(LoadBytes(HandFile(Tensors(s), kMetaS)).ok());
  EXPECT_TRUE(LoadBytes(HandFile(Tensors(t), base + R"(,"traceflow.input":"T")")).ok());
}

// ---- fingerprint checks -----------------------------------------------------------------------

TEST(RetrievalHeadTest, CheckFingerprintAcceptsOnlyTheSameHead) {
  const std::string a(64, 'a');
  const std::string b = std::string(63, 'a') + "b";
  EXPECT_TRUE(CheckFingerprint(a, a).ok());
  EXPECT_TRUE(CheckFingerprint("", "").ok());

  Status st = CheckFingerprint(a, b);
  EXPECT_EQ(st.code(), StatusCode::kFailedPrecondition);
  EXPECT_THAT(st.message(), HasSubstr(a));
  EXPECT_THAT(st.message(), HasSubstr(b));
  EXPECT_EQ(CheckFingerprint("", a).code(), StatusCode::kFailedPrecondition);
  EXPECT_EQ(CheckFingerprint(a, "").code(), StatusCode::kFailedPrecondition);

  EXPECT_EQ(CheckFingerprint(a, std::string(64, 'A')).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(CheckFingerprint(a, "abc").code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(CheckFingerprint("xyz", a).code(), StatusCode::kFailedPrecondition);
  EXPECT_FALSE(IsValidFingerprint(std::string(64, 'g')));
  EXPECT_FALSE(IsValidFingerprint(std::string(65, 'a')));
}

TEST(RetrievalHeadTest, RawInputsNeedTheBanksOwnHead) {
  const Weights w = MakeWeights(6, 5, 4, 13);
  Result<RetrievalHead> head = LoadBytes(HandFile(Tensors(w), kMetaS));
  ASSERT_TRUE(head.ok());
  EXPECT_TRUE(CheckRawInputHead(head->fingerprint(), &*head).ok());
  const Status none = CheckRawInputHead("", &*head);
  EXPECT_EQ(none.code(), StatusCode::kFailedPrecondition);
  EXPECT_THAT(none.message(), HasSubstr("tokens only"));
  EXPECT_EQ(CheckRawInputHead(head->fingerprint(), nullptr).code(), StatusCode::kFailedPrecondition);
  const Status other = CheckRawInputHead(std::string(64, 'c'), &*head);
  EXPECT_EQ(other.code(), StatusCode::kFailedPrecondition);
  EXPECT_THAT(other.message(), HasSubstr(head->fingerprint()));
}

}  // namespace
}  // namespace traceflow::bank
