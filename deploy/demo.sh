#!/usr/bin/env bash
# Sets up a fresh Debian 12 machine and runs TraceFlow's main job: traceflow-demo, the
# end-to-end evaluation on the embedded SQLite default. It starts tracebank-server as a
# separate process on a loopback port with a database in a temporary directory, creates a
# bank, imports scripted expert demonstrations as round 0, and runs paired arms
# (docs/evaluation.md), then prints the Table III-like summary.
#
# Two tasks (pick with TRACEFLOW_DEMO_TASK or a first argument --task mujoco|mock):
#   mujoco  (default) the MuJoCo packing benchmark in two regimes side by side, 100 DEV
#           episodes each (run seeds 3001..3005) with 50 expert demos from a slightly
#           different embodiment: the paper's regime (regions J = 3 cm, the mostly-ordered
#           base, realworld preset, T-Dense5 head; Base, bounded, direct, one joint stacking
#           round, similarity-scaled caps) and continuous layouts (the order-indifferent base;
#           Base, bounded); then two sentences on where TraceFlow helped. About 4.5 minutes on
#           2 cores after the build.
#   mock    the ordered-packing mock (the fast integration-test task): the paper's arms on 400
#           episodes, ~30 s.
# Extra arguments go to traceflow-demo (try --help; e.g. --out-dir demo-results).
#   TRACEFLOW_DEMO_TASK=mock bash deploy/demo.sh
#   bash deploy/demo.sh --task mock --out-dir demo-results
set -euo pipefail
cd "$(dirname "$0")/.."

task="${TRACEFLOW_DEMO_TASK:-mujoco}"
if [[ "${1:-}" == "--task" && -n "${2:-}" ]]; then
  task="$2"
  shift 2
fi
case "$task" in
  mock|mujoco) ;;
  *) echo "demo.sh: unknown task '$task' (mock, mujoco)" >&2; exit 2 ;;
esac

bash deploy/install-deps.sh
jobs=$(nproc 2>/dev/null || echo 2)
cmake -S . -B build/release -DCMAKE_BUILD_TYPE=Release -DTRACEFLOW_BUILD_TESTS=OFF -DTRACEFLOW_BUILD_BENCH=OFF
cmake --build build/release -j "$jobs" --target traceflow-demo tracebank-server
start=$(date +%s)
./build/release/client/eval/traceflow-demo --task "$task" --server-binary ./build/release/server/tracebank-server "$@"
echo "demo ($task): $(( $(date +%s) - start )) s wall after the build"
