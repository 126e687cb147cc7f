// FlowPolicy: the MuJoCo packing task's frozen base policy, a flow-matching network trained
// by sim/training/train_policy.py and run here in float32 with Eigen (docs/mujoco-policy.md).
// Two architectures ("traceflow.arch"):
//
//   flow_mlp:     v(obs, A_t, t) = L_{n-1}( GELU( ... GELU( L_0([norm(obs), vec(A_t), temb(t)]) ) ) )
//   flow_objects: the object-centric network over the 32-float packing observation: one token
//                 per object in the gripper's and the target's frame, shared token weights,
//                 an attention over the tokens (formula in flow_policy.cc, torch twin in
//                 sim/training/flow_model.py: FlowObjects)
//
// openpi's path and time convention (SPEC §2.5): A_t = t·ε + (1 − t)·A_0, t = 1 is noise,
// t = 0 the action chunk, v ≈ ε − A_0; the Euler sampler steps A ← A − Δt·v. Chunks and
// velocities live in the policy's normalized action coordinates (action_normalizer()).
//
// Threads: a loaded FlowPolicy is immutable; Velocity() is const and may run concurrently.
// The function returned by VelocityAt() keeps scratch buffers: one thread at a time, and the
// policy must outlive it. NaN/Inf in an observation, a chunk or t is INVALID_ARGUMENT.
#pragma once

#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include <Eigen/Core>

#include "bank/safetensors.h"
#include "common/status.h"
#include "guidance/euler_sampler.h"
#include "guidance/normalizer.h"

namespace traceflow::sim {

// Metadata keys of a policy file (string values, as safetensors requires). Every key is
// required; any other "traceflow." key is refused (a newer format must not load silently).
inline constexpr char kPolicyMetaArch[] = "traceflow.arch";             // "flow_mlp" or "flow_objects"
inline constexpr char kPolicyMetaObsDim[] = "traceflow.obs_dim";        // observation floats
inline constexpr char kPolicyMetaHorizon[] = "traceflow.horizon";       // H
inline constexpr char kPolicyMetaActionDim[] = "traceflow.action_dim";  // d
inline constexpr char kPolicyMetaHiddenDim[] = "traceflow.hidden_dim";  // width of hidden layers
inline constexpr char kPolicyMetaDepth[] = "traceflow.depth";           // flow_mlp: Linear layers, >= 2
inline constexpr char kPolicyMetaObsLayout[] = "traceflow.obs_layout";  // flow_objects: "packing32"
inline constexpr char kPolicyMetaTimeDim[] = "traceflow.time_dim";      // sin-cos embedding, even
inline constexpr char kPolicyMetaTimeMinPeriod[] = "traceflow.time_min_period";  // openpi: 4e-3
inline constexpr char kPolicyMetaTimeMaxPeriod[] = "traceflow.time_max_period";  // openpi: 4.0
inline constexpr char kPolicyMetaGelu[] = "traceflow.gelu";                      // "erf" (nn.GELU())
inline constexpr char kPolicyMetaActionNorm[] = "traceflow.action_norm";         // "zscore" or "quantile"
// openpi norm_stats.json text: {"norm_stats": {"actions": {...}, "state": {mean, std}}};
// "state" z-scores the observation, "actions" defines action_normalizer().
inline constexpr char kPolicyMetaNormStats[] = "traceflow.norm_stats";

enum class FlowArchKind { kMlp, kObjects };

struct FlowPolicyArch {
  FlowArchKind kind = FlowArchKind::kMlp;
  int obs_dim = 0;
  int horizon = 0;
  int action_dim = 0;
  int hidden_dim = 0;
  int depth = 0;     // flow_mlp: number of Linear layers (layers.0 .. layers.{depth-1}); flow_objects: 0
  int time_dim = 0;  // even; first half sin, second half cos
  double time_min_period = 4e-3;
  double time_max_period = 4.0;
  // flow_mlp: floats of the first layer's input: obs_dim + horizon·action_dim + time_dim.
  int input_dim() const { return obs_dim + horizon * action_dim + time_dim; }
  // Floats of a chunk: horizon·action_dim.
  int chunk_size() const { return horizon * action_dim; }
};

// flow_objects' packing32 observation: 4 objects, 16 global and 15 token features.
inline constexpr int kPackingObsDim = 32;
inline constexpr int kPackingObjects = 4;
inline constexpr int kPackingGlobalDim = 16;
inline constexpr int kPackingTokenDim = 15;

// openpi's sin-cos time embedding (posemb_sincos), computed in double and rounded once:
// period_i = min·(max/min)^(i/(half−1)), out[i] = sin(2πt/period_i), out[half+i] = cos(...).
void TimeEmbedding(double t, int dim, double min_period, double max_period, float* out);

class FlowPolicy {
 public:
  // Reads and validates a policy file. INVALID_ARGUMENT (naming the key or tensor) on a
  // missing, malformed or unknown "traceflow." key, a missing or extra tensor, a shape
  // that disagrees with the metadata, a NaN/Inf weight, or norm stats of the wrong length
  // or a negative std. Container errors as bank::ReadSafetensors (NOT_FOUND, DATA_LOSS...).
  static Result<FlowPolicy> Load(const std::string& path);
  // Builds a policy from a parsed file; fingerprint() is file.sha256.
  static Result<FlowPolicy> FromFile(const bank::SafetensorsFile& file);

