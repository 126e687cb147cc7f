// A fresh folder for one test, removed with everything in it when the test is done.
#pragma once

#include <stdlib.h>  // mkdtemp

#include <filesystem>
#include <fstream>
#include <string>
#include <string_view>
#include <system_error>

#include <gtest/gtest.h>

namespace traceflow::testing {

// A folder made by mkdtemp under the system's temp dir ($TMPDIR or /tmp), named
// <prefix>-<suite>.<test>-XXXXXX so that a folder left behind by a killed run says which test
// made it. The destructor removes it and all it holds; a failure to make it fails the test.
class TempDir {
 public:
  explicit TempDir(std::string_view prefix = "traceflow") {
    std::string name(prefix);
    if (const auto* info = ::testing::UnitTest::GetInstance()->current_test_info()) {
      name += std::string("-") + info->test_suite_name() + "." + info->name();
    }
    for (char& c : name) {
      if (c == '/') c = '_';  // parameterized tests are named "Suite/Test/0"
    }
    std::string tmpl = (std::filesystem::temp_directory_path() / (name + "-XXXXXX")).string();
    if (::mkdtemp(tmpl.data()) == nullptr) ADD_FAILURE() << "cannot make a temp folder " << tmpl;
    path_ = tmpl;
  }
  ~TempDir() {
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  TempDir(const TempDir&) = delete;
  TempDir& operator=(const TempDir&) = delete;

  const std::filesystem::path& path() const { return path_; }
  // The path of `name` inside the folder (nothing is created).
  std::string File(const std::string& name) const { return (path_ / name).string(); }
  // Writes `text` to `name` inside the folder, making its parent folders; returns its path.
  std::string Write(const std::string& name, const std::string& text) const {
    const std::filesystem::path p = path_ / name;
    std::filesystem::create_directories(p.parent_path());
    std::ofstream(p, std::ios::binary) << text;
    return p.string();
  }

 private:
  std::filesystem::path path_;
};

}  // namespace traceflow::testing
