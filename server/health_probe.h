// `tracebank-server health`: one Health call to a running server through TraceBankClient,
// for container HEALTHCHECKs, systemd and operators (docs/operations.md, "Health checks").
// The probe speaks the same contract as every client, so it fails exactly when clients would:
// no reply, refused Curve keys, or a server that does not say SERVING.
// Thread safety: ProbeHealth owns its client; calls from several threads are independent.
#pragma once

#include <string>

#include "common/status.h"

namespace traceflow::server {

struct HealthProbeOptions {
  std::string endpoint = "tcp://127.0.0.1:5555";  // the server to ask
  int timeout_ms = 2000;                          // budget of the call, retries included
  // CurveZMQ, in the key-file formats of client::LoadCurveClientKeys (bare Z85 or zcert).
  // All empty: no Curve. Otherwise the server key and the secret key are required; the
  // public key is derived from the secret key when its file is not given.
  std::string curve_server_key_file;  // the server's public key
  std::string curve_public_key_file;  // this probe's public key (optional)
  std::string curve_secret_key_file;  // this probe's secret key
};

// INVALID_ARGUMENT naming the flag when `options` cannot describe a probe (a timeout
// outside [1, 600000] ms, Curve with the server key or the secret key missing).
Status ValidateHealthProbeOptions(const HealthProbeOptions& options);

// One Health call. When the server answers with status SERVING: OK with the line to print,
// "SERVING version 0.1.0 uptime 42 s at tcp://127.0.0.1:5555". Otherwise the reason, one
// line: the key files' error (NOT_FOUND, INVALID_ARGUMENT); UNAVAILABLE or DEADLINE_EXCEEDED
// when no reply came within the timeout; UNAUTHENTICATED when the server refused the keys;
// the server's own error code; UNAVAILABLE "not serving" for any other status. Returns
// within timeout_ms (plus the client's closing of its socket).
Result<std::string> ProbeHealth(const HealthProbeOptions& options);

}  // namespace traceflow::server
