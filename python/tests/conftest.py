"""Shared pytest fixtures of python/tests (docs/python.md).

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
        """SIGSTOP, and waits (bounded) until every thread of the server is stopped."""
        self.proc.send_signal(signal.SIGSTOP)
        self._paused = True
        end = time.monotonic() + 2.0
        task_dir = f"/proc/{self.proc.pid}/task"
        while time.monotonic() < end:
            states = []
            for tid in os.listdir(task_dir):
                try:
                    with open(f"{task_dir}/{tid}/stat") as f:
                        states.append(f.read().rsplit(")", 1)[1].split()[0])
                except OSError:
                    pass
            if states and all(st in ("T", "t") for st in states):
                return
            time.sleep(0.001)
        raise RuntimeError("tracebank-server did not stop on SIGSTOP")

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


def run_queue_waits():
    """Nanoseconds each thread of this process has waited on a run queue, by thread id."""
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/schedstat") as f:
                out[tid] = int(f.read().split()[1])
        except (OSError, IndexError, ValueError):
            pass
    return out


def time_call(f):
    """Runs f() and returns (result, wall_ms, charged_ms): as tests/client/timing.h, a call is
    charged its wall time minus the longest run-queue wait of any thread of the process during
    it (time the shared machine, not the call, spent), so deadline checks hold under load."""
    w0 = run_queue_waits()
    t0 = time.monotonic()
    result = f()
    wall_ms = (time.monotonic() - t0) * 1000
    w1 = run_queue_waits()
    starved_ms = max([(after - w0.get(tid, 0)) / 1e6 for tid, after in w1.items()] + [0.0])
    return result, wall_ms, wall_ms - min(starved_ms, wall_ms)


def rate_while_waiting(call):
    """Runs call() in another thread and counts loop iterations in this one meanwhile.
    Returns (call's result, iterations/s during the call, iterations/s while another thread
    only sleeps, seconds counted during the call). If the call held the GIL while it waits,
    this thread could not count: its rate drops to a fraction of the sleeping baseline."""
    import threading
    guard = time.monotonic() + 5.0

    def count_while(thread):
        n, t0 = 0, time.monotonic()
        while thread.is_alive() and time.monotonic() < guard:
            n += 1
        return n, time.monotonic() - t0

    sleeper = threading.Thread(target=time.sleep, args=(0.15,))  # time.sleep releases the GIL
    sleeper.start()
    alone, alone_s = count_while(sleeper)
    sleeper.join()
    result = {}
    waiter = threading.Thread(target=lambda: result.update(value=call()))
    waiter.start()
    during, during_s = count_while(waiter)
    waiter.join(timeout=5)
    return result.get("value"), during / during_s, alone / alone_s, during_s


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
