# The tracebank-server container image (docs/operations.md, "Container").
#
#   docker build -f deploy/Dockerfile -t traceflow/tracebank-server:0.1.0 .    # from the repository root
#   docker run -d -p 127.0.0.1:5555:5555 -v tracebank-data:/var/lib/tracebank traceflow/tracebank-server:0.1.0
#
# Two stages on Debian 12 (bookworm). The build stage installs the toolchain with
# deploy/install-deps.sh --server (the one place dependencies are named) and builds only the
# server, from only the folders it reads.
# The runtime stage gets the server binary, the Debian packages of the shared libraries that
# binary actually loads (worked out from its `ldd` in the build stage, so the list cannot
# drift from the code); its health check is the server binary's own `health` subcommand. It
# runs as an unprivileged user with the database on a volume.
#
# Security (SPEC §9): inside a container the server must bind 0.0.0.0 to be reachable, and a
# non-loopback bind needs CurveZMQ. The entrypoint therefore creates, on first start, a server
# key pair and a key pair for the health probe in the data volume (keys/), and registers the
# probe's public key as a reader. Add your clients' keys to keys/authorized_keys (see
# docs/operations.md, "Keys"), or set TRACEBANK_INSECURE=1 on a trusted network only.
# The entrypoint and the health check are deploy/tracebank-entrypoint.sh and
# deploy/tracebank-healthcheck.sh. Nothing here needs BuildKit or a frontend image from a
# registry: Debian 12's own docker.io (20.10, legacy builder) builds it, also offline given a
# local base image (--build-arg DEBIAN_IMAGE=...; deploy/container-check.sh makes one).

ARG DEBIAN_IMAGE=debian:bookworm-slim

# ---- build ---------------------------------------------------------------------------------
FROM ${DEBIAN_IMAGE} AS build
WORKDIR /src
# Dependencies first, so that the layer is cached across source changes: the server's
# selection only (no Python, torch, MuJoCo, HDF5, ...).
COPY deploy/install-deps.sh deploy/install-deps.sh
RUN bash deploy/install-deps.sh --server && rm -rf /var/lib/apt/lists/*
# Only what the server's build reads: the top-level CMakeLists.txt adds every other part
# only when its folder is there (one "not present, skipped" line each). The ctest
# dockerfile_context (tests/deploy/dockerfile_context_test.py) configures exactly these
# COPY lines and follows the server's includes, so a missing folder fails the fast tests.
COPY CMakeLists.txt ./
COPY common common
COPY proto/CMakeLists.txt proto/*.cc proto/*.h proto/
COPY proto/traceflow proto/traceflow
COPY bank bank
COPY client/CMakeLists.txt client/*.cc client/*.h client/
COPY server server
RUN cmake -S . -B /build -DCMAKE_BUILD_TYPE=Release -DTRACEFLOW_WERROR=OFF \
          -DTRACEFLOW_BUILD_TESTS=OFF -DTRACEFLOW_BUILD_BENCH=OFF \
 && cmake --build /build -j"$(nproc)" --target tracebank-server \
 && mkdir -p /out/bin \
 && install -m 0755 -s /build/server/tracebank-server /out/bin/tracebank-server \
 && /out/bin/tracebank-server --version \
 && /out/bin/tracebank-server health --help > /dev/null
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
# Expected on Debian 12: libzmq5, libprotobuf32, libsqlite3-0, libpq5, libspdlog1.10, libfmt9,
# libssl3 (+ libc6, libstdc++6, libgcc-s1, already in the base image). sqlite3 is for
# online backups (docs/operations.md, "Backups"); tini reaps and forwards signals.
RUN set -eu; apt-get update; \
    DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      $(cat /usr/local/share/tracebank/runtime-packages.txt) sqlite3 tini; \
    rm -rf /var/lib/apt/lists/*; \
    groupadd --system --gid 10001 tracebank; \
    useradd --system --uid 10001 --gid tracebank --home-dir /var/lib/tracebank --no-create-home \
            --shell /usr/sbin/nologin tracebank; \
    install -d -o tracebank -g tracebank -m 0750 /var/lib/tracebank; \
    install -d -m 0755 /etc/tracebank
COPY --from=build /out/bin/tracebank-server /usr/local/bin/tracebank-server
# The example configuration, with the two settings a container needs: the database in the
# volume and a bind on every interface (Curve, or TRACEBANK_INSECURE=1, is then required).
COPY deploy/tracebank.toml /etc/tracebank/tracebank.toml.example
RUN sed -e 's|^db = .*|db = "/var/lib/tracebank/tracebank.db"|' \
        -e 's|^bind = .*|bind = "tcp://0.0.0.0:5555"|' \
        /etc/tracebank/tracebank.toml.example > /etc/tracebank/tracebank.toml \
 && grep -q '^bind = "tcp://0.0.0.0:5555"$' /etc/tracebank/tracebank.toml \
 && grep -q '^db = "/var/lib/tracebank/tracebank.db"$' /etc/tracebank/tracebank.toml
COPY deploy/tracebank-entrypoint.sh /usr/local/bin/tracebank-entrypoint
COPY deploy/tracebank-healthcheck.sh /usr/local/bin/tracebank-healthcheck
# The scripts are executable and parse; every shared library resolves in this stage.
RUN chmod 0755 /usr/local/bin/tracebank-entrypoint /usr/local/bin/tracebank-healthcheck \
 && sh -n /usr/local/bin/tracebank-entrypoint && sh -n /usr/local/bin/tracebank-healthcheck \
 && if ldd /usr/local/bin/tracebank-server | grep -q "not found"; then \
      ldd /usr/local/bin/tracebank-server; exit 1; fi \
 && /usr/local/bin/tracebank-server --version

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
