#include "guidance/serving/policy_server_config.h"

#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>
#include <utility>

#include <nlohmann/json.hpp>

namespace traceflow::serving {

namespace {

using json = nlohmann::json;

Status Bad(const std::string& key, const std::string& what) {
  return Status::InvalidArgument("policy server config: \"" + key + "\" " + what);
}

Status CheckKeys(const json& obj, const std::string& where, std::initializer_list<const char*> allowed) {
  for (auto it = obj.begin(); it != obj.end(); ++it) {
    if (!it.key().empty() && it.key()[0] == '_') continue;
    bool known = false;
    for (const char* a : allowed) known = known || it.key() == a;
    if (!known) return Bad(where + it.key(), "is not a known key");
  }
  return Status::Ok();
}

Status GetString(const json& obj, const char* key, std::string* out) {
  const auto it = obj.find(key);
  if (it == obj.end()) return Status::Ok();
  if (!it->is_string()) return Bad(key, "must be a string");
  *out = it->get<std::string>();
  return Status::Ok();
}

template <typename T>
Status GetInteger(const json& obj, const char* key, const std::string& where, T* out) {
  const auto it = obj.find(key);
  if (it == obj.end()) return Status::Ok();
  if (!it->is_number_integer()) return Bad(where + key, "must be an integer");
  if (std::is_unsigned_v<T> && it->get<std::int64_t>() < 0) return Bad(where + key, "must be >= 0");
  const auto v = it->get<std::int64_t>();
  if (v < static_cast<std::int64_t>(std::numeric_limits<T>::min()) ||
      (std::is_signed_v<T> && v > static_cast<std::int64_t>(std::numeric_limits<T>::max()))) {
    return Bad(where + key, "is out of range");
  }
  *out = static_cast<T>(v);
  return Status::Ok();
}

Status GetBool(const json& obj, const char* key, bool* out) {
  const auto it = obj.find(key);
  if (it == obj.end()) return Status::Ok();
  if (!it->is_boolean()) return Bad(key, "must be true or false");
  *out = it->get<bool>();
  return Status::Ok();
}

Status GetDouble(const json& obj, const char* key, const std::string& where, double* out) {
  const auto it = obj.find(key);
  if (it == obj.end()) return Status::Ok();
  if (!it->is_number()) return Bad(where + key, "must be a number");
  *out = it->get<double>();
  return Status::Ok();
}

std::string Resolve(const std::string& path, const std::string& base_dir) {
  if (path.empty() || std::filesystem::path(path).is_absolute()) return path;
  return (std::filesystem::path(base_dir) / path).string();
}

}  // namespace

Status PolicyServerConfig::Validate() const {
  if (bank.empty() && sidecar_config.empty()) return Bad("bank", "is required (the bank to retrieve from)");
  if (port < 0 || port > 65535) return Bad("port", "must be in [0, 65535]");
  if (deadline_ms <= 0) return Bad("deadline_ms", "must be > 0");
  if (session_deadline_ms <= 0) return Bad("session_deadline_ms", "must be > 0");
  if (policy != "packing-mock") return Bad("policy", "must be \"packing-mock\" (the built-in policy), got \"" + policy + "\"");
  if (replan_interval < 0) return Bad("replan_interval", "must be >= 0");
  if (max_connections < 1) return Bad("max_connections", "must be >= 1");
  return mock.task.Validate().WithContext("policy server config: mock");
}

Result<PolicyServerConfig> ParsePolicyServerConfig(std::string_view json_text, const std::string& base_dir) {
  const json doc = json::parse(json_text, nullptr, /*allow_exceptions=*/false);
  if (doc.is_discarded()) return Status::InvalidArgument("policy server config: not valid JSON");
  if (!doc.is_object()) return Status::InvalidArgument("policy server config: the top level must be an object");
  TF_RETURN_IF_ERROR(CheckKeys(doc, "",
                               {"host", "port", "bank_endpoint", "bank", "sidecar_config", "policy", "replan_interval",
                                "seed", "max_connections", "max_message_bytes", "deadline_ms", "session_deadline_ms",
                                "record", "mock"}));
  PolicyServerConfig c;
  TF_RETURN_IF_ERROR(GetString(doc, "host", &c.host));
  TF_RETURN_IF_ERROR(GetInteger(doc, "port", "", &c.port));
  TF_RETURN_IF_ERROR(GetString(doc, "bank_endpoint", &c.bank_endpoint));
  TF_RETURN_IF_ERROR(GetString(doc, "bank", &c.bank));
  TF_RETURN_IF_ERROR(GetString(doc, "sidecar_config", &c.sidecar_config));
  c.sidecar_config = Resolve(c.sidecar_config, base_dir);
  TF_RETURN_IF_ERROR(GetString(doc, "policy", &c.policy));
  TF_RETURN_IF_ERROR(GetInteger(doc, "replan_interval", "", &c.replan_interval));
  TF_RETURN_IF_ERROR(GetInteger(doc, "seed", "", &c.seed));
  TF_RETURN_IF_ERROR(GetInteger(doc, "max_connections", "", &c.max_connections));
  TF_RETURN_IF_ERROR(GetInteger(doc, "max_message_bytes", "", &c.max_message_bytes));
  TF_RETURN_IF_ERROR(GetInteger(doc, "deadline_ms", "", &c.deadline_ms));
  TF_RETURN_IF_ERROR(GetInteger(doc, "session_deadline_ms", "", &c.session_deadline_ms));
  TF_RETURN_IF_ERROR(GetBool(doc, "record", &c.record));
  if (const auto m = doc.find("mock"); m != doc.end()) {
    if (!m->is_object()) return Bad("mock", "must be an object");
    TF_RETURN_IF_ERROR(CheckKeys(*m, "mock.", {"horizon", "n_exec", "max_steps", "max_speed", "state_dim", "obs_noise",
                                               "projection_seed", "task"}));
    const std::string w = "mock.";
    TF_RETURN_IF_ERROR(GetInteger(*m, "horizon", w, &c.mock.task.horizon));
    TF_RETURN_IF_ERROR(GetInteger(*m, "n_exec", w, &c.mock.task.n_exec));
    TF_RETURN_IF_ERROR(GetInteger(*m, "max_steps", w, &c.mock.task.max_steps));
    TF_RETURN_IF_ERROR(GetDouble(*m, "max_speed", w, &c.mock.task.max_speed));
    TF_RETURN_IF_ERROR(GetInteger(*m, "state_dim", w, &c.mock.features.state_dim));
    TF_RETURN_IF_ERROR(GetDouble(*m, "obs_noise", w, &c.mock.features.obs_noise));
    TF_RETURN_IF_ERROR(GetInteger(*m, "projection_seed", w, &c.mock.features.projection_seed));
    TF_RETURN_IF_ERROR(GetString(*m, "task", &c.mock.task_name));
  }
  return c;
}

Result<PolicyServerConfig> LoadPolicyServerConfig(const std::string& path) {
  std::ifstream in(path);
  if (!in) return Status::NotFound("policy server config: cannot read " + path);
  std::stringstream ss;
  ss << in.rdbuf();
  Result<PolicyServerConfig> c =
      ParsePolicyServerConfig(ss.str(), std::filesystem::path(path).parent_path().string());
  if (!c.ok()) return c.status().WithContext(path);
  return c;
}

Result<std::unique_ptr<PolicyService>> MakeService(const PolicyServerConfig& config) {
  TF_RETURN_IF_ERROR(config.Validate());
  PackingMockOptions mock = config.mock;
  mock.seed = config.seed;
  TF_ASSIGN_OR_RETURN(std::unique_ptr<PackingMockPolicy> policy, PackingMockPolicy::Create(mock));

  PolicyServiceOptions options;
  if (!config.sidecar_config.empty()) {
    TF_ASSIGN_OR_RETURN(options.sidecar, sidecar::LoadSidecarConfig(config.sidecar_config));
  } else {
    options.sidecar.deadline = std::chrono::milliseconds(config.deadline_ms);
    options.sidecar.session_deadline = std::chrono::milliseconds(config.session_deadline_ms);
    options.sidecar.client.deadline = options.sidecar.session_deadline;
    options.sidecar.record = config.record;
  }
  if (!config.bank.empty()) options.sidecar.bank = config.bank;
  if (!config.bank_endpoint.empty()) options.sidecar.client.endpoint = config.bank_endpoint;
  options.replan_interval = config.replan_interval;
  options.seed = config.seed;
  options.max_connections = config.max_connections;
  options.limits.max_bytes = config.max_message_bytes;
  return PolicyService::Create(std::move(options), std::move(policy));
}

}  // namespace traceflow::serving
