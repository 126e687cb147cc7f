#!/usr/bin/env bash
# Installs the Debian packages TraceFlow needs to build, test and run.
# The one place dependencies are named: the README, .ci/run, deploy/Dockerfile and
# deploy/container-check.sh call it.
#
#   deploy/install-deps.sh              everything: build, test and run the whole project
#   deploy/install-deps.sh --server     only what building tracebank-server needs (the container's build stage)
#   deploy/install-deps.sh --docker     Debian's Docker engine (docker.io), for deploy/container-check.sh
#   deploy/install-deps.sh --debootstrap  debootstrap, for container-check's offline base image
#   deploy/install-deps.sh --arx5       optional: KDL, kdl_parser, urdfdom for building against the real
#                                       arx5-sdk (docs/bridge.md; SOEM is not in Debian: built from source)
#   deploy/install-deps.sh --list [--server|...]  print a selection's packages, install nothing
#
# Idempotent: packages already present are left as they are; apt runs only when needed.
set -euo pipefail

# tracebank-server alone (server/, bank/, client/, proto/, common/): the container's build stage.
server=(
  build-essential cmake pkg-config
  libzmq3-dev cppzmq-dev
  libprotobuf-dev protobuf-compiler
  libeigen3-dev libspdlog-dev libfmt-dev
  libsqlite3-dev
  # The PostgreSQL store (--store postgresql://...): the client library only.
  libpq-dev
  nlohmann-json3-dev libcli11-dev libssl-dev
  # The optional /metrics endpoint (--metrics-bind): HTTP from cpp-httplib.
  libcpp-httplib-dev
)
# The rest of the project, its tests and benchmarks.
rest=(
  git sqlite3
  libgtest-dev libgmock-dev libbenchmark-dev
  # The admin CLI's trace files (client/admin/); the evaluator's plots.
  libhdf5-dev libzip-dev gnuplot-nox
  python3 python3-zmq python3-protobuf python3-numpy python3-h5py
  # The /metrics test parses the scrape with the reference text-format parser.
  python3-prometheus-client
  # Policy serving and the robot bridge (SPEC section 11): WebSocket + msgpack in C++.
  libwebsocketpp-dev libasio-dev libmsgpack-cxx-dev
  # The Python package (python/): bindings, torch guidance, the openpi-compatible server.
  pybind11-dev python3-pybind11 python3-dev python3-torch python3-pytest
  python3-websockets python3-msgpack python3-pip python3-setuptools python3-wheel
  # The MuJoCo benchmark (sim/).
  libmujoco-dev
  # The PostgreSQL store's tests start their own server (initdb in a temporary folder).
  postgresql-15
  # The web inspector's browser test (client/inspect/; cpp-httplib is in the server's list).
  chromium chromium-driver python3-selenium
)
# deploy/container-check.sh, only where no Docker daemon runs (docker.io conflicts with
# Docker's own docker-ce packages) and where no registry serves debian:bookworm-slim.
docker=(docker.io)
debootstrap=(debootstrap)
# Optional: Arx5Arm against the real arx5-sdk (-DTRACEFLOW_WITH_ARX5=ON, docs/bridge.md).
# The SDK's headers include KDL, kdl_parser and urdfdom's headers; libboost-container-dev
# only for the SDK's own CMake. Not part of the default install.
arx5=(liborocos-kdl-dev libkdl-parser-dev liburdfdom-headers-dev liburdfdom-dev libboost-container-dev)

list=0
selection=all
for arg in "$@"; do
  case "$arg" in
    --list) list=1 ;;
    --server|--docker|--debootstrap|--arx5) selection=${arg#--} ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "install-deps: unknown argument $arg (see --help)" >&2; exit 2 ;;
  esac
done
case "$selection" in
  all) packages=("${server[@]}" "${rest[@]}") ;;
  server) packages=("${server[@]}") ;;
  docker) packages=("${docker[@]}") ;;
  debootstrap) packages=("${debootstrap[@]}") ;;
  arx5) packages=("${arx5[@]}") ;;
esac
if [ $list -eq 1 ]; then
  printf '%s\n' "${packages[@]}"
  exit 0
fi

missing=()
for p in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if [ ${#missing[@]} -eq 0 ]; then
  echo "install-deps: all ${#packages[@]} packages present ($selection)"
  exit 0
fi

echo "install-deps: installing ${missing[*]}"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
