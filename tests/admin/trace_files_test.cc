// Trace-file readers and writer (client/admin/trace_files.h). HDF5 fixtures are written
// here with the HDF5 C API, numpy fixtures by /usr/bin/python3 (tests/admin/
// write_fixture.py), and the docs' h5py example (docs/trace-files.md) is run verbatim, so
// the readers are checked against files other writers made, not only against our own.
#include "client/admin/trace_files.h"

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iterator>
#include <limits>
#include <sstream>
#include <string>
#include <vector>

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <hdf5.h>
#include <nlohmann/json.hpp>
#include <unistd.h>

#include "tests/support/temp_dir.h"

namespace traceflow::admin {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;
using json = nlohmann::json;

constexpr const char* kPython = "/usr/bin/python3";

// ---- temp dirs, files ------------------------------------------------------------------

using ::traceflow::testing::TempDir;

std::string ReadAll(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

void WriteAll(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

json Meta(const bank::TraceData& t) { return json::parse(t.metadata_json); }

// HDF5 files, groups, datasets, types and attributes open in this process: every hid_t
// the library under test opens must be closed again, on error paths too.
ssize_t OpenHdf5Objects() { return H5Fget_obj_count(H5F_OBJ_ALL, H5F_OBJ_ALL); }

// ---- HDF5 fixture writer (the C API, as robomimic / LIBERO files are made) -------------

// Closes an hid_t at scope exit.
struct Hid {
  hid_t id;
  herr_t (*close)(hid_t);
  ~Hid() {
    if (id >= 0) close(id);
  }
};

hid_t Lcpl() {
  static const hid_t lcpl = [] {
    const hid_t p = H5Pcreate(H5P_LINK_CREATE);
    H5Pset_create_intermediate_group(p, 1);
    return p;
  }();
  return lcpl;
}

void WriteDataset(hid_t loc, const std::string& name, hid_t file_type, hid_t mem_type,
                  const std::vector<hsize_t>& dims, const void* data) {
  Hid space{H5Screate_simple(static_cast<int>(dims.size()), dims.data(), nullptr), H5Sclose};
  Hid ds{H5Dcreate2(loc, name.c_str(), file_type, space.id, Lcpl(), H5P_DEFAULT, H5P_DEFAULT), H5Dclose};
  ASSERT_GE(ds.id, 0) << name;
  static const double kNoData = 0;  // HDF5 wants a buffer even for zero elements
  ASSERT_GE(H5Dwrite(ds.id, mem_type, H5S_ALL, H5S_ALL, H5P_DEFAULT, data != nullptr ? data : &kNoData), 0)
      << name;
}
void WriteF64(hid_t loc, const std::string& name, const std::vector<hsize_t>& dims,
              const std::vector<double>& v) {
  WriteDataset(loc, name, H5T_IEEE_F64LE, H5T_NATIVE_DOUBLE, dims, v.data());
}
void WriteF32(hid_t loc, const std::string& name, const std::vector<hsize_t>& dims,
              const std::vector<float>& v) {
  WriteDataset(loc, name, H5T_IEEE_F32LE, H5T_NATIVE_FLOAT, dims, v.data());
}
void WriteI32(hid_t loc, const std::string& name, const std::vector<hsize_t>& dims,
              const std::vector<int>& v) {
  WriteDataset(loc, name, H5T_STD_I32LE, H5T_NATIVE_INT, dims, v.data());
}

void StrAttr(hid_t obj, const char* name, const std::string& value) {
  Hid type{H5Tcopy(H5T_C_S1), H5Tclose};
  H5Tset_size(type.id, H5T_VARIABLE);
  H5Tset_cset(type.id, H5T_CSET_UTF8);
  Hid space{H5Screate(H5S_SCALAR), H5Sclose};
  Hid attr{H5Acreate2(obj, name, type.id, space.id, H5P_DEFAULT, H5P_DEFAULT), H5Aclose};
  const char* p = value.c_str();
  ASSERT_GE(H5Awrite(attr.id, type.id, &p), 0) << name;
}

// A fixed-length string attribute (np.bytes_ / older writers).
void FixedStrAttr(hid_t obj, const char* name, const std::string& value) {
  Hid type{H5Tcopy(H5T_C_S1), H5Tclose};
  H5Tset_size(type.id, value.size() + 4);
  H5Tset_strpad(type.id, H5T_STR_NULLPAD);
  Hid space{H5Screate(H5S_SCALAR), H5Sclose};
  Hid attr{H5Acreate2(obj, name, type.id, space.id, H5P_DEFAULT, H5P_DEFAULT), H5Aclose};
  std::string buf = value + std::string(4, '\0');
  ASSERT_GE(H5Awrite(attr.id, type.id, buf.data()), 0) << name;
}

void IntAttr(hid_t obj, const char* name, long long v) {
  Hid space{H5Screate(H5S_SCALAR), H5Sclose};
  Hid attr{H5Acreate2(obj, name, H5T_STD_I64LE, space.id, H5P_DEFAULT, H5P_DEFAULT), H5Aclose};
  ASSERT_GE(H5Awrite(attr.id, H5T_NATIVE_LLONG, &v), 0) << name;
}

// A bool attribute as h5py writes numpy bools: an enum over int8 {FALSE = 0, TRUE = 1}.
void BoolAttr(hid_t obj, const char* name, bool value) {
  Hid type{H5Tenum_create(H5T_NATIVE_INT8), H5Tclose};
  std::int8_t f = 0, t = 1;
  H5Tenum_insert(type.id, "FALSE", &f);
  H5Tenum_insert(type.id, "TRUE", &t);
  Hid space{H5Screate(H5S_SCALAR), H5Sclose};
  Hid attr{H5Acreate2(obj, name, type.id, space.id, H5P_DEFAULT, H5P_DEFAULT), H5Aclose};
  const std::int8_t v = value ? 1 : 0;
  ASSERT_GE(H5Awrite(attr.id, type.id, &v), 0) << name;
}

// Creates `path` with group "data" and lets `fill(data)` write the rest.
void MakeHdf5(const std::string& path, const std::function<void(hid_t data)>& fill) {
  Hid file{H5Fcreate(path.c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, H5P_DEFAULT), H5Fclose};
  ASSERT_GE(file.id, 0) << path;
  Hid data{H5Gcreate2(file.id, "data", Lcpl(), H5P_DEFAULT, H5P_DEFAULT), H5Gclose};
  fill(data.id);
}

hid_t NewGroup(hid_t loc, const std::string& name) {
  return H5Gcreate2(loc, name.c_str(), Lcpl(), H5P_DEFAULT, H5P_DEFAULT);
}

// L x 3 unit keys e_{(t + shift) % 3}.
std::vector<float> BasisKeys(int length, int shift) {
  std::vector<float> k(static_cast<std::size_t>(length) * 3, 0.0f);
  for (int t = 0; t < length; ++t) k[static_cast<std::size_t>(t * 3 + (t + shift) % 3)] = 1.0f;
  return k;
}

// A demo with `length` steps: float64 actions L x 2, float32 keys L x 3.
void WriteGoodDemo(hid_t data, const std::string& name, int length) {
  Hid g{NewGroup(data, name), H5Gclose};
  std::vector<double> a(static_cast<std::size_t>(length) * 2);
  for (std::size_t i = 0; i < a.size(); ++i) a[i] = 0.5 * static_cast<double>(i);
  const auto L = static_cast<hsize_t>(length);
  WriteF64(g.id, "actions", {L, 2}, a);
  WriteF32(g.id, "obs/traceflow_keys", {L, 3}, BasisKeys(length, 0));
}

// ---- HDF5: robomimic layout ----------------------------------------------------------

// robomimic: demo_<n> with n in {0, 1, 2, 10}, written out of order. L = 3 + n (n < 10),
// 7 for demo_10. actions float64 (a = n + 0.25 t + 0.125 c), keys float32 (basis rows),
// a robot0_gripper_qpos L x 2 (column 1 = 0.5 t + n), progress float32 t/(L-1).
int RobomimicLength(int n) { return n == 10 ? 7 : 3 + n; }

void WriteRobomimic(const std::string& path) {
  MakeHdf5(path, [](hid_t data) {
    StrAttr(data, "task", "top task");
    StrAttr(data, "env_args", R"({"env_name": "Lift", "type": 1})");
    for (const int n : {10, 0, 2, 1}) {
      const std::string name = "demo_" + std::to_string(n);
      Hid g{NewGroup(data, name), H5Gclose};
      const int L = RobomimicLength(n);
      const auto hL = static_cast<hsize_t>(L);
      std::vector<double> a;
      std::vector<double> grip;
      std::vector<float> prog;
      for (int t = 0; t < L; ++t) {
        for (int c = 0; c < 2; ++c) a.push_back(n + 0.25 * t + 0.125 * c);
        grip.push_back(-1.0 - t);
        grip.push_back(0.5 * t + n);
        prog.push_back(static_cast<float>(t) / static_cast<float>(L - 1));
      }
      WriteF64(g.id, "actions", {hL, 2}, a);
      WriteF32(g.id, "obs/traceflow_keys", {hL, 3}, BasisKeys(L, n));
      WriteF64(g.id, "obs/robot0_gripper_qpos", {hL, 2}, grip);
      WriteF32(g.id, "progress", {hL}, prog);
      WriteF32(g.id, "rewards", {hL}, std::vector<float>(static_cast<std::size_t>(L), 0.0f));
      IntAttr(g.id, "num_samples", L);
      if (n == 1) {
        FixedStrAttr(g.id, "task", "demo one task");
        BoolAttr(g.id, "success", true);
      }
      if (n == 2) BoolAttr(g.id, "success", false);
      if (n == 10) IntAttr(g.id, "success", 7);
      if (n == 0) StrAttr(g.id, "metadata_json", R"({"operator": "ann", "demo": "spoofed"})");
    }
  });
}

Hdf5ImportOptions RobomimicOptions() {
  Hdf5ImportOptions o;
  o.gripper = "obs/robot0_gripper_qpos";
  o.gripper_column = 1;
  o.progress = "progress";
  o.outcome = bank::Outcome::kFailure;  // demo_0 has no success attribute
  o.source = bank::Source::kRollout;
  return o;
}

TEST(Hdf5ImportTest, RobomimicLayoutReadsEveryValueInNaturalOrder) {
  TempDir dir;
  const std::string path = dir.File("robomimic.hdf5");
  WriteRobomimic(path);

  std::vector<std::pair<std::size_t, std::size_t>> calls;
  auto r = ReadHdf5Traces(path, RobomimicOptions(),
                          [&](std::size_t d, std::size_t n) { calls.emplace_back(d, n); });
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  const std::vector<int> order = {0, 1, 2, 10};
  ASSERT_EQ(r->size(), order.size());
  EXPECT_EQ(calls, (std::vector<std::pair<std::size_t, std::size_t>>{{1, 4}, {2, 4}, {3, 4}, {4, 4}}));
  for (std::size_t i = 0; i < order.size(); ++i) {
    const int n = order[i];
    const bank::TraceData& t = (*r)[i];
    SCOPED_TRACE("demo_" + std::to_string(n));
    const int L = RobomimicLength(n);
    ASSERT_EQ(t.length, L);
    ASSERT_EQ(t.actions.size(), static_cast<std::size_t>(L * 2));
    ASSERT_EQ(t.keys, BasisKeys(L, n));
    ASSERT_EQ(t.gripper.size(), static_cast<std::size_t>(L));
    ASSERT_EQ(t.progress.size(), static_cast<std::size_t>(L));
    EXPECT_TRUE(t.head_inputs.empty());
    for (int s = 0; s < L; ++s) {
      for (int c = 0; c < 2; ++c) {
        EXPECT_EQ(t.actions[static_cast<std::size_t>(s * 2 + c)],
                  static_cast<float>(n + 0.25 * s + 0.125 * c));
      }
      EXPECT_EQ(t.gripper[static_cast<std::size_t>(s)], static_cast<float>(0.5 * s + n));
      EXPECT_EQ(t.progress[static_cast<std::size_t>(s)], static_cast<float>(s) / static_cast<float>(L - 1));
    }
    EXPECT_EQ(t.task, n == 1 ? "demo one task" : "top task");
    const bank::Outcome want = (n == 1 || n == 10) ? bank::Outcome::kSuccess : bank::Outcome::kFailure;
    EXPECT_EQ(t.outcome, want);
    EXPECT_EQ(t.source, bank::Source::kRollout);
    const json m = Meta(t);
    EXPECT_EQ(m.at("source_file"), "robomimic.hdf5");
    EXPECT_EQ(m.at("demo"), "demo_" + std::to_string(n));  // never the file's "spoofed"
    if (n == 0) {
      EXPECT_EQ(m.at("operator"), "ann");
      EXPECT_EQ(m.size(), 3u);
    } else {
      EXPECT_EQ(m.size(), 2u);
    }
  }

  auto demos = ListHdf5Demos(path, "data");
  ASSERT_TRUE(demos.ok()) << demos.status().ToString();
  EXPECT_EQ(*demos, (std::vector<std::string>{"demo_0", "demo_1", "demo_2", "demo_10"}));
  EXPECT_EQ(OpenHdf5Objects(), 0);
}

TEST(Hdf5ImportTest, DemoSelectionAndLimit) {
  TempDir dir;
  const std::string path = dir.File("robomimic.h5");
  WriteRobomimic(path);
  Hdf5ImportOptions o = RobomimicOptions();
  o.demos = {"demo_10", "demo_0", "demo_2"};
  o.max_demos = 2;
  auto r = ReadHdf5Traces(path, o);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->size(), 2u);
  EXPECT_EQ(Meta((*r)[0]).at("demo"), "demo_10");
  EXPECT_EQ((*r)[0].length, 7);
  EXPECT_EQ(Meta((*r)[1]).at("demo"), "demo_0");

  o.max_demos = 0;
  o.demos = {"demo_0", "demo_7"};
  auto missing = ReadHdf5Traces(path, o);
  ASSERT_EQ(missing.status().code(), StatusCode::kNotFound);
  EXPECT_THAT(missing.status().message(), HasSubstr("demo_7"));
  EXPECT_THAT(missing.status().message(), HasSubstr(path));

  o.demos = {"demo_0", "demo_0"};
  EXPECT_EQ(ReadHdf5Traces(path, o).status().code(), StatusCode::kInvalidArgument);
}

TEST(Hdf5ImportTest, LiberoProblemInfoAndHeadInputsWithoutKeys) {
  TempDir dir;
  const std::string path = dir.File("libero_kitchen_demo.hdf5");
  MakeHdf5(path, [](hid_t data) {
    StrAttr(data, "problem_info",
            R"({"problem_name": "libero_kitchen_tabletop_manipulation", "domain_name": "robosuite", )"
            R"("language_instruction": "put the black bowl on the plate"})");
    StrAttr(data, "env_args", R"({"type": 1, "env_name": "Libero_Kitchen"})");
    for (int n = 0; n < 2; ++n) {
      Hid g{NewGroup(data, "demo_" + std::to_string(n)), H5Gclose};
      const int L = 3 + n;
      std::vector<float> a, vlm;
      for (int t = 0; t < L; ++t) {
        for (int c = 0; c < 7; ++c) a.push_back(static_cast<float>(t * 7 + c) / 8.0f);
        for (int c = 0; c < 4; ++c) vlm.push_back(static_cast<float>(n * 100 + t * 4 + c));
      }
      WriteF32(g.id, "actions", {static_cast<hsize_t>(L), 7}, a);
      WriteF32(g.id, "obs/vlm_state", {static_cast<hsize_t>(L), 4}, vlm);
    }
  });
  Hdf5ImportOptions o;  // keys keeps its default: absent here, the head inputs suffice
  o.head_inputs = "obs/vlm_state";
  auto r = ReadHdf5Traces(path, o);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->size(), 2u);
  for (int n = 0; n < 2; ++n) {
    const bank::TraceData& t = (*r)[static_cast<std::size_t>(n)];
    const int L = 3 + n;
    EXPECT_EQ(t.task, "put the black bowl on the plate");
    EXPECT_EQ(t.outcome, bank::Outcome::kSuccess);
    EXPECT_EQ(t.source, bank::Source::kTrain);
    EXPECT_TRUE(t.keys.empty());
    EXPECT_TRUE(t.progress.empty());
    ASSERT_EQ(t.length, L);
    ASSERT_EQ(t.head_inputs.size(), static_cast<std::size_t>(L * 4));
    ASSERT_EQ(t.actions.size(), static_cast<std::size_t>(L * 7));
    for (int i = 0; i < L * 4; ++i) EXPECT_EQ(t.head_inputs[static_cast<std::size_t>(i)], n * 100 + i);
    for (int i = 0; i < L * 7; ++i) {
      EXPECT_EQ(t.actions[static_cast<std::size_t>(i)], static_cast<float>(i) / 8.0f);
    }
  }

  o.keys = "";
  o.head_inputs = "";
  EXPECT_EQ(ReadHdf5Traces(path, o).status().code(), StatusCode::kInvalidArgument);
}

TEST(Hdf5ImportTest, TaskFallbacks) {
  TempDir dir;
  const std::string path = dir.File("untitled.h5");
  MakeHdf5(path, [](hid_t data) { WriteGoodDemo(data, "demo_0", 3); });
  auto none = ReadHdf5Traces(path, {});
  ASSERT_EQ(none.status().code(), StatusCode::kInvalidArgument);
  EXPECT_THAT(none.status().message(), HasSubstr("demo_0"));
  EXPECT_THAT(none.status().message(), HasSubstr("task"));

  Hdf5ImportOptions o;
  o.task = "fallback task";
  auto r = ReadHdf5Traces(path, o);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_EQ((*r)[0].task, "fallback task");

  const std::string bad_info = dir.File("bad_info.h5");
  MakeHdf5(bad_info, [](hid_t data) {
    StrAttr(data, "problem_info", R"({"problem_name": "x"})");
    WriteGoodDemo(data, "demo_0", 3);
  });
  auto bad = ReadHdf5Traces(bad_info, o);
  ASSERT_EQ(bad.status().code(), StatusCode::kInvalidArgument);
  EXPECT_THAT(bad.status().message(), HasSubstr("problem_info"));
}

// ---- HDF5: errors -----------------------------------------------------------------------

struct ErrorCase {
  std::string name;
  std::function<void(hid_t data)> fill;
  std::function<void(Hdf5ImportOptions*)> options;
  StatusCode code;
  std::vector<std::string> substrings;  // besides the file path
};

void PrintTo(const ErrorCase& c, std::ostream* os) { *os << c.name; }

class Hdf5ErrorTest : public ::testing::TestWithParam<ErrorCase> {};

TEST_P(Hdf5ErrorTest, ReportsCodeAndNamesFileDemoDataset) {
  const ErrorCase& c = GetParam();
  TempDir dir;
  const std::string path = dir.File(c.name + ".h5");
  MakeHdf5(path, [&](hid_t data) {
    StrAttr(data, "task", "t");
    c.fill(data);
  });
  Hdf5ImportOptions o;
  if (c.options) c.options(&o);
  auto r = ReadHdf5Traces(path, o);
  ASSERT_FALSE(r.ok());
  EXPECT_EQ(r.status().code(), c.code) << r.status().ToString();
  EXPECT_THAT(r.status().message(), HasSubstr(path));
  for (const std::string& s : c.substrings) EXPECT_THAT(r.status().message(), HasSubstr(s));
  EXPECT_EQ(OpenHdf5Objects(), 0);
}

std::vector<double> Iota(std::size_t n) {
  std::vector<double> v(n);
  for (std::size_t i = 0; i < n; ++i) v[i] = static_cast<double>(i);
  return v;
}

INSTANTIATE_TEST_SUITE_P(
    Cases, Hdf5ErrorTest,
    ::testing::Values(ErrorCase{"missing_actions",
                                [](hid_t data) {
                                  Hid g{NewGroup(data, "demo_0"), H5Gclose};
                                  WriteF32(g.id, "obs/traceflow_keys", {2, 3}, BasisKeys(2, 0));
                                },
                                nullptr,
                                StatusCode::kNotFound,
                                {"demo_0", "'actions'", "not found"}},
                      ErrorCase{"missing_keys_and_head",
                                [](hid_t data) {
                                  Hid g{NewGroup(data, "demo_0"), H5Gclose};
                                  WriteF64(g.id, "actions", {2, 2}, Iota(4));
                                },
                                [](Hdf5ImportOptions* o) { o->head_inputs = "obs/vlm_state"; },
                                StatusCode::kNotFound,
                                {"demo_0", "obs/traceflow_keys", "obs/vlm_state"}},
                      ErrorCase{"missing_progress",
                                [](hid_t data) { WriteGoodDemo(data, "demo_0", 3); },
                                [](Hdf5ImportOptions* o) { o->progress = "progress"; },
                                StatusCode::kNotFound,
                                {"demo_0", "'progress'"}},
                      ErrorCase{"gripper_in_no_demo",
                                [](hid_t data) { WriteGoodDemo(data, "demo_0", 3); },
                                [](Hdf5ImportOptions* o) { o->gripper = "obs/gripper"; },
                                StatusCode::kNotFound,
                                {"obs/gripper"}},
                      ErrorCase{"nan_at_step_3",
                                [](hid_t data) {
                                  Hid g{NewGroup(data, "demo_0"), H5Gclose};
                                  std::vector<double> a = Iota(10);
                                  a[7] = std::nan("");  // row 3, column 1
                                  WriteF64(g.id, "actions", {5, 2}, a);
                                  WriteF32(g.id, "obs/traceflow_keys", {5, 3}, BasisKeys(5, 0));
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"demo_0", "'actions'", "step 3", "column 1", "non-finite"}},
                      ErrorCase{"inf_in_float32_keys",
                                [](hid_t data) {
                                  Hid g{NewGroup(data, "demo_1"), H5Gclose};
                                  WriteF64(g.id, "actions", {3, 2}, Iota(6));
                                  std::vector<float> k = BasisKeys(3, 0);
                                  k[5] = std::numeric_limits<float>::infinity();
                                  WriteF32(g.id, "obs/traceflow_keys", {3, 3}, k);
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"demo_1", "obs/traceflow_keys", "step 1"}},
                      ErrorCase{"float64_out_of_float32_range",
                                [](hid_t data) {
                                  Hid g{NewGroup(data, "demo_0"), H5Gclose};
                                  std::vector<double> a = Iota(4);
                                  a[2] = 1e300;
                                  WriteF64(g.id, "actions", {2, 2}, a);
                                  WriteF32(g.id, "obs/traceflow_keys", {2, 3}, BasisKeys(2, 0));
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"'actions'", "float32 range", "step 1"}},
                      ErrorCase{"row_mismatch",
                                [](hid_t data) {
                                  Hid g{NewGroup(data, "demo_0"), H5Gclose};
                                  WriteF64(g.id, "actions", {5, 2}, Iota(10));
                                  WriteF32(g.id, "obs/traceflow_keys", {4, 3}, BasisKeys(4, 0));
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"demo_0", "obs/traceflow_keys", "4 rows", "5 steps"}},
                      ErrorCase{"actions_rank_3",
                                [](hid_t data) {
                                  Hid g{NewGroup(data, "demo_0"), H5Gclose};
                                  WriteF64(g.id, "actions", {2, 2, 2}, Iota(8));
                                  WriteF32(g.id, "obs/traceflow_keys", {2, 3}, BasisKeys(2, 0));
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"demo_0", "'actions'", "rank 3"}},
                      ErrorCase{"actions_rank_1",
                                [](hid_t data) {
                                  Hid g{NewGroup(data, "demo_0"), H5Gclose};
                                  WriteF64(g.id, "actions", {4}, Iota(4));
                                  WriteF32(g.id, "obs/traceflow_keys", {4, 3}, BasisKeys(4, 0));
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"'actions'", "rank 1"}},
                      ErrorCase{"integer_actions",
                                [](hid_t data) {
                                  Hid g{NewGroup(data, "demo_0"), H5Gclose};
                                  WriteI32(g.id, "actions", {2, 2}, {1, 2, 3, 4});
                                  WriteF32(g.id, "obs/traceflow_keys", {2, 3}, BasisKeys(2, 0));
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"'actions'", "integer", "float32 or float64"}},
                      ErrorCase{"empty_demo",
                                [](hid_t data) {
                                  Hid g{NewGroup(data, "demo_0"), H5Gclose};
                                  WriteF64(g.id, "actions", {0, 2}, {});
                                  WriteF32(g.id, "obs/traceflow_keys", {0, 3}, {});
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"demo_0", "no steps"}},
                      ErrorCase{"gripper_column_out_of_range",
                                [](hid_t data) {
                                  WriteGoodDemo(data, "demo_0", 2);
                                  Hid g{H5Gopen2(data, "demo_0", H5P_DEFAULT), H5Gclose};
                                  WriteF32(g.id, "obs/gripper", {2, 2}, {0, 1, 2, 3});
                                },
                                [](Hdf5ImportOptions* o) {
                                  o->gripper = "obs/gripper";
                                  o->gripper_column = 2;
                                },
                                StatusCode::kInvalidArgument,
                                {"demo_0", "obs/gripper", "column 2"}},
                      ErrorCase{"metadata_not_an_object",
                                [](hid_t data) {
                                  WriteGoodDemo(data, "demo_0", 2);
                                  Hid g{H5Gopen2(data, "demo_0", H5P_DEFAULT), H5Gclose};
                                  StrAttr(g.id, "metadata_json", "[1, 2]");
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"demo_0", "metadata_json", "JSON object"}},
                      ErrorCase{"success_is_a_string",
                                [](hid_t data) {
                                  WriteGoodDemo(data, "demo_0", 2);
                                  Hid g{H5Gopen2(data, "demo_0", H5P_DEFAULT), H5Gclose};
                                  StrAttr(g.id, "success", "yes");
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"demo_0", "success"}},
                      ErrorCase{"key_dims_differ",
                                [](hid_t data) {
                                  WriteGoodDemo(data, "demo_0", 2);
                                  Hid g{NewGroup(data, "demo_1"), H5Gclose};
                                  WriteF64(g.id, "actions", {2, 2}, Iota(4));
                                  WriteF32(g.id, "obs/traceflow_keys", {2, 4}, {1, 0, 0, 0, 0, 1, 0, 0});
                                },
                                nullptr,
                                StatusCode::kInvalidArgument,
                                {"demo_1", "key dimension 4"}},
                      ErrorCase{"missing_group",
                                [](hid_t data) { WriteGoodDemo(data, "demo_0", 2); },
                                [](Hdf5ImportOptions* o) { o->group = "nope"; },
                                StatusCode::kNotFound,
                                {"'nope'"}},
                      ErrorCase{"group_is_a_dataset",
                                [](hid_t data) {
                                  WriteF64(data, "mask", {2}, {0, 1});
                                },
                                [](Hdf5ImportOptions* o) { o->group = "data/mask"; },
                                StatusCode::kInvalidArgument,
                                {"data/mask", "not a group"}}),
    [](const ::testing::TestParamInfo<ErrorCase>& p) { return p.param.name; });

TEST(Hdf5ImportTest, NotAFile) {
  TempDir dir;
  const auto missing = ReadHdf5Traces(dir.File("missing.h5"), {});
  EXPECT_EQ(missing.status().code(), StatusCode::kNotFound);
  EXPECT_THAT(missing.status().message(), HasSubstr("missing.h5"));

  const std::string text = dir.File("notes.h5");
  WriteAll(text, "this is not an HDF5 file\n");
  const auto not_hdf5 = ReadHdf5Traces(text, {});
  EXPECT_EQ(not_hdf5.status().code(), StatusCode::kInvalidArgument);
  EXPECT_THAT(not_hdf5.status().message(), HasSubstr("not an HDF5 file"));

  EXPECT_EQ(ReadHdf5Traces(dir.path().string(), {}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(ListHdf5Demos(dir.File("missing.h5")).status().code(), StatusCode::kNotFound);
  EXPECT_EQ(OpenHdf5Objects(), 0);
}

// ---- HDF5 export ------------------------------------------------------------------------

std::vector<bank::StoredTrace> ExportTraces() {
  std::vector<bank::StoredTrace> out(3);
  {
    bank::StoredTrace& s = out[0];
    s.trace_id = 11;
    s.round = 0;
    bank::TraceData& t = s.data;
    t.task = "open the drawer";
    t.outcome = bank::Outcome::kSuccess;
    t.source = bank::Source::kTrain;
    t.metadata_json = R"({"operator":"x","n":[1,2]})";
    t.length = 5;
    t.keys = BasisKeys(5, 1);
    for (int i = 0; i < 10; ++i) t.actions.push_back(0.1f * static_cast<float>(i) - 0.3f);
    t.progress = {0.0f, 0.2f, 0.45f, 0.8f, 1.0f};
    t.gripper = {1.0f, 1.0f, 0.0f, -0.5f, 0.25f};
    for (int i = 0; i < 20; ++i) t.head_inputs.push_back(std::sqrt(static_cast<float>(i)));
  }
  {
    bank::StoredTrace& s = out[1];  // no gripper, no head inputs: fits the others
    s.trace_id = 12;
    s.round = 2;
    bank::TraceData& t = s.data;
    t.task = "close the drawer \xE2\x9C\x93";
    t.outcome = bank::Outcome::kFailure;
    t.source = bank::Source::kRollout;
    t.length = 1;
    t.keys = {0.0f, 0.6f, 0.8f};
    t.actions = {1e-7f, -123.5f};
    t.progress = {0.0f};
  }
  {
    bank::StoredTrace& s = out[2];  // no progress: exported as step/(L-1)
    s.trace_id = 13;
    s.round = 1;
    bank::TraceData& t = s.data;
    t.task = "open the drawer";
    t.length = 3;
    t.keys = BasisKeys(3, 2);
    t.actions = {1, 2, 3, 4, 5, 6};
    t.gripper = {0.5f, 0.5f, 0.5f};
  }
  return out;
}

Hdf5ImportOptions ExportReadOptions() {
  Hdf5ImportOptions o;
  o.keys = "obs/traceflow_keys";
  o.progress = "progress";
  o.gripper = "gripper";
  o.head_inputs = "obs/head_inputs";
  return o;
}

std::string ReadStrAttr(hid_t loc, const char* obj, const char* name) {
  Hid attr{H5Aopen_by_name(loc, obj, name, H5P_DEFAULT, H5P_DEFAULT), H5Aclose};
  Hid type{H5Tcopy(H5T_C_S1), H5Tclose};
  H5Tset_size(type.id, H5T_VARIABLE);
  H5Tset_cset(type.id, H5T_CSET_UTF8);
  char* p = nullptr;
  if (attr.id < 0 || H5Aread(attr.id, type.id, &p) < 0 || p == nullptr) return "<unreadable>";
  std::string s(p);
  H5free_memory(p);
  return s;
}

long long ReadIntAttrAt(hid_t loc, const char* obj, const char* name) {
  Hid attr{H5Aopen_by_name(loc, obj, name, H5P_DEFAULT, H5P_DEFAULT), H5Aclose};
  long long v = -999;
  if (attr.id < 0 || H5Aread(attr.id, H5T_NATIVE_LLONG, &v) < 0) return -999;
  return v;
}

TEST(Hdf5ExportTest, RoundTripImportsIdentically) {
  TempDir dir;
  const std::string path = dir.File("export.hdf5");
  const std::vector<bank::StoredTrace> traces = ExportTraces();
  ASSERT_TRUE(WriteHdf5Traces(path, traces, {}).ok());

  auto r = ReadHdf5Traces(path, ExportReadOptions());
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->size(), traces.size());
  for (std::size_t i = 0; i < traces.size(); ++i) {
    SCOPED_TRACE(i);
    const bank::TraceData& want = traces[i].data;
    const bank::TraceData& got = (*r)[i];
    EXPECT_EQ(got.task, want.task);
    EXPECT_EQ(got.outcome, want.outcome);
    EXPECT_EQ(got.length, want.length);
    EXPECT_EQ(got.keys, want.keys);  // float32 both ways: bit-exact
    EXPECT_EQ(got.actions, want.actions);
    EXPECT_EQ(got.gripper, want.gripper);
    EXPECT_EQ(got.head_inputs, want.head_inputs);
    if (want.progress.empty()) {
      EXPECT_EQ(got.progress, (std::vector<float>{0.0f, 0.5f, 1.0f}));
    } else {
      EXPECT_EQ(got.progress, want.progress);
    }
    json m = json::parse(want.metadata_json);
    m["source_file"] = "export.hdf5";
    m["demo"] = "demo_" + std::to_string(i);
    EXPECT_EQ(Meta(got), m);
  }

  EXPECT_EQ(OpenHdf5Objects(), 0);

  // The identity attributes that the import does not turn into TraceData.
  Hid file{H5Fopen(path.c_str(), H5F_ACC_RDONLY, H5P_DEFAULT), H5Fclose};
  ASSERT_GE(file.id, 0);
  EXPECT_EQ(ReadStrAttr(file.id, "data", "traceflow_export"), kHdf5ExportVersion);
  EXPECT_EQ(ReadIntAttrAt(file.id, "data", "total"), 9);
  EXPECT_EQ(ReadIntAttrAt(file.id, "data/demo_1", "trace_id"), 12);
  EXPECT_EQ(ReadIntAttrAt(file.id, "data/demo_1", "round"), 2);
  EXPECT_EQ(ReadIntAttrAt(file.id, "data/demo_1", "success"), 0);
  EXPECT_EQ(ReadIntAttrAt(file.id, "data/demo_2", "num_samples"), 3);
  EXPECT_EQ(ReadStrAttr(file.id, "data/demo_1", "source"), "rollout");
  EXPECT_EQ(ReadStrAttr(file.id, "data/demo_0", "source"), "train");
  EXPECT_EQ(ReadStrAttr(file.id, "data/demo_0", "metadata_json"), traces[0].data.metadata_json);
}

TEST(Hdf5ExportTest, RefusesToOverwriteAndLeavesNoTemporaryFiles) {
  TempDir dir;
  const std::string path = dir.File("export.h5");
  WriteAll(path, "precious");
  std::vector<bank::StoredTrace> traces = ExportTraces();
  const Status st = WriteHdf5Traces(path, traces, {});
  EXPECT_EQ(st.code(), StatusCode::kAlreadyExists) << st.ToString();
  EXPECT_EQ(ReadAll(path), "precious");

  Hdf5ExportOptions o;
  o.overwrite = true;
  ASSERT_TRUE(WriteHdf5Traces(path, traces, o).ok());
  auto r = ReadHdf5Traces(path, ExportReadOptions());
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_EQ(r->size(), 3u);

  // A bad trace: nothing is written.
  const std::string other = dir.File("bad.h5");
  traces[1].data.actions.push_back(1.0f);  // 3 action values for L = 1 with action_dim 2
  const Status bad = WriteHdf5Traces(other, traces, {});
  EXPECT_EQ(bad.code(), StatusCode::kInvalidArgument) << bad.ToString();
  EXPECT_THAT(bad.message(), HasSubstr("trace 1"));
  EXPECT_FALSE(fs::exists(other));
  traces[1].data.actions.pop_back();
  traces[1].data.actions[0] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_EQ(WriteHdf5Traces(other, traces, {}).code(), StatusCode::kInvalidArgument);
  traces[1].data.actions[0] = 0.0f;
  traces[1].data.metadata_json = "not json";
  EXPECT_EQ(WriteHdf5Traces(other, traces, {}).code(), StatusCode::kInvalidArgument);

  // A missing directory.
  EXPECT_FALSE(WriteHdf5Traces(dir.File("no/such/dir.h5"), ExportTraces(), {}).ok());

  std::vector<std::string> names;
  for (const auto& e : fs::directory_iterator(dir.path())) names.push_back(e.path().filename().string());
  EXPECT_EQ(names, std::vector<std::string>{"export.h5"});
}

TEST(Hdf5ExportTest, EmptyExportReadsBackEmpty) {
  TempDir dir;
  const std::string path = dir.File("empty.h5");
  ASSERT_TRUE(WriteHdf5Traces(path, {}, {}).ok());
  auto r = ReadHdf5Traces(path, ExportReadOptions());
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  EXPECT_TRUE(r->empty());
}

// ---- .npy parser (hand-built images) ------------------------------------------------------

// A .npy image: magic, version, header length, the dict padded to 64 bytes, the data.
std::string Npy(const std::string& dict, const std::string& data, int major = 1) {
  const std::size_t prefix = major == 1 ? 10 : 12;
  std::string header = dict;
  while ((prefix + header.size() + 1) % 64 != 0) header += ' ';
  header += '\n';
  std::string out = "\x93NUMPY";
  out += static_cast<char>(major);
  out += '\0';
  const std::size_t n = header.size();
  out += static_cast<char>(n & 0xff);
  out += static_cast<char>((n >> 8) & 0xff);
  if (major != 1) {
    out += static_cast<char>((n >> 16) & 0xff);
    out += static_cast<char>((n >> 24) & 0xff);
  }
  return out + header + data;
}

std::string F32Bytes(const std::vector<float>& v) {
  std::string s(v.size() * 4, '\0');
  std::memcpy(s.data(), v.data(), s.size());
  return s;
}

Result<NpyArray> ParseBytes(const std::string& s) { return ParseNpy(s.data(), s.size(), "x.npy"); }

TEST(NpyParserTest, ParsesVersionsAndDtypes) {
  const std::string data = F32Bytes({1, 2, 3, 4, 5, 6});
  for (const int major : {1, 2, 3}) {
    auto r = ParseBytes(Npy("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }", data, major));
    ASSERT_TRUE(r.ok()) << major << ": " << r.status().ToString();
    EXPECT_EQ(r->dtype, NpyDtype::kF4);
    EXPECT_EQ(r->shape, (std::vector<std::int64_t>{2, 3}));
    EXPECT_EQ(std::string(r->data.begin(), r->data.end()), data);
  }
  auto scalar =
      ParseBytes(Npy("{'descr': '|b1', 'fortran_order': False, 'shape': (), }", std::string(1, '\1')));
  ASSERT_TRUE(scalar.ok()) << scalar.status().ToString();
  EXPECT_EQ(scalar->dtype, NpyDtype::kBool);
  EXPECT_TRUE(scalar->shape.empty());
  auto u = ParseBytes(Npy("{'descr': '<U3', 'fortran_order': False, 'shape': (), }", std::string(12, '\0')));
  ASSERT_TRUE(u.ok()) << u.status().ToString();
  EXPECT_EQ(u->dtype, NpyDtype::kUnicode);
  EXPECT_EQ(u->item_size, 12u);
  auto i8 =
      ParseBytes(Npy("{'descr': '<i8', 'fortran_order': False, 'shape': (1,), }", std::string(8, '\0')));
  ASSERT_TRUE(i8.ok()) << i8.status().ToString();
  EXPECT_EQ(i8->dtype, NpyDtype::kI8);
  auto empty = ParseBytes(Npy("{'descr': '<f8', 'fortran_order': False, 'shape': (0, 3), }", ""));
  ASSERT_TRUE(empty.ok()) << empty.status().ToString();
}

TEST(NpyParserTest, RejectsWhatItCannotRead) {
  const std::string data = F32Bytes({1, 2, 3, 4, 5, 6});
  const std::string good = Npy("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }", data);
  struct Case {
    std::string bytes;
    std::string substring;
  };
  const std::vector<Case> cases = {
      {Npy("{'descr': '<f4', 'fortran_order': True, 'shape': (2, 3), }", data), "fortran_order"},
      {Npy("{'descr': '>f4', 'fortran_order': False, 'shape': (2, 3), }", data), "big-endian"},
      {Npy("{'descr': '<f2', 'fortran_order': False, 'shape': (2, 3), }", data), "unsupported dtype"},
      {Npy("{'descr': '<c8', 'fortran_order': False, 'shape': (3,), }", data), "unsupported dtype"},
      {Npy("{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (6,), }", data), "structured"},
      {Npy("{'descr': '<f4', 'shape': (2, 3), }", data), "fortran_order"},
      {Npy("{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3) ", data), "malformed"},
      {good.substr(0, good.size() - 1), "truncated"},
      {good + "x", "trailing"},
      {good.substr(0, 40), "truncated"},
      {"\x93NUMPZ" + good.substr(6), "magic"},
      {good.substr(0, 6) + std::string("\x04\x00", 2) + good.substr(8), "version 4.0"},
      {"", "magic"},
  };
  for (const Case& c : cases) {
    auto r = ParseBytes(c.bytes);
    ASSERT_FALSE(r.ok()) << c.substring;
    EXPECT_EQ(r.status().code(), StatusCode::kInvalidArgument) << r.status().ToString();
    EXPECT_THAT(r.status().message(), HasSubstr(c.substring));
    EXPECT_THAT(r.status().message(), HasSubstr("x.npy"));
  }
}

TEST(NaturalLessTest, OrdersDigitRunsAsNumbers) {
  std::vector<std::string> v = {"demo_10", "demo_2",  "demo_1", "demo_0", "demo_002",
                                "demo",    "demo_1a", "a10b2",  "a10b10", "a9"};
  std::sort(v.begin(), v.end(), NaturalLess);
  EXPECT_EQ(v, (std::vector<std::string>{"a9", "a10b2", "a10b10", "demo", "demo_0", "demo_1", "demo_1a",
                                         "demo_002", "demo_2", "demo_10"}));
  EXPECT_FALSE(NaturalLess("demo_2", "demo_2"));
}

// ---- numpy and h5py fixtures written by Python ---------------------------------------------

// Runs write_fixture.py and the docs' example once; the Python tests fail (never skip)
// when /usr/bin/python3 lacks numpy or h5py: CI installs python3-numpy and python3-h5py.
class PythonFixtureTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new TempDir();
    error_ = new std::string();
    if (::access(kPython, X_OK) != 0) {
      *error_ = std::string(kPython) + " not found: install python3, python3-numpy and python3-h5py";
      return;
    }
    const std::string check = std::string(kPython) + " -c 'import numpy, h5py' 2>" + dir_->File("check.err");
    if (std::system(check.c_str()) != 0) {
      *error_ = std::string(kPython) +
                " cannot import numpy and h5py (install python3-numpy python3-h5py): " +
                ReadAll(dir_->File("check.err"));
      return;
    }
    const std::string script = std::string(TRACEFLOW_SOURCE_DIR) + "/tests/admin/write_fixture.py";
    const std::string fixtures =
        std::string(kPython) + " '" + script + "' '" + dir_->File("fx") + "' 2>" + dir_->File("fixture.err");
    if (std::system(fixtures.c_str()) != 0) {
      *error_ = "write_fixture.py failed: " + ReadAll(dir_->File("fixture.err"));
      return;
    }
    // The docs' example, verbatim: the python block after the marker line.
    const std::string doc = ReadAll(std::string(TRACEFLOW_SOURCE_DIR) + "/docs/trace-files.md");
    const std::size_t marker = doc.find("<!-- trace-files-example");
    const std::size_t open = doc.find("```python\n", marker == std::string::npos ? doc.size() : marker);
    const std::size_t close = open == std::string::npos ? open : doc.find("\n```", open + 10);
    if (marker == std::string::npos || open == std::string::npos || close == std::string::npos) {
      *error_ = "docs/trace-files.md: no python block after the trace-files-example marker";
      return;
    }
    WriteAll(dir_->File("example.py"), doc.substr(open + 10, close - open - 10 + 1));
    const std::string example = std::string(kPython) + " '" + dir_->File("example.py") + "' '" +
                                dir_->File("example.hdf5") + "' 2>" + dir_->File("example.err");
    if (std::system(example.c_str()) != 0) {
      *error_ = "the docs' example failed: " + ReadAll(dir_->File("example.err"));
    }
  }
  static void TearDownTestSuite() {
    delete dir_;
    delete error_;
  }
  void SetUp() override { ASSERT_TRUE(error_->empty()) << *error_; }

