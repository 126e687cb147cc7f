#!/bin/sh
# The container's HEALTHCHECK (/usr/local/bin/tracebank-healthcheck in deploy/Dockerfile):
# one Health call with `tracebank-server health` (docs/operations.md, "Health checks"), over
# Curve with the probe's key pair that the entrypoint created in $TRACEBANK_KEYS, unless
# TRACEBANK_INSECURE=1. Healthy (0) when the server answers SERVING; any failure, a usage
# error included, is 1 (Docker reserves exit status 2).
set -eu
KEYS=${TRACEBANK_KEYS:-/var/lib/tracebank/keys}
set -- --endpoint "${TRACEBANK_HEALTH_ENDPOINT:-tcp://127.0.0.1:5555}" \
       --timeout-ms "${TRACEBANK_HEALTH_TIMEOUT_MS:-2000}"
if [ "${TRACEBANK_INSECURE:-0}" != "1" ]; then
  set -- "$@" --curve-server-key "$KEYS/server.pub" \
         --curve-public-key "$KEYS/healthcheck.pub" --curve-secret-key "$KEYS/healthcheck.key"
fi
/usr/local/bin/tracebank-server health "$@" || exit 1
