#!/usr/bin/env python3
"""Python interop test for tracebank-server.

Shows that a client written from the contract alone (proto/traceflow/v1/*.proto and
docs/protocol.md) works: Python code is generated from the .proto files with protoc at test
time, tensors are built and read with numpy, and the transport is pyzmq's DEALER.

It starts the real server binary on a free loopback port with a temporary database and
checks, on real replies: Health; CreateBank (and ALREADY_EXISTS); ImportTraces; GetInfo;
OpenSession; Retrieve with a token (windows equal the imported actions from the returned
start steps, holding the last action past a trace's end; the session cursor moves
forward); a stateless Retrieve (windows start at anchors); GetStats; bad input (random
bytes, a garbage payload, a NaN token, an unknown session) answered with an error while
the server stays healthy; CloseSession; and a clean exit on SIGTERM.

Usage: interop_test.py --server PATH --proto-dir DIR [--protoc PROTOC] [--keep]
Needs Debian's python3-zmq, python3-protobuf and python3-numpy (deploy/install-deps.sh).
Every wait is bounded; the server is killed in `finally`. Exit status 0 = all passed.
"""

import argparse
import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback


def _reexec_with_system_python():
    """Debian's python3-* packages live in /usr/bin/python3's path. When a different
    python3 is first on PATH (pyenv, a venv) and lacks them, run again under Debian's."""
    try:
        import numpy  # noqa: F401
        import zmq  # noqa: F401
        import google.protobuf  # noqa: F401
        return
    except ImportError as e:
        system = "/usr/bin/python3"
        if os.path.realpath(sys.executable) != os.path.realpath(system) and os.path.exists(system) \
                and not os.environ.get("TRACEFLOW_INTEROP_REEXEC"):
            os.environ["TRACEFLOW_INTEROP_REEXEC"] = "1"
            os.execv(system, [system] + sys.argv)
        print(f"interop: FAIL: missing Python module ({e}); run deploy/install-deps.sh", file=sys.stderr)
        sys.exit(2)


_reexec_with_system_python()

import numpy as np  # noqa: E402
import zmq  # noqa: E402

METHOD_PREFIX = "traceflow.v1.TraceBank/"
KEY_DIM = 16
ACTION_DIM = 3
STRIDE = 2
RPC_TIMEOUT_S = 10.0
STARTUP_TIMEOUT_S = 20.0


class CheckFailed(Exception):
    pass


def check(cond, what):
    if not cond:
        raise CheckFailed(what)


def generate_python(proto_dir, protoc, out_dir):
    """protoc --python_out; returns the three generated modules."""
    protos = sorted(glob.glob(os.path.join(proto_dir, "traceflow", "v1", "*.proto")))
    check(protos, f"no .proto files under {proto_dir}/traceflow/v1")
    os.makedirs(out_dir, exist_ok=True)
    subprocess.run([protoc, f"--python_out={out_dir}", "-I", proto_dir] + protos, check=True,
                   timeout=60)
    sys.path.insert(0, out_dir)
    from traceflow.v1 import envelope_pb2, tensor_pb2, tracebank_pb2  # noqa: E402
    return envelope_pb2, tensor_pb2, tracebank_pb2


