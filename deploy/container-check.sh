#!/usr/bin/env bash
# Verifies the tracebank-server container for real (docs/operations.md, "Container"):
#   1. a Docker daemon: the running one; otherwise Debian's docker.io is installed (only when
#      `docker` cannot reach a daemon and apt-get exists) and dockerd is started, logging to a
#      temporary file, and stopped again at the end;
#   2. the base image: debian:bookworm-slim from the registry; when no registry answers, an
#      equivalent minimal Debian 12 built with debootstrap from the Debian mirror (BASE_IMAGE=
#      names an image of your own instead);
#   3. `docker build -f deploy/Dockerfile`;
#   4. `docker run` with Curve (the image's default; --insecure: TRACEBANK_INSECURE=1), the port
#      published on 127.0.0.1:$PORT and a memory limit of $MEMORY_MIB, and a wait (bounded)
#      until `docker inspect` says healthy; the server must have sized its trace cache to a
#      quarter of that limit (its start-up log line);
#   5. a Health call from the host with `tracebank-server health` and the container's keys
#      (the binary given with --server-binary, else the image's own binary copied out), and a
#      call without keys that must fail (Curve is on); plus the image's probe via `docker exec`;
#   6. `docker stop` (SIGTERM): the server must exit 0 after checkpointing; the container is
#      removed (the image is kept, so that a second run reuses the build cache).
# Every step has a time limit. Exit status 0 when every check passed, 1 otherwise (2: usage).
#
#   deploy/container-check.sh [--insecure] [--server-binary PATH]
# Environment: IMAGE (traceflow/tracebank-server:check), PORT (15555), MEMORY_MIB (1024), BASE_IMAGE,
#   DOCKERD_FLAGS (extra dockerd flags), BUILD_TIMEOUT_S (3600), HEALTHY_TIMEOUT_S (180).
set -euo pipefail
cd "$(dirname "$0")/.."

IMAGE=${IMAGE:-traceflow/tracebank-server:check}
PORT=${PORT:-15555}
MEMORY_MIB=${MEMORY_MIB:-1024}
BASE_IMAGE=${BASE_IMAGE:-}
BUILD_TIMEOUT_S=${BUILD_TIMEOUT_S:-3600}
HEALTHY_TIMEOUT_S=${HEALTHY_TIMEOUT_S:-180}
INSECURE=0
SERVER_BINARY=""
while [ $# -gt 0 ]; do
  case "$1" in
    --insecure) INSECURE=1 ;;
    --server-binary) SERVER_BINARY=${2:?--server-binary needs a path}; shift ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "container-check: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done

NAME=tracebank-check-$$
WORK=$(mktemp -d /tmp/tracebank-container-check.XXXXXX)
DOCKERD_PID=""
STARTED=$(date +%s)

say() { echo "container-check [$(( $(date +%s) - STARTED ))s]: $*"; }
fail() { echo "container-check: FAILED: $*" >&2; exit 1; }

cleanup() {
  local rc=$?
  set +e
  if [ -n "${DOCKER_OK:-}" ]; then
    if timeout 10 docker inspect "$NAME" > /dev/null 2>&1; then
      [ $rc -eq 0 ] || { echo "--- container logs (last 30 lines) ---" >&2; timeout 10 docker logs --tail 30 "$NAME" >&2 2>&1; }
      timeout 40 docker rm -f "$NAME" > /dev/null 2>&1 && say "removed container $NAME"
    fi
  fi
  if [ -n "$DOCKERD_PID" ]; then
    kill "$DOCKERD_PID" 2> /dev/null
    for _ in $(seq 1 30); do kill -0 "$DOCKERD_PID" 2> /dev/null || break; sleep 1; done
    say "stopped the dockerd this check started (log: $WORK/dockerd.log)"
    cp "$WORK/dockerd.log" /tmp/tracebank-container-check-dockerd.log 2> /dev/null
  fi
  rm -rf "$WORK"
  if [ $rc -eq 0 ]; then say "PASSED"; fi
  exit $rc
}
trap cleanup EXIT

daemon_up() { timeout 15 docker info > /dev/null 2>&1; }

# ---- 1. Docker daemon ---------------------------------------------------------------------
command -v docker > /dev/null || NO_CLIENT=1
if [ -z "${NO_CLIENT:-}" ] && daemon_up; then
  say "using the running Docker daemon ($(docker version -f '{{.Server.Version}}' 2> /dev/null))"
