#!/usr/bin/env bash
# Installs every Debian package TraceFlow needs to build, test and run.
# The one place dependencies are named: the README, .ci/run and deploy/Dockerfile call it.
# Idempotent: packages already present are left as they are; apt runs only when needed.
set -euo pipefail

packages=(
  build-essential cmake pkg-config git
  libzmq3-dev cppzmq-dev
  libprotobuf-dev protobuf-compiler
  libeigen3-dev libspdlog-dev libfmt-dev
  libsqlite3-dev sqlite3
  libgtest-dev libgmock-dev libbenchmark-dev
  nlohmann-json3-dev libcli11-dev libssl-dev libhdf5-dev libzip-dev gnuplot-nox
  python3 python3-zmq python3-protobuf python3-numpy python3-h5py
  # Policy serving and the robot bridge (SPEC section 11): WebSocket + msgpack in C++.
  libwebsocketpp-dev libasio-dev libmsgpack-cxx-dev
  # The Python package (python/): bindings, torch guidance, the openpi-compatible server.
  pybind11-dev python3-pybind11 python3-dev python3-torch python3-pytest
  python3-websockets python3-msgpack python3-pip python3-setuptools python3-wheel
  # The MuJoCo benchmark (sim/).
  libmujoco-dev
)

missing=()
for p in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
    missing+=("$p")
  fi
done

if [ ${#missing[@]} -eq 0 ]; then
  echo "install-deps: all ${#packages[@]} packages present"
  exit 0
fi

echo "install-deps: installing ${missing[*]}"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
