#!/usr/bin/env bash
# Sets up a fresh Debian 12 machine and runs TraceFlow's main job: traceflow-demo, the
# end-to-end evaluation on the embedded SQLite default. It starts tracebank-server as a
# separate process on a loopback port with a database in a temporary directory, creates a
# bank, imports a scripted expert's demonstrations as round 0, and runs the paired arms on
# the ordered-packing mock task (Base, TraceFlow bounded, TraceFlow direct, TraceFlow after
# one joint stacking round of its own rollouts), then prints the table (docs/evaluation.md).
# Extra arguments go to traceflow-demo (try --help; e.g. --out-dir demo-results).
set -euo pipefail
cd "$(dirname "$0")/.."

bash deploy/install-deps.sh
jobs=$(nproc 2>/dev/null || echo 2)
cmake -S . -B build/release -DCMAKE_BUILD_TYPE=Release -DTRACEFLOW_BUILD_TESTS=OFF -DTRACEFLOW_BUILD_BENCH=OFF
cmake --build build/release -j "$jobs" --target traceflow-demo tracebank-server
./build/release/client/eval/traceflow-demo --server-binary ./build/release/server/tracebank-server "$@"
