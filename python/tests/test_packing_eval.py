"""Paired evaluation through the Python path: on the packing mock, the bounded TraceFlow arm
run through TraceFlowPolicy (torch mock through the wrapped denoise_step, the Sidecar's
split retrieve, torch guidance) against the C++ evaluator's bounded arm (traceflow-eval:
Sidecar::Query, C++ EulerSampler and GuidanceField) on the same seed.

Both sides build the same bank from the same seed: the random head's weights, the expert's
demonstrations, the layouts, the VLM states and the flow noise come from the same random
streams (packing_sim transcribes them). The outcomes must agree episode by episode on the
aggregate TSR, WS and CSR; the per-step floats differ only by rounding (torch vs C++ op
order, openpi's accumulated time vs (steps−k)/steps), which a packing decision can in
principle amplify: the test asserts equality and, on failure, says by how much.
"""

import csv
import os
import subprocess

import numpy as np
import pytest

import traceflow
from traceflow.integrations import TraceFlowPolicy
from traceflow.mock import MixtureFlowModel, MockPolicy, PackingConfig, packing_mixture

from packing_sim import (DEMO_STREAM, LAYOUT_STREAM, OBS_STREAM, Encoder, Env, Task, derive_seed, flow_noise,
                         make_layout, random_head_tensors, run_expert)
from serving_support import HEAD_METADATA, write_safetensors

SEED, EPISODES, DEMOS = 5, 8, 24
ARM = "TraceFlow (bounded)"


def _eval_binary():
    explicit = os.environ.get("TRACEFLOW_EVAL")
    if explicit:
        return explicit
    server = os.environ.get("TRACEFLOW_SERVER", "")
    build = os.path.dirname(os.path.dirname(server))
    return os.path.join(build, "client", "eval", "traceflow-eval")


def _cpp_bounded_arm(tmp_path):
    binary = _eval_binary()
    assert os.path.exists(binary), f"traceflow-eval not found at {binary} (set TRACEFLOW_EVAL)"
    out = tmp_path / "cpp"
    cmd = [binary, "--seed", str(SEED), "--episodes", str(EPISODES), "--demos", str(DEMOS), "--threads", "1",
           "--out-dir", str(out), "--workdir", str(tmp_path / "cpp-work")]
    if os.environ.get("TRACEFLOW_SERVER"):
        cmd += ["--server-binary", os.environ["TRACEFLOW_SERVER"]]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    with open(out / "results.csv", newline="") as f:
        rows = {r["arm"]: r for r in csv.DictReader(f)}
    r = rows[ARM]
    return {"n": int(r["n"]), "tsr": int(r["tsr"]), "ws": int(r["ws"]), "stages": int(r["stages"]),
            "guided": int(r["guided"]), "queries": int(r["queries"])}


def _python_bounded_arm(server, client, tmp_path):
    encoder = Encoder()
    head = str(tmp_path / "head.safetensors")
    write_safetensors(head, random_head_tensors(), HEAD_METADATA)
    from traceflow.v1 import tracebank_pb2 as pb

    client.create_bank(name="packing", key_dim=0, action_dim=3, anchor_stride=5, head_path=head)
    traces = []
    for i in range(DEMOS):
        layout = make_layout(derive_seed(SEED, DEMO_STREAM, i, 0))
        states, actions, gripper, success = run_expert(layout, encoder, derive_seed(SEED, DEMO_STREAM, i, 1))
        traces.append(pb.Trace(task="pack_fruits", success=success, rollout=False,
                               actions=traceflow.to_tensor(actions), gripper=traceflow.to_tensor(gripper),
                               head_inputs=traceflow.to_tensor(states)))
    client.import_traces(bank="packing", traces=traces)

    cfg = PackingConfig()
    stats = tmp_path / "norm_stats.json"
    stats.write_text('{"norm_stats": {"actions": {"mean": [0, 0, 0.5], "std": [0.05, 0.05, 0.5]}}}')
    sidecar = traceflow.Sidecar.from_json(
        {"endpoint": server.endpoint, "bank": "packing", "task": "pack_fruits", "deadline_ms": 200,
         "session_deadline_ms": 2000, "record": False, "gripper_column": 2,
         "chunk": {"horizon": Task.horizon, "dim": 3, "robot_dim": 3},
         "normalizer": {"kind": "zscore", "norm_stats": str(stats), "key": "actions"}})
    policy = MockPolicy(MixtureFlowModel(Task.horizon, 3), robot_dim=3, norm_mean=cfg.norm_mean, norm_std=cfg.norm_std)
    guided_policy = TraceFlowPolicy(policy, sidecar, head_input_fn=lambda obs: obs["observation/state"])
    result = {"n": EPISODES, "tsr": 0, "ws": 0, "stages": 0, "guided": 0, "queries": 0}
    for e in range(EPISODES):
        env = Env(make_layout(derive_seed(SEED, LAYOUT_STREAM, e)))
        executed, q = 0, 0
        while not env.done():
            obs = env.observe()
            reply = guided_policy.infer({
                "observation/state": encoder.encode(obs, derive_seed(SEED, OBS_STREAM, e, q)),
                "mock/mixture": packing_mixture(cfg, obs),
                "mock/noise": flow_noise(SEED, e, q).reshape(Task.horizon, 3),
                "traceflow/episode": f"e{e}", "traceflow/n_exec": executed})
            result["queries"] += 1
            result["guided"] += int(reply["traceflow"]["guided"])
            executed = 0
            while executed < Task.n_exec and not env.done():
                env.step(reply["actions"][executed])
                executed += 1
            q += 1
        guided_policy.infer({"traceflow/control": "end_episode", "traceflow/episode": f"e{e}",
                             "traceflow/n_exec": executed})
        outcome = env.outcome()
        result["tsr"] += int(outcome["success"])
        result["ws"] += int(outcome["wrong_sequence"])
        result["stages"] += outcome["stages"]
    return result


def test_python_bounded_arm_reproduces_the_cpp_evaluator(server, client, tmp_path):
    cpp = _cpp_bounded_arm(tmp_path)
    python = _python_bounded_arm(server, client, tmp_path)
    print(f"packing, seed {SEED}, {EPISODES} episodes, {DEMOS} demos: C++ {cpp}, Python {python}")
    assert python["guided"] == python["queries"] > 0, python
    assert cpp["guided"] == cpp["queries"], cpp
    assert {k: python[k] for k in ("n", "tsr", "ws", "stages")} == {k: cpp[k] for k in ("n", "tsr", "ws", "stages")}, \
        f"Python path {python} vs C++ evaluator {cpp}"
    assert python["queries"] == cpp["queries"], (python, cpp)
