"""One traceflow-bridge episode against the Python policy server (traceflow.serve, SPEC §11),
serving traceflow.packing's PackingPolicy over the keys the bridge's packing scene sends,
with two cameras (the scene seen from above, a synthetic one). The server runs in this
process (traceflow.serve.PolicyServer on a free loopback port, on its own thread) so that
the test can see what each request carried after the wire: the episode completes (ticks run,
rows sent, the server episode ended), and every request's images were uint8 [224, 224, 3]
arrays under the bridge's keys. Nothing is guided (no sidecar, no bank).

Run by ctest (label integration;python) with TRACEFLOW_BRIDGE = the traceflow-bridge binary
and PYTHONPATH = <src>/python:<build>/python.
"""
import asyncio
import json
import os
import subprocess
import sys
import threading

import numpy as np

from traceflow.integrations import TraceFlowPolicy
from traceflow.packing import PackingPolicy
from traceflow.serve import PolicyServer

BRIDGE = os.environ["TRACEFLOW_BRIDGE"]
IMAGE_KEYS = ("observation/image", "observation/wrist_image")


class Recording:
    """A TraceFlowPolicy session that keeps, per request, the images the policy received."""

    def __init__(self):
        self.lock = threading.Lock()
        self.images = []      # per query: {key: (shape, dtype)}
        self.controls = []    # traceflow/control values received
        self.scene_frames = set()

    def make_session(self):
        policy = PackingPolicy(seed=3)
        session = TraceFlowPolicy(policy, None, replan_interval=5)
        recording = self
        infer = session.infer

        def recorded_infer(obs):
            out = infer(obs)
            with recording.lock:
                if "traceflow/control" in obs:
                    recording.controls.append(obs["traceflow/control"])
                else:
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
