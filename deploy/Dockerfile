# syntax=docker/dockerfile:1.4
# The tracebank-server container image (docs/operations.md, "Container").
#
#   docker build -f deploy/Dockerfile -t traceflow/tracebank-server:0.1.0 .    # from the repository root
#   docker run -d -p 127.0.0.1:5555:5555 -v tracebank-data:/var/lib/tracebank traceflow/tracebank-server:0.1.0
#
# Two stages on Debian 12 (bookworm). The build stage installs the toolchain with
# deploy/install-deps.sh (the one place dependencies are named) and builds only the server.
# The runtime stage gets the server binary, the Debian packages of the shared libraries that
# binary actually loads (worked out from its `ldd` in the build stage, so the list cannot
# drift from the code), and a small health probe. It runs as an unprivileged user with the
# database on a volume.
#
# Security (SPEC §9): inside a container the server must bind 0.0.0.0 to be reachable, and a
# non-loopback bind needs CurveZMQ. The entrypoint therefore creates, on first start, a server
# key pair and a key pair for the health probe in the data volume (keys/), and registers the
# probe's public key as a reader. Add your clients' keys to keys/authorized_keys (see
# docs/operations.md, "Keys"), or set TRACEBANK_INSECURE=1 on a trusted network only.
# Heredocs (COPY <<EOF) need BuildKit, the default builder of Docker 23 and later.

ARG DEBIAN_IMAGE=debian:bookworm-slim

