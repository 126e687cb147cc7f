// guidance: samples one action chunk from an analytic two-mode flow-matching policy, with
// and without TraceFlow guidance toward a retrieved success window, and prints the
// per-step record (λ, ‖v‖, ‖g+‖, ‖g−‖, ‖g‖, active caps).
//
// The base policy is the exact velocity of an equal mixture of two chunks ("good" and
// "bad"), so it picks either; one retrieved success window sits near "good" and one
// failure window near "bad".
#include <cmath>
#include <cstdio>
#include <random>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>

#include "guidance/euler_sampler.h"
#include "guidance/guidance_field.h"

namespace tg = traceflow::guidance;

namespace {

tg::VelocityFn TwoModePolicy(const std::vector<float>& m0, const std::vector<float>& m1) {
  return [m0, m1](const float* a, float t, float* v) {
    double sq0 = 0.0, sq1 = 0.0;
    for (std::size_t i = 0; i < m0.size(); ++i) {
      const double d0 = a[i] - (1.0 - t) * m0[i], d1 = a[i] - (1.0 - t) * m1[i];
      sq0 += d0 * d0;
      sq1 += d1 * d1;
    }
    // Posterior weight of mode 0, as a logistic of the log-likelihood difference.
    const double w0 = 1.0 / (1.0 + std::exp((sq0 - sq1) / (2.0 * t * t)));
    for (std::size_t i = 0; i < m0.size(); ++i) {
      const double mean = w0 * m0[i] + (1.0 - w0) * m1[i];
      v[i] = static_cast<float>((a[i] - mean) / t);
    }
    return traceflow::Status::Ok();
  };
}

double Distance(const std::vector<float>& x, const std::vector<float>& y) {
  double s = 0.0;
  for (std::size_t i = 0; i < x.size(); ++i) s += (x[i] - y[i]) * (x[i] - y[i]);
  return std::sqrt(s);
}

void PrintRecords(const char* title, const std::vector<tg::StepRecord>& records) {
  std::printf("%s\n", title);
  std::printf("  %5s %7s %8s %8s %8s %8s  %s\n", "t", "lambda", "|v|", "|g+|", "|g-|", "|g|", "caps (+ - total)");
  for (const tg::StepRecord& r : records) {
    std::printf("  %5.2f %7.4f %8.4f %8.4f %8.4f %8.4f  %c %c %c\n", r.t, r.lambda, r.v_norm, r.g_pos_norm,
                r.g_neg_norm, r.g_norm, r.cap_pos ? 'x' : '.', r.cap_neg ? 'x' : '.', r.cap_total ? 'x' : '.');
  }
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"Sample one action chunk with and without TraceFlow guidance and print the per-step record."};
  unsigned seed = 3;
  int horizon = 10, robot_dim = 7, steps = 10;
  std::string mode = "bounded";
  app.add_option("--seed", seed, "random seed of the layout and the noise")->capture_default_str();
  app.add_option("--horizon", horizon, "H: actions per chunk")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--robot-dim", robot_dim, "d_robot: action dimension")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--steps", steps, "Euler steps")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--mode", mode, "guidance mode: bounded or direct")->capture_default_str();
  CLI11_PARSE(app, argc, argv);

  tg::GuidanceConfig config;
  config.steps = steps;
  auto parsed_mode = tg::ParseGuidanceMode(mode);
  if (!parsed_mode.ok()) {
    std::fprintf(stderr, "error: %s\n", parsed_mode.status().ToString().c_str());
    return 2;
  }
  config.mode = *parsed_mode;
  const tg::ChunkShape shape{horizon, robot_dim, robot_dim};

  std::mt19937 rng(seed);
  std::normal_distribution<float> normal(0.0f, 1.0f);
  std::vector<float> good(shape.size()), bad(shape.size()), success(shape.size()), failure(shape.size()),
      noise(shape.size());
  for (std::size_t i = 0; i < shape.size(); ++i) {
    good[i] = 0.5f * normal(rng);
    bad[i] = 0.5f * normal(rng);
    success[i] = good[i] + 0.05f * normal(rng);
    failure[i] = bad[i] + 0.05f * normal(rng);
  }
  for (float& x : noise) x = normal(rng);
  const float similarity = 0.92f;

  auto sampler = tg::EulerSampler::Create(config, shape);
  auto field = tg::GuidanceField::Create(config, shape, {success.data(), &similarity, 1}, {failure.data(), nullptr, 1});
  if (!sampler.ok() || !field.ok()) {
    std::fprintf(stderr, "error: %s\n", (sampler.ok() ? field.status() : sampler.status()).ToString().c_str());
    return 1;
  }
  const tg::VelocityFn policy = TwoModePolicy(good, bad);
  std::vector<float> base(shape.size()), guided(shape.size());
  std::vector<tg::StepRecord> base_records, guided_records;
  traceflow::Status s = sampler->Sample(policy, noise.data(), nullptr, base.data(), &base_records);
  if (s.ok()) s = sampler->Sample(policy, noise.data(), &*field, guided.data(), &guided_records);
  if (!s.ok()) {
    std::fprintf(stderr, "error: %s\n", s.ToString().c_str());
    return 1;
  }

  std::printf("chunk H=%d d=%d, %d Euler steps, mode %s, seed %u\n\n", horizon, robot_dim, steps, mode.c_str(), seed);
  PrintRecords("base policy (no guidance):", base_records);
  PrintRecords("\nTraceFlow guidance (1 success window near 'good', 1 failure window near 'bad'):", guided_records);
  std::printf("\n%-10s %14s %14s\n", "", "dist to good", "dist to bad");
  std::printf("%-10s %14.4f %14.4f\n", "base", Distance(base, good), Distance(base, bad));
  std::printf("%-10s %14.4f %14.4f\n", "guided", Distance(guided, good), Distance(guided, bad));

  // The same comparison over many noises: how often the chunk lands on the success mode.
  const int trials = 500;
  int base_good = 0, guided_good = 0;
  for (int trial = 0; trial < trials; ++trial) {
    for (float& x : noise) x = normal(rng);
    s = sampler->Sample(policy, noise.data(), nullptr, base.data(), nullptr);
    if (s.ok()) s = sampler->Sample(policy, noise.data(), &*field, guided.data(), nullptr);
    if (!s.ok()) {
      std::fprintf(stderr, "error: %s\n", s.ToString().c_str());
      return 1;
    }
    base_good += Distance(base, good) < Distance(base, bad);
    guided_good += Distance(guided, good) < Distance(guided, bad);
  }
  std::printf("\nover %d noises, chunks that land on the success mode: base %d, guided %d\n", trials, base_good,
              guided_good);
  return 0;
}
