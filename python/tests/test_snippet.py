"""The TraceFlowPolicy and LeRobot snippets of docs/python.md are the code these tests run:
read from the doc (between their snippet markers) and executed against a real bank, with the
PI0Pytorch stand-in (openpi_standin.py) in an openpi Policy, its VLM state captured, and the LeRobot stand-in (lerobot_standin.py) as LeRobot's.
Checks: guided replies of H × d_robot actions (LeRobot: chunks, RTC from the 2nd query), one
episode recorded with every executed row (0 + 5 + 5 at the queries, 5 at end_episode).
"""

import pathlib
import re
import sqlite3

import numpy as np

from serving_support import HORIZON, KEY_DIM, ROBOT_DIM, make_bank, sidecar_config, trace_states, write_head

DOC = pathlib.Path(__file__).resolve().parents[2] / "docs" / "python.md"


def snippet():
    text = DOC.read_text(encoding="utf-8")
    m = re.search(r"<!-- snippet: openpi[^\n]*-->\n```python\n(.*?)```\n<!-- snippet end -->", text, re.S)
    assert m, f"no openpi snippet in {DOC}"
    return m.group(1)


def test_the_documented_snippet_runs_guided_and_records(server, client, tmp_path):
    from openpi_standin import OpenpiPolicy, PI0Pytorch, Pi0Config

    code = snippet()
    assert len(code.strip().splitlines()) <= 10
    assert "vlm_state" not in code and "head_input_fn" not in code  # the key is captured, not written
    head = str(tmp_path / "head.safetensors")
    write_head(head)
    make_bank(client, "snippet", head)
    queries = iter(range(100))
    model = PI0Pytorch(Pi0Config(action_dim=ROBOT_DIM, action_horizon=HORIZON, width=KEY_DIM))
    policy = OpenpiPolicy(model, robot_dim=ROBOT_DIM)
    scope = {"policy": policy,
             "sidecar_json": sidecar_config(str(tmp_path / "sidecar.json"), server.endpoint, "snippet"),
             "observe": lambda: {"observation/state": trace_states(0, [5 * next(queries)])[0], "prompt": "pack"}}
    exec(compile(code, str(DOC), "exec"), scope)
    capture = model._traceflow_vlm_capture
    assert capture.captures == 3 and scope["guided"].last_vlm_state.shape == (KEY_DIM,)
    assert np.array_equal(scope["guided"].last_vlm_state, capture.state()[0].numpy())  # this query's state
    reply = scope["reply"]
    assert scope["actions"].shape == (HORIZON, ROBOT_DIM) and np.all(np.isfinite(scope["actions"]))
    assert reply["traceflow"]["guided"] is True and reply["traceflow"]["success_windows"] == 3
    episode_id = reply["traceflow"]["episode_id"]
    conn = sqlite3.connect(f"file:{server.db}?mode=ro", uri=True, timeout=10)
    try:
        (count,) = conn.execute("SELECT COUNT(*) FROM episode_steps WHERE episode_id = ?", (episode_id,)).fetchone()
    finally:
        conn.close()
    assert count == 15, (scope["guided"].last_episode_error, scope["sidecar"].counters())


def lerobot_snippet():
    text = DOC.read_text(encoding="utf-8")
    m = re.search(r"<!-- snippet: lerobot[^\n]*-->\n```python\n(.*?)```\n<!-- snippet end -->", text, re.S)
    assert m, f"no lerobot snippet in {DOC}"
    return m.group(1)


def test_the_documented_lerobot_snippet_runs_guided_with_rtc_and_records(server, client, tmp_path):
    """The LeRobot snippet against a real bank, with the LeRobot stand-in (lerobot_standin.py)
    as `modeling_pi0` and its PI0Policy: predict_action_chunk (never select_action), RTC
    guided mode from the second query on (the previous chunk's leftover), every query
    guided, the committed chunks recorded (0 + 5 + 5 rows at the queries, 5 at the end)."""
    import importlib.util

    import torch
    import traceflow
    from traceflow.mock import Mixture

    code = lerobot_snippet()
    assert "predict_action_chunk" in code and "select_action" not in code.replace("never select_action", "")
    head = str(tmp_path / "head.safetensors")
    write_head(head)
    make_bank(client, "lerobot", head)
    spec = importlib.util.spec_from_file_location("lerobot_standin_snippet",
                                                  pathlib.Path(__file__).with_name("lerobot_standin.py"))
    modeling = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(modeling)
    rng = np.random.default_rng(3)
    mixture = Mixture(0.5 * rng.normal(size=(3, HORIZON, ROBOT_DIM)), [1.0, 2.0, 3.0], 0.05)
    policy = modeling.FlowPolicy(modeling.FlowModel(mixture, rtc_config=modeling.RTCConfig(execution_horizon=5)),
                                 action_dim=ROBOT_DIM)
    chunks, queries = [], iter(range(100))

    def observe():
        q = next(queries)
        batch = {"observation.state": torch.from_numpy(trace_states(0, [5 * q]))}
        if not chunks:
            return batch, {}
        return batch, {"inference_delay": 2, "prev_chunk_left_over": chunks[-1][:, 5:]}

    original = policy.predict_action_chunk

    def predict_action_chunk(batch, **kwargs):
        chunk = original(batch, **kwargs)
        chunks.append(chunk)
        return chunk

    policy.predict_action_chunk = predict_action_chunk
    rtc_steps = []
    rtc_denoise = policy.model.rtc_processor.denoise_step

    def counted(**kwargs):
        rtc_steps.append(kwargs["prev_chunk_left_over"] is not None)
        return rtc_denoise(**kwargs)

    policy.model.rtc_processor.denoise_step = counted
    sidecar = traceflow.Sidecar.from_config(sidecar_config(str(tmp_path / "sidecar.json"), server.endpoint, "lerobot"))
    scope = {"modeling_pi0": modeling, "policy": policy, "sidecar": sidecar, "observe": observe,
             "vlm_state": lambda batch: batch["observation.state"].numpy()[0]}
    exec(compile(code, str(DOC), "exec"), scope)
    hook = modeling._traceflow_hook
    assert hook is scope["hook"] and len(chunks) == 3 and scope["r"].guided
    assert rtc_steps == [False] * 10 + [True] * 20  # RTC's correction on the 2nd and 3rd queries
    assert scope["chunk"].shape == (1, HORIZON, ROBOT_DIM) and torch.all(torch.isfinite(scope["chunk"]))
    episode_id = sidecar.episode_id
    conn = sqlite3.connect(f"file:{server.db}?mode=ro", uri=True, timeout=10)
    try:
        (count,) = conn.execute("SELECT COUNT(*) FROM episode_steps WHERE episode_id = ?", (episode_id,)).fetchone()
    finally:
        conn.close()
    assert count == 15, sidecar.counters()
