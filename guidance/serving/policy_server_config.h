// The traceflow-policy-server config file (JSON, docs/policy-server.md) and the assembly of
// a PolicyService from it: which policy (the packing mock by default), the bank, the
// sidecar (a sidecar config file, docs/sidecar.md, or defaults), the WebSocket address.
//
// Plain values and pure functions (MakeService opens no socket to the bank before a query).
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <string_view>

#include "common/status.h"
#include "guidance/serving/packing_mock_policy.h"
#include "guidance/serving/policy_server.h"
#include "guidance/serving/policy_service.h"

namespace traceflow::serving {

struct PolicyServerConfig {
  std::string host = "127.0.0.1";                     // WebSocket bind address
  int port = 8000;                                    // openpi's default; 0 = a free port
  std::string bank_endpoint;  // the tracebank-server; "" = the sidecar file's, else tcp://127.0.0.1:5555
  std::string bank;           // the bank to retrieve from and record into (required without a sidecar file)
  std::string sidecar_config;                         // a sidecar config file; "" = defaults (below)
  std::string policy = "packing-mock";                // the served policy (only the packing mock is built in)
  int replan_interval = 0;                            // default n_exec; 0 = the policy's (mock: n_exec 5)
  std::uint64_t seed = 1;                             // flow and observation noise of the mock
  std::size_t max_connections = 8;
  std::size_t max_message_bytes = 64u << 20;
  // Sidecar defaults used without a sidecar config file.
  int deadline_ms = 20;           // retrieval budget per query (SPEC §10)
  int session_deadline_ms = 200;  // OpenSession / CloseSession / flush at episode boundaries
  bool record = true;             // record every episode's executed steps into the bank
  PackingMockOptions mock;        // the mock's task / features (defaults: the evaluator's)

  // OK when usable: a bank is named (here or in the sidecar file), port in [0, 65535], deadlines > 0, a known policy.
  Status Validate() const;
};

// Parses the config file's JSON; relative paths resolve against `base_dir`. Unknown keys
// are INVALID_ARGUMENT ("_"-prefixed keys are comments).
Result<PolicyServerConfig> ParsePolicyServerConfig(std::string_view json_text, const std::string& base_dir = ".");
// Reads and parses the file at `path`.
Result<PolicyServerConfig> LoadPolicyServerConfig(const std::string& path);

// Builds the policy and the service of `config` (the sidecar file is read here; its bank
// and endpoint are replaced by the config's when those are set).
Result<std::unique_ptr<PolicyService>> MakeService(const PolicyServerConfig& config);

}  // namespace traceflow::serving