def free_loopback_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Client:
    """One DEALER socket; one request in flight; replies matched by request id."""

    def __init__(self, ctx, endpoint, pb):
        self.env_pb, self.tensor_pb, self.tb_pb = pb
        self.sock = ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(endpoint)
        self.next_id = 1

    def close(self):
        self.sock.close(0)

    def send_raw(self, frame):
        self.sock.send(frame)

    def recv_envelope(self, request_id, timeout_s):
        """The reply to `request_id`, or None on timeout. Stale replies are dropped."""
        end = time.monotonic() + timeout_s
        while True:
            left = end - time.monotonic()
            if left <= 0 or not self.sock.poll(int(left * 1000) + 1, zmq.POLLIN):
                return None
            frames = self.sock.recv_multipart()
            reply = self.env_pb.ReplyEnvelope()
            reply.ParseFromString(frames[-1])
            if request_id is None or reply.request_id == request_id:
                return reply

    def call_raw(self, method, payload, deadline_ms=5000, timeout_s=RPC_TIMEOUT_S):
        req = self.env_pb.RequestEnvelope(method=METHOD_PREFIX + method, request_id=self.next_id,
                                          deadline_ms=deadline_ms, payload=payload,
                                          protocol_version=1)
        self.next_id += 1
        self.sock.send(req.SerializeToString())
        return self.recv_envelope(req.request_id, timeout_s)

    def call(self, method, request, reply_type, **kw):
        """(code, message, reply message or None); raises on timeout."""
        env = self.call_raw(method, request.SerializeToString(), **kw)
        check(env is not None, f"{method}: no reply within {kw.get('timeout_s', RPC_TIMEOUT_S)} s")
        reply = None
        if env.code == 0:
            reply = reply_type()
            reply.ParseFromString(env.payload)
        return env.code, env.message, reply

    def ok(self, method, request, reply_type, **kw):
        code, message, reply = self.call(method, request, reply_type, **kw)
        check(code == 0, f"{method}: expected OK, got {self.code_name(code)}: {message}")
        return reply

    def code_name(self, code):
        return self.env_pb.StatusCode.Name(code) if code in self.env_pb.StatusCode.values() else str(code)

    def tensor(self, array):
        a = np.ascontiguousarray(array, dtype="<f4")
        return self.tensor_pb.Tensor(shape=list(a.shape), data=a.tobytes())


def from_tensor(t):
    """The numpy view of a Tensor: frombuffer(...).reshape(shape)."""
    return np.frombuffer(t.data, dtype="<f4").reshape(tuple(t.shape))


def unit_rows(rng, n, d):
    x = rng.standard_normal((n, d)).astype(np.float32)
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def make_traces(rng):
    """Traces with random unit keys (near-orthogonal in 16 dims) and actions that encode
    (trace index, step), so any misplaced window row is visible."""
    specs = [  # task, success, length
        ("pick", True, 12),
        ("pick", True, 9),
        ("pick", True, 15),
        ("pick", False, 11),
        ("pick", False, 7),
        ("place", True, 10),
    ]
    traces = []
    for i, (task, success, length) in enumerate(specs):
        steps = np.arange(length, dtype=np.float32)
        actions = np.stack([np.full(length, 100.0 * (i + 1), np.float32) + steps,
                            0.5 * steps, -steps - 0.25], axis=1).astype(np.float32)
        traces.append(dict(task=task, success=success, keys=unit_rows(rng, length, KEY_DIM),
                           actions=actions))
    return traces


def expected_window(actions, start, horizon):
    """SPEC §3: row h is the action at min(start + h, L-1) (the robot holds)."""
    idx = np.minimum(start + np.arange(horizon), actions.shape[0] - 1)
    return actions[idx]


def check_window_set(ws, by_id, horizon, success, task, what):
    """Every window equals the imported actions from its start step; outcome and task match."""
    n = len(ws.trace_id)
    check(len(ws.start_step) == n and len(ws.anchor_step) == n and len(ws.similarity) == n
          and len(ws.progress) == n, f"{what}: per-window fields disagree in length")
    if n == 0:
        return np.zeros((0, horizon, ACTION_DIM), np.float32)
    windows = from_tensor(ws.windows)
    check(windows.shape == (n, horizon, ACTION_DIM),
          f"{what}: windows shape {windows.shape}, expected {(n, horizon, ACTION_DIM)}")
    for k in range(n):
        tid = ws.trace_id[k]
        check(tid in by_id, f"{what}: unknown trace id {tid}")
        tr = by_id[tid]
        check(tr["success"] == success, f"{what}: trace {tid} has the wrong outcome")
        check(tr["task"] == task, f"{what}: trace {tid} is of task {tr['task']}, not {task}")
        check(ws.anchor_step[k] % STRIDE == 0, f"{what}: anchor step {ws.anchor_step[k]} is not an anchor")
        start = ws.start_step[k]
        check(0 <= start < tr["actions"].shape[0], f"{what}: start step {start} out of range")
        check(np.array_equal(windows[k], expected_window(tr["actions"], start, horizon)),
              f"{what}: window {k} (trace {tid}, start {start}) differs from the imported actions")
        sim = float(tr["keys"][ws.anchor_step[k]] @ tr["query"]) if "query" in tr else None
        if sim is not None:
            check(abs(sim - ws.similarity[k]) < 1e-4, f"{what}: similarity {ws.similarity[k]} != {sim}")
    return windows


