"""traceflow.serve against a real tracebank-server, driven by a client written from openpi's
wire format alone (serving_support.WireClient: msgpack + openpi's ndarray maps, metadata
first), as an unmodified openpi client would.

Checks, on real replies:
- GET /healthz answers 200; the metadata frame comes first and carries SPEC §11's
  "traceflow" map (version, bank, action_horizon, action_dim, guidance config);
- an episode driven over the socket gets guided H × d_robot chunks (3 success windows:
  the bank's round-0 traces), and is recorded: the bank's stored steps are exactly the
  executed actions the client sent (read from the server's SQLite file, read-only);
- FinishEpisode labels it (the bridge's job, here the test's), StackRound (the admin path)
  admits it into round 1, and the next episode over the socket retrieves from that round
  (4 success windows);
- a malformed request gets a text frame with the error and the connection closes (1011);
  an object-dtype array is refused the same way; the server keeps serving new connections;
- without any traceflow/* key a connection is one episode and n_exec defaults to the
  replan interval.
"""

import sqlite3
import time
import types
import urllib.request

import numpy as np
import pytest

from serving_support import (HORIZON, ROBOT_DIM, TASK, ServeProcess, WireClient, env_with_pythonpath, make_bank,
                             pack, sidecar_config, trace_states, write_head)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """One bank server, one bank and one traceflow.serve for the module (each start costs
    seconds: the serve process imports torch)."""
    import traceflow
    from conftest import ServerProcess, server_binary

    tmp = tmp_path_factory.mktemp("serve")
    server = ServerProcess(server_binary(), tmp)
    try:
        client = traceflow.Client(server.endpoint, deadline_ms=5000)
        head = str(tmp / "head.safetensors")
        write_head(head)
        make_bank(client, "served", head)
        config = sidecar_config(str(tmp / "sidecar.json"), server.endpoint, "served")
        proc = ServeProcess(["--sidecar-config", config, "--replan-interval", "4"], env=env_with_pythonpath())
        try:
            yield types.SimpleNamespace(server=server, client=client, serve=proc)
        finally:
            assert proc.stop() in (0, -15), "".join(proc.lines)
    finally:
        server.stop()


def _stored_actions(db, episode_id):
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10)
    try:
        rows = conn.execute("SELECT step, action FROM episode_steps WHERE episode_id = ? ORDER BY step",
                            (episode_id,)).fetchall()
    finally:
        conn.close()
    assert [r[0] for r in rows] == list(range(len(rows)))
    return np.stack([np.frombuffer(r[1], "<f4") for r in rows]) if rows else np.zeros((0, ROBOT_DIM))


def _run_episode(wire, name, queries, rng):
    """Drives one episode; returns (replies, the executed actions sent, the end reply)."""
    replies, sent = [], []
    for q in range(queries):
        obs = {"observation/state": trace_states(0, [4 * q])[0], "prompt": TASK, "traceflow/episode": name}
        if q > 0:
            executed = (replies[-1]["actions"][:4] + rng.normal(scale=1e-3, size=(4, ROBOT_DIM))).astype(np.float32)
            obs.update({"traceflow/n_exec": 4, "traceflow/executed_actions": executed})
            sent.append(executed)
        else:
            obs["traceflow/n_exec"] = 0
        replies.append(wire.infer(obs))
    executed = replies[-1]["actions"][:3].astype(np.float32).copy()
    sent.append(executed)
    end = wire.infer({"traceflow/control": "end_episode", "traceflow/episode": name, "traceflow/n_exec": 3,
                      "traceflow/executed_actions": executed})
    return replies, np.concatenate(sent), end


