#include "guidance/sidecar/sidecar_config.h"

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <set>
#include <sstream>
#include <utility>

#include <nlohmann/json.hpp>

#include "common/client_id.h"

namespace traceflow::sidecar {
namespace {

using nlohmann::json;
using std::chrono::milliseconds;

Status CheckKeys(const json& obj, const std::string& where, std::initializer_list<const char*> allowed) {
  const std::set<std::string> ok(allowed.begin(), allowed.end());
  for (const auto& [k, v] : obj.items()) {
    if (!k.empty() && k[0] == '_') continue;  // "_comment" and friends
    if (ok.count(k) == 0) {
      std::string list;
      for (const auto& a : ok) list += (list.empty() ? "" : ", ") + a;
      return Status::InvalidArgument("sidecar config: unknown key '" + where + k + "' (known: " + list + ")");
    }
  }
  return Status::Ok();
}

Status GetString(const json& obj, const char* key, const std::string& where, std::string* out) {
  const auto it = obj.find(key);
  if (it == obj.end()) return Status::Ok();
  if (!it->is_string())
    return Status::InvalidArgument("sidecar config: " + where + key + " must be a string");
  *out = it->get<std::string>();
  return Status::Ok();
}

Status GetBool(const json& obj, const char* key, const std::string& where, bool* out) {
  const auto it = obj.find(key);
  if (it == obj.end()) return Status::Ok();
  if (!it->is_boolean())
    return Status::InvalidArgument("sidecar config: " + where + key + " must be true or false");
  *out = it->get<bool>();
  return Status::Ok();
}

Status GetInt(const json& obj, const char* key, const std::string& where, int* out) {
  const auto it = obj.find(key);
  if (it == obj.end()) return Status::Ok();
  if (!it->is_number_integer())
    return Status::InvalidArgument("sidecar config: " + where + key + " must be an integer");
  const auto v = it->get<std::int64_t>();
  if (v < std::numeric_limits<int>::min() || v > std::numeric_limits<int>::max()) {
    return Status::InvalidArgument("sidecar config: " + where + key + " is out of range");
  }
  *out = static_cast<int>(v);
  return Status::Ok();
}

Status GetFloat(const json& obj, const char* key, const std::string& where, float* out) {
  const auto it = obj.find(key);
  if (it == obj.end()) return Status::Ok();
  if (!it->is_number())
    return Status::InvalidArgument("sidecar config: " + where + key + " must be a number");
  *out = static_cast<float>(it->get<double>());
  return Status::Ok();
}

Status GetMillis(const json& obj, const char* key, const std::string& where, milliseconds* out) {
  int v = static_cast<int>(out->count());
  TF_RETURN_IF_ERROR(GetInt(obj, key, where, &v));
  *out = milliseconds(v);
  return Status::Ok();
}

Result<std::string> ReadFile(const std::string& path, const std::string& what) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status::NotFound("cannot read " + what + " " + path);
  std::stringstream buf;
  buf << in.rdbuf();
  return buf.str();
}

std::string Resolve(const std::string& base_dir, const std::string& path) {
  if (path.empty() || std::filesystem::path(path).is_absolute()) return path;
  return (std::filesystem::path(base_dir) / path).string();
}

Status ParseGuidance(const json& g, guidance::GuidanceConfig* c) {
  if (!g.is_object()) return Status::InvalidArgument("sidecar config: guidance must be an object");
  TF_RETURN_IF_ERROR(CheckKeys(g, "guidance.",
                               {"preset", "steps", "k_pos", "k_neg", "sigma_pos", "sigma_neg", "lambda_max",
                                "beta_neg", "t_cut", "c_pos", "c_neg", "c_total", "temperature", "trust_gain",
                                "trust_similarity", "mode"}));
  const std::string w = "guidance.";
  // A named preset first (guidance_config.h), then the fields given beside it override it.
  std::string preset;
  TF_RETURN_IF_ERROR(GetString(g, "preset", w, &preset));
  if (!preset.empty()) {
    TF_ASSIGN_OR_RETURN(*c, guidance::GuidancePreset(preset));
  }
  TF_RETURN_IF_ERROR(GetInt(g, "steps", w, &c->steps));
  TF_RETURN_IF_ERROR(GetInt(g, "k_pos", w, &c->k_pos));
  TF_RETURN_IF_ERROR(GetInt(g, "k_neg", w, &c->k_neg));
  TF_RETURN_IF_ERROR(GetFloat(g, "sigma_pos", w, &c->sigma_pos));
  TF_RETURN_IF_ERROR(GetFloat(g, "sigma_neg", w, &c->sigma_neg));
  TF_RETURN_IF_ERROR(GetFloat(g, "lambda_max", w, &c->lambda_max));
  TF_RETURN_IF_ERROR(GetFloat(g, "beta_neg", w, &c->beta_neg));
  TF_RETURN_IF_ERROR(GetFloat(g, "t_cut", w, &c->t_cut));
  TF_RETURN_IF_ERROR(GetFloat(g, "c_pos", w, &c->c_pos));
  TF_RETURN_IF_ERROR(GetFloat(g, "c_neg", w, &c->c_neg));
  TF_RETURN_IF_ERROR(GetFloat(g, "c_total", w, &c->c_total));
  TF_RETURN_IF_ERROR(GetFloat(g, "temperature", w, &c->temperature));
  TF_RETURN_IF_ERROR(GetFloat(g, "trust_gain", w, &c->trust_gain));
  TF_RETURN_IF_ERROR(GetFloat(g, "trust_similarity", w, &c->trust_similarity));
  std::string mode(guidance::GuidanceModeName(c->mode));
  TF_RETURN_IF_ERROR(GetString(g, "mode", w, &mode));
  TF_ASSIGN_OR_RETURN(c->mode, guidance::ParseGuidanceMode(mode));
  return Status::Ok();
}

// "action_transforms": {"openpi_config_family": ..., "sign_flip": [...], "aloha_gripper": [...],
// "delta_mask": [...] | "make_bool_mask": [...]} (docs/sidecar.md). The family's chain first;
// the fields given beside it replace its fields.
Status ParseActionTransforms(const json& a, guidance::ActionTransformConfig* c) {
  const std::string w = "action_transforms.";
  if (!a.is_object()) return Status::InvalidArgument("sidecar config: action_transforms must be an object");
  TF_RETURN_IF_ERROR(
      CheckKeys(a, w, {"openpi_config_family", "sign_flip", "aloha_gripper", "delta_mask", "make_bool_mask"}));
  std::string family;
  TF_RETURN_IF_ERROR(GetString(a, "openpi_config_family", w, &family));
  if (!family.empty()) {
    auto preset = guidance::OpenpiFamilyTransforms(family);
    if (!preset.ok()) return preset.status().WithContext("sidecar config: " + w + "openpi_config_family");
    *c = std::move(preset).value();
  }
  if (const auto it = a.find("sign_flip"); it != a.end()) {
    if (!it->is_array()) return Status::InvalidArgument("sidecar config: " + w + "sign_flip must be an array of 1 / -1");
    c->sign_flip.clear();
    for (const auto& x : *it) {
      if (!x.is_number() || (x.get<double>() != 1.0 && x.get<double>() != -1.0)) {
        return Status::InvalidArgument("sidecar config: " + w + "sign_flip entries must be 1 or -1");
      }
      c->sign_flip.push_back(static_cast<float>(x.get<double>()));
    }
  }
  if (const auto it = a.find("aloha_gripper"); it != a.end()) {
    if (!it->is_array())
      return Status::InvalidArgument("sidecar config: " + w + "aloha_gripper must be an array of robot columns");
    c->aloha_gripper.clear();
    for (const auto& x : *it) {
      if (!x.is_number_integer() || x.get<std::int64_t>() < 0 || x.get<std::int64_t>() > (1 << 20)) {
        return Status::InvalidArgument("sidecar config: " + w + "aloha_gripper entries must be column indices >= 0");
      }
      c->aloha_gripper.push_back(static_cast<int>(x.get<std::int64_t>()));
    }
  }
  const bool has_mask = a.contains("delta_mask"), has_dims = a.contains("make_bool_mask");
  if (has_mask && has_dims) {
    return Status::InvalidArgument("sidecar config: give " + w + "delta_mask or " + w + "make_bool_mask, not both");
  }
  if (has_mask) {
    const json& m = a["delta_mask"];
    if (!m.is_array()) return Status::InvalidArgument("sidecar config: " + w + "delta_mask must be an array of booleans");
    c->delta_mask.clear();
    for (const auto& x : m) {
      if (!x.is_boolean()) return Status::InvalidArgument("sidecar config: " + w + "delta_mask must be an array of booleans");
      c->delta_mask.push_back(x.get<bool>());
    }
  }
  if (has_dims) {
    const json& m = a["make_bool_mask"];
    if (!m.is_array())
      return Status::InvalidArgument("sidecar config: " + w + "make_bool_mask must be an array of integers");
    std::vector<int> dims;
    for (const auto& x : m) {
      if (!x.is_number_integer() || std::llabs(x.get<std::int64_t>()) > (1 << 20)) {
        return Status::InvalidArgument("sidecar config: " + w +
                                       "make_bool_mask must be an array of integers (openpi's make_bool_mask(*dims))");
      }
      dims.push_back(static_cast<int>(x.get<std::int64_t>()));
    }
    c->delta_mask = guidance::MakeBoolMask(dims);
  }
  return Status::Ok();
}

}  // namespace

