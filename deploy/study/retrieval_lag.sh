#!/usr/bin/env bash
# The retrieval-lag measurement (docs/results/retrieval-lag/README.md, docs/evaluation.md
# "Retrieval lag"): Base, bounded and similarity-scaled-caps TraceFlow, each at lag 0 and
# lag 1, side by side on the same paired episodes, in the paper's regime (the T2 row's
# settings: regions J = 3 cm, the mostly-ordered base, realworld preset, T-Dense5 head, 50
# demos). DEV first (run seeds 3010..3015 x 10), then TEST in two runs (4001..4020 x 10 = the
# T2 row's episodes, then 4021..4040 x 10), each followed by the paired lag-1-vs-lag-0 tests
# from its results.json, and last the two TEST runs pooled (400 paired episodes).
# About 3 + 2 x 8 minutes on the 2-core development VM.
# Usage: deploy/study/retrieval_lag.sh [BUILD_DIR] [OUT_DIR]
set -euo pipefail
BUILD=${1:-build/ci}
OUT=${2:-retrieval-lag}
EVAL="$BUILD/client/eval/traceflow-eval"
[ -x "$EVAL" ] || { echo "retrieval_lag: $EVAL not found (build first, or pass BUILD_DIR)" >&2; exit 2; }
mkdir -p "$OUT"
ARMS=base,bounded,bounded-lag1,simcaps,simcaps-lag1
REAL=(--base ordered --head t-dense5 --preset realworld --layout regions --jitter 0.03 --demos 50)
run() {  # run NAME SPLIT SEEDS
  local t0; t0=$(date +%s)
  "$EVAL" --task mujoco --split "$2" --seeds "$3" --episodes 10 --threads 2 "${REAL[@]}" --arms "$ARMS" \
    --progress plain --out-dir "$OUT/$1" > "$OUT/$1.txt" 2> "$OUT/$1.log"
  echo "retrieval_lag: $1 done in $(( $(date +%s) - t0 )) s"
  python3 "$(dirname "$0")/paired_arms.py" "$OUT/$1/results.json" | tee "$OUT/$1.paired.txt"
}
run dev dev 3010-3015
run test test 4001-4020
run test2 test 4021-4040
python3 "$(dirname "$0")/paired_arms.py" "$OUT/test/results.json" "$OUT/test2/results.json" | tee "$OUT/test-pooled.txt"
