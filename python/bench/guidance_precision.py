"""The float32 precision of the guidance field (C++ GuidanceField, TorchGuidance) against a
float64 reference (NumpyGuidance, which works in float64), over the input ranges the field
accepts (docs/guidance.md, "Precision"). Prints the worst relative error
max|g − g_ref| / max|g_ref| per implementation and per logit range (the spread of the
responsibilities' logits, max_i l_i − min_i l_i over both outcomes).

    PYTHONPATH=python:build/ci/python /usr/bin/python3 python/bench/guidance_precision.py [cases]
"""

import sys

import numpy as np
import torch

import traceflow
from traceflow.guidance import GuidanceConfig, NumpyGuidance
from traceflow.torch import TorchGuidance


def case(rng, i):
    h = int(rng.choice([10, 50]))
    d = 32
    dr = int(rng.choice([7, 14, 32]))
    kp, kn = 16, 8
    sigma = float(rng.uniform(0.05, 1.0))
    config = GuidanceConfig(sigma_pos=sigma, sigma_neg=float(rng.uniform(0.05, 1.0)), lambda_max=float(rng.uniform(0.1, 1.0)),
                            beta_neg=0.1, temperature=float(rng.uniform(0, 20)), t_cut=0.3,
                            mode="direct" if i % 3 == 0 else "bounded")
    base = rng.normal(size=(h, d)) * float(10 ** rng.uniform(-1, 1))  # normalized actions: O(1), up to 10
    # Spread relative to σ·sqrt(N): from mixed responsibilities (logit spread ~1) to logits in the thousands.
    spread = float(10 ** rng.uniform(-1, 2)) * sigma
    sp = (base + spread * rng.normal(size=(kp, h, d))).astype(np.float32)
    sn = (base + spread * rng.normal(size=(kn, h, d))).astype(np.float32)
    sp[:, :, dr:] = 0
    sn[:, :, dr:] = 0
    a = (base + spread * rng.normal(size=(h, d))).astype(np.float32)
    v = (float(10 ** rng.uniform(-2, 2)) * rng.normal(size=(h, d))).astype(np.float32)
    sims = rng.uniform(0.2, 1.0, kp).astype(np.float32)
    return config, h, d, dr, sp, sims, sn, a, v


def main(n):
    rng = np.random.default_rng(0)
    worst = {}
    for i in range(n):
        config, h, d, dr, sp, sims, sn, a, v = case(rng, i)
        t = 0.9
        kw = dict(success_windows=sp, success_similarities=sims, failure_windows=sn, robot_dim=dr)
        ref_field = NumpyGuidance(config, **kw)
        ref = ref_field.compute(a, t, v).astype(np.float64)
        scale = np.abs(ref).max()
        if scale == 0:
            continue
        act = lambda w: w[:, :, :dr].reshape(w.shape[0], -1).astype(np.float64)
        aa = a[:, :dr].reshape(-1).astype(np.float64)
        logits = np.concatenate([-((act(sp) - aa) ** 2).sum(1) / (2 * config.sigma_pos ** 2),
                                 -((act(sn) - aa) ** 2).sum(1) / (2 * config.sigma_neg ** 2)])
        big = float(np.abs(logits).max())  # L: the largest squared-distance term of a logit
        bucket = "L < 10" if big < 10 else "L < 1e3" if big < 1e3 else "L < 1e5" if big < 1e5 else "L >= 1e5"
        cpp = traceflow.GuidanceField(config, traceflow.ChunkShape(h, d, dr), success_windows=sp,
                                      success_similarities=sims, failure_windows=sn)
        g_cpp, _ = cpp.guidance_record(a, t, v)
        g_f32 = TorchGuidance(config, **kw, dtype=torch.float32)(torch.from_numpy(a), t, torch.from_numpy(v)).numpy()
        g_torch = TorchGuidance(config, **kw)(torch.from_numpy(a), t, torch.from_numpy(v)).numpy()
        for name, g in (("C++ GuidanceField", g_cpp), ("TorchGuidance float32", g_f32),
                        ("TorchGuidance default", g_torch)):
            err = float(np.abs(g.astype(np.float64) - ref).max() / scale)
            key = (name, bucket)
            e, c = worst.get(key, (0.0, 0.0))
            # c: the error in units of float32's unit roundoff times (1 + L)
            worst[key] = (max(e, err), max(c, err / (2.0 ** -24 * (1.0 + big))))
    for (name, bucket), (err, c) in sorted(worst.items()):
        print(f"{name:24s} {bucket:10s} worst relative error {err:.2e}   err / (u32 (1 + L)) <= {c:.2f}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 2000)
