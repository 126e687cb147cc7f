#!/usr/bin/env bash
# Verifies the tracebank-server container for real (docs/operations.md, "Container"); the
# README's test command (deploy/test.sh) runs it, so every CI run builds the image.
#   1. a Docker daemon: the running one; otherwise Debian's docker.io (deploy/install-deps.sh
#      --docker, only when `docker` cannot reach a daemon) and dockerd started here, logging to
#      a temporary file, and stopped again at the end, whatever the outcome;
#   2. the base image: debian:bookworm-slim from the registry; when no registry answers, an
#      equivalent minimal Debian 12 built with debootstrap from the Debian mirror and kept in
#      the daemon (BASE_IMAGE= names an image of your own instead);
#   3. `docker build -f deploy/Dockerfile` (a rerun with unchanged sources takes its layers
#      from the build cache; the step says how many);
#   4. `docker run` with Curve (the image's default; --insecure: TRACEBANK_INSECURE=1), the port
#      published on 127.0.0.1 (PORT, else one the daemon picks) and a memory limit of
#      $MEMORY_MIB, and a wait (bounded) until `docker inspect` says healthy; the server must
#      have sized its trace cache to a quarter of that limit (its start-up log line);
#   5. Health calls: the image's probe via `docker exec`; from the host with `tracebank-server
#      health` (the binary given with --server-binary, else the image's own copied out), one
#      without keys that must get no answer (Curve is on) and one with the container's probe
#      keys that must answer SERVING (when no such binary runs on the host, the keyless call
#      is made inside the container instead);
#   6. `docker stop` (SIGTERM): the server must exit 0 after checkpointing; the container and
#      its volume are removed (the image is kept, so that a second run reuses the build cache).
# Every step has a time limit; on any exit (an interrupt included) the container is removed
# and a dockerd started here is stopped. Exit status 0 when every check passed, 1 when one
# failed, 3 when the check cannot run on this machine (no daemon and no way to start one; one
# line says why), 2 on a usage error.
#
#   deploy/container-check.sh [--insecure] [--server-binary PATH]
# Environment: IMAGE (traceflow/tracebank-server:check), PORT (any free one), MEMORY_MIB (1024),
#   BASE_IMAGE, DOCKERD_FLAGS (extra dockerd flags), BUILD_TIMEOUT_S (1800), HEALTHY_TIMEOUT_S (180),
#   NO_CACHE=1 (docker build --no-cache: time a build from scratch).
set -euo pipefail
cd "$(dirname "$0")/.."

IMAGE=${IMAGE:-traceflow/tracebank-server:check}
PORT=${PORT:-}
MEMORY_MIB=${MEMORY_MIB:-1024}
BASE_IMAGE=${BASE_IMAGE:-}
BUILD_TIMEOUT_S=${BUILD_TIMEOUT_S:-1800}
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
if [ -n "$SERVER_BINARY" ]; then
  [ -x "$SERVER_BINARY" ] || { echo "container-check: --server-binary $SERVER_BINARY is not executable" >&2; exit 2; }
  SERVER_BINARY=$(realpath "$SERVER_BINARY")
fi

NAME=tracebank-check-$$
WORK=$(mktemp -d /tmp/tracebank-container-check.XXXXXX)
DOCKER=docker
DOCKERD_PID=""
CHILD_PID=""
STARTED=$(date +%s)
exec 7>&1 8>&2  # this script's own stdout and stderr, for the cleanup

say() { echo "container-check [$(( $(date +%s) - STARTED ))s]: $*"; }
fail() { echo "container-check: FAILED: $*" >&2; exit 1; }
# The check cannot run on this machine at all: one line, exit 3 (deploy/test.sh fails on it).
cannot() { echo "container-check: CANNOT RUN HERE: $* (docs/operations.md, \"Container\", says how to run it elsewhere)" >&2; exit 3; }

# Runs a long step in the background and waits for it, so that an interrupt reaches the
# cleanup at once (bash runs traps only between commands); the step is killed there.
bounded() {
  local secs=$1; shift
  timeout "$secs" "$@" &
  CHILD_PID=$!
  local rc=0
  wait "$CHILD_PID" || rc=$?
  CHILD_PID=""
  return $rc
}

