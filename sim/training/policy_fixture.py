#!/usr/bin/python3
"""Writes a fixture of torch outputs for a policy or head file, so the C++ networks can be
checked against torch (flow-policy-tool --fixture). Random inputs from --seed.

policy: tensors obs [N, obs_dim] (raw), a_t [N, H, d], t [N], v [N, H, d].
head:   tensors input [N, in], z [N, out] (unit vectors).
"""
import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import flow_model  # noqa: E402
import head_model  # noqa: E402
import safetensors_io  # noqa: E402


def objects_observations(model, rng, rows):
    """Packing observations whose flow_objects features lie around the training data's:
    independent raw floats would put target − fingertip etc. tens of stds out (|v| ~ 100)."""
    gm, gs = model.global_mean.numpy(), model.global_std.numpy()
    tm, ts = model.token_mean.numpy(), model.token_std.numpy()
    normal = lambda m, s: m + s * rng.normal(size=(rows, len(m)))  # noqa: E731
    obs = np.zeros((rows, 32))
    ee = normal(gm[0:3], gs[0:3])
    obs[:, 0:3] = ee
    obs[:, 3:6] = ee + normal(gm[6:9], gs[6:9])
    obs[:, 6:8] = normal(gm[9:11], gs[9:11])
    obs[:, 8:10] = ee[:, :2] + normal(gm[11:13], gs[11:13])
    for k in range(4):
        obs[:, 10 + 5 * k:13 + 5 * k] = ee + normal(tm[0:3], ts[0:3])
        obs[:, 13 + 5 * k:15 + 5 * k] = (rng.uniform(size=(rows, 2)) < tm[9:11]).astype(float)
    obs[:, 30] = normal(gm[15:16], gs[15:16])[:, 0]
    obs[:, 31] = 1.0
    return obs.astype(np.float32)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", required=True, help="policy or head .safetensors")
    ap.add_argument("--out", required=True, help="fixture .safetensors to write")
    ap.add_argument("--rows", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    _, meta, sha = safetensors_io.read(args.weights)
    if meta.get("traceflow.arch") in (flow_model.ARCH, flow_model.OBJECTS_ARCH):
        model, _, _ = flow_model.load_any(args.weights)
        if isinstance(model, flow_model.FlowObjects):
            obs = objects_observations(model, rng, args.rows)
        else:
            # Observations around the data's scale: mean + std * N(0, 1).
            obs = (model.obs_mean.numpy() + model.obs_std.numpy() * rng.normal(size=(args.rows, model.obs_dim))).astype(np.float32)
        a_t = rng.normal(size=(args.rows, model.horizon, model.action_dim)).astype(np.float32)
        t = rng.uniform(0, 1, size=args.rows).astype(np.float32)
        t[:2] = [1.0, 0.0]  # the ends of the path
        with torch.no_grad():
            v = model(torch.from_numpy(obs), torch.from_numpy(a_t), torch.from_numpy(t)).numpy()
        tensors = {"obs": obs, "a_t": a_t, "t": t, "v": v}
    else:
        head, _ = head_model.load(args.weights)
        x = rng.normal(size=(args.rows, head.fc1.in_features)).astype(np.float32) * 0.2
        with torch.no_grad():
            z = head(torch.from_numpy(x)).numpy()
        tensors = {"input": x, "z": z}
    safetensors_io.write(args.out, tensors, {"fixture.weights_sha256": sha})
    print(f"policy_fixture: {args.rows} rows for {args.weights} ({sha[:16]}) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