  static std::string Fx(const std::string& name) { return dir_->File("fx/" + name); }
  static TempDir* dir_;
  static std::string* error_;
};
TempDir* PythonFixtureTest::dir_ = nullptr;
std::string* PythonFixtureTest::error_ = nullptr;

const char* const kCafeTask = "pick up the caf\xC3\xA9 mug \xE2\x98\x95";

void ExpectFlatTrace(const bank::TraceData& t, const std::string& file) {
  ASSERT_EQ(t.length, 4);
  ASSERT_EQ(t.actions.size(), 8u);
  for (std::size_t i = 0; i < 8; ++i) EXPECT_EQ(t.actions[i], 0.5f * static_cast<float>(i));
  std::vector<float> keys;
  for (int s = 0; s < 4; ++s) {
    for (int c = 0; c < 3; ++c) keys.push_back(c == s % 3 ? 1.0f : 0.0f);
  }
  EXPECT_EQ(t.keys, keys);
  EXPECT_EQ(t.gripper, (std::vector<float>{0, 1, 0, 1}));
  EXPECT_EQ(t.progress, (std::vector<float>{0.0f, 1.0f / 3.0f, 2.0f / 3.0f, 1.0f}));
  EXPECT_TRUE(t.head_inputs.empty());
  EXPECT_EQ(t.outcome, bank::Outcome::kFailure);
  EXPECT_EQ(t.task, kCafeTask);
  EXPECT_EQ(Meta(t), (json{{"operator", "bob"}, {"source_file", file}}));
}

