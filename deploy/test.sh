#!/usr/bin/env bash
# Sets up a fresh Debian 12 machine and runs the whole test suite:
#   1. installs the Debian packages (deploy/install-deps.sh),
#   2. builds everything with warnings as errors and runs every test with ctest,
#   3. builds again with AddressSanitizer + UndefinedBehaviorSanitizer and runs the unit tests.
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
