#!/usr/bin/env python3
"""Per-step guidance cost: traceflow.torch, traceflow.guidance (numpy) and the C++ field
(the traceflow.GuidanceField binding), side by side in one run.

    PYTHONPATH=python:build/python /usr/bin/python3 python/bench/guidance_bench.py [--repeats N]

One "step" is g(A_t, t, v) at an active solver time (t = 0.9, bounded mode, caps as they
fall) for one chunk, with the windows prepared once (as per query). Prints the median and
the 10th/90th percentiles per call in microseconds, for B = 1, H = 50, d = 32, K+ = 16,
K− = 8, at d_robot = 32 and 14; torch on the CPU, and on CUDA when one is present (device
time includes a synchronize per step, i.e. the latency a policy loop sees).
"""

import argparse
import statistics
import time

import numpy as np
import torch

from traceflow.guidance import GuidanceConfig, NumpyGuidance
from traceflow.torch import TorchGuidance


def _time(fn, repeats, sync=None):
    for _ in range(max(10, repeats // 10)):
        fn()
    if sync:
        sync()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        if sync:
            sync()
        samples.append((time.perf_counter() - start) * 1e6)
    samples.sort()
    return statistics.median(samples), samples[len(samples) // 10], samples[(9 * len(samples)) // 10]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: one core)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    h, d, k_pos, k_neg = 50, 32, 16, 8
    config = GuidanceConfig()
    rng = np.random.default_rng(0)
    print(f"guidance per step, B=1 H={h} d={d} K+={k_pos} K-={k_neg}, bounded, t=0.9; "
          f"median [p10, p90] us over {args.repeats} calls; torch threads={args.threads}")
    for robot_dim in (32, 14):
        base = rng.normal(size=(h, d)).astype(np.float32)
        success = (base + 0.05 * rng.normal(size=(k_pos, h, d))).astype(np.float32)
        failure = (base + 0.05 * rng.normal(size=(k_neg, h, d))).astype(np.float32)
        sims = rng.uniform(0.5, 1.0, k_pos).astype(np.float32)
        a = (base + 0.05 * rng.normal(size=(h, d))).astype(np.float32)
        v = rng.normal(size=(h, d)).astype(np.float32)
        kw = dict(success_windows=success, success_similarities=sims, failure_windows=failure, robot_dim=robot_dim)
        rows = []
        numpy_field = NumpyGuidance(config, **kw)
        rows.append(("numpy (float64 inside)", _time(lambda: numpy_field.compute(a, 0.9, v), args.repeats)))
        torch_field = TorchGuidance(config, **kw)
        ta, tv = torch.from_numpy(a)[None], torch.from_numpy(v)[None]
        rows.append(("torch cpu float32", _time(lambda: torch_field(ta, 0.9, tv), args.repeats)))
        if torch.cuda.is_available():
            cuda_field = TorchGuidance(config, device="cuda", **kw)
            ca, cv, ct = ta.cuda(), tv.cuda(), torch.tensor([0.9], device="cuda")
            rows.append(("torch cuda float32 (t on device)",
                         _time(lambda: cuda_field(ca, ct, cv), args.repeats, torch.cuda.synchronize)))
        try:
            import traceflow

            cpp = traceflow.GuidanceField(config, traceflow.ChunkShape(h, d, robot_dim), success_windows=success,
                                          success_similarities=sims, failure_windows=failure)
            rows.append(("C++ GuidanceField (binding, incl. call)", _time(lambda: cpp.guidance(a, 0.9, v),
                                                                         args.repeats)))
        except (ImportError, AttributeError) as e:
            rows.append((f"C++ GuidanceField: unavailable ({e})", None))
        print(f"\nd_robot = {robot_dim}")
        for name, r in rows:
            print(f"  {name:42s} " + ("-" if r is None else f"{r[0]:9.1f}  [{r[1]:.1f}, {r[2]:.1f}]"))


if __name__ == "__main__":
    main()
