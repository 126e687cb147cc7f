// ServedPolicy: what a C++ policy plugs into the policy server (docs/policy-server.md). The
// policy turns one observation (the request map of SPEC §11 without its traceflow/* keys)
// into the retrieval head's input (or a token) and its base velocity function v_base(A_t, t);
// the server does the rest: retrieval, guidance and the Euler loop (the Sidecar), the
// unnormalization to robot units, the episodes and the wire.
//
// Thread safety: the server calls a policy from its one serving thread only; a policy need
// not be thread-safe.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "common/status.h"
#include "guidance/euler_sampler.h"
#include "guidance/guidance_config.h"
#include "guidance/normalizer.h"
#include "proto/openpi/openpi_wire.h"

namespace traceflow::serving {

// What the server needs to know about a policy, fixed for its lifetime.
struct PolicyInfo {
  std::string name;             // reported in the metadata ("policy")
  guidance::ChunkShape shape;   // H, d (the model's, e.g. padded to 32), d_robot
  // The policy's own action normalizer (openpi's norm_stats): chunks come out of the sampler
  // in normalized units; the server unnormalizes the first d_robot columns for the reply.
  guidance::NormalizationKind normalization = guidance::NormalizationKind::kIdentity;
  guidance::NormStats norm_stats;
  int replan_interval = 1;      // rows executed per chunk when the client does not say (n_exec)
  std::string default_task;     // the task when a request names none (no traceflow/task, no prompt)
  int gripper_column = -1;      // the robot action column of the gripper, -1 none (recorded per step)
  openpi::Value metadata = openpi::Value::Map();  // extra metadata keys sent on connect
};

// Where a query sits in its episode.
struct EpisodeContext {
  std::string episode;            // the client's traceflow/episode ("" when it sends none)
  std::string task;
  std::uint64_t episode_index = 0;  // episodes served so far by the server (a seed for the policy)
  std::int64_t query_index = 0;     // queries of this episode before this one
};

// One observation, prepared for the sampler.
struct PreparedQuery {
  std::vector<float> head_input;  // the retrieval head's raw input (the bank applies the head); or
  std::vector<float> token;       // a unit retrieval token (the sidecar config names its fingerprint)
  guidance::VelocityFn velocity;  // v_base(A_t, t) over H×d; must own what it captures
  std::vector<float> noise;       // A_1 (H×d); empty: the server draws N(0, 1)
};

class ServedPolicy {
 public:
  virtual ~ServedPolicy() = default;
  // The policy's fixed description.
  virtual const PolicyInfo& info() const = 0;
  // Prepares one observation. INVALID_ARGUMENT (naming the key) for a missing or unusable
  // observation key; NaN/Inf in the observation must be refused here.
  virtual Result<PreparedQuery> Prepare(const openpi::Value& observation, const EpisodeContext& context) = 0;
};

}  // namespace traceflow::serving
