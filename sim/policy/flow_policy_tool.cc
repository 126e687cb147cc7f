// flow-policy-tool: loads a FlowPolicy file (--weights) or a retrieval head (--head, through
// bank::RetrievalHead, the bank's own loader), optionally compares it with a fixture of torch
// outputs (sim/training/policy_fixture.py) and times one network evaluation. Prints one
// JSON object; exits 1 on a load error or a fixture mismatch above --tolerance.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <random>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>

#include "bank/retrieval_head.h"
#include "bank/safetensors.h"
#include "sim/policy/flow_policy.h"

namespace {

using traceflow::Status;
using traceflow::sim::FlowPolicy;

int Fail(const std::string& what, const Status& st) {
  std::fprintf(stderr, "flow-policy-tool: %s: %s\n", what.c_str(), st.ToString().c_str());
  return 1;
}

// --head: loads with the bank's loader and compares ApplyBatch with the fixture's z.
int CheckHead(const std::string& path, const std::string& fixture, double tolerance) {
  traceflow::Result<traceflow::bank::RetrievalHead> head = traceflow::bank::RetrievalHead::Load(path);
  if (!head.ok()) return Fail("load head " + path, head.status());
  nlohmann::json out = {{"sha256", head->fingerprint()},
                        {"input_dim", head->input_dim()},
                        {"output_dim", head->output_dim()}};
  bool ok = true;
  if (!fixture.empty()) {
    traceflow::Result<traceflow::bank::SafetensorsFile> f = traceflow::bank::ReadSafetensors(fixture);
    if (!f.ok()) return Fail("read " + fixture, f.status());
    if (f->tensors.count("input") == 0 || f->tensors.count("z") == 0) {
      std::fprintf(stderr, "flow-policy-tool: head fixture lacks 'input' or 'z'\n");
      return 1;
    }
    const auto& x = f->tensors.at("input").values;
    const auto& z = f->tensors.at("z").values;
    const auto in = static_cast<std::size_t>(head->input_dim()), dim = static_cast<std::size_t>(head->output_dim());
    const std::size_t n = x.size() / in;
    if (x.size() != n * in || z.size() != n * dim) {
      std::fprintf(stderr, "flow-policy-tool: head fixture shapes do not match the head\n");
      return 1;
    }
    std::vector<float> got(n * dim);
    const Status st = head->ApplyBatch(x.data(), n, got.data());
    if (!st.ok()) return Fail("apply head", st);
    double max_err = 0.0;
    for (std::size_t i = 0; i < got.size(); ++i) max_err = std::max(max_err, std::abs(static_cast<double>(got[i]) - z[i]));
    out["fixture_rows"] = n;
    out["max_abs_error"] = max_err;
    ok = max_err <= tolerance;
  }
  std::printf("%s\n", out.dump().c_str());
  return ok ? 0 : 1;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"flow-policy-tool: check a flow-matching policy file against torch and time it"};
  std::string weights, head, fixture;
  double tolerance = 1e-5;
  int bench = 0;
  auto* w = app.add_option("--weights", weights, "policy safetensors file");
  auto* h = app.add_option("--head", head, "retrieval-head safetensors file (instead of --weights)");
  w->excludes(h);
  app.add_option("--fixture", fixture, "fixture safetensors (obs, a_t, t, v) from policy_fixture.py");
  app.add_option("--tolerance", tolerance, "largest |v_cpp - v_torch| accepted")->capture_default_str();
  app.add_option("--bench", bench, "time this many single evaluations (0: none)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  if (weights.empty() == head.empty()) {
    std::fprintf(stderr, "flow-policy-tool: give exactly one of --weights and --head (see --help)\n");
    return 2;
  }
  if (!head.empty()) return CheckHead(head, fixture, tolerance);

  traceflow::Result<FlowPolicy> policy = FlowPolicy::Load(weights);
  if (!policy.ok()) return Fail("load " + weights, policy.status());
  const auto& arch = policy->arch();
  nlohmann::json out = {{"sha256", policy->fingerprint()},
                        {"parameters", policy->parameter_count()},
                        {"obs_dim", arch.obs_dim},
                        {"horizon", arch.horizon},
                        {"action_dim", arch.action_dim}};
  bool ok = true;
  if (!fixture.empty()) {
    traceflow::Result<traceflow::bank::SafetensorsFile> f = traceflow::bank::ReadSafetensors(fixture);
    if (!f.ok()) return Fail("read " + fixture, f.status());
    for (const char* name : {"obs", "a_t", "t", "v"}) {
      if (f->tensors.count(name) == 0) {
        std::fprintf(stderr, "flow-policy-tool: fixture lacks tensor '%s'\n", name);
        return 1;
      }
    }
    const auto& obs = f->tensors.at("obs").values;
    const auto& a_t = f->tensors.at("a_t").values;
    const auto& t = f->tensors.at("t").values;
    const auto& v = f->tensors.at("v").values;
    const std::size_t n = t.size(), chunk = static_cast<std::size_t>(arch.chunk_size());
    if (obs.size() != n * static_cast<std::size_t>(arch.obs_dim) || a_t.size() != n * chunk || v.size() != n * chunk) {
      std::fprintf(stderr, "flow-policy-tool: fixture shapes do not match the policy\n");
      return 1;
    }
    double max_err = 0.0;
    std::vector<float> got(chunk);
    for (std::size_t i = 0; i < n; ++i) {
      const Status st = policy->Velocity(obs.data() + i * static_cast<std::size_t>(arch.obs_dim),
                                         a_t.data() + i * chunk, t[i], got.data());
      if (!st.ok()) return Fail("velocity of fixture row " + std::to_string(i), st);
      for (std::size_t j = 0; j < chunk; ++j) {
        max_err = std::max(max_err, std::abs(static_cast<double>(got[j]) - v[i * chunk + j]));
      }
    }
    out["fixture_rows"] = n;
    out["max_abs_error"] = max_err;
    ok = max_err <= tolerance;
  }
  if (bench > 0) {
    std::mt19937 rng(7);
    std::normal_distribution<float> normal;
    std::vector<float> obs(static_cast<std::size_t>(arch.obs_dim)), a(static_cast<std::size_t>(arch.chunk_size())),
        v(a.size());
    for (float& x : obs) x = normal(rng);
    for (float& x : a) x = normal(rng);
    traceflow::Result<traceflow::guidance::VelocityFn> fn = policy->VelocityAt(obs.data());
    if (!fn.ok()) return Fail("VelocityAt", fn.status());
    const auto start = std::chrono::steady_clock::now();
    for (int i = 0; i < bench; ++i) {
      const Status st = (*fn)(a.data(), 0.5f, v.data());
      if (!st.ok()) return Fail("velocity", st);
      a[0] += 1e-3f * v[0];  // a data dependence, so the loop cannot be folded
    }
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    out["bench_evaluations"] = bench;
    out["us_per_evaluation"] = 1e6 * s / bench;
  }
  std::printf("%s\n", out.dump().c_str());
  return ok ? 0 : 1;
}
