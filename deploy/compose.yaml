# tracebank-server under Docker Compose (docs/operations.md, "Container").
#
#   docker compose -f deploy/compose.yaml up -d --build
#   docker compose -f deploy/compose.yaml logs -f tracebank
#   docker compose -f deploy/compose.yaml exec tracebank cat /var/lib/tracebank/keys/server.pub
#
# The database, the WAL and the Curve keys live in the named volume `tracebank-data`.
# The port is published on the host's loopback only; publish it wider (e.g. "5555:5555")
# once clients hold keys listed in keys/authorized_keys.
name: tracebank

services:
  tracebank:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: traceflow/tracebank-server:0.1.0
    restart: unless-stopped
    ports:
      - "127.0.0.1:5555:5555"
    volumes:
      - tracebank-data:/var/lib/tracebank
    environment:
      # "1" turns Curve off (every client is admin): trusted networks only.
      TRACEBANK_INSECURE: "0"
    # Flags after the image's config file override it (docs/operations.md, "Configuration").
    command: ["--threads", "4", "--log-level", "info"]
    stop_signal: SIGTERM
    stop_grace_period: 30s
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    ulimits:
      nofile: 65536
    healthcheck:
      test: ["CMD", "/usr/local/bin/tracebank-healthcheck"]
      interval: 30s
      timeout: 5s
      start_period: 60s
      retries: 3
    logging:
      driver: json-file
      options:
        max-size: "50m"
        max-file: "5"

volumes:
  tracebank-data: {}
