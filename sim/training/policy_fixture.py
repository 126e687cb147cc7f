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
    if meta.get("traceflow.arch") == flow_model.ARCH:
        model, _, _ = flow_model.load(args.weights)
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
