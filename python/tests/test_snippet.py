"""The TraceFlowPolicy snippet of docs/python.md is the code this test runs: it is read from
the doc (between its snippet markers) and executed against a real bank, with a torch mock
as the openpi policy. Checks: guided replies of H × d_robot actions, one episode recorded
with every executed row (0 + 5 + 5 at the queries, 5 at end_episode).
"""

import pathlib
import re
import sqlite3

import numpy as np

from serving_support import HORIZON, ROBOT_DIM, make_bank, sidecar_config, trace_states, write_head

DOC = pathlib.Path(__file__).resolve().parents[2] / "docs" / "python.md"


def snippet():
    text = DOC.read_text(encoding="utf-8")
    m = re.search(r"<!-- snippet: openpi[^\n]*-->\n```python\n(.*?)```\n<!-- snippet end -->", text, re.S)
    assert m, f"no openpi snippet in {DOC}"
    return m.group(1)


def test_the_documented_snippet_runs_guided_and_records(server, client, tmp_path):
    from traceflow.mock import MockPolicy

    code = snippet()
    assert len(code.strip().splitlines()) <= 10
    head = str(tmp_path / "head.safetensors")
    write_head(head)
    make_bank(client, "snippet", head)
    queries = iter(range(100))
    scope = {"policy": MockPolicy.demo(horizon=HORIZON, dim=ROBOT_DIM, robot_dim=ROBOT_DIM),
             "sidecar_json": sidecar_config(str(tmp_path / "sidecar.json"), server.endpoint, "snippet"),
             "vlm_state": lambda obs: obs["observation/state"],
             "observe": lambda: {"observation/state": trace_states(0, [5 * next(queries)])[0], "prompt": "pack"}}
    exec(compile(code, str(DOC), "exec"), scope)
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
