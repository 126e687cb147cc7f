#!/usr/bin/env bash
# Sets up a fresh Debian 12 machine and runs TraceFlow's main job.
# For now the main job is the guidance example: one action chunk sampled from an analytic
# flow-matching policy with and without TraceFlow guidance, with the per-step record.
# Extra arguments go to the example (try --help).
set -euo pipefail
cd "$(dirname "$0")/.."

bash deploy/install-deps.sh
jobs=$(nproc 2>/dev/null || echo 2)
cmake -S . -B build/release -DCMAKE_BUILD_TYPE=Release -DTRACEFLOW_BUILD_TESTS=OFF -DTRACEFLOW_BUILD_BENCH=OFF
cmake --build build/release -j "$jobs" --target guidance_example
./build/release/examples/guidance "$@"