def test_health_metadata_episode_recording_stacking(stack):
    from traceflow.v1 import tracebank_pb2 as pb

    served, server, client = stack.serve, stack.server, stack.client
    with urllib.request.urlopen(f"http://127.0.0.1:{served.port}/healthz", timeout=10) as r:
        assert r.status == 200
    rng = np.random.default_rng(11)
    wire = WireClient(served.port)
    meta = wire.metadata["traceflow"]
    assert meta["version"] == 1 and meta["bank"] == "served"
    assert meta["action_horizon"] == HORIZON and meta["action_dim"] == ROBOT_DIM
    assert meta["guidance"]["k_pos"] == 16 and meta["guidance"]["mode"] == "bounded"

    replies, sent, end = _run_episode(wire, "ep-1", 3, rng)
    for reply in replies:
        assert reply["actions"].shape == (HORIZON, ROBOT_DIM) and reply["actions"].dtype == np.float32
        assert np.all(np.isfinite(reply["actions"]))
        tf = reply["traceflow"]
        assert tf["guided"] is True, tf
        assert tf["reason"] == "none" and tf["success_windows"] == 3 and tf["failure_windows"] == 0
        assert tf["retrieval_ms"] >= 0.0
        assert "infer_ms" in reply["server_timing"] and "infer_ms" in reply["policy_timing"]
    episode_id = replies[0]["traceflow"]["episode_id"]
    assert episode_id > 0 and end["traceflow"]["episode_id"] == episode_id and "actions" not in end

    stored = _stored_actions(server.db, episode_id)
    assert stored.shape == sent.shape == (4 + 4 + 3, ROBOT_DIM)
    assert np.array_equal(stored, sent)

    client.finish_episode(episode_id=episode_id, success=True)
    stacked = client.stack_round(bank="served", rule=pb.ADMISSION_RULE_SUCCESS)
    assert stacked.committed and stacked.round == 1
    assert [(e.episode_id, e.admitted) for e in stacked.episodes] == [(episode_id, True)]

    replies2, _, _ = _run_episode(wire, "ep-2", 1, rng)
    tf = replies2[0]["traceflow"]
    assert tf["guided"] is True and tf["success_windows"] == 4, tf
    assert tf["episode_id"] not in (0, episode_id)
    wire.close()


def test_errors_close_the_connection_and_the_server_keeps_serving(stack):
    served = stack.serve
    import msgpack
    import websockets

    object_array = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}
    for bad in (b"\xc1 not msgpack", msgpack.packb({"observation/state": object_array}),
                pack({"traceflow/control": "reboot"}), pack([1, 2, 3])):
        wire = WireClient(served.port)
        wire.send_raw(bad)
        text = wire.recv_raw()
        assert isinstance(text, str) and text.startswith("Traceback"), text
        with pytest.raises(websockets.ConnectionClosed) as closed:
            wire.recv_raw()
        assert closed.value.code == 1011
        wire.close()
    wire = WireClient(served.port)
    reply = wire.infer({"observation/state": trace_states(1, [0])[0]})
    assert reply["actions"].shape == (HORIZON, ROBOT_DIM)
    wire.close()


def test_a_connection_without_traceflow_keys_is_one_episode(stack):
    served, server = stack.serve, stack.server
    wire = WireClient(served.port)
    replies = [wire.infer({"observation/state": trace_states(2, [4 * q])[0], "prompt": TASK}) for q in range(3)]
    episode_ids = {r["traceflow"]["episode_id"] for r in replies}
    assert len(episode_ids) == 1 and 0 not in episode_ids
    wire.close()
    # n_exec defaulted to the replan interval (4): two chunks' first 4 rows so far, plus the
    # last chunk's 0 rows recorded when the connection closed.
    episode_id = episode_ids.pop()
    for _ in range(100):
        stored = _stored_actions(server.db, episode_id)
        if len(stored) == 8:
            break
        time.sleep(0.05)
    # Exactly the actions the client got back (not the server's internal final chunk, which
    # the sidecar would unnormalize again: up to 1.8e-7 off).
    returned = np.concatenate([replies[0]["actions"][:4], replies[1]["actions"][:4]]).astype(np.float32)
    assert np.array_equal(stored, returned), np.abs(stored - returned).max()