cleanup() {
  local rc=$?
  set +e
  exec 1>&7 2>&8  # an interrupt may come while a step's output goes to a log file
  trap - INT TERM
  if [ -n "$CHILD_PID" ]; then kill "$CHILD_PID" 2> /dev/null; wait "$CHILD_PID" 2> /dev/null; fi
  if [ -n "${DOCKER_OK:-}" ]; then
    if timeout 10 "$DOCKER" inspect "$NAME" > /dev/null 2>&1; then
      [ $rc -eq 0 ] || { echo "--- container logs (last 30 lines) ---" >&2; timeout 10 "$DOCKER" logs --tail 30 "$NAME" >&2 2>&1; }
      timeout 40 "$DOCKER" rm -f -v "$NAME" > /dev/null 2>&1 && say "removed container $NAME"
    fi
  fi
  if [ -n "$DOCKERD_PID" ]; then
    kill "$DOCKERD_PID" 2> /dev/null
    for _ in $(seq 1 30); do kill -0 "$DOCKERD_PID" 2> /dev/null || break; sleep 1; done
    if kill -0 "$DOCKERD_PID" 2> /dev/null; then
      kill -KILL "$DOCKERD_PID" 2> /dev/null
      say "dockerd did not stop within 30 s of SIGTERM: killed"
    fi
    wait "$DOCKERD_PID" 2> /dev/null
    cp "$WORK/dockerd.log" /tmp/tracebank-container-check-dockerd.log 2> /dev/null
    say "stopped the dockerd this check started (log: /tmp/tracebank-container-check-dockerd.log)"
  fi
  rm -rf "$WORK"
  if [ $rc -eq 0 ]; then say "PASSED"; fi
  exit $rc
}
trap cleanup EXIT
trap 'echo "container-check: interrupted" >&2; exit 130' INT
trap 'echo "container-check: terminated" >&2; exit 143' TERM

# One check at a time on a machine: a second one would share (and stop) the first one's dockerd.
# (A read-only descriptor is enough for flock, so users other than the file's owner share it.)
LOCK=/tmp/tracebank-container-check.lock
[ -e "$LOCK" ] || : > "$LOCK"
exec 9< "$LOCK"
if ! flock -n 9; then
  say "another container-check runs on this machine: waiting for it (15 min at most)"
  flock -w 900 9 || fail "another container-check held $LOCK for 15 min"
fi

daemon_up() { timeout 15 "$DOCKER" info > /dev/null 2>&1; }
# The line of dockerd's log that says why it failed (else its last one), for a one-line reason.
dockerd_reason() {
  { grep -iE 'failed to start daemon|level=fatal|^Status:' "$WORK/dockerd.log" || grep -v '^\s*$' "$WORK/dockerd.log"; } \
    | tail -n 1 | cut -c1-200
}

# ---- 1. Docker daemon ---------------------------------------------------------------------
if command -v docker > /dev/null && daemon_up; then
  say "using the running Docker daemon ($("$DOCKER" version -f '{{.Server.Version}}' 2> /dev/null))"