def start_server(args, tmp, port):
    db = os.path.join(tmp, "interop.db")
    cmd = [args.server, "--db", db, "--bind", f"tcp://127.0.0.1:{port}", "--threads", "2",
           "--log-level", "info"] + args.server_arg
    log = open(os.path.join(tmp, "server.log"), "wb")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    return proc, log


def wait_healthy(client, proc, pb):
    end = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < end:
        check(proc.poll() is None, f"server exited during start-up with status {proc.returncode}")
        env = client.call_raw("Health", pb[2].HealthRequest().SerializeToString(), timeout_s=0.5)
        if env is not None and env.code == 0:
            return
    raise CheckFailed(f"server not healthy within {STARTUP_TIMEOUT_S} s")


def run_checks(client, pb, results):
    env_pb, _, tb = pb
    rng = np.random.default_rng(20240611)

    def step(name, fn):
        t0 = time.monotonic()
        fn()
        results.append((name, True, f"{(time.monotonic() - t0) * 1000:.1f} ms"))
        print(f"  ok    {name}", flush=True)

    state = {}

    def health():
        reply = client.ok("Health", tb.HealthRequest(), tb.HealthReply)
        check(reply.status == "SERVING", f"Health status {reply.status!r}")
        check(reply.server_version != "", "Health: empty server_version")

    def create_bank():
        reply = client.ok("CreateBank", tb.CreateBankRequest(name="interop", key_dim=KEY_DIM,
                                                              action_dim=ACTION_DIM,
                                                              anchor_stride=STRIDE),
                          tb.CreateBankReply)
        b = reply.bank
        check((b.name, b.key_dim, b.action_dim, b.anchor_stride) == ("interop", KEY_DIM, ACTION_DIM, STRIDE),
              f"CreateBank echoed {b.name} {b.key_dim} {b.action_dim} {b.anchor_stride}")
        code, _, _ = client.call("CreateBank", tb.CreateBankRequest(name="interop", key_dim=KEY_DIM,
                                                                     action_dim=ACTION_DIM),
                                 tb.CreateBankReply)
        check(code == env_pb.ALREADY_EXISTS, f"second CreateBank: {client.code_name(code)}, expected ALREADY_EXISTS")

    def import_traces():
        traces = make_traces(rng)
        req = tb.ImportTracesRequest(bank="interop")
        for tr in traces:
            req.traces.append(tb.Trace(task=tr["task"], success=tr["success"],
                                       keys=client.tensor(tr["keys"]),
                                       actions=client.tensor(tr["actions"])))
        reply = client.ok("ImportTraces", req, tb.ImportTracesReply)
        check(len(reply.trace_ids) == len(traces), f"ImportTraces returned {len(reply.trace_ids)} ids")
        check(len(set(reply.trace_ids)) == len(traces), "ImportTraces: duplicate trace ids")
        state["traces"] = traces
        state["by_id"] = dict(zip(reply.trace_ids, traces))
        state["ids"] = list(reply.trace_ids)

    def get_info():
        reply = client.ok("GetInfo", tb.GetInfoRequest(bank="interop"), tb.GetInfoReply)
        check(len(reply.banks) == 1, f"GetInfo: {len(reply.banks)} banks")
        b = reply.banks[0]
        traces = state["traces"]
        n_succ = sum(t["success"] for t in traces)
        check((b.traces.success, b.traces.failure) == (n_succ, len(traces) - n_succ),
              f"GetInfo traces {b.traces.success}/{b.traces.failure}")
        anchors = lambda ok: sum((t["keys"].shape[0] + STRIDE - 1) // STRIDE for t in traces if t["success"] == ok)
        check((b.anchors.success, b.anchors.failure) == (anchors(True), anchors(False)),
              f"GetInfo anchors {b.anchors.success}/{b.anchors.failure}, expected {anchors(True)}/{anchors(False)}")

    def open_session():
        reply = client.ok("OpenSession", tb.OpenSessionRequest(bank="interop", task="pick"),
                          tb.OpenSessionReply)
        check(reply.session_id != 0, "OpenSession: session id 0")
        check(reply.as_of_round == 0, f"OpenSession: as_of_round {reply.as_of_round}")
        state["session"] = reply.session_id

    def retrieve(token, n_exec, horizon, **kw):
        req = tb.RetrieveRequest(token=client.tensor(token), n_exec=n_exec, k_pos=3, k_neg=2,
                                 horizon=horizon, **kw)
        return client.ok("Retrieve", req, tb.RetrieveReply)

    def set_query(q):
        for tr in state["traces"]:
            tr["query"] = q

    def retrieve_session():
        t0 = state["traces"][0]
        first = state["ids"][0]
        # Query = trace 0's key at anchor step 4: that anchor is the best match (similarity 1).
        q = t0["keys"][4]
        set_query(q)
        horizon = 10  # longer than the 8 steps left in trace 0: the last action must repeat
        reply = retrieve(q, 0, horizon, session_id=state["session"])
        s = reply.success
        check(len(s.trace_id) == 3, f"Retrieve: {len(s.trace_id)} success windows, expected 3 (K+)")
        check(s.trace_id[0] == first and s.anchor_step[0] == 4 and s.start_step[0] == 4,
              f"Retrieve: best success window is trace {s.trace_id[0]} anchor {s.anchor_step[0]} "
              f"start {s.start_step[0]}, expected trace {first} at step 4")
        check(abs(s.similarity[0] - 1.0) < 1e-5, f"Retrieve: similarity {s.similarity[0]}")
        check(list(s.similarity) == sorted(s.similarity, reverse=True), "success windows not best first")
        w = check_window_set(s, state["by_id"], horizon, True, "pick", "session retrieve, success")
        check(np.array_equal(w[0][-2:], np.repeat(t0["actions"][-1:], 2, axis=0)),
              "window past the trace's end does not hold the last action")
        f = reply.failure
        check(len(f.trace_id) == 2, f"Retrieve: {len(f.trace_id)} failure windows, expected 2 (K-)")
        check_window_set(f, state["by_id"], horizon, False, "pick", "session retrieve, failure")
        check(list(f.start_step) == list(f.anchor_step), "failure windows must start at their anchors")
        check(reply.HasField("progress_estimate"), "no progress estimate with success hits")
        check(0.0 <= reply.progress_estimate <= 1.0, f"progress estimate {reply.progress_estimate}")
        tok = from_tensor(reply.token)
        check(tok.shape == (KEY_DIM,) and np.allclose(tok, q, atol=1e-6), "reply token differs from the query")

        # Next query: 3 actions executed, the state is now trace 0's step 7. The cursor moves
        # forward by local matching within [4, min(4 + 3 + radius, L-1)] to step 7 (not an anchor).
        q2 = t0["keys"][7]
        set_query(q2)
        reply2 = retrieve(q2, 3, 4, session_id=state["session"])
        s2 = reply2.success
        check(first in list(s2.trace_id), "trace 0 missing from the second retrieval")
        k = list(s2.trace_id).index(first)
        check(s2.start_step[k] == 7, f"cursor of trace 0 at step {s2.start_step[k]}, expected 7")
        for tr in state["traces"]:
            tr.pop("query")  # cursor windows start away from the anchor: no similarity check
        check_window_set(s2, state["by_id"], 4, True, "pick", "second retrieve, success")
        check_window_set(reply2.failure, state["by_id"], 4, False, "pick", "second retrieve, failure")
        state["session_retrieves"] = 2

    def retrieve_stateless():
        t5 = state["traces"][5]  # the "place" trace
        q = t5["keys"][6]
        set_query(q)
        reply = retrieve(q, 0, 5, bank="interop", scope=tb.SCOPE_WHOLE_BANK)
        s = reply.success
        check(len(s.trace_id) == 3, f"stateless: {len(s.trace_id)} success windows")
        check(s.trace_id[0] == state["ids"][5] and s.anchor_step[0] == 6, "stateless: wrong best match")
        check(list(s.start_step) == list(s.anchor_step), "stateless windows must start at anchors")
        windows = from_tensor(s.windows)
        for k, tid in enumerate(s.trace_id):
            tr = state["by_id"][tid]
            check(tr["success"], "stateless: failure trace among successes")
            check(np.array_equal(windows[k], expected_window(tr["actions"], s.start_step[k], 5)),
                  f"stateless: window {k} differs from the imported actions")
        for tr in state["traces"]:
            tr.pop("query")

    def get_stats():
        reply = client.ok("GetStats", tb.GetStatsRequest(), tb.GetStatsReply)
        by = {m.method: m for m in reply.methods}
        r = by.get(METHOD_PREFIX + "Retrieve")
        check(r is not None and r.requests >= 3, f"GetStats: Retrieve requests {r.requests if r else None}")
        check(r.p50_ms >= 0 and r.p99_ms >= r.p50_ms and r.max_ms >= r.p99_ms,
              f"GetStats: percentiles p50 {r.p50_ms} p99 {r.p99_ms} max {r.max_ms}")
        check(reply.open_sessions >= 1, f"GetStats: open_sessions {reply.open_sessions}")

    def bad_input():
        # 1. A frame that is no envelope at all.
        junk = np.random.default_rng(7).integers(0, 256, 257, dtype=np.uint8).tobytes()
        client.send_raw(junk)
        env = client.recv_envelope(None, RPC_TIMEOUT_S)
        check(env is not None, "random bytes: no reply")
        check(env.code == env_pb.INVALID_ARGUMENT,
              f"random bytes: {client.code_name(env.code)}, expected INVALID_ARGUMENT")
        # 2. A valid envelope whose payload is not a RetrieveRequest.
        env = client.call_raw("Retrieve", b"\xff\xff\xff\xff\x0f" + junk)
        check(env is not None and env.code == env_pb.INVALID_ARGUMENT,
              f"garbage payload: {client.code_name(env.code) if env else 'no reply'}")
        # 3. A token with a NaN.
        q = state["traces"][0]["keys"][0].copy()
        q[3] = np.nan
        code, msg, _ = client.call("Retrieve", tb.RetrieveRequest(session_id=state["session"],
                                                                  token=client.tensor(q)),
                                   tb.RetrieveReply)
        check(code == env_pb.INVALID_ARGUMENT, f"NaN token: {client.code_name(code)} {msg}")
        # 4. A token whose shape disagrees with its data.
        bad = client.tensor(state["traces"][0]["keys"][0])
        bad.shape[:] = [KEY_DIM + 1]
        code, msg, _ = client.call("Retrieve", tb.RetrieveRequest(session_id=state["session"], token=bad),
                                   tb.RetrieveReply)
        check(code == env_pb.INVALID_ARGUMENT, f"shape/data mismatch: {client.code_name(code)} {msg}")
        # 5. An unknown session.
        code, msg, _ = client.call("Retrieve", tb.RetrieveRequest(session_id=0x1234567890ABCDEF,
                                                                  token=client.tensor(state["traces"][0]["keys"][0])),
                                   tb.RetrieveReply)
        check(code == env_pb.NOT_FOUND, f"unknown session: {client.code_name(code)} {msg}")
        # 6. An unknown method.
        env = client.call_raw("NoSuchMethod", b"")
        check(env is not None and env.code != 0, "unknown method answered OK")
        # Still healthy, and the session still works.
        health()
        q = state["traces"][0]["keys"][8]
        reply = client.ok("Retrieve", tb.RetrieveRequest(session_id=state["session"], token=client.tensor(q),
                                                         n_exec=1), tb.RetrieveReply)
        check(len(reply.success.trace_id) > 0, "session broken after bad input")
        stats = client.ok("GetStats", tb.GetStatsRequest(), tb.GetStatsReply)
        check(stats.malformed_requests >= 1, f"GetStats: malformed_requests {stats.malformed_requests}")

    def close_session():
        client.ok("CloseSession", tb.CloseSessionRequest(session_id=state["session"]), tb.CloseSessionReply)
        code, _, _ = client.call("Retrieve", tb.RetrieveRequest(session_id=state["session"],
                                                                token=client.tensor(state["traces"][0]["keys"][0])),
                                 tb.RetrieveReply)
        check(code == env_pb.NOT_FOUND, f"closed session: {client.code_name(code)}, expected NOT_FOUND")

    step("Health", health)
    step("CreateBank (+ ALREADY_EXISTS)", create_bank)
    step("ImportTraces", import_traces)
    step("GetInfo counts", get_info)
    step("OpenSession", open_session)
    step("Retrieve in a session (windows, hold past end, cursor)", retrieve_session)
    step("Retrieve stateless, whole bank", retrieve_stateless)
    step("GetStats", get_stats)
    step("bad input answered, server still healthy", bad_input)
    step("CloseSession", close_session)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--server", required=True, help="path of the tracebank-server binary")
    ap.add_argument("--proto-dir", required=True, help="the repository's proto/ folder")
    ap.add_argument("--protoc", default=shutil.which("protoc") or "/usr/bin/protoc")
    ap.add_argument("--server-arg", action="append", default=[], help="extra server argument (repeatable)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder (db, log)")
    args = ap.parse_args()

    tmp = tempfile.mkdtemp(prefix="tracebank-interop-")
    results = []
    proc = log = client = None
    ctx = zmq.Context()
    failed = None
    try:
        pb = generate_python(args.proto_dir, args.protoc, os.path.join(tmp, "gen"))
        port = free_loopback_port()
        proc, log = start_server(args, tmp, port)
        client = Client(ctx, f"tcp://127.0.0.1:{port}", pb)
        wait_healthy(client, proc, pb)
        print(f"interop: server up on 127.0.0.1:{port} (pid {proc.pid})", flush=True)
        run_checks(client, pb, results)

        # Graceful stop: SIGTERM must end the server promptly with status 0.
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            raise CheckFailed("server did not exit within 15 s of SIGTERM")
        check(rc == 0, f"server exited with status {rc} after SIGTERM")
        results.append(("clean exit on SIGTERM", True, ""))
        print("  ok    clean exit on SIGTERM", flush=True)
    except Exception as e:  # noqa: BLE001 - every failure is reported, then the exit is non-zero
        failed = e
        name = "unexpected error" if not isinstance(e, CheckFailed) else "check"
        results.append((name, False, str(e)))
        print(f"  FAIL  {e}", flush=True)
        if not isinstance(e, CheckFailed):
            traceback.print_exc()
    finally:
        if client is not None:
            client.close()
        ctx.term()
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        if log is not None:
            log.close()
        if failed is not None:
            path = os.path.join(tmp, "server.log")
            if os.path.exists(path):
                with open(path, "rb") as f:
                    tail = f.read()[-4000:].decode(errors="replace")
                print("---- server log (tail) ----\n" + tail + "\n---------------------------")
        if args.keep or failed is not None and os.environ.get("TRACEFLOW_KEEP_TMP"):
            print(f"interop: kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)

    passed = sum(1 for r in results if r[1])
    n_failed = sum(1 for r in results if not r[1])
    print(f"interop: {passed} passed, {n_failed} failed")
    return 0 if failed is None else 1


if __name__ == "__main__":
    sys.exit(main())
