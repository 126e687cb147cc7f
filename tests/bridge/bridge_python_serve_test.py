"""One traceflow-bridge episode against the Python policy server (traceflow.serve, SPEC §11),
serving traceflow.packing's PackingPolicy over the keys the bridge's packing scene sends,
with two cameras (the scene seen from above, a synthetic one). The server runs in this
process (traceflow.serve.PolicyServer on a free loopback port, on its own thread) so that
the test can see what each request carried after the wire: the episode completes (ticks run,
rows sent, the server episode ended), and every request's images were uint8 [224, 224, 3]
arrays under the bridge's keys. Nothing is guided there (no sidecar, no bank).

The second test runs the same episode guided: a real tracebank-server with the simulated
bank of deploy/sim-deployment.sh (traceflow-sim-seed's random head and expert demos), the
server's TraceFlowPolicy with a Sidecar keyed by PackingPolicy.head_input (the mock VLM
state made by the C++ encoder from the bridge's keys), and the bridge sending its labels
to the bank: the queries are guided, and the bank holds one labeled, untruncated episode
whose stored rows are the rows the arm executed (count and the bridge's own trace file).

Run by ctest (label integration;python) with TRACEFLOW_BRIDGE, TRACEFLOW_SERVER,
TRACEFLOW_ADMIN, TRACEFLOW_SIM_SEED = the binaries and PYTHONPATH =
<src>/python:<build>/python.
"""
import asyncio
import json
import os
import socket
import sqlite3
import subprocess
import sys
import threading
import time

import numpy as np

from traceflow.integrations import TraceFlowPolicy
from traceflow.packing import PackingPolicy
from traceflow.serve import PolicyServer

BRIDGE = os.environ["TRACEFLOW_BRIDGE"]
IMAGE_KEYS = ("observation/image", "observation/wrist_image")


class Recording:
    """A TraceFlowPolicy session that keeps, per request, the images the policy received and
    the reply's traceflow info."""

    def __init__(self, sidecar_config=None):
        self.lock = threading.Lock()
        self.images = []      # per query: {key: (shape, dtype)}
        self.controls = []    # traceflow/control values received
        self.scene_frames = set()
        self.infos = []       # per query: the reply's "traceflow" map
        self.keys = []        # per query (guided test): the head input the policy sent
        self.sidecar_config = sidecar_config

    def make_session(self):
        policy = PackingPolicy(seed=3)
        sidecar = None
        if self.sidecar_config is not None:
            import traceflow

            sidecar = traceflow.Sidecar.from_json(self.sidecar_config)
        session = TraceFlowPolicy(policy, sidecar, head_input_fn=policy.head_input, replan_interval=5)
        recording = self
        infer = session.infer

        def recorded_infer(obs):
            out = infer(obs)
            with recording.lock:
                if "traceflow/control" in obs:
                    recording.controls.append(obs["traceflow/control"])
                else:
                    recording.infos.append(dict(out.get("traceflow", {})))
                    if recording.sidecar_config is not None:
                        recording.keys.append(policy.head_input(obs))
                    if "observation/image" in obs:
                        recording.images.append(dict(policy.last_images))
                        recording.scene_frames.add(np.asarray(obs["observation/image"]).tobytes().__hash__())
            return out

        session.infer = recorded_infer
        return session


def serve_in_background(recording):
    ready = threading.Event()
    state = {}

    def run():
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        stop = loop.create_future()
        state["stop"] = lambda: loop.call_soon_threadsafe(lambda: stop.done() or stop.set_result(None))
        server = PolicyServer(recording.make_session, port=0)

        def on_ready(port):
            state["port"] = port
            ready.set()

        loop.run_until_complete(server.run(ready=on_ready, stop=stop))
        loop.close()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(30), "traceflow.serve did not start"
    return state, thread


def test_one_bridge_episode_against_traceflow_serve(tmp_path):
    recording = Recording()
    state, thread = serve_in_background(recording)
    summary = tmp_path / "summary.json"
    try:
        proc = subprocess.run(
            [BRIDGE, "--arm", "sim", "--policy", f"ws://127.0.0.1:{state['port']}", "--episodes", "1",
             "--label-from", "sim", "--max-ticks", "120", "--seed", "5", "--episode-prefix", "py",
             "--camera", "observation/image=scene", "--camera", "observation/wrist_image=synthetic",
             "--summary-json", str(summary), "--connect-timeout", "20"],
            stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=90)
    finally:
        state["stop"]()
        thread.join(10)
    print(proc.stdout)
    print(proc.stderr, file=sys.stderr)
    assert proc.returncode == 0, proc.stderr
    episodes = json.loads(summary.read_text())["episodes"]
    assert len(episodes) == 1
    ep = episodes[0]
    assert ep["episode"] == "py-0"
    assert ep["ticks"] > 20
    assert ep["rows"] > 20, "the Python server's chunks reached the arm"
    assert ep["rows"] + ep["held_ticks"] == ep["ticks"]
    # The server saw the episode's queries, each with both images as openpi's clients send
    # them, and the bridge's end_episode.
    with recording.lock:
        images = list(recording.images)
        controls = list(recording.controls)
        frames = len(recording.scene_frames)
    assert len(images) >= ep["rows"] // 5
    for per_query in images:
        assert set(per_query) == set(IMAGE_KEYS), per_query
        for key in IMAGE_KEYS:
            assert per_query[key] == ((224, 224, 3), "|u1"), (key, per_query[key])
    assert controls == ["end_episode"]
    assert frames > 1, "the scene camera's frames follow the scene"


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _start_bank(tmp_path):
    """tracebank-server on a free loopback port with bank "sim": the simulated deployment's
    random head and 20 expert demos (deploy/sim-deployment.sh's steps)."""
    subprocess.run([os.environ["TRACEFLOW_SIM_SEED"], "--out", str(tmp_path), "--demos", "20"], check=True,
                   capture_output=True, timeout=60)
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    log = open(tmp_path / "bank.log", "wb")
    proc = subprocess.Popen([os.environ["TRACEFLOW_SERVER"], "--db", str(tmp_path / "bank.db"), "--bind", endpoint,
                             "--threads", "2", "--log-level", "warn"], stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)
    import traceflow

    admin = [os.environ["TRACEFLOW_ADMIN"], "--server", endpoint]
    probe = traceflow.Client(endpoint, deadline_ms=200, retries=0)
    end = time.monotonic() + 20
    while True:
        try:
            if probe.health().status == "SERVING":
                break
        except traceflow.TraceFlowError:
            pass
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise RuntimeError("tracebank-server did not start: " + (tmp_path / "bank.log").read_text())
    subprocess.run(admin + ["create", "--bank", "sim", "--action-dim", "3", "--head",
                            str(tmp_path / "retrieval_head.safetensors")], check=True, capture_output=True, timeout=30)
    subprocess.run(admin + ["import", "--bank", "sim", str(tmp_path / "demos.hdf5"), "--keys", "", "--head-inputs",
                            "obs/head_inputs", "--gripper", "gripper", "--task", "packing"],
                   check=True, capture_output=True, timeout=60)
    return proc, endpoint


