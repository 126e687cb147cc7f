#!/bin/bash
# Rebuilds the shipped weights of the MuJoCo packing task (docs/mujoco-policy.md):
#   1. base-policy TRAIN demos: run seeds 1011..1034, 100 episodes each (2400 layouts), uniformly
#      random order, the proportional expert (--expert-gain 0.5: smooth deltas, see
#      docs/mujoco-policy.md), two seeds at a time;
#   2. the flow-matching base policy (train_policy.py --arch objects: the object-centric
#      network) + its torch fixture + SHA-256;
#   3. round-0 demos in each task's order: run seeds 2001..2004 (tasks 0123, 3210, 1302, 2031);
#   4. the retrieval head (train_head.py) + its torch fixture + SHA-256 + evaluation report.
# Usage: sim/training/make_weights.sh [BUILD_DIR] [WORK_DIR]   (from the repository root)
# Runs under nice -n 10; about 35 min wall on the 2-core VM (see the doc's figures).
set -euo pipefail
BUILD=${1:-build}
WORK=${2:-out/mujoco-weights}
PY=/usr/bin/python3
DEMOS=$BUILD/sim/mujoco_packing/traceflow-sim-demos
W=sim/policy/weights
mkdir -p "$WORK" "$W"

POLICY_SEEDS=$(seq 1011 1034)
printf '%s\n' $POLICY_SEEDS | xargs -P 2 -I{} nice -n 10 "$DEMOS" --out "$WORK/train_{}.hdf5" --episodes 100 \
  --seed {} --order random --expert-gain 0.5 --overwrite
nice -n 10 $PY sim/training/train_policy.py --data $(for s in $POLICY_SEEDS; do echo "$WORK/train_$s.hdf5"; done) \
  --out $W/base_policy.safetensors --arch objects --steps 20000 --batch-size 256 --lr 1e-3 --hidden 128 \
  --time-dim 32 --horizon 10 --norm zscore --seed 0 --threads 1 | tee "$WORK/train_policy.log"
$PY sim/training/policy_fixture.py --weights $W/base_policy.safetensors --out $W/base_policy_fixture.safetensors \
  --rows 32 --seed 0
(cd $W && sha256sum base_policy.safetensors > base_policy.safetensors.sha256)

tasks=(0123 3210 1302 2031)
for i in 0 1 2 3; do
  nice -n 10 "$DEMOS" --out "$WORK/round0_${tasks[$i]}.hdf5" --episodes 20 --seed $((2001 + i)) \
    --order "${tasks[$i]}" --overwrite
done
nice -n 10 $PY sim/training/train_head.py --data "$WORK"/round0_*.hdf5 --out $W/retrieval_head.safetensors \
  --steps 1500 --batch-size 256 --hidden 256 --out-dim 64 --input S --seed 0 --threads 1 \
  --report $W/retrieval_head_report.json | tee "$WORK/train_head.log"
$PY sim/training/policy_fixture.py --weights $W/retrieval_head.safetensors \
  --out $W/retrieval_head_fixture.safetensors --rows 32 --seed 0
(cd $W && sha256sum retrieval_head.safetensors > retrieval_head.safetensors.sha256)
