#!/usr/bin/env bash
# The three-process deployment in simulation (docs/bridge.md): tracebank-server,
# traceflow-policy-server (the packing mock with the sidecar inside) and
# traceflow-bridge --arm sim, as three processes on loopback. It runs N episodes labeled by
# the simulated success check, stacks a round with `tracebank-admin stack`, runs N more on
# the same layouts, and prints TSR / WS per round.
#
#   deploy/sim-deployment.sh [--build DIR] [--episodes N] [--demos M] [--workdir DIR] [--rule joint]
#
# Each process reads one config file, written into the work directory first (bank.toml,
# policy-server.json, bridge.toml); docs/bridge.md describes them.
set -euo pipefail

BUILD=build
EPISODES=10
DEMOS=40
WORKDIR=""
RULE=joint
while [[ $# -gt 0 ]]; do
  case "$1" in
    --build) BUILD="$2"; shift 2 ;;
    --episodes) EPISODES="$2"; shift 2 ;;
    --demos) DEMOS="$2"; shift 2 ;;
    --workdir) WORKDIR="$2"; shift 2 ;;
    --rule) RULE="$2"; shift 2 ;;
    -h|--help) sed -n '2,12p' "$0"; exit 0 ;;
    *) echo "unknown argument: $1" >&2; exit 2 ;;
  esac
done
BUILD="$(cd "$BUILD" && pwd)"
SERVER="$BUILD/server/tracebank-server"
ADMIN="$BUILD/client/admin/tracebank-admin"
POLICY="$BUILD/guidance/serving/traceflow-policy-server"
BRIDGE="$BUILD/client/bridge/traceflow-bridge"
SEED_TOOL="$BUILD/client/bridge/traceflow-sim-seed"
for b in "$SERVER" "$ADMIN" "$POLICY" "$BRIDGE" "$SEED_TOOL"; do
  [[ -x "$b" ]] || { echo "missing $b: build it first (cmake --build $BUILD)" >&2; exit 1; }
done
if [[ -z "$WORKDIR" ]]; then
  WORKDIR="$(mktemp -d -t traceflow-sim-XXXXXX)"
fi
mkdir -p "$WORKDIR"
WORKDIR="$(cd "$WORKDIR" && pwd)"
PY=/usr/bin/python3
PIDS=()
cleanup() {
  for pid in "${PIDS[@]}"; do kill "$pid" 2>/dev/null || true; done
  for pid in "${PIDS[@]}"; do wait "$pid" 2>/dev/null || true; done
}
trap cleanup EXIT

wait_file() {  # path seconds
  for _ in $(seq 1 $(( $2 * 20 ))); do [[ -s "$1" ]] && return 0; sleep 0.05; done
  echo "timed out waiting for $1" >&2; return 1
}

echo "work directory: $WORKDIR"
"$SEED_TOOL" --out "$WORKDIR" --demos "$DEMOS"

# 1. The bank server (config: bank.toml).
cat > "$WORKDIR/bank.toml" <<TOML
db = "$WORKDIR/bank.db"
bind = "tcp://127.0.0.1:*"
endpoint-file = "$WORKDIR/bank.endpoint"
threads = 2
TOML
rm -f "$WORKDIR/bank.endpoint"
"$SERVER" --config "$WORKDIR/bank.toml" > "$WORKDIR/bank.log" 2>&1 &
PIDS+=($!)
wait_file "$WORKDIR/bank.endpoint" 20
BANK_ENDPOINT="$(cat "$WORKDIR/bank.endpoint")"
echo "tracebank-server at $BANK_ENDPOINT"
"$ADMIN" --server "$BANK_ENDPOINT" create --bank sim --action-dim 3 --head "$WORKDIR/retrieval_head.safetensors" > /dev/null
"$ADMIN" --server "$BANK_ENDPOINT" import --bank sim "$WORKDIR/demos.hdf5" --keys "" \
  --head-inputs obs/head_inputs --gripper gripper --task packing > "$WORKDIR/import.log" 2>&1
echo "bank sim: $DEMOS expert demonstrations as round 0"

# 2. The policy server (config: policy-server.json).
cat > "$WORKDIR/policy-server.json" <<JSON
{"bank": "sim", "bank_endpoint": "$BANK_ENDPOINT", "port": 0}
JSON
rm -f "$WORKDIR/policy.port"
"$POLICY" --config "$WORKDIR/policy-server.json" --port-file "$WORKDIR/policy.port" > "$WORKDIR/policy.log" 2>&1 &
PIDS+=($!)
wait_file "$WORKDIR/policy.port" 20
POLICY_PORT="$(tr -d '\n' < "$WORKDIR/policy.port")"
echo "traceflow-policy-server at ws://127.0.0.1:$POLICY_PORT"

# 3. The bridge (config: bridge.toml), once per round on the same layouts.
cat > "$WORKDIR/bridge.toml" <<TOML
arm = "sim"
policy = "ws://127.0.0.1:$POLICY_PORT"
bank-endpoint = "$BANK_ENDPOINT"
label-from = "sim"
episodes = $EPISODES
seed = 1
task = "packing"
record-dir = "$WORKDIR/episodes"
TOML
run_round() {  # round
  "$BRIDGE" --config "$WORKDIR/bridge.toml" --episode-prefix "round$1" \
    --summary-json "$WORKDIR/round$1.json" > "$WORKDIR/bridge-round$1.log" 2>&1
  tail -n 1 "$WORKDIR/bridge-round$1.log"
}
echo "round 0: $EPISODES episodes"
run_round 0
"$ADMIN" --server "$BANK_ENDPOINT" stack --bank sim --rule "$RULE" | tail -n 3
echo "round 1: $EPISODES episodes"
run_round 1

"$PY" - "$WORKDIR" <<'PY'
import json, sys
w = sys.argv[1]
print("round  episodes  TSR     WS      held ticks")
for r in (0, 1):
    eps = json.load(open(f"{w}/round{r}.json"))["episodes"]
    n = len(eps)
    tsr = sum(e["label"] == "success" for e in eps) / n
    ws = sum(e["wrong_sequence"] for e in eps) / n
    held = sum(e["held_ticks"] for e in eps) / max(1, sum(e["ticks"] for e in eps))
    print(f"{r:5d}  {n:8d}  {tsr:6.2f}  {ws:6.2f}  {100 * held:5.1f} %")
PY
