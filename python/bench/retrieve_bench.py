#!/usr/bin/env python3
"""Retrieve round trip from Python vs from the C++ client, on the same server.

Starts tracebank-server (--server PATH, or $TRACEFLOW_SERVER) on a free loopback port with a
temporary database, imports a bank, then times the same stateless Retrieve request
(K+ = 16, K− = 8, H = 50 by default) made
  cpp      by the C++ TraceBankClient in a loop inside the extension (timed in C++),
  cpp-sidecar  by the C++ Sidecar::Retrieve in a loop inside the extension (timed in C++),
  client   by traceflow.Client.retrieve (request message -> reply message),
  client+np  the same plus the windows as numpy arrays (from_tensor),
  sidecar  by traceflow.Sidecar.retrieve (stateless: windows normalized, padded, log-weights),
in interleaved blocks, and prints median / p90 per path and Python's overhead over C++.

Usage (build tree): PYTHONPATH=python:build/python /usr/bin/python3 python/bench/retrieve_bench.py \\
          --server build/server/tracebank-server [--calls 2000] [--key-dim 64] [--traces 40]
"""

import argparse
import os
import statistics
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import traceflow  # noqa: E402
from traceflow.v1 import tracebank_pb2 as pb  # noqa: E402
from conftest import ServerProcess, make_bank, unit_keys  # noqa: E402  (the tests' server launcher)


def percentile(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", default=os.environ.get("TRACEFLOW_SERVER", ""))
    ap.add_argument("--calls", type=int, default=2000, help="calls per path (in blocks of 100)")
    ap.add_argument("--key-dim", type=int, default=64)
    ap.add_argument("--action-dim", type=int, default=7)
    ap.add_argument("--dim", type=int, default=32, help="the model's padded d (sidecar path)")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--traces", type=int, default=40)
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    if not args.server:
        ap.error("--server (or $TRACEFLOW_SERVER) is required")

    with tempfile.TemporaryDirectory() as tmp:
        server = ServerProcess(args.server, tmp)
        try:
            run(server, args)
        finally:
            server.stop()


def run(server, args):
    rng = np.random.default_rng(0)
    client = traceflow.Client(server.endpoint, deadline_ms=5000)
    traces = []
    for i in range(args.traces):
        traces.append({"success": i % 3 != 0, "keys": unit_keys(rng, args.steps, args.key_dim),
                       "actions": rng.standard_normal((args.steps, args.action_dim)).astype(np.float32)})
    make_bank(client, "bench", key_dim=args.key_dim, action_dim=args.action_dim, stride=5, traces=traces)
    token = unit_keys(rng, 1, args.key_dim)[0]
    request = pb.RetrieveRequest(bank="bench", k_pos=16, k_neg=8, horizon=args.horizon, scope=pb.SCOPE_WHOLE_BANK)
    traceflow.to_tensor(token, request.token)
    payload = request.SerializeToString()
    sidecar = traceflow.Sidecar.from_json({
        "endpoint": server.endpoint, "bank": "bench", "task": "t", "deadline_ms": 1000, "use_session": False,
        "record": False, "scope": "whole_bank",
        "chunk": {"horizon": args.horizon, "dim": args.dim, "robot_dim": args.action_dim},
        "guidance": {"k_pos": 16, "k_neg": 8}})
    check = sidecar.retrieve(token=token)
    assert check.guided and check.success_count == 16 and check.failure_count == 8, check

    def py_client():
        t0 = time.perf_counter()
        client.retrieve(request)
        return (time.perf_counter() - t0) * 1e6

    def py_client_np():
        t0 = time.perf_counter()
        r = client.retrieve(request)
        traceflow.from_tensor(r.success.windows)
        traceflow.from_tensor(r.failure.windows)
        return (time.perf_counter() - t0) * 1e6

    def py_sidecar():
        t0 = time.perf_counter()
        r = sidecar.retrieve(token=token)
        r.success_windows, r.failure_windows, r.success_log_weights  # noqa: B018  (the numpy views)
        return (time.perf_counter() - t0) * 1e6

    times = {"cpp": [], "client": [], "client+np": [], "cpp-sidecar": [], "sidecar": []}
    for name, f in (("client", py_client), ("client+np", py_client_np), ("sidecar", py_sidecar)):
        for _ in range(50):
            f()  # warm up
    client._core._cpp_retrieve_loop(payload, 50)
    block = 100
    for _ in range(max(1, args.calls // block)):
        times["cpp"] += client._core._cpp_retrieve_loop(payload, block)
        times["client"] += [py_client() for _ in range(block)]
        times["client+np"] += [py_client_np() for _ in range(block)]
        times["cpp-sidecar"] += sidecar._core._cpp_retrieve_loop(token, block)
        times["sidecar"] += [py_sidecar() for _ in range(block)]

    reply_bytes = len(client.retrieve(request).SerializeToString())
    print(f"Retrieve round trip, stateless, K+=16 K-=8 H={args.horizon} d_robot={args.action_dim} "
          f"(sidecar pads to d={args.dim}), key_dim={args.key_dim}, {args.traces}x{args.steps} steps in the bank, "
          f"reply {reply_bytes} bytes, {len(times['cpp'])} calls per path, interleaved blocks of {block}")
    print(f"{'path':<13}{'median us':>11}{'p90 us':>10}{'vs C++':>10}")
    for name, xs in times.items():
        base = statistics.median(times["cpp-sidecar" if "sidecar" in name else "cpp"])
        med = statistics.median(xs)
        print(f"{name:<13}{med:>11.1f}{percentile(xs, 0.9):>10.1f}{(med / base - 1) * 100:>+9.1f}%")
    print("cpp: the C++ TraceBankClient, timed in C++ on the same client object and request bytes;")
    print("cpp-sidecar: the C++ Sidecar::Retrieve on the same sidecar (the base of the sidecar row).")


if __name__ == "__main__":
    main()
