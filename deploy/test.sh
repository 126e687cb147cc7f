#!/usr/bin/env bash
# Sets up a fresh Debian 12 machine and runs the whole test suite:
#   1. installs the Debian packages (deploy/install-deps.sh),
#   2. builds everything with warnings as errors and runs every test with ctest,
#   3. builds again with AddressSanitizer + UndefinedBehaviorSanitizer and runs the unit tests,
#   4. builds the tracebank-server container image and checks it for real
#      (deploy/container-check.sh: healthy, a keyless call refused, a Curve call answered, a
#      clean stop), then once more with TRACEBANK_INSECURE=1, which takes the image from the
#      build cache; each run's seconds are printed. Where no Docker daemon runs and none can be
#      started, this step says so in one line and the command fails (docs/operations.md,
#      "Container", says how to run it on another machine).
# Build trees: build/ci and build/asan. Exit status is non-zero on any failure.
set -euo pipefail
cd "$(dirname "$0")/.."

bash deploy/install-deps.sh
jobs=$(nproc 2>/dev/null || echo 2)

echo "== build (warnings are errors) =="
cmake -S . -B build/ci -DCMAKE_BUILD_TYPE=RelWithDebInfo -DTRACEFLOW_WERROR=ON
cmake --build build/ci -j "$jobs"
echo "== ctest: all tests =="
ctest --test-dir build/ci --output-on-failure -j "$jobs" --timeout 600

echo "== build (ASan + UBSan) =="
cmake -S . -B build/asan -DCMAKE_BUILD_TYPE=Debug -DTRACEFLOW_WERROR=ON -DTRACEFLOW_SANITIZE=ON \
  -DTRACEFLOW_BUILD_BENCH=OFF
cmake --build build/asan -j "$jobs"
echo "== ctest: unit tests under the sanitizers =="
ASAN_OPTIONS=detect_leaks=1:abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
  ctest --test-dir build/asan --output-on-failure -j "$jobs" --timeout 900 -L unit

echo "== container: build the tracebank-server image and check it (deploy/container-check.sh) =="
# Root installs and starts Docker where no daemon answers (as install-deps.sh, sudo otherwise).
container_check=(bash deploy/container-check.sh)
if [ "$(id -u)" -ne 0 ] && ! timeout 15 docker info > /dev/null 2>&1; then
  container_check=(sudo "${container_check[@]}")
fi
# The host's own build of the server makes the calls from outside the container.
for mode in "" --insecure; do
  step_start=$(date +%s)
  rc=0
  "${container_check[@]}" --server-binary build/ci/server/tracebank-server $mode || rc=$?
  echo "== container check${mode:+ $mode}: $([ $rc -eq 0 ] && echo passed || echo "FAILED (exit $rc)") in $(( $(date +%s) - step_start )) s =="
  [ $rc -eq 0 ] || exit 1
done