Status SidecarConfig::Validate() const {
  if (bank.empty()) return Status::InvalidArgument("sidecar config: bank is empty");
  TF_RETURN_IF_ERROR(shape.Validate().WithContext("sidecar config"));
  TF_RETURN_IF_ERROR(guidance.Validate());
  if (deadline.count() <= 0) return Status::InvalidArgument("sidecar config: deadline_ms must be > 0");
  if (session_deadline.count() <= 0)
    return Status::InvalidArgument("sidecar config: session_deadline_ms must be > 0");
  if (breaker_probe_interval.count() <= 0 || breaker_max_probe_interval < breaker_probe_interval) {
    return Status::InvalidArgument(
        "sidecar config: breaker.probe_interval_ms must be > 0 and <= breaker.max_probe_interval_ms");
  }
  if (breaker_deadline_misses < 0) {
    return Status::InvalidArgument("sidecar config: breaker.deadline_misses must be >= 0");
  }
  if (report_interval.count() < 0) return Status::InvalidArgument("sidecar config: report_interval_ms must be >= 0");
  if (!client_id.empty() && !ValidClientId(client_id)) {
    return Status::InvalidArgument("sidecar config: client_id '" + client_id +
                                   "' must be 1-128 characters of [A-Za-z0-9_.:@/-]");
  }
  if (scope == RetrievalScope::kSameTask && !use_session) {
    return Status::InvalidArgument("sidecar config: scope same_task needs a session (use_session = true)");
  }
  if (gripper_column < -1 || gripper_column >= shape.robot_dim) {
    return Status::InvalidArgument("sidecar config: gripper_column " + std::to_string(gripper_column) +
                                   " must be -1 or a robot action column in [0, " + std::to_string(shape.robot_dim) +
                                   ")");
  }
  if (scope == RetrievalScope::kTasks && tasks.empty()) {
    return Status::InvalidArgument("sidecar config: scope tasks needs a non-empty tasks list");
  }
  TF_RETURN_IF_ERROR(guidance::Normalizer::FromStats(normalization, norm_stats, shape.robot_dim)
                         .status()
                         .WithContext("sidecar config: normalizer"));
  TF_RETURN_IF_ERROR(guidance::ActionTransform::Create(action_transforms, shape.robot_dim)
                         .status()
                         .WithContext("sidecar config"));
  return Status::Ok();
}

