# A fleet on one bank under Docker Compose: PostgreSQL as the shared store and two
# tracebank-server replicas on it (docs/operations.md, section 8, "A fleet on PostgreSQL").
#
#   export TRACEBANK_PG_PASSWORD=$(openssl rand -hex 24)    # once; keep it (e.g. in .env)
#   docker compose -f deploy/compose.fleet.yml up -d --build
#   docker compose -f deploy/compose.fleet.yml ps            # postgres, then replica-a, then replica-b healthy
#   docker compose -f deploy/compose.fleet.yml exec replica-a cat /var/lib/tracebank/keys/server.pub
#
# Clients list both replicas: endpoint "tcp://HOST:5555,tcp://HOST:5556" (sidecar config,
# policy servers' bank_endpoint, the bridge's --bank-endpoint, traceflow.Client). A robot
# whose replica goes away moves to the other one and resumes its episode there.
#
# The replicas share one Curve key pair and authorized_keys (volume tracebank-keys, created by
# replica-a's first start): a client holds one server key for the fleet. The database lives
# in the volume postgres-data; the replicas hold no data of their own. Ports are published
# on the host's loopback only, as in compose.yaml.
#
# PostgreSQL: the image is Debian-based PostgreSQL 15 (the major version of Debian 12's
# postgresql-15, which the project's tests run against). Back up with pg_dump, or with
# `tracebank-admin backup --db postgresql://... --out FILE.db` (an SQLite file; restore it
# with `tracebank-admin copy --from FILE.db --to postgresql://...` into an empty database).
name: tracebank-fleet

x-replica: &replica
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  image: traceflow/tracebank-server:0.1.0
  restart: unless-stopped
  volumes:
    - tracebank-keys:/var/lib/tracebank/keys
  environment: &replica-env
    TRACEBANK_INSECURE: "0"
    # libpq reads the password from here, so it never appears in a command line or a log.
    PGPASSWORD: ${TRACEBANK_PG_PASSWORD:?set TRACEBANK_PG_PASSWORD}
  # Flags after the image's config file override it: the store is the database, not a file.
  command: ["--store", "postgresql://traceflow@postgres:5432/traceflow?connect_timeout=5",
            "--store-sync-ms", "1000", "--threads", "8", "--log-level", "info"]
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
    interval: 15s
    timeout: 5s
    start_period: 60s
    retries: 3
  logging:
    driver: json-file
    options:
      max-size: "50m"
      max-file: "5"

services:
  postgres:
    image: postgres:15-bookworm
    restart: unless-stopped
    environment:
      POSTGRES_USER: traceflow
      POSTGRES_DB: traceflow
      POSTGRES_PASSWORD: ${TRACEBANK_PG_PASSWORD:?set TRACEBANK_PG_PASSWORD}
    # Commits are durable when acknowledged (the replicas ask for synchronous_commit = on).
    command: ["postgres", "-c", "max_connections=200", "-c", "fsync=on", "-c", "synchronous_commit=on"]
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U traceflow -d traceflow"]
      interval: 5s
      timeout: 5s
      retries: 12
    stop_grace_period: 60s

  replica-a:
    <<: *replica
    ports:
      - "127.0.0.1:5555:5555"
    depends_on:
      postgres:
        condition: service_healthy

  # Starts once replica-a is healthy: the Curve keys exist by then, and the schema too.
  replica-b:
    <<: *replica
    ports:
      - "127.0.0.1:5556:5555"
    depends_on:
      postgres:
        condition: service_healthy
      replica-a:
        condition: service_healthy

volumes:
  postgres-data: {}
  tracebank-keys: {}