def test_a_guided_bridge_episode_against_traceflow_serve_reaches_the_bank_whole(tmp_path):
    bank, endpoint = _start_bank(tmp_path)
    # The packing mock's z-score normalization (PackingConfig.norm_mean / norm_std) as the
    # sidecar's normalizer, so that the bank's windows (robot units) meet the policy's space.
    (tmp_path / "norm_stats.json").write_text(json.dumps(
        {"norm_stats": {"actions": {"mean": [0.0, 0.0, 0.5], "std": [0.05, 0.05, 0.5]}}}))
    config = {"endpoint": endpoint, "bank": "sim", "task": "packing", "deadline_ms": 2000,
              "session_deadline_ms": 2000, "gripper_column": 2,
              "chunk": {"horizon": 10, "dim": 3, "robot_dim": 3},
              "normalizer": {"kind": "zscore", "norm_stats": str(tmp_path / "norm_stats.json")}}
    recording = Recording(json.dumps(config))
    state, thread = serve_in_background(recording)
    summary = tmp_path / "summary.json"
    try:
        proc = subprocess.run(
            [BRIDGE, "--arm", "sim", "--policy", f"ws://127.0.0.1:{state['port']}", "--episodes", "1",
             "--label-from", "sim", "--bank-endpoint", endpoint, "--task", "packing", "--max-ticks", "120",
             "--seed", "5", "--episode-prefix", "g", "--record-dir", str(tmp_path / "episodes"),
             "--summary-json", str(summary), "--connect-timeout", "20"],
            stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=90)
    finally:
        state["stop"]()
        thread.join(10)
        bank.terminate()
        bank.wait(10)
    print(proc.stdout)
    print(proc.stderr, file=sys.stderr)
    assert proc.returncode == 0, proc.stderr
    ep = json.loads(summary.read_text())["episodes"][0]
    assert ep["rows"] > 20
    assert "(bank: sent)" in proc.stdout, proc.stdout
    with recording.lock:
        infos = list(recording.infos)
    assert infos, "no query reached the policy"
    # Every query keyed by the mock VLM state is guided (today's gap: each was refused).
    assert all(i.get("guided") for i in infos), [(i.get("guided"), i.get("reason")) for i in infos]
    assert all(i.get("success_windows", 0) > 0 for i in infos)
    # The bank holds exactly one episode: labeled, not truncated, with the executed rows.
    conn = sqlite3.connect(f"file:{tmp_path / 'bank.db'}?mode=ro", uri=True, timeout=10)
    try:
        episodes = conn.execute("SELECT episode_id, state, outcome, length, truncated FROM episodes").fetchall()
        assert len(episodes) == 1, episodes
        episode_id, st, outcome, length, truncated = episodes[0]
        steps = conn.execute("SELECT action FROM episode_steps WHERE episode_id = ? ORDER BY step",
                             (episode_id,)).fetchall()
    finally:
        conn.close()
    assert episode_id == ep["episode_id"]
    assert st == 1 and truncated == 0, (st, truncated)  # 1: labeled
    assert outcome == (1 if ep["label"] == "success" else 0)
    assert length == ep["rows"] == len(steps)
    stored = np.stack([np.frombuffer(r[0], "<f4") for r in steps])
    import h5py  # noqa: PLC0415 (the bridge's own file of the rows it sent)

    with h5py.File(tmp_path / "episodes" / "g-0.hdf5", "r") as f:
        names = {}
        f.visit(lambda name: names.setdefault(name.split("/")[-1], []).append(name))
        assert len(names["actions"]) == 1 and len(names["head_inputs"]) == 1, names
        sent = np.asarray(f[names["actions"][0]], np.float32)
        scene_states = np.asarray(f[names["head_inputs"][0]], np.float32)
    np.testing.assert_array_equal(stored, sent[:, :3])
    # The Python policy's keys are the C++ encoder's states of the same scenes: each query's
    # head input is (to the float32 rounding of the wire's observation) the scene's own state
    # before one of the ticks that sent a row.
    with recording.lock:
        keys = np.stack(recording.keys)
    assert keys.shape[1] == scene_states.shape[1] == 256
    nearest = np.min(np.linalg.norm(keys[:, None, :] - scene_states[None, :, :], axis=2), axis=1)
    assert np.all(nearest < 1e-4 * np.linalg.norm(keys, axis=1)), nearest
