"""Shared pytest fixtures of python/tests (part A owns this file; docs/python.md).

- ``server``: a real tracebank-server (the binary in $TRACEFLOW_SERVER, set by ctest) on a
  free loopback port with a temporary database; attributes ``endpoint``, ``db``, ``port``,
  ``proc``, ``log_path``; ``pause()`` / ``resume()`` (SIGSTOP / SIGCONT: a bank that is
  connected but does not answer) and ``stop()``. One server per test; stopped by the fixture.
- ``client``: a ``traceflow.Client`` of that server.
- ``make_bank(client, name, ...)``: creates a bank of token keys and imports traces.
Every wait is bounded; the server is killed when the test ends, whatever happened.
"""

import os
import signal
import socket
import subprocess
import time

import numpy as np
import pytest

import traceflow

STARTUP_TIMEOUT_S = 20.0


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    def __init__(self, binary, tmp_dir, extra_args=()):
        self.db = os.path.join(str(tmp_dir), "bank.db")
        self.log_path = os.path.join(str(tmp_dir), "server.log")
        self.port = free_port()
        self.endpoint = f"tcp://127.0.0.1:{self.port}"
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            [binary, "--db", self.db, "--bind", self.endpoint, "--threads", "2", "--log-level", "warn",
             *extra_args], stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self._paused = False
        self._wait_healthy()

    def _wait_healthy(self):
        probe = traceflow.Client(self.endpoint, deadline_ms=200, retries=0)
        end = time.monotonic() + STARTUP_TIMEOUT_S
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"tracebank-server exited with {self.proc.returncode}: {self.log()}")
            try:
                if probe.health().status == "SERVING":
                    return
            except traceflow.TraceFlowError:
                pass
        self.stop()
        raise RuntimeError(f"tracebank-server not healthy within {STARTUP_TIMEOUT_S} s: {self.log()}")

    def log(self):
        with open(self.log_path, "rb") as f:
            return f.read().decode(errors="replace")[-2000:]

    def pause(self):
        self.proc.send_signal(signal.SIGSTOP)
        self._paused = True

    def resume(self):
        self.proc.send_signal(signal.SIGCONT)
        self._paused = False

    def stop(self):
        if self.proc.poll() is None:
            if self._paused:
                self.resume()
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._log.close()


def server_binary():
    binary = os.environ.get("TRACEFLOW_SERVER", "")
    if not binary or not os.access(binary, os.X_OK):
        raise RuntimeError("set TRACEFLOW_SERVER to the tracebank-server binary (ctest does)")
    return binary


@pytest.fixture
def server(tmp_path):
    s = ServerProcess(server_binary(), tmp_path)
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture
def client(server):
    return traceflow.Client(server.endpoint, deadline_ms=5000)


def unit_keys(rng, n, dim):
    k = rng.standard_normal((n, dim)).astype(np.float32)
    return k / np.linalg.norm(k, axis=1, keepdims=True)


def make_bank(client, name, key_dim=4, action_dim=3, stride=2, traces=(), task="pick"):
    """Creates bank `name` (token keys, no head) and imports `traces`: a list of dicts with
    keys (T, key_dim), actions (T, action_dim), success (bool), optional task. Returns the
    trace ids."""
    client.create_bank(name=name, key_dim=key_dim, action_dim=action_dim, anchor_stride=stride)
    if not traces:
        return []
    reply = client.import_traces(bank=name, traces=[
        {"task": t.get("task", task), "success": bool(t["success"]), "keys": t["keys"], "actions": t["actions"]}
        for t in traces])
    return list(reply.trace_ids)