  const FlowPolicyArch& arch() const { return arch_; }
  // Lowercase hex SHA-256 of the weights file.
  const std::string& fingerprint() const { return fingerprint_; }
  // The normalizer that maps robot-unit actions to the flow's coordinates and back.
  const guidance::Normalizer& action_normalizer() const { return action_normalizer_; }
  // Number of parameters (weights and biases).
  std::int64_t parameter_count() const;

  // v = velocity at raw observation `obs` (obs_dim floats), chunk `a_t` (H×d, normalized
  // coordinates) and solver time t ∈ [0, 1]; writes H×d floats to `v`.
  // INVALID_ARGUMENT on NaN/Inf input, t outside [0, 1], or a non-finite result.
  Status Velocity(const float* obs, const float* a_t, float t, float* v) const;

  // The base velocity at one observation, for guidance::EulerSampler and the sidecar:
  // normalizes `obs` and folds it into the first layer once, so each Euler step costs only
  // the chunk and time part. INVALID_ARGUMENT on NaN/Inf in `obs`. The returned function
  // holds scratch (one thread at a time) and a pointer to this policy (which must outlive it
  // and stay where it is: do not move the policy while a returned function is in use).
  Result<guidance::VelocityFn> VelocityAt(const float* obs) const;

 private:
  using RowMatrix = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

  FlowPolicy()
      : action_normalizer_(guidance::Normalizer::Identity(1)),
        obs_normalizer_(guidance::Normalizer::Identity(1)) {}
  struct ObjectsNet;  // flow_objects weights (flow_policy.cc)
  // What one observation contributes, computed once per query. flow_mlp: `first` =
  // W0_obs · norm(obs) + b0. flow_objects: `first` = the context layer's observation part,
  // `tokens` (H × 4) the token layer's, `zt` (15 × 4) the normalized token features.
  struct ObservationTerms {
    Eigen::VectorXf first;
    Eigen::MatrixXf tokens;
    Eigen::MatrixXf zt;
  };
  // Scratch of one evaluation.
  struct Scratch {
    Eigen::VectorXf h, g, c, y;
    Eigen::MatrixXf e;
    std::vector<float> temb, input;
  };
  Status ObservationTerm(const float* obs, ObservationTerms* out) const;
  // The rest of the network from those terms.
  Status Forward(const ObservationTerms& terms, const float* a_t, float t, Scratch* s, float* v) const;
  void ForwardMlp(const ObservationTerms& terms, const float* a_t, Scratch* s) const;
  void ForwardObjects(const ObservationTerms& terms, const float* a_t, Scratch* s) const;
  static Status LoadObjects(const bank::SafetensorsFile& file, FlowPolicy* p);

  FlowPolicyArch arch_;
  std::string fingerprint_;
  guidance::Normalizer action_normalizer_;
  guidance::Normalizer obs_normalizer_;
  RowMatrix w0_obs_, w0_act_, w0_time_;  // column blocks of layers.0.weight
  Eigen::VectorXf b0_;
  std::vector<RowMatrix> w_;  // layers.1 .. layers.{depth-1}, PyTorch layout [out, in]
  std::vector<Eigen::VectorXf> b_;
  std::shared_ptr<const ObjectsNet> objects_;  // flow_objects only (immutable, shared by copies)
};

}  // namespace traceflow::sim