else
  if ! command -v dockerd > /dev/null; then
    command -v apt-get > /dev/null || fail "no Docker daemon is reachable, no dockerd is installed, and there is no apt-get to install docker.io"
    [ "$(id -u)" -eq 0 ] || fail "no Docker daemon is reachable; installing docker.io needs root"
    say "no Docker daemon reachable: installing Debian's docker.io (10 min at most)"
    export DEBIAN_FRONTEND=noninteractive
    timeout 300 apt-get update -qq || fail "apt-get update failed or timed out"
    timeout 600 apt-get install -y -qq --no-install-recommends docker.io > "$WORK/apt.log" 2>&1 \
      || { tail -20 "$WORK/apt.log" >&2; fail "apt-get install docker.io failed or timed out"; }
    command -v dockerd > /dev/null || fail "docker.io is installed but dockerd is not on PATH"
  fi
  command -v docker > /dev/null || fail "dockerd exists but there is no docker client"
  [ "$(id -u)" -eq 0 ] || fail "no Docker daemon is reachable and starting dockerd needs root"
  say "starting dockerd (log: $WORK/dockerd.log)"
  # shellcheck disable=SC2086  # DOCKERD_FLAGS is a list of flags
  dockerd ${DOCKERD_FLAGS:-} > "$WORK/dockerd.log" 2>&1 &
  DOCKERD_PID=$!
  for _ in $(seq 1 60); do
    daemon_up && break
    kill -0 "$DOCKERD_PID" 2> /dev/null || { tail -30 "$WORK/dockerd.log" >&2; DOCKERD_PID=""; fail "dockerd exited during start-up (log above)"; }
    sleep 1
  done
  daemon_up || { tail -30 "$WORK/dockerd.log" >&2; fail "dockerd did not answer within 60 s (log above)"; }
  say "dockerd $(docker version -f '{{.Server.Version}}' 2> /dev/null) is up (storage driver $(docker info -f '{{.Driver}}' 2> /dev/null))"
fi
DOCKER_OK=1

