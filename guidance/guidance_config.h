// GuidanceConfig: the TraceFlow guidance parameters (SPEC §2), with the paper's reference
// bounded configuration as defaults, and ChunkShape: the H×d layout of an action chunk.
//
// Plain values; safe to copy and share between threads.
#pragma once

#include <cstddef>
#include <string>
#include <string_view>

#include "common/status.h"

namespace traceflow::guidance {

// `bounded` caps each term and their sum relative to ‖v_base‖; `direct` adds g+ + g−.
enum class GuidanceMode { kBounded, kDirect };

// Returns "bounded" or "direct".
std::string_view GuidanceModeName(GuidanceMode mode);
// Parses "bounded" / "direct"; INVALID_ARGUMENT otherwise.
Result<GuidanceMode> ParseGuidanceMode(std::string_view name);

// Numeric ranges that keep every quantity of the field a finite float (docs/guidance.md,
// "Numeric range"). Chunks, velocities and windows are in the policy's normalized action
// coordinates, where values are O(1): a value beyond ±1e9 means something upstream broke.
inline constexpr float kMaxGuidanceMagnitude = 1e9f;  // |A_t|, |v|, |window| entries
inline constexpr float kMinSigma = 1e-6f;             // σ± range
inline constexpr float kMaxSigma = 1e6f;
inline constexpr float kMaxGain = 1e6f;               // λ_max, β−, temperature at most

struct GuidanceConfig {
  int steps = 10;              // Euler steps from t = 1 to t = 0; Δt = 1/steps
  int k_pos = 16;              // K+: success windows asked of the bank
  int k_neg = 8;               // K−: failure windows asked of the bank
  float sigma_pos = 0.30f;     // σ+: success kernel width, normalized action units
  float sigma_neg = 0.30f;     // σ−: failure kernel width, normalized action units
  float lambda_max = 0.20f;    // λ(1): guidance strength at t = 1
  float beta_neg = 0.10f;      // β−: weight of the failure (repulsion) term
  float t_cut = 0.30f;         // λ(t) = 0 for t <= t_cut: late steps run on the base flow alone
  float c_pos = 0.20f;         // cap of ‖g+‖ relative to ‖v_base‖ (dimensionless)
  float c_neg = 0.10f;         // cap of ‖g−‖ relative to ‖v_base‖
  float c_total = 0.20f;       // cap of ‖g+ + g−‖ relative to ‖v_base‖
  float temperature = 10.0f;   // success prior w_i = softmax_i(temperature · a_i)
  GuidanceMode mode = GuidanceMode::kBounded;
  // Beyond the paper (docs/guidance.md, "Similarity-scaled caps"; 0 = the paper's fixed
  // caps): per query, c_pos and c_total are multiplied by
  //   1 + trust_gain · clip((ā − trust_similarity) / (1 − trust_similarity), 0, 1),
  // ā the prior-weighted mean cosine similarity of the success windows: the caps open only
  // when the bank's successes match the query closely (scenes that repeat). c_neg stays.
  float trust_gain = 0.0f;        // dimensionless, >= 0
  float trust_similarity = 0.9f;  // similarity below which the caps stay the paper's, [-1, 1)

  // OK when every field is in range: steps >= 1, k >= 0, σ in [1e-6, 1e6],
  // 0 <= λ_max, β−, temperature, trust_gain <= 1e6, 0 <= t_cut < 1, caps >= 0,
  // -1 <= trust_similarity < 1, all finite. INVALID_ARGUMENT otherwise,
  // naming the field and its value.
  Status Validate() const;

  // λ(t) = λ_max (t − t_cut)/(1 − t_cut) for t > t_cut, else exactly 0.
  float Lambda(float t) const;
};

// Named configurations, each written once (docs/guidance.md, "Presets"):
//   "reference"  the paper's reference bounded configuration (the defaults above);
//   "realworld"  the paper's real-world setting: K+/K− = 8/8 and total cap c = 0.10, all
//                else as reference (used there with a T-Dense5 head).
// INVALID_ARGUMENT for another name.
Result<GuidanceConfig> GuidancePreset(std::string_view name);

// Sets one field from "key=value", the key a GuidanceConfig field name (steps, k_pos, k_neg,
// sigma_pos, sigma_neg, lambda_max, beta_neg, t_cut, c_pos, c_neg, c_total, temperature,
// trust_gain, trust_similarity, mode). INVALID_ARGUMENT, naming the text, for an unknown key or a value that is not a whole
// number / finite number / mode name; ranges are checked by Validate().
Status ApplyGuidanceSetting(std::string_view key_value, GuidanceConfig* config);

// The layout of an action chunk A ∈ R^{H×d}, row-major; guidance acts on the first
// d_robot columns (the "active block"), padded columns get none.
struct ChunkShape {
  int horizon = 0;      // H: actions per chunk
  int dim = 0;          // d: the model's action dimension (openpi pads to 32)
  int robot_dim = 0;    // d_robot <= d: the robot's own action dimension

  // Floats in one chunk (H·d).
  std::size_t size() const { return static_cast<std::size_t>(horizon) * static_cast<std::size_t>(dim); }
  // OK when H >= 1, d >= 1 and 1 <= d_robot <= d.
  Status Validate() const;
};

}  // namespace traceflow::guidance