TEST_F(PythonFixtureTest, FlatNpzStoredAndDeflated) {
  for (const std::string file : {"flat.npz", "flat_compressed.npz"}) {
    SCOPED_TRACE(file);
    auto r = ReadNumpyTraces(Fx(file), {});
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    ASSERT_EQ(r->size(), 1u);
    ExpectFlatTrace((*r)[0], file);
    EXPECT_EQ((*r)[0].source, bank::Source::kTrain);
  }
}

TEST_F(PythonFixtureTest, PrefixedNpzOneTracePerNameInNaturalOrder) {
  for (const std::string file : {"prefixed.npz", "prefixed_compressed.npz"}) {
    SCOPED_TRACE(file);
    NumpyImportOptions o;
    o.source = bank::Source::kRollout;
    auto r = ReadNumpyTraces(Fx(file), o);
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    const std::vector<int> order = {1, 2, 10};
    ASSERT_EQ(r->size(), order.size());
    for (std::size_t i = 0; i < order.size(); ++i) {
      const int n = order[i];
      const bank::TraceData& t = (*r)[i];
      const int L = 3 + n;
      ASSERT_EQ(t.length, L);
      ASSERT_EQ(t.actions.size(), static_cast<std::size_t>(2 * L));
      for (int s = 0; s < L; ++s) {
        EXPECT_EQ(t.actions[static_cast<std::size_t>(2 * s)], static_cast<float>(n + s));
        EXPECT_EQ(t.actions[static_cast<std::size_t>(2 * s + 1)], static_cast<float>(n + s));
        EXPECT_EQ(t.keys[static_cast<std::size_t>(2 * s)], 0.6f);
        EXPECT_EQ(t.keys[static_cast<std::size_t>(2 * s + 1)], 0.8f);
      }
      EXPECT_EQ(t.outcome, n % 2 ? bank::Outcome::kSuccess : bank::Outcome::kFailure);
      EXPECT_EQ(t.task, "task " + std::to_string(n));
      EXPECT_EQ(t.source, bank::Source::kRollout);
      EXPECT_EQ(Meta(t), (json{{"source_file", file}, {"demo", "demo_" + std::to_string(n)}}));
    }
  }
}