# ---- build ---------------------------------------------------------------------------------
FROM ${DEBIAN_IMAGE} AS build
WORKDIR /src
# Dependencies first, so that the layer is cached across source changes.
COPY deploy/install-deps.sh deploy/install-deps.sh
RUN bash deploy/install-deps.sh && rm -rf /var/lib/apt/lists/*
# Only what the server's build reads (BuildKit then sends no build trees or test data).
COPY CMakeLists.txt ./
COPY common common
COPY proto proto
COPY guidance guidance
COPY bank bank
COPY client client
COPY server server
COPY examples examples
RUN cmake -S . -B /build -DCMAKE_BUILD_TYPE=Release -DTRACEFLOW_WERROR=OFF \
          -DTRACEFLOW_BUILD_TESTS=OFF -DTRACEFLOW_BUILD_BENCH=OFF \
 && cmake --build /build -j"$(nproc)" --target tracebank-server \
 && mkdir -p /out/bin /out/python \
 && install -m 0755 -s /build/server/tracebank-server /out/bin/tracebank-server \
 && /out/bin/tracebank-server --version
# The health probe speaks the wire contract through code generated from proto/.
RUN protoc --python_out=/out/python -I proto proto/traceflow/v1/*.proto
# The Debian packages that own the shared libraries the server loads. ldd prints
# /lib/... paths on merged-/usr Debian 12; dpkg may have recorded either form, so both
# are tried. A library no package owns fails the build.
RUN set -eu; : > /out/runtime-packages.txt; \
    for lib in $(ldd /out/bin/tracebank-server | awk '$2 == "=>" && $3 ~ /^\// {print $3}'); do \
      owner=$(dpkg -S "$lib" 2>/dev/null || dpkg -S "$(realpath "$lib")" 2>/dev/null \
              || dpkg -S "/usr$lib" 2>/dev/null || dpkg -S "${lib#/usr}" 2>/dev/null || true); \
      [ -n "$owner" ] || { echo "no Debian package owns $lib" >&2; exit 1; }; \
      echo "$owner" | head -n1 | cut -d: -f1 >> /out/runtime-packages.txt; \
    done; \
    sort -u -o /out/runtime-packages.txt /out/runtime-packages.txt; \
    echo "runtime packages:"; cat /out/runtime-packages.txt

# ---- runtime -------------------------------------------------------------------------------
FROM ${DEBIAN_IMAGE} AS runtime
LABEL org.opencontainers.image.title="tracebank-server" \
      org.opencontainers.image.description="TraceFlow's TraceBank: success/failure trace memory over ZeroMQ"
COPY --from=build /out/runtime-packages.txt /usr/local/share/tracebank/runtime-packages.txt
# Expected on Debian 12: libzmq5, libprotobuf32, libsqlite3-0, libspdlog1.10, libfmt9,
# libssl3 (+ libc6, libstdc++6, libgcc-s1, already in the base image). python3-zmq and
# python3-protobuf are for the health probe; sqlite3 is for online backups
# (docs/operations.md, "Backups"); tini reaps and forwards signals.
RUN set -eu; apt-get update; \
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      $(cat /usr/local/share/tracebank/runtime-packages.txt) python3-zmq python3-protobuf sqlite3 tini; \
    rm -rf /var/lib/apt/lists/*; \
    groupadd --system --gid 10001 tracebank; \
    useradd --system --uid 10001 --gid tracebank --home-dir /var/lib/tracebank --no-create-home \
            --shell /usr/sbin/nologin tracebank; \
    install -d -o tracebank -g tracebank -m 0750 /var/lib/tracebank; \
    install -d -m 0755 /etc/tracebank /usr/local/lib/tracebank
COPY --from=build /out/bin/tracebank-server /usr/local/bin/tracebank-server
COPY --from=build /out/python /usr/local/lib/tracebank/python
# The example configuration, with the two settings a container needs: the database in the
# volume and a bind on every interface (Curve, or TRACEBANK_INSECURE=1, is then required).
COPY deploy/tracebank.toml /etc/tracebank/tracebank.toml.example
RUN sed -e 's|^db = .*|db = "/var/lib/tracebank/tracebank.db"|' \
        -e 's|^bind = .*|bind = "tcp://0.0.0.0:5555"|' \
        /etc/tracebank/tracebank.toml.example > /etc/tracebank/tracebank.toml \
 && grep -q '^bind = "tcp://0.0.0.0:5555"$' /etc/tracebank/tracebank.toml \
 && grep -q '^db = "/var/lib/tracebank/tracebank.db"$' /etc/tracebank/tracebank.toml
# Every shared library must resolve in this stage.
RUN if ldd /usr/local/bin/tracebank-server | grep -q "not found"; then \
      ldd /usr/local/bin/tracebank-server; exit 1; fi; \
    /usr/local/bin/tracebank-server --version

COPY --chmod=0755 <<'EOF' /usr/local/bin/tracebank-entrypoint
#!/bin/sh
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
EOF

COPY --chmod=0755 <<'EOF' /usr/local/bin/tracebank-healthcheck
#!/usr/bin/python3
"""One Health call to the local tracebank-server (docs/protocol.md); exit 0 when SERVING.
Uses Curve with the probe's key pair unless TRACEBANK_INSECURE=1."""
import os
import sys

import zmq

sys.path.insert(0, "/usr/local/lib/tracebank/python")
from traceflow.v1 import envelope_pb2, tracebank_pb2  # noqa: E402


def z85_key(path, field):
    """A bare 40-character Z85 key, or the `field = "..."` line of a zcert file."""
    text = open(path, encoding="ascii").read()
    for line in text.splitlines():
        line = line.strip()
        if line.startswith(field) and "=" in line:
            return line.split("=", 1)[1].strip().strip('"').encode()
    return text.strip().encode()


endpoint = os.environ.get("TRACEBANK_HEALTH_ENDPOINT", "tcp://127.0.0.1:5555")
keys = os.environ.get("TRACEBANK_KEYS", "/var/lib/tracebank/keys")
timeout_ms = int(os.environ.get("TRACEBANK_HEALTH_TIMEOUT_MS", "2000"))
ctx = zmq.Context()
sock = ctx.socket(zmq.DEALER)
sock.setsockopt(zmq.LINGER, 0)
if os.environ.get("TRACEBANK_INSECURE", "0") != "1":
    sock.curve_serverkey = z85_key(os.path.join(keys, "server.pub"), "public-key")
    sock.curve_publickey = z85_key(os.path.join(keys, "healthcheck.pub"), "public-key")
    sock.curve_secretkey = z85_key(os.path.join(keys, "healthcheck.key"), "secret-key")
sock.connect(endpoint)
request = envelope_pb2.RequestEnvelope(
    method="traceflow.v1.TraceBank/Health", request_id=1, deadline_ms=timeout_ms,
    payload=tracebank_pb2.HealthRequest().SerializeToString(), protocol_version=1)
sock.send(request.SerializeToString())
if not sock.poll(timeout_ms, zmq.POLLIN):
    print(f"unhealthy: no reply from {endpoint} within {timeout_ms} ms")
    sys.exit(1)
reply = envelope_pb2.ReplyEnvelope()
reply.ParseFromString(sock.recv_multipart()[-1])
health = tracebank_pb2.HealthReply()
health.ParseFromString(reply.payload)
if reply.code != 0 or health.status != "SERVING":
    print(f"unhealthy: {envelope_pb2.StatusCode.Name(reply.code)} {reply.message} {health.status}")
    sys.exit(1)
print(f"{health.status} version {health.server_version} uptime {health.uptime_s} s")
EOF

USER tracebank:tracebank
WORKDIR /var/lib/tracebank
VOLUME ["/var/lib/tracebank"]
EXPOSE 5555
ENV TRACEBANK_KEYS=/var/lib/tracebank/keys \
    TRACEBANK_HEALTH_ENDPOINT=tcp://127.0.0.1:5555
# Stop with SIGTERM (the server drains and checkpoints the WAL); give it time.
STOPSIGNAL SIGTERM
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
  CMD ["/usr/local/bin/tracebank-healthcheck"]
ENTRYPOINT ["/usr/bin/tini", "--", "/usr/local/bin/tracebank-entrypoint"]
CMD []
