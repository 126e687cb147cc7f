"""An openpi-format policy client written from the wire format alone (SPEC §11): WebSocket
binary frames of msgpack, numpy arrays as msgpack_numpy maps with bytes keys, the metadata
frame first, a text frame for an error. It knows nothing of TraceFlow's code; it speaks to a
running traceflow-policy-server and writes what it saw as JSON for the C++ test to check.

Usage: openpi_client.py --port PORT --out result.json
"""
import argparse
import asyncio
import json
import urllib.request

import msgpack
import numpy as np
import websockets


def pack_array(obj):  # openpi_client.msgpack_numpy.pack_array
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def unpack_array(obj):  # openpi_client.msgpack_numpy.unpack_array
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj):
    return msgpack.packb(obj, default=pack_array)


def unpackb(data):
    return msgpack.unpackb(data, object_hook=unpack_array)


class Scene:
    """A stand-in for the packing scene: the end effector moves by the executed actions."""

    def __init__(self):
        self.ee = np.array([0.0, 0.0], np.float32)
        self.gripper = 0.0
        self.last_move = np.zeros(2, np.float32)
        self.step = 0

    def observation(self):
        return {
            "observation/ee": self.ee.copy(),
            "observation/gripper": np.float32(self.gripper),  # a numpy scalar (npgeneric)
            "observation/held": -1,
            "observation/fruit": np.array([[-0.32, 0.38], [0.0, 0.5], [0.32, 0.38]], np.float32),
            "observation/in_box": np.zeros(3, np.bool_),
            "observation/box": np.zeros(2, np.float64),
            "observation/last_move": self.last_move.copy(),
            "observation/step": self.step,
            "prompt": "packing",
        }

    def execute(self, rows):
        for r in rows:
            self.last_move = r[:2].astype(np.float32)
            self.ee = self.ee + self.last_move
            self.gripper = float(r[2])
            self.step += 1


async def infer(ws, obs):
    await ws.send(packb(obs))
    reply = await ws.recv()
    if isinstance(reply, str):
        raise RuntimeError(f"Error in inference server:\n{reply}")
    return unpackb(reply)


async def run(port, out):
    uri = f"ws://127.0.0.1:{port}"
    result = {}
    # 1. An episode with the traceflow/* keys; the "safety clipped" rows sent back are 0.9x the chunk's.
    async with websockets.connect(uri, compression=None, max_size=None) as ws:
        first = await ws.recv()
        result["metadata_is_binary"] = isinstance(first, bytes)
        metadata = unpackb(first)
        result["metadata"] = json.loads(json.dumps(metadata))
        horizon = metadata["traceflow"]["action_horizon"]
        n_exec = 5
        scene = Scene()
        executed, replies, prev = [], [], None
        for q in range(4):
            obs = scene.observation()
            obs["traceflow/episode"] = "ep-A"
            obs["traceflow/guidance"] = "on"
            if prev is None:
                obs["traceflow/n_exec"] = 0
            else:
                rows = (prev[:n_exec] * np.float32(0.9)).astype(np.float32)
                obs["traceflow/n_exec"] = n_exec
                obs["traceflow/executed_actions"] = rows
                executed.extend(rows.tolist())
            reply = await infer(ws, obs)
            actions = reply["actions"]
            assert isinstance(actions, np.ndarray), type(actions)
            result.setdefault("actions_dtype", actions.dtype.str)
            result.setdefault("actions_shape", list(actions.shape))
            tf = reply["traceflow"]
            replies.append({k: tf[k] for k in tf})
            timing = sorted(list(reply["policy_timing"]) + list(reply["server_timing"]))
            result.setdefault("timing_keys_first", timing)
            result["timing_keys_last"] = timing
            prev = actions
            scene.execute((prev[:n_exec] * np.float32(0.9)).astype(np.float32))
        last = (prev[:n_exec] * np.float32(0.9)).astype(np.float32)
        executed.extend(last.tolist())
        end = await infer(ws, {"traceflow/control": "end_episode", "traceflow/episode": "ep-A",
                               "traceflow/n_exec": n_exec, "traceflow/executed_actions": last})
        result["end"] = end["traceflow"]
        result["end_has_actions"] = "actions" in end
        result["replies"] = replies
        result["executed"] = executed
        result["horizon"] = horizon

    # 2. A plain openpi client (no traceflow/* key), then a request that fails.
    async with websockets.connect(uri, compression=None, max_size=None) as ws:
        unpackb(await ws.recv())
        scene = Scene()
        plain = await infer(ws, scene.observation())
        result["plain_shape"] = list(plain["actions"].shape)
        result["plain_n_exec"] = [plain["traceflow"]["n_exec"]]
        plain = await infer(ws, scene.observation())
        result["plain_n_exec"].append(plain["traceflow"]["n_exec"])
        await ws.send(packb({"observation/ee": "not an array"}))
        err = await ws.recv()
        result["error_is_text"] = isinstance(err, str)
        result["error_text"] = err if isinstance(err, str) else ""
        try:
            await asyncio.wait_for(ws.recv(), timeout=5)
            result["closed_after_error"] = False
        except websockets.exceptions.ConnectionClosed as e:
            result["closed_after_error"] = True
            result["close_code"] = e.code
    # 3. The health check.
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
        result["healthz"] = r.status
    with open(out, "w") as f:
        json.dump(result, f)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    asyncio.run(run(a.port, a.out))


if __name__ == "__main__":
    main()
