#!/usr/bin/env bash
# The regime map of issue 24 (docs/evaluation.md, "Where TraceFlow helps"): the MuJoCo
# benchmark on the TEST split, settings chosen beforehand on DEV (never changed here).
#   1. t2      the paper's T2 row: regions J = 3 cm, the mostly-ordered base, realworld preset
#              with the T-Dense5 head; Base, bounded, direct, one joint stacking round, and
#              bounded with the similarity-scaled caps (beyond the paper); 200 paired episodes.
#   2. harm    the same regime with a bank that teaches the base's own failure (demos packed
#              0213, imported as pack-0123): does bounded keep CSR, does direct lower it?
#   3. map     reference preset, the shipped S head: {continuous, regions J = 1, 3, 6 cm} x
#              {order-indifferent, mostly-ordered base}; Base, bounded, direct, sim. caps;
#              200 paired episodes a cell.
#   4. realmap realworld preset + T-Dense5 head for the mostly-ordered base at J = 1, 6 cm and
#              continuous (J = 3 is the t2 row).
#   5. banksize Base, bounded, direct against the round-0 demos (10, 200, 1000; 50 is in t2 and
#              map-indifferent-continuous): regions J = 3 cm with the t2 row's settings, and
#              continuous layouts with the order-indifferent base and the reference preset
#              (each layout regime with the base that is competent in it).
#   6. stacking five stacking rounds from an empty bank in the t2 row's regime: 3 admission
#              rules x 6 independent histories (run seeds 4021..4050, 5 seeds x 6 episodes =
#              30 paired evaluation episodes and 30 collection rollouts per round each);
#              pool with deploy/study/summarize_stacking.py OUT/stack-*/.
#   7. joint   the map's "+1 joint round" arm (Base beside it for the pairing) in every map
#              and realmap cell: joint-<base>-<regime> (reference), joint-real-ordered-<regime>.
# Each cell writes CSV / JSON / PNG under OUT/<cell>/; summarize with
#   /usr/bin/python3 deploy/study/summarize_regimes.py OUT
# Usage: deploy/study/regime_map.sh [BUILD_DIR] [OUT] [STAGES]   (from the repository root;
#   STAGES: a comma list of t2,harm,map,realmap,banksize,stacking,joint; default all). Prints one
#   line per cell.
set -euo pipefail
BUILD=${1:-build/ci}
OUT=${2:-docs/results/regime-test}
STAGES=${3:-t2,harm,map,realmap,banksize,stacking,joint}
EVAL=$BUILD/client/eval/traceflow-eval
[ -x "$EVAL" ] || { echo "regime_map: $EVAL not found (build first, or pass BUILD_DIR)" >&2; exit 2; }
mkdir -p "$OUT"
run() {  # run NAME ARGS...: one cell, its table in OUT/NAME.txt
  local name=$1; shift
  local t0; t0=$(date +%s)
  local demos=(--demos 50)  # unless the cell names its own
  [[ " $* " == *" --demos "* ]] && demos=()
  "$EVAL" --task mujoco --split test --threads 2 --out-dir "$OUT/$name" "${demos[@]}" "$@" > "$OUT/$name.txt" 2> "$OUT/$name.log"
  echo "regime_map: $name done in $(( $(date +%s) - t0 )) s"
}
has() { [[ ",$STAGES," == *",$1,"* ]]; }
REAL=(--base ordered --head t-dense5 --preset realworld)
if has t2; then
  run t2 --seeds 4001-4020 --episodes 10 --layout regions --jitter 0.03 "${REAL[@]}" \
    --arms base,bounded,direct,stacking,simcaps
fi
if has harm; then
  run harm-0213 --seeds 4001-4020 --episodes 10 --layout regions --jitter 0.03 "${REAL[@]}" \
    --bank-mismatch order --bank-order 0213 --arms base,bounded,direct,simcaps
fi
if has map; then
  for base in ordered indifferent; do
    run "map-$base-continuous" --seeds 4001-4020 --episodes 10 --base $base --layout continuous \
      --arms base,bounded,direct,simcaps
    for j in 0.01 0.03 0.06; do
      run "map-$base-J${j#0.0}" --seeds 4001-4020 --episodes 10 --base $base --layout regions --jitter $j \
        --arms base,bounded,direct,simcaps
    done
  done
fi
if has realmap; then
  run "real-ordered-continuous" --seeds 4001-4020 --episodes 10 --layout continuous "${REAL[@]}" \
    --arms base,bounded,direct,simcaps
  for j in 0.01 0.06; do
    run "real-ordered-J${j#0.0}" --seeds 4001-4020 --episodes 10 --layout regions --jitter $j "${REAL[@]}" \
      --arms base,bounded,direct,simcaps
  done
fi
if has banksize; then
  for d in 10 200 1000; do
    run "bank-regions-d$d" --seeds 4001-4020 --episodes 10 --layout regions --jitter 0.03 "${REAL[@]}" \
      --demos $d --arms base,bounded,direct
    run "bank-continuous-d$d" --seeds 4001-4020 --episodes 10 --base indifferent --layout continuous \
      --demos $d --arms base,bounded,direct
  done
fi
if has stacking; then
  for rule in success failure joint; do
    for h in 1 2 3 4 5 6; do
      lo=$((4016 + 5 * h))
      run "stack-$rule-$h" --seeds $lo-$((lo + 4)) --episodes 6 --layout regions --jitter 0.03 "${REAL[@]}" \
        --demos 0 --rounds 5 --admission $rule --arms base,bounded,stacking
    done
  done
fi
if has joint; then
  for base in ordered indifferent; do
    run "joint-$base-continuous" --seeds 4001-4020 --episodes 10 --base $base --layout continuous --arms base,stacking
    for j in 0.01 0.03 0.06; do
      run "joint-$base-J${j#0.0}" --seeds 4001-4020 --episodes 10 --base $base --layout regions --jitter $j \
        --arms base,stacking
    done
    if [ $base = ordered ]; then
      run "joint-real-ordered-continuous" --seeds 4001-4020 --episodes 10 --layout continuous "${REAL[@]}" \
        --arms base,stacking
      for j in 0.01 0.06; do
        run "joint-real-ordered-J${j#0.0}" --seeds 4001-4020 --episodes 10 --layout regions --jitter $j "${REAL[@]}" \
          --arms base,stacking
      done
    fi
  done
fi
