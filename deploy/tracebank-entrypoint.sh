#!/bin/sh
# The container's entrypoint (/usr/local/bin/tracebank-entrypoint in deploy/Dockerfile).
# Starts tracebank-server with /etc/tracebank/tracebank.toml (flags given to the container
# are appended and override it). Unless TRACEBANK_INSECURE=1, Curve is on: the server key
# pair, the health probe's key pair and the authorized-keys file live in $TRACEBANK_KEYS
# (default: keys/ in the data volume) and are created when missing.
set -eu
CONFIG=${TRACEBANK_CONFIG:-/etc/tracebank/tracebank.toml}
KEYS=${TRACEBANK_KEYS:-/var/lib/tracebank/keys}
# A first argument that is not a flag is a command: run it (e.g. `sh`, `tracebank-server keygen`).
if [ $# -gt 0 ] && [ "${1#-}" = "$1" ]; then exec "$@"; fi
if [ "${TRACEBANK_INSECURE:-0}" = "1" ]; then
  echo "tracebank-entrypoint: TRACEBANK_INSECURE=1: no authentication, every client is admin" >&2
  exec /usr/local/bin/tracebank-server --config "$CONFIG" --insecure "$@"
fi
umask 077
mkdir -p "$KEYS"
[ -f "$KEYS/server.key" ] || /usr/local/bin/tracebank-server keygen --out "$KEYS/server"
[ -f "$KEYS/healthcheck.key" ] || /usr/local/bin/tracebank-server keygen --out "$KEYS/healthcheck"
[ -f "$KEYS/authorized_keys" ] || printf '# <reader|admin> <z85-public-key> [name], one per line\n' > "$KEYS/authorized_keys"
probe=$(tr -d ' \n' < "$KEYS/healthcheck.pub")
if ! grep -qF -- "$probe" "$KEYS/authorized_keys"; then
  if [ -w "$KEYS/authorized_keys" ]; then
    echo "reader $probe healthcheck" >> "$KEYS/authorized_keys"
  else
    echo "tracebank-entrypoint: $KEYS/authorized_keys is read-only and lacks the health probe's key" \
         "($probe): the container will report unhealthy" >&2
  fi
fi
echo "tracebank-entrypoint: server public key $(tr -d ' \n' < "$KEYS/server.pub")" >&2
exec /usr/local/bin/tracebank-server --config "$CONFIG" \
  --curve-secret-key "$KEYS/server.key" --curve-authorized-keys "$KEYS/authorized_keys" "$@"