else
  if ! command -v dockerd > /dev/null; then
    command -v apt-get > /dev/null || cannot "no Docker daemon is reachable, no dockerd is installed, and there is no apt-get to install docker.io"
    [ "$(id -u)" -eq 0 ] || cannot "no Docker daemon is reachable; installing docker.io and starting dockerd need root"
    say "no Docker daemon reachable: installing Debian's docker.io (deploy/install-deps.sh --docker, 10 min at most)"
    bounded 600 bash deploy/install-deps.sh --docker > "$WORK/apt.log" 2>&1 \
      || { cp "$WORK/apt.log" /tmp/tracebank-container-check-apt.log
           cannot "no Docker daemon is reachable and docker.io cannot be installed: $(tail -n 1 "$WORK/apt.log") (log: /tmp/tracebank-container-check-apt.log)"; }
    command -v dockerd > /dev/null || cannot "docker.io is installed but dockerd is not on PATH"
  fi
  [ "$(id -u)" -eq 0 ] || cannot "no Docker daemon is reachable and starting dockerd needs root"
  # The client that came with this dockerd (Debian's: /usr/bin/docker, /usr/sbin/dockerd)
  # rather than another one earlier on PATH.
  dockerd_bin=$(command -v dockerd)
  for client in "$(dirname "$dockerd_bin")/docker" /usr/bin/docker; do
    if [ -x "$client" ]; then DOCKER=$client; break; fi
  done
  command -v "$DOCKER" > /dev/null || cannot "dockerd exists but there is no docker client"
  # A dockerd killed earlier leaves its pid file, and a new one then refuses to start.
  if [ -f /var/run/docker.pid ] && ! kill -0 "$(cat /var/run/docker.pid)" 2> /dev/null; then
    rm -f /var/run/docker.pid
  fi
  say "starting $dockerd_bin (log: $WORK/dockerd.log)"
  # shellcheck disable=SC2086  # DOCKERD_FLAGS is a list of flags
  "$dockerd_bin" ${DOCKERD_FLAGS:-} > "$WORK/dockerd.log" 2>&1 7>&- 8>&- 9>&- &
  DOCKERD_PID=$!
  for _ in $(seq 1 60); do
    daemon_up && break
    if ! kill -0 "$DOCKERD_PID" 2> /dev/null; then
      DOCKERD_PID=""
      cp "$WORK/dockerd.log" /tmp/tracebank-container-check-dockerd.log
      cannot "dockerd exited during start-up: $(dockerd_reason) (log: /tmp/tracebank-container-check-dockerd.log)"
    fi
    sleep 1
  done
  daemon_up || cannot "dockerd did not answer within 60 s: $(dockerd_reason) (log: /tmp/tracebank-container-check-dockerd.log, once it is stopped)"
  say "dockerd $("$DOCKER" version -f '{{.Server.Version}}' 2> /dev/null) is up (storage driver $("$DOCKER" info -f '{{.Driver}}' 2> /dev/null))"
fi
DOCKER_OK=1

