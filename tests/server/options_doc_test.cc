// docs/operations.md §2 and deploy/tracebank.toml agree with `tracebank-server --help`:
// every option the binary takes has a row (and a key), every row names a real option, and
// each documented default is the binary's (issue 15: the table had drifted).
#include <algorithm>
#include <cstdio>
#include <fstream>
#include <map>
#include <regex>
#include <set>
#include <sstream>
#include <string>

#include <gtest/gtest.h>

namespace {

std::string ReadFile(const std::string& path) {
  std::ifstream in(path);
  std::stringstream s;
  s << in.rdbuf();
  return s.str();
}

std::string RunHelp() {
  const std::string cmd = std::string(TRACEFLOW_SERVER_BINARY) + " --help";
  FILE* p = popen(cmd.c_str(), "r");
  if (p == nullptr) return "";
  std::string out;
  char buf[4096];
  while (std::size_t n = fread(buf, 1, sizeof buf, p)) out.append(buf, n);
  pclose(p);
  return out;
}

// Option name → default as --help prints it ("" when it has none).
std::map<std::string, std::string> HelpOptions() {
  std::map<std::string, std::string> out;
  const std::string help = RunHelp();
  const std::regex line(R"(^  (?:-\w,)?--([a-z0-9-]+)(?: [A-Z:]+(?: \[[^\]]*\])?(?:\{[^}]*\})?)?(?:=(\S+))?)");
  std::istringstream in(help);
  for (std::string l; std::getline(in, l);) {
    std::smatch m;
    if (std::regex_search(l, m, line)) out[m[1]] = m[2];
  }
  return out;
}

// The first value of a documented default in the help's form: "64 MiB" → bytes,
// true/false → 1/0, backticks dropped.
std::string Normalize(std::string doc) {
  doc.erase(std::remove(doc.begin(), doc.end(), '`'), doc.end());
  std::istringstream in(doc);
  std::string value, unit;
  in >> value >> unit;
  if (value == "true") return "1";
  if (value == "false") return "0";
  if (unit == "MiB") return std::to_string(std::stoll(value) << 20);
  if (unit == "GiB") return std::to_string(std::stoll(value) << 30);
  return value;
}

TEST(OptionsDoc, OperationsTableMatchesTheBinarysHelp) {
  const auto help = HelpOptions();
  ASSERT_GT(help.size(), 15u) << "could not read --help";
  const std::string doc = ReadFile(std::string(TRACEFLOW_SOURCE_DIR) + "/docs/operations.md");
  const std::size_t begin = doc.find("## 2. Configuration");
  ASSERT_NE(begin, std::string::npos);
  const std::string section = doc.substr(begin, doc.find("\n## ", begin + 1) - begin);
  std::map<std::string, std::string> rows;
  const std::regex row(R"(\n\| `([a-z0-9-]+)` \| ([^|]*) \|)");
  for (std::sregex_iterator it(section.begin(), section.end(), row), end; it != end; ++it) {
    rows[(*it)[1]] = (*it)[2];
  }
  const std::set<std::string> not_in_table{"help", "config", "version"};
  for (const auto& [name, def] : help) {
    if (not_in_table.count(name) != 0) continue;
    auto it = rows.find(name);
    ASSERT_NE(it, rows.end()) << "--" << name << " is missing from docs/operations.md §2";
    if (!def.empty()) {
      EXPECT_EQ(Normalize(it->second), def) << "default of --" << name;
    }
  }
  for (const auto& [name, def] : rows) EXPECT_EQ(help.count(name), 1u) << "row `" << name << "` is no option";

  // deploy/tracebank.toml names every option too (commented or not).
  const std::string toml = ReadFile(std::string(TRACEFLOW_SOURCE_DIR) + "/deploy/tracebank.toml");
  for (const auto& [name, def] : help) {
    if (not_in_table.count(name) != 0 || name == "db") continue;
    EXPECT_NE(toml.find(name + " ="), std::string::npos) << name << " is missing from deploy/tracebank.toml";
  }
}

}  // namespace