TEST_F(PythonFixtureTest, NpyDirectory) {
  NumpyImportOptions o;
  o.outcome = bank::Outcome::kFailure;  // success.npy (int32 1) overrides it
  auto no_task = ReadNumpyTraces(Fx("npydir"), o);
  ASSERT_EQ(no_task.status().code(), StatusCode::kInvalidArgument);
  EXPECT_THAT(no_task.status().message(), HasSubstr("task"));
  o.task = "dir task";
  auto r = ReadNumpyTraces(Fx("npydir"), o);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->size(), 1u);
  const bank::TraceData& t = (*r)[0];
  ASSERT_EQ(t.length, 5);
  for (std::size_t i = 0; i < 15; ++i) EXPECT_EQ(t.actions[i], static_cast<float>(i));
  for (int s = 0; s < 5; ++s) {
    EXPECT_EQ(t.keys[static_cast<std::size_t>(3 * s + 2)], 1.0f);
    EXPECT_EQ(t.keys[static_cast<std::size_t>(3 * s)], 0.0f);
  }
  EXPECT_EQ(t.task, "dir task");
  EXPECT_EQ(t.outcome, bank::Outcome::kSuccess);
  EXPECT_EQ(Meta(t), (json{{"source_file", "npydir"}}));
}

TEST_F(PythonFixtureTest, NpyVersionsAndRejectionsAsNumpyWritesThem) {
  for (const std::string file : {"v2.npy", "v3.npy"}) {
    const std::string bytes = ReadAll(Fx(file));
    auto r = ParseNpy(bytes.data(), bytes.size(), file);
    ASSERT_TRUE(r.ok()) << r.status().ToString();
    EXPECT_EQ(r->dtype, NpyDtype::kF8);
    EXPECT_EQ(r->shape, (std::vector<std::int64_t>{2, 3}));
    ASSERT_EQ(r->data.size(), 48u);
    for (int i = 0; i < 6; ++i) {
      double v;
      std::memcpy(&v, r->data.data() + 8 * i, 8);
      EXPECT_EQ(v, i / 4.0);
    }
    auto cut = ParseNpy(bytes.data(), bytes.size() - 3, file);
    EXPECT_EQ(cut.status().code(), StatusCode::kInvalidArgument);
    EXPECT_THAT(cut.status().message(), HasSubstr("truncated"));
  }
  const std::string fortran = ReadAll(Fx("fortran.npy"));
  auto f = ParseNpy(fortran.data(), fortran.size(), "fortran.npy");
  EXPECT_EQ(f.status().code(), StatusCode::kInvalidArgument);
  EXPECT_THAT(f.status().message(), HasSubstr("fortran_order"));
  const std::string big = ReadAll(Fx("bigendian.npy"));
  auto b = ParseNpy(big.data(), big.size(), "bigendian.npy");
  EXPECT_EQ(b.status().code(), StatusCode::kInvalidArgument);
  EXPECT_THAT(b.status().message(), HasSubstr("big-endian"));

  auto dir = ReadNumpyTraces(Fx("npydir_fortran"), {});
  EXPECT_EQ(dir.status().code(), StatusCode::kInvalidArgument);
  EXPECT_THAT(dir.status().message(), HasSubstr("actions.npy"));
  EXPECT_THAT(dir.status().message(), HasSubstr("fortran_order"));
}