# ---- 2. base image ------------------------------------------------------------------------
if [ -z "$BASE_IMAGE" ]; then
  BASE_IMAGE=debian:bookworm-slim
  if ! timeout 10 "$DOCKER" image inspect "$BASE_IMAGE" > /dev/null 2>&1; then
    BASE_IMAGE=traceflow/debian-bookworm-minbase:local
    if timeout 10 "$DOCKER" image inspect "$BASE_IMAGE" > /dev/null 2>&1; then
      say "no debian:bookworm-slim here; using $BASE_IMAGE, made by an earlier run"
    else
      BASE_IMAGE=debian:bookworm-slim
      say "pulling $BASE_IMAGE (3 min at most)"
      if ! bounded 180 "$DOCKER" pull -q "$BASE_IMAGE" > "$WORK/pull.log" 2>&1; then
        say "cannot pull $BASE_IMAGE: $(tail -1 "$WORK/pull.log")"
        BASE_IMAGE=traceflow/debian-bookworm-minbase:local
        if ! command -v debootstrap > /dev/null; then
          bounded 300 bash deploy/install-deps.sh --debootstrap > "$WORK/apt.log" 2>&1 \
            || { tail -5 "$WORK/apt.log" >&2; fail "no registry and debootstrap cannot be installed: set BASE_IMAGE to a local Debian 12 image"; }
        fi
        say "building $BASE_IMAGE with debootstrap from the Debian mirror (15 min at most)"
        bounded 900 debootstrap --variant=minbase bookworm "$WORK/rootfs" http://deb.debian.org/debian > "$WORK/debootstrap.log" 2>&1 \
          || { tail -20 "$WORK/debootstrap.log" >&2; fail "debootstrap failed or timed out"; }
        rm -rf "$WORK"/rootfs/var/cache/apt/archives/*.deb "$WORK"/rootfs/var/lib/apt/lists/*
        # shellcheck disable=SC2016  # the inner shell expands its own arguments
        bounded 300 bash -c 'tar -C "$1" -c . | "$2" import - "$3" > /dev/null' _ "$WORK/rootfs" "$DOCKER" "$BASE_IMAGE" \
          || fail "docker import of the debootstrap tree failed"
        rm -rf "$WORK/rootfs"
      fi
    fi
  fi
fi
say "base image: $BASE_IMAGE"

# ---- 3. build -----------------------------------------------------------------------------
say "docker build -f deploy/Dockerfile -t $IMAGE (${BUILD_TIMEOUT_S} s at most; log: $WORK/build.log)"
build_start=$(date +%s)
cache_flags=()
[ "${NO_CACHE:-0}" = "1" ] && cache_flags=(--no-cache)
# Each log line is prefixed with the second it arrived, for the slowest steps below.
# shellcheck disable=SC2016  # the inner shell expands its own arguments
if ! bounded "$BUILD_TIMEOUT_S" bash -c 'set -o pipefail; "$@" 2>&1 | while IFS= read -r l; do printf "%(%s)T %s\n" -1 "$l"; done' _ \
      "$DOCKER" build --force-rm "${cache_flags[@]}" -f deploy/Dockerfile --build-arg "DEBIAN_IMAGE=$BASE_IMAGE" \
      -t "$IMAGE" . > "$WORK/build.log"; then
  tail -40 "$WORK/build.log" >&2
  cp "$WORK/build.log" /tmp/tracebank-container-check-build.log
  fail "docker build failed or timed out (log above; full log: /tmp/tracebank-container-check-build.log)"
fi
build_end=$(date +%s)
cp "$WORK/build.log" /tmp/tracebank-container-check-build.log
ran=$(grep -c -- '---> Running in' "$WORK/build.log" || true)
cached=$(grep -c -- '---> Using cache' "$WORK/build.log" || true)
say "built $IMAGE in $(( build_end - build_start )) s ($("$DOCKER" image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1 / 1e6}'); ${cached:-0} steps from the build cache, ${ran:-0} run)"
# The steps that took 10 s or more (a step lasts until the next one starts).
awk -v end="$build_end" '
  $2 == "Step" { if (name != "") print $1 - t, name; t = $1; name = substr($0, index($0, "Step ")) }
  END { if (name != "") print end - t, name }' "$WORK/build.log" \
  | sort -rn | awk '$1 >= 10 { printf "  %4d s  %s\n", $1, substr($0, index($0, " ") + 1) }' | cut -c1-110 | head -n 5

# ---- 4. run until healthy -----------------------------------------------------------------
env_flags=()
[ $INSECURE -eq 1 ] && env_flags=(-e TRACEBANK_INSECURE=1)
# The image's HEALTHCHECK command, run every 2 s instead of 30 s so that the check is quick.
timeout 60 "$DOCKER" run -d --name "$NAME" -p "127.0.0.1:${PORT}:5555" "${env_flags[@]}" --memory "${MEMORY_MIB}m" \
  --health-interval 2s --health-timeout 5s --health-retries 3 --health-start-period 60s \
  "$IMAGE" --threads 2 > /dev/null || fail "docker run failed${PORT:+ (is 127.0.0.1:$PORT free?)}"
PORT=$(timeout 10 "$DOCKER" port "$NAME" 5555/tcp | sed -n 's/^127\.0\.0\.1:\([0-9]*\)$/\1/p' | head -n 1)
[ -n "$PORT" ] || fail "docker port: the container's 5555 is not published on 127.0.0.1"
say "started container $NAME ($([ $INSECURE -eq 1 ] && echo TRACEBANK_INSECURE=1 || echo Curve)), port 127.0.0.1:$PORT; waiting for healthy (${HEALTHY_TIMEOUT_S} s at most)"
deadline=$(( $(date +%s) + HEALTHY_TIMEOUT_S ))
while true; do
  state=$(timeout 10 "$DOCKER" inspect -f '{{.State.Status}} {{.State.Health.Status}}' "$NAME" 2> /dev/null || echo "gone gone")
  case "$state" in
    "running healthy") break ;;
    "running unhealthy") fail "the container is unhealthy: $("$DOCKER" inspect -f '{{range .State.Health.Log}}{{.Output}}{{end}}' "$NAME" | tail -3)" ;;
    running*) ;;
    *) fail "the container stopped before it was healthy (state: $state)" ;;
  esac
  [ "$(date +%s)" -lt "$deadline" ] || fail "not healthy within ${HEALTHY_TIMEOUT_S} s (state: $state)"
  sleep 1
done
say "docker inspect: healthy; last probe: $("$DOCKER" inspect -f '{{range .State.Health.Log}}{{.Output}}{{end}}' "$NAME" | grep -v '^$' | tail -n 1)"
want_cache=$(( MEMORY_MIB / 4 > 64 ? MEMORY_MIB / 4 : 64 ))
cache_line=$(timeout 10 "$DOCKER" logs "$NAME" 2>&1 | grep -m1 "trace cache" || true)
case "$cache_line" in
  *"trace cache $want_cache MiB"*) say "memory limit ${MEMORY_MIB} MiB: ${cache_line#* info }" ;;
  *) fail "with --memory ${MEMORY_MIB}m the trace cache should be $want_cache MiB; the log says: ${cache_line:-nothing}" ;;
esac

# ---- 5. Health calls ----------------------------------------------------------------------
out=$(timeout 15 "$DOCKER" exec "$NAME" /usr/local/bin/tracebank-healthcheck 2>&1) || fail "docker exec tracebank-healthcheck: $out"
say "docker exec tracebank-healthcheck: $out"

if [ -z "$SERVER_BINARY" ]; then
  timeout 30 "$DOCKER" cp "$NAME:/usr/local/bin/tracebank-server" "$WORK/tracebank-server" > /dev/null \
    || fail "cannot copy the server binary out of the container"
  if "$WORK/tracebank-server" --version > /dev/null 2>&1; then
    SERVER_BINARY=$WORK/tracebank-server
  else
    say "the image's tracebank-server does not run on this host (missing libraries?): the keyless call is made inside the container; pass --server-binary to call from the host"
  fi
fi
if [ -n "$SERVER_BINARY" ]; then
  host_flags=(--endpoint "tcp://127.0.0.1:$PORT" --timeout-ms 3000)
  if [ $INSECURE -eq 0 ]; then
    for f in server.pub healthcheck.pub healthcheck.key; do
      timeout 15 "$DOCKER" exec "$NAME" cat "/var/lib/tracebank/keys/$f" > "$WORK/$f" || fail "cannot read keys/$f from the container"
    done
    chmod 0600 "$WORK/healthcheck.key"
    out=$(timeout 10 "$SERVER_BINARY" health --endpoint "tcp://127.0.0.1:$PORT" --timeout-ms 1000 2>&1) \
      && fail "a Health call without keys was answered: Curve is off ($out)"
    say "host, no keys (must get no answer): $out"
    host_flags+=(--curve-server-key "$WORK/server.pub" --curve-public-key "$WORK/healthcheck.pub"
                 --curve-secret-key "$WORK/healthcheck.key")
  fi
  out=$(timeout 15 "$SERVER_BINARY" health "${host_flags[@]}" 2>&1) || fail "host Health call: $out"
  case "$out" in SERVING*) ;; *) fail "host Health call printed: $out" ;; esac
  say "host, $([ $INSECURE -eq 1 ] && echo "no keys" || echo "Curve with the probe's keys"): $out"
elif [ $INSECURE -eq 0 ]; then
  out=$(timeout 15 "$DOCKER" exec "$NAME" /usr/local/bin/tracebank-server health --endpoint tcp://127.0.0.1:5555 --timeout-ms 1000 2>&1) \
    && fail "a Health call without keys was answered inside the container: Curve is off ($out)"
  say "inside the container, no keys (must get no answer): $out"
fi

# ---- 6. stop and remove -------------------------------------------------------------------
timeout 60 "$DOCKER" stop -t 30 "$NAME" > /dev/null || fail "docker stop timed out"
code=$("$DOCKER" inspect -f '{{.State.ExitCode}}' "$NAME")
[ "$code" = "0" ] || fail "the server exited with status $code after SIGTERM"
timeout 10 "$DOCKER" logs "$NAME" 2>&1 | grep -q "stopped; WAL checkpointed" \
  || fail "the server's log lacks 'stopped; WAL checkpointed'"
say "docker stop: exit status 0, 'stopped; WAL checkpointed' logged"
timeout 40 "$DOCKER" rm -v "$NAME" > /dev/null || fail "docker rm failed"
say "removed container $NAME and its volume"
