"""Helpers of the bank-backed tests: a retrieval head file, a small bank of round-0
traces, a sidecar config, traceflow.serve as a subprocess, and an openpi wire client
written from the wire format alone (msgpack maps, openpi's ndarray maps, metadata first).

Every wait is bounded; processes are stopped by the fixtures that start them.
"""

import json
import os
import re
import struct
import subprocess
import sys
import time

import numpy as np

KEY_DIM = 16          # the VLM state (head input) size of the test bank
TOKEN_DIM = 16
ROBOT_DIM = 3
HORIZON = 10
TASK = "pack"
TRACE_LEN = 30
STRIDE = 2


def write_safetensors(path, tensors, metadata):
    """F32 tensors (name order) and string metadata as a safetensors file."""
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        values = np.ascontiguousarray(tensors[name], "<f4")
        blob = values.tobytes()
        header[name] = {"dtype": "F32", "shape": list(values.shape), "data_offsets": [offset, offset + len(blob)]}
        blobs.append(blob)
        offset += len(blob)
    header["__metadata__"] = dict(metadata)
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * ((8 - len(text) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text + b"".join(blobs))


HEAD_METADATA = {"traceflow.arch": "mlp3", "traceflow.input": "S", "traceflow.gelu": "erf"}


def write_head(path, in_dim=KEY_DIM, hidden=32, out=TOKEN_DIM, seed=29):
    """A frozen random S-input MLP head as a safetensors file (docs/retrieval-head.md)."""
    rng = np.random.default_rng(seed)
    tensors = {}
    for name, o, i in (("fc1", hidden, in_dim), ("fc2", hidden, hidden), ("fc3", out, hidden)):
        tensors[name + ".weight"] = rng.normal(size=(o, i)) / np.sqrt(i)
        tensors[name + ".bias"] = np.zeros(o)
    write_safetensors(path, tensors, HEAD_METADATA)


def trace_states(trace, steps):
    """The VLM states (head inputs) of round-0 trace `trace` at `steps`: a smooth curve."""
    s = np.asarray(steps, np.float64)[:, None]
    k = np.arange(KEY_DIM)[None, :]
    return np.cos(0.08 * s * (1 + (k % 4)) + 0.9 * trace + 0.37 * k).astype(np.float32)


def trace_actions(trace):
    s = np.arange(TRACE_LEN, dtype=np.float32)[:, None]
    return (0.3 * (trace + 1) * np.array([1.0, -1.0, 0.5], np.float32) + 0.01 * s).astype(np.float32)


def make_bank(client, name, head_path, traces=3):
    """A bank with a head and `traces` successful round-0 traces of TASK."""
    import traceflow
    from traceflow.v1 import tracebank_pb2 as pb

    client.create_bank(name=name, key_dim=0, action_dim=ROBOT_DIM, anchor_stride=STRIDE, head_path=head_path)
    items = []
    for i in range(traces):
        items.append(pb.Trace(task=TASK, success=True,
                              head_inputs=traceflow.to_tensor(trace_states(i, range(TRACE_LEN))),
                              actions=traceflow.to_tensor(trace_actions(i))))
    client.import_traces(bank=name, traces=items)


def sidecar_config(path, endpoint, bank, **overrides):
    config = {"endpoint": endpoint, "bank": bank, "task": TASK, "deadline_ms": 2000, "session_deadline_ms": 2000,
              "chunk": {"horizon": HORIZON, "dim": ROBOT_DIM, "robot_dim": ROBOT_DIM},
              "normalizer": {"kind": "identity"}}
    config.update(overrides)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(config, f)
    return path


def stop_process(proc):
    """SIGTERM, then SIGKILL after 10 s; returns the exit code."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    return proc.returncode


class ServeProcess:
    """`python3 -m traceflow.serve --port 0 ...` as a subprocess; .port once listening."""

    def __init__(self, args, env=None, timeout_s=60.0):
        self.proc = subprocess.Popen([sys.executable, "-m", "traceflow.serve", "--port", "0"] + list(args),
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)
        self.lines = []
        end = time.monotonic() + timeout_s
        self.port = None
        while time.monotonic() < end:
            line = self.proc.stdout.readline()
            if not line:
                break
            self.lines.append(line)
            m = re.search(r"listening on ws://[^:]+:(\d+)", line)
            if m:
                self.port = int(m.group(1))
                break
        if self.port is None:
            self.stop()
            raise RuntimeError("traceflow.serve did not start:\n" + "".join(self.lines))

    def stop(self):
        return stop_process(self.proc)


# --- an openpi wire client from the format alone -------------------------------------------

def _encode(obj):
    """openpi's msgpack_numpy.pack_array: arrays as {b"__ndarray__", b"data", b"dtype", b"shape"}."""
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    return obj


def _decode(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    return obj


def pack(obj):
    import msgpack

    return msgpack.packb(obj, default=_encode)


def unpack(data):
    import msgpack

    return msgpack.unpackb(data, object_hook=_decode)


class WireClient:
    """A blocking openpi-style client: connect, read the metadata frame, then infer()."""

    def __init__(self, port, timeout_s=30.0):
        import asyncio

        import websockets

        self._loop = asyncio.new_event_loop()
        self._timeout = timeout_s
        async def connect():  # built inside the loop, so that the connection belongs to it
            return await websockets.connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None)

        self._ws = self._run(connect())
        self.metadata = unpack(self._run(self._ws.recv()))

    def _run(self, coro):
        import asyncio

        return self._loop.run_until_complete(asyncio.wait_for(coro, self._timeout))

    def send_raw(self, data):
        self._run(self._ws.send(data))

    def recv_raw(self):
        return self._run(self._ws.recv())

    def infer(self, obs):
        self.send_raw(pack(obs))
        reply = self.recv_raw()
        if isinstance(reply, str):
            raise RuntimeError(f"server error:\n{reply}")
        return unpack(reply)

    def close(self):
        try:
            self._run(self._ws.close())
        finally:
            self._loop.close()


def env_with_pythonpath():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    return env