Result<SidecarConfig> ParseSidecarConfig(std::string_view json_text, const std::string& base_dir) {
  const json doc = json::parse(json_text, nullptr, /*allow_exceptions=*/false);
  if (doc.is_discarded()) return Status::InvalidArgument("sidecar config: not valid JSON");
  if (!doc.is_object()) return Status::InvalidArgument("sidecar config: the top level must be an object");
  TF_RETURN_IF_ERROR(CheckKeys(
      doc, "",
      {"endpoint", "bank", "task", "deadline_ms", "session_deadline_ms", "use_session", "record",
       "gripper_column", "scope", "tasks", "token_fingerprint", "retries", "reconnect_interval_ms", "chunk", "guidance", "normalizer", "curve",
       "breaker", "action_transforms", "client_id", "report_interval_ms"}));
  SidecarConfig c;
  TF_RETURN_IF_ERROR(GetString(doc, "endpoint", "", &c.client.endpoint));
  TF_RETURN_IF_ERROR(GetString(doc, "bank", "", &c.bank));
  TF_RETURN_IF_ERROR(GetString(doc, "task", "", &c.task));
  TF_RETURN_IF_ERROR(GetMillis(doc, "deadline_ms", "", &c.deadline));
  TF_RETURN_IF_ERROR(GetMillis(doc, "session_deadline_ms", "", &c.session_deadline));
  TF_RETURN_IF_ERROR(GetBool(doc, "use_session", "", &c.use_session));
  TF_RETURN_IF_ERROR(GetBool(doc, "record", "", &c.record));
  TF_RETURN_IF_ERROR(GetInt(doc, "gripper_column", "", &c.gripper_column));
  TF_RETURN_IF_ERROR(GetString(doc, "token_fingerprint", "", &c.token_fingerprint));
  TF_RETURN_IF_ERROR(GetInt(doc, "retries", "", &c.client.retries));
  TF_RETURN_IF_ERROR(GetMillis(doc, "reconnect_interval_ms", "", &c.client.reconnect_interval));
  TF_RETURN_IF_ERROR(GetString(doc, "client_id", "", &c.client_id));
  TF_RETURN_IF_ERROR(GetMillis(doc, "report_interval_ms", "", &c.report_interval));
  c.client.deadline = c.session_deadline;
  std::string scope = "same_task";
  TF_RETURN_IF_ERROR(GetString(doc, "scope", "", &scope));
  if (scope == "same_task") {
    c.scope = RetrievalScope::kSameTask;
  } else if (scope == "tasks") {
    c.scope = RetrievalScope::kTasks;
  } else if (scope == "whole_bank") {
    c.scope = RetrievalScope::kWholeBank;
  } else {
    return Status::InvalidArgument("sidecar config: scope must be same_task, tasks or whole_bank, got '" +
                                   scope + "'");
  }
  if (const auto it = doc.find("tasks"); it != doc.end()) {
    if (!it->is_array()) return Status::InvalidArgument("sidecar config: tasks must be an array of strings");
    for (const auto& t : *it) {
      if (!t.is_string()) return Status::InvalidArgument("sidecar config: tasks must be an array of strings");
      c.tasks.push_back(t.get<std::string>());
    }
  }
  if (const auto it = doc.find("chunk"); it != doc.end()) {
    if (!it->is_object()) return Status::InvalidArgument("sidecar config: chunk must be an object");
    TF_RETURN_IF_ERROR(CheckKeys(*it, "chunk.", {"horizon", "dim", "robot_dim"}));
    TF_RETURN_IF_ERROR(GetInt(*it, "horizon", "chunk.", &c.shape.horizon));
    TF_RETURN_IF_ERROR(GetInt(*it, "dim", "chunk.", &c.shape.dim));
    TF_RETURN_IF_ERROR(GetInt(*it, "robot_dim", "chunk.", &c.shape.robot_dim));
  }
  if (const auto it = doc.find("breaker"); it != doc.end()) {
    if (!it->is_object()) return Status::InvalidArgument("sidecar config: breaker must be an object");
    TF_RETURN_IF_ERROR(
        CheckKeys(*it, "breaker.", {"enabled", "probe_interval_ms", "max_probe_interval_ms", "deadline_misses"}));
    TF_RETURN_IF_ERROR(GetBool(*it, "enabled", "breaker.", &c.breaker));
    TF_RETURN_IF_ERROR(GetMillis(*it, "probe_interval_ms", "breaker.", &c.breaker_probe_interval));
    TF_RETURN_IF_ERROR(GetMillis(*it, "max_probe_interval_ms", "breaker.", &c.breaker_max_probe_interval));
    TF_RETURN_IF_ERROR(GetInt(*it, "deadline_misses", "breaker.", &c.breaker_deadline_misses));
  }
  if (const auto it = doc.find("guidance"); it != doc.end())
    TF_RETURN_IF_ERROR(ParseGuidance(*it, &c.guidance));
  if (const auto it = doc.find("normalizer"); it != doc.end()) {
    if (!it->is_object()) return Status::InvalidArgument("sidecar config: normalizer must be an object");
    TF_RETURN_IF_ERROR(CheckKeys(*it, "normalizer.", {"kind", "norm_stats", "key"}));
    std::string kind = "identity", path, key = "actions";
    TF_RETURN_IF_ERROR(GetString(*it, "kind", "normalizer.", &kind));
    TF_RETURN_IF_ERROR(GetString(*it, "norm_stats", "normalizer.", &path));
    TF_RETURN_IF_ERROR(GetString(*it, "key", "normalizer.", &key));
    TF_ASSIGN_OR_RETURN(c.normalization, guidance::ParseNormalizationKind(kind));
    if (c.normalization != guidance::NormalizationKind::kIdentity) {
      if (path.empty()) {
        return Status::InvalidArgument("sidecar config: normalizer." + kind +
                                       " needs normalizer.norm_stats (a file)");
      }
      const std::string file = Resolve(base_dir, path);
      TF_ASSIGN_OR_RETURN(std::string text, ReadFile(file, "norm stats file"));
      auto stats = guidance::ParseOpenpiNormStats(text, key);
      if (!stats.ok()) return stats.status().WithContext(file);
      c.norm_stats = std::move(stats).value();
    }
  }
  if (const auto it = doc.find("action_transforms"); it != doc.end())
    TF_RETURN_IF_ERROR(ParseActionTransforms(*it, &c.action_transforms));
  if (const auto it = doc.find("curve"); it != doc.end()) {
    if (!it->is_object()) return Status::InvalidArgument("sidecar config: curve must be an object");
    TF_RETURN_IF_ERROR(CheckKeys(
        *it, "curve.", {"server_public_key_file", "client_secret_key_file", "client_public_key_file"}));
    std::string server_pub, client_sec, client_pub;
    TF_RETURN_IF_ERROR(GetString(*it, "server_public_key_file", "curve.", &server_pub));
    TF_RETURN_IF_ERROR(GetString(*it, "client_secret_key_file", "curve.", &client_sec));
    TF_RETURN_IF_ERROR(GetString(*it, "client_public_key_file", "curve.", &client_pub));
    if (server_pub.empty() || client_sec.empty()) {
      return Status::InvalidArgument(
          "sidecar config: curve needs server_public_key_file and client_secret_key_file");
    }
    TF_ASSIGN_OR_RETURN(c.client.curve, client::LoadCurveClientKeys(Resolve(base_dir, server_pub),
                                                                    Resolve(base_dir, client_sec),
                                                                    Resolve(base_dir, client_pub)));
  }
  TF_RETURN_IF_ERROR(c.Validate());
  return c;
}

Result<SidecarConfig> LoadSidecarConfig(const std::string& path) {
  TF_ASSIGN_OR_RETURN(std::string text, ReadFile(path, "sidecar config"));
  const std::string dir = std::filesystem::path(path).parent_path().string();
  auto c = ParseSidecarConfig(text, dir.empty() ? "." : dir);
  if (!c.ok()) return c.status().WithContext(path);
  return c;
}

}  // namespace traceflow::sidecar
