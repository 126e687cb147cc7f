#!/bin/bash
# Rebuilds the shipped weights of the MuJoCo benchmark's paper regime (docs/mujoco-policy.md,
# "The mostly-ordered base"):
#   1. TRAIN demos of pack-0123 in the regions layout regime (its nominal scene, each object
#      jittered by +-6 cm, the widest J of the regime map), 40 % of them with stages 2 and 3
#      swapped (an inconsistent demonstrator), the proportional expert (--expert-gain 0.5, as
#      the order-indifferent base's demos): run seeds 1201..1204, 150 episodes each;
#   2. the flow-matching base policy on them (the same network and flags as base_policy, fewer
#      steps) + its torch fixture + SHA-256: ordered_policy.safetensors;
#   3. the T-Dense5 retrieval head (three causal states at frame offsets -20, -10, 0) on round-0
#      style demos of the four tasks in regions (J = 3 cm), run seeds 2101..2104, 30 each, +
#      fixture + SHA-256 + evaluation report: retrieval_head_t5.safetensors.
# Usage: sim/training/make_ordered_weights.sh [BUILD_DIR] [WORK_DIR]   (from the repository root)
# Runs under nice -n 10; about 15 min wall on the 2-core VM when nothing else runs.
set -euo pipefail
BUILD=${1:-build/ci}
WORK=${2:-out/mujoco-ordered-weights}
PY=/usr/bin/python3
DEMOS=$BUILD/sim/mujoco_packing/traceflow-sim-demos
W=sim/policy/weights
[ -x "$DEMOS" ] || { echo "make_ordered_weights: $DEMOS not found (build first, or pass BUILD_DIR)" >&2; exit 2; }
mkdir -p "$WORK" "$W"

SEEDS=$(seq 1201 1204)
printf '%s\n' $SEEDS | xargs -P 2 -I{} nice -n 10 "$DEMOS" --out "$WORK/train_{}.hdf5" --episodes 150 \
  --seed {} --order 0123 --layout regions --jitter 0.06 --swap-fraction 0.4 --expert-gain 0.5 --overwrite
nice -n 10 $PY sim/training/train_policy.py --data $(for s in $SEEDS; do echo "$WORK/train_$s.hdf5"; done) \
  --out $W/ordered_policy.safetensors --arch objects --steps 12000 --batch-size 256 --lr 1e-3 --hidden 128 \
  --time-dim 32 --horizon 10 --norm zscore --seed 0 --threads 1 | tee "$WORK/train_policy.log"
cp "$WORK/train_policy.log" $W/ordered_policy_training.log
$PY sim/training/policy_fixture.py --weights $W/ordered_policy.safetensors \
  --out $W/ordered_policy_fixture.safetensors --rows 32 --seed 0
(cd $W && sha256sum ordered_policy.safetensors > ordered_policy.safetensors.sha256)

tasks=(0123 3210 1302 2031)
for i in 0 1 2 3; do
  nice -n 10 "$DEMOS" --out "$WORK/round0_${tasks[$i]}.hdf5" --episodes 30 --seed $((2101 + i)) \
    --order "${tasks[$i]}" --layout regions --jitter 0.03 --overwrite
done
nice -n 10 $PY sim/training/train_head.py --data "$WORK"/round0_*.hdf5 --out $W/retrieval_head_t5.safetensors \
  --steps 1500 --batch-size 256 --hidden 256 --out-dim 64 --input T --frame-offsets=-20,-10,0 --seed 0 \
  --threads 1 --report $W/retrieval_head_t5_report.json | tee "$WORK/train_head.log"
cp "$WORK/train_head.log" $W/retrieval_head_t5_training.log
$PY sim/training/policy_fixture.py --weights $W/retrieval_head_t5.safetensors \
  --out $W/retrieval_head_t5_fixture.safetensors --rows 32 --seed 0
(cd $W && sha256sum retrieval_head_t5.safetensors > retrieval_head_t5.safetensors.sha256)
