#include "server/health_probe.h"

#include <chrono>
#include <utility>

#include "client/trace_bank_client.h"

namespace traceflow::server {

Status ValidateHealthProbeOptions(const HealthProbeOptions& o) {
  if (o.endpoint.empty()) return Status::InvalidArgument("--endpoint is empty");
  if (o.timeout_ms < 1 || o.timeout_ms > 600000) {
    return Status::InvalidArgument("--timeout-ms must be in [1, 600000]");
  }
  const bool any_curve =
      !o.curve_server_key_file.empty() || !o.curve_public_key_file.empty() || !o.curve_secret_key_file.empty();
  if (any_curve && (o.curve_server_key_file.empty() || o.curve_secret_key_file.empty())) {
    return Status::InvalidArgument(
        "Curve needs both --curve-server-key (the server's public key) and --curve-secret-key (this probe's)");
  }
  return Status::Ok();
}

Result<std::string> ProbeHealth(const HealthProbeOptions& o) {
  TF_RETURN_IF_ERROR(ValidateHealthProbeOptions(o));
  client::ClientOptions co;
  co.endpoint = o.endpoint;
  co.deadline = std::chrono::milliseconds(o.timeout_ms);
  if (!o.curve_server_key_file.empty()) {
    TF_ASSIGN_OR_RETURN(co.curve, client::LoadCurveClientKeys(o.curve_server_key_file, o.curve_secret_key_file,
                                                              o.curve_public_key_file));
  }
  TF_ASSIGN_OR_RETURN(client::TraceBankClient client, client::TraceBankClient::Create(std::move(co)));
  TF_ASSIGN_OR_RETURN(const v1::HealthReply reply, client.Health());
  if (reply.status() != "SERVING") {
    return Status::Unavailable("not serving: " + o.endpoint + " answered status '" + reply.status() +
                               "' (version " + reply.server_version() + ")");
  }
  return reply.status() + " version " + reply.server_version() + " uptime " + std::to_string(reply.uptime_s()) +
         " s at " + o.endpoint;
}

}  // namespace traceflow::server