TEST_F(PythonFixtureTest, NpzErrors) {
  TempDir dir;
  const std::string not_zip = dir.File("junk.npz");
  WriteAll(not_zip, "definitely not a zip archive");
  EXPECT_EQ(ReadNumpyTraces(not_zip, {}).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(ReadNumpyTraces(dir.File("missing.npz"), {}).status().code(), StatusCode::kNotFound);

  // A truncated zip: the central directory is gone.
  const std::string flat = ReadAll(Fx("flat.npz"));
  const std::string cut = dir.File("cut.npz");
  WriteAll(cut, flat.substr(0, flat.size() / 2));
  EXPECT_EQ(ReadNumpyTraces(cut, {}).status().code(), StatusCode::kInvalidArgument);

  // A member whose deflated data were corrupted (inflate or the CRC check fails).
  std::string damaged = ReadAll(Fx("flat_compressed.npz"));
  ASSERT_EQ(damaged.substr(0, 4), "PK\x03\x04");
  const auto u16 = [&](std::size_t at) {
    return static_cast<std::size_t>(static_cast<unsigned char>(damaged[at])) |
           (static_cast<std::size_t>(static_cast<unsigned char>(damaged[at + 1])) << 8);
  };
  const std::size_t first_data = 30 + u16(26) + u16(28);  // after the first local header
  ASSERT_LT(first_data + 8, damaged.size());
  for (std::size_t i = first_data + 2; i < first_data + 8; ++i) {
    damaged[i] = static_cast<char>(damaged[i] ^ 0x5a);
  }
  const std::string bad = dir.File("damaged.npz");
  WriteAll(bad, damaged);
  EXPECT_FALSE(ReadNumpyTraces(bad, {}).ok());
}

TEST_F(PythonFixtureTest, DocsH5pyExampleImports) {
  Hdf5ImportOptions o;
  o.progress = "progress";
  o.gripper = "gripper";
  auto r = ReadHdf5Traces(dir_->File("example.hdf5"), o);
  ASSERT_TRUE(r.ok()) << r.status().ToString();
  ASSERT_EQ(r->size(), 12u);
  for (int i = 0; i < 12; ++i) {
    SCOPED_TRACE(i);
    const bank::TraceData& t = (*r)[static_cast<std::size_t>(i)];
    const int L = 4 + i;
    ASSERT_EQ(t.length, L);
    ASSERT_EQ(t.actions.size(), static_cast<std::size_t>(3 * L));
    ASSERT_EQ(t.keys.size(), static_cast<std::size_t>(3 * L));
    ASSERT_EQ(t.progress.size(), static_cast<std::size_t>(L));
    ASSERT_EQ(t.gripper.size(), static_cast<std::size_t>(L));
    for (int s = 0; s < L; ++s) {
      const auto k = static_cast<std::size_t>(s);
      EXPECT_EQ(t.actions[3 * k], static_cast<float>(0.01 * s + i));
      EXPECT_NEAR(t.actions[3 * k + 1], std::sin(static_cast<double>(s)), 1e-6);
      EXPECT_EQ(t.actions[3 * k + 2], static_cast<float>(-s));
      const double kx = std::cos(0.1 * s), ky = std::sin(0.1 * s), kz = 1.0 + i;
      const double norm = std::sqrt(kx * kx + ky * ky + kz * kz);
      EXPECT_NEAR(t.keys[3 * k], kx / norm, 1e-6);
      EXPECT_NEAR(t.keys[3 * k + 1], ky / norm, 1e-6);
      EXPECT_NEAR(t.keys[3 * k + 2], kz / norm, 1e-6);
      EXPECT_EQ(t.progress[k], static_cast<float>(static_cast<double>(s) / (L - 1)));
      EXPECT_EQ(t.gripper[k], s % 2 == 0 ? 1.0f : 0.0f);
    }
    EXPECT_EQ(t.task, i % 2 == 0 ? "open the drawer" : "close the drawer");
    EXPECT_EQ(t.outcome, i % 3 != 0 ? bank::Outcome::kSuccess : bank::Outcome::kFailure);
    EXPECT_EQ(Meta(t), (json{{"operator", "alice"},
                             {"take", i},
                             {"source_file", "example.hdf5"},
                             {"demo", "demo_" + std::to_string(i)}}));
  }
}

TEST_F(PythonFixtureTest, ReadTraceFileDispatches) {
  TempDir dir;
  TraceFileOptions o;
  o.numpy.task = "dir task";
  o.hdf5.progress = "progress";
  o.hdf5.gripper = "gripper";

  auto npz = ReadTraceFile(Fx("flat.npz"), o);
  ASSERT_TRUE(npz.ok()) << npz.status().ToString();
  ExpectFlatTrace((*npz)[0], "flat.npz");

  std::size_t calls = 0;
  auto npy = ReadTraceFile(Fx("npydir"), o, [&](std::size_t, std::size_t) { ++calls; });
  ASSERT_TRUE(npy.ok()) << npy.status().ToString();
  EXPECT_EQ((*npy)[0].task, "dir task");
  EXPECT_EQ(calls, 1u);

  auto h5 = ReadTraceFile(dir_->File("example.hdf5"), o);
  ASSERT_TRUE(h5.ok()) << h5.status().ToString();
  EXPECT_EQ(h5->size(), 12u);

  // Unknown extensions: by magic.
  const std::string h5_bin = dir.File("traces.bin");
  fs::copy_file(dir_->File("example.hdf5"), h5_bin);
  auto by_magic = ReadTraceFile(h5_bin, o);
  ASSERT_TRUE(by_magic.ok()) << by_magic.status().ToString();
  EXPECT_EQ(by_magic->size(), 12u);
  const std::string npz_dat = dir.File("bundle.dat");
  fs::copy_file(Fx("flat.npz"), npz_dat);
  auto zip_magic = ReadTraceFile(npz_dat, o);
  ASSERT_TRUE(zip_magic.ok()) << zip_magic.status().ToString();
  ExpectFlatTrace((*zip_magic)[0], "bundle.dat");

  const std::string text = dir.File("notes.txt");
  WriteAll(text, "hello");
  EXPECT_EQ(ReadTraceFile(text, o).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(ReadTraceFile(Fx("v2.npy"), o).status().code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(ReadTraceFile(dir.File("missing.h5"), o).status().code(), StatusCode::kNotFound);
  // An .h5 name on a zip: the extension decides, the HDF5 reader refuses it.
  const std::string fake = dir.File("fake.h5");
  fs::copy_file(Fx("flat.npz"), fake);
  EXPECT_EQ(ReadTraceFile(fake, o).status().code(), StatusCode::kInvalidArgument);
}

}  // namespace
}  // namespace traceflow::admin