# ---- 2. base image ------------------------------------------------------------------------
if [ -z "$BASE_IMAGE" ]; then
  BASE_IMAGE=debian:bookworm-slim
  if ! timeout 10 docker image inspect "$BASE_IMAGE" > /dev/null 2>&1; then
    say "pulling $BASE_IMAGE (3 min at most)"
    if ! timeout 180 docker pull -q "$BASE_IMAGE" > "$WORK/pull.log" 2>&1; then
      say "cannot pull $BASE_IMAGE: $(tail -1 "$WORK/pull.log")"
      BASE_IMAGE=traceflow/debian-bookworm-minbase:local
      if ! timeout 10 docker image inspect "$BASE_IMAGE" > /dev/null 2>&1; then
        command -v debootstrap > /dev/null || { timeout 300 apt-get install -y -qq --no-install-recommends debootstrap > "$WORK/apt.log" 2>&1 \
          || fail "no registry and debootstrap cannot be installed: set BASE_IMAGE to a local Debian 12 image"; }
        say "building $BASE_IMAGE with debootstrap from the Debian mirror (15 min at most)"
        timeout 900 debootstrap --variant=minbase bookworm "$WORK/rootfs" http://deb.debian.org/debian > "$WORK/debootstrap.log" 2>&1 \
          || { tail -20 "$WORK/debootstrap.log" >&2; fail "debootstrap failed or timed out"; }
        rm -rf "$WORK"/rootfs/var/cache/apt/archives/*.deb "$WORK"/rootfs/var/lib/apt/lists/*
        timeout 300 tar -C "$WORK/rootfs" -c . | timeout 300 docker import - "$BASE_IMAGE" > /dev/null \
          || fail "docker import of the debootstrap tree failed"
        rm -rf "$WORK/rootfs"
      fi
    fi
  fi
fi
say "base image: $BASE_IMAGE"

# ---- 3. build -----------------------------------------------------------------------------
say "docker build -f deploy/Dockerfile -t $IMAGE (${BUILD_TIMEOUT_S} s at most; log: $WORK/build.log)"
if ! timeout "$BUILD_TIMEOUT_S" docker build -f deploy/Dockerfile --build-arg "DEBIAN_IMAGE=$BASE_IMAGE" \
      -t "$IMAGE" . > "$WORK/build.log" 2>&1; then
  tail -40 "$WORK/build.log" >&2
  cp "$WORK/build.log" /tmp/tracebank-container-check-build.log
  fail "docker build failed or timed out (log above; full log: /tmp/tracebank-container-check-build.log)"
fi
say "built $IMAGE ($(docker image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1 / 1e6}'))"

# ---- 4. run until healthy -----------------------------------------------------------------
env_flags=()
[ $INSECURE -eq 1 ] && env_flags=(-e TRACEBANK_INSECURE=1)
# The image's HEALTHCHECK command, run every 2 s instead of 30 s so that the check is quick.
timeout 60 docker run -d --name "$NAME" -p "127.0.0.1:$PORT:5555" "${env_flags[@]}" --memory "${MEMORY_MIB}m" \
  --health-interval 2s --health-timeout 5s --health-retries 3 --health-start-period 60s \
  "$IMAGE" --threads 2 > /dev/null || fail "docker run failed (is 127.0.0.1:$PORT free?)"
say "started container $NAME ($([ $INSECURE -eq 1 ] && echo TRACEBANK_INSECURE=1 || echo Curve)), port 127.0.0.1:$PORT; waiting for healthy (${HEALTHY_TIMEOUT_S} s at most)"
deadline=$(( $(date +%s) + HEALTHY_TIMEOUT_S ))
while true; do
  state=$(timeout 10 docker inspect -f '{{.State.Status}} {{.State.Health.Status}}' "$NAME" 2> /dev/null || echo "gone gone")
  case "$state" in
    "running healthy") break ;;
    "running unhealthy") fail "the container is unhealthy: $(docker inspect -f '{{range .State.Health.Log}}{{.Output}}{{end}}' "$NAME" | tail -3)" ;;
    running*) ;;
    *) fail "the container stopped before it was healthy (state: $state)" ;;
  esac
  [ "$(date +%s)" -lt "$deadline" ] || fail "not healthy within ${HEALTHY_TIMEOUT_S} s (state: $state)"
  sleep 1
done
say "docker inspect: healthy; last probe: $(docker inspect -f '{{range .State.Health.Log}}{{.Output}}{{end}}' "$NAME" | grep -v '^$' | tail -n 1)"
want_cache=$(( MEMORY_MIB / 4 > 64 ? MEMORY_MIB / 4 : 64 ))
cache_line=$(timeout 10 docker logs "$NAME" 2>&1 | grep -m1 "trace cache" || true)
case "$cache_line" in
  *"trace cache $want_cache MiB"*) say "memory limit ${MEMORY_MIB} MiB: ${cache_line#* info }" ;;
  *) fail "with --memory ${MEMORY_MIB}m the trace cache should be $want_cache MiB; the log says: ${cache_line:-nothing}" ;;
esac

# ---- 5. Health calls ----------------------------------------------------------------------
out=$(timeout 15 docker exec "$NAME" /usr/local/bin/tracebank-healthcheck 2>&1) || fail "docker exec tracebank-healthcheck: $out"
say "docker exec tracebank-healthcheck: $out"

if [ -z "$SERVER_BINARY" ]; then
  timeout 30 docker cp "$NAME:/usr/local/bin/tracebank-server" "$WORK/tracebank-server" > /dev/null \
    || fail "cannot copy the server binary out of the container"
  if "$WORK/tracebank-server" --version > /dev/null 2>&1; then
    SERVER_BINARY=$WORK/tracebank-server
  else
    say "the image's tracebank-server does not run on this host (missing libraries?); pass --server-binary to call from the host"
  fi
fi
if [ -n "$SERVER_BINARY" ]; then
  [ -x "$SERVER_BINARY" ] || fail "--server-binary $SERVER_BINARY is not executable"
  host_flags=(--endpoint "tcp://127.0.0.1:$PORT" --timeout-ms 3000)
  if [ $INSECURE -eq 0 ]; then
    for f in server.pub healthcheck.pub healthcheck.key; do
      timeout 15 docker exec "$NAME" cat "/var/lib/tracebank/keys/$f" > "$WORK/$f" || fail "cannot read keys/$f from the container"
    done
    chmod 0600 "$WORK/healthcheck.key"
    out=$(timeout 10 "$SERVER_BINARY" health --endpoint "tcp://127.0.0.1:$PORT" --timeout-ms 1000 2>&1) \
      && fail "a Health call without keys was answered: Curve is off ($out)"
    say "host, no keys (must fail): $out"
    host_flags+=(--curve-server-key "$WORK/server.pub" --curve-public-key "$WORK/healthcheck.pub"
                 --curve-secret-key "$WORK/healthcheck.key")
  fi
  out=$(timeout 15 "$SERVER_BINARY" health "${host_flags[@]}" 2>&1) || fail "host Health call: $out"
  case "$out" in SERVING*) ;; *) fail "host Health call printed: $out" ;; esac
  say "host, $SERVER_BINARY health: $out"
fi

# ---- 6. stop and remove -------------------------------------------------------------------
timeout 60 docker stop -t 30 "$NAME" > /dev/null || fail "docker stop timed out"
code=$(docker inspect -f '{{.State.ExitCode}}' "$NAME")
[ "$code" = "0" ] || fail "the server exited with status $code after SIGTERM"
timeout 10 docker logs "$NAME" 2>&1 | grep -q "stopped; WAL checkpointed" \
  || fail "the server's log lacks 'stopped; WAL checkpointed'"
say "docker stop: exit status 0, 'stopped; WAL checkpointed' logged"
timeout 40 docker rm "$NAME" > /dev/null || fail "docker rm failed"
say "removed container $NAME"
