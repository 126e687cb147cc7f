#!/usr/bin/python3
"""Trains the MuJoCo packing task's flow-matching base policy (docs/mujoco-policy.md).

Data: robomimic-layout demo files (demos.py). Every step j of a demo gives one sample:
observation obs_j and the chunk actions[j : j+H]; past the demo's end the robot holds
(zero motion, last gripper command). Actions are normalized (z-score by default, or
quantile) with statistics of the training data; observations are z-scored. The loss is
openpi's flow-matching loss: t ~ Beta(1.5, 1)·0.999 + 0.001, eps ~ N(0, I),
A_t = t·eps + (1 - t)·A_0, target eps - A_0, mean squared error.

Output: one safetensors file (architecture and normalization stats in its metadata) that
sim/policy/flow_policy.h loads. Deterministic for a given seed, data and thread count.
"""
import argparse
import hashlib
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import demos as demo_io  # noqa: E402
import flow_model  # noqa: E402

OBS_STD_FLOOR = 1e-3  # constant observation columns (the bias feature) stay 0, not 1/eps


def relative_objects(obs):
    """Perceived object positions minus the gripper position, 4 x 3 floats per row
    (policy_obs layout: ee at [0:3], object k's x, y, z at [10 + 5k : 13 + 5k])."""
    return np.concatenate([obs[:, 10 + 5 * k:13 + 5 * k] - obs[:, 0:3] for k in range(4)], 1)


def build_samples(demos, horizon, hold_columns, prev_action=False, rel_objects=False):
    """Returns (obs [N, o], chunks [N, H, d]) in robot units. rel_objects: each observation is
    followed by relative_objects(obs); prev_action: then by the previous executed action
    (zeros at the first step; `executed_actions` where the demo has them, as under DART noise
    the executed action differs from the label)."""
    obs, chunks = [], []
    for d in demos:
        n, dim = d.actions.shape
        hold = d.actions[-1].copy()
        hold[hold_columns] = 0.0  # holding still: zero motion, the gripper as it was
        padded = np.concatenate([d.actions, np.repeat(hold[None], horizon, 0)], 0)
        idx = np.arange(n)[:, None] + np.arange(horizon)[None, :]
        chunks.append(padded[idx])
        o = np.concatenate([d.obs, relative_objects(d.obs)], 1) if rel_objects else d.obs
        if prev_action:
            prev = np.concatenate([np.zeros((1, dim), np.float32), d.executed[:-1]], 0)
            obs.append(np.concatenate([o, prev], 1))
        else:
            obs.append(o)
    return np.concatenate(obs, 0).astype(np.float32), np.concatenate(chunks, 0).astype(np.float32)


def file_sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="demo HDF5 file(s)")
    ap.add_argument("--out", required=True, help="output .safetensors")
    ap.add_argument("--steps", type=int, default=20000, help="optimizer steps")
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--lr", type=float, default=1e-3, help="peak AdamW learning rate (cosine decay)")
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--horizon", type=int, default=10, help="chunk horizon H")
    ap.add_argument("--arch", choices=("mlp", "objects"), default="mlp",
                    help="mlp: flow_mlp over the observation; objects: flow_objects, the object-centric "
                         "network over the 32-float packing observation (docs/mujoco-policy.md)")
    ap.add_argument("--hidden", type=int, default=256, help="hidden width")
    ap.add_argument("--depth", type=int, default=4, help="number of Linear layers")
    ap.add_argument("--time-dim", type=int, default=32, help="sin-cos time embedding size")
    ap.add_argument("--norm", choices=("zscore", "quantile"), default="zscore", help="action normalization")
    ap.add_argument("--hold-columns", default="0,1,2",
                    help="action columns set to 0 when padding past a demo's end (motion deltas)")
    ap.add_argument("--prev-action", action="store_true",
                    help="append the previous executed action to the observation (obs_dim + d)")
    ap.add_argument("--rel-objects", action="store_true",
                    help="append object positions relative to the gripper (12 floats) to the observation")
    ap.add_argument("--val-fraction", type=float, default=0.05, help="demos held out for the validation loss")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (results depend on it)")
    ap.add_argument("--log-every", type=int, default=500)
    args = ap.parse_args(argv)

    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng(args.seed)

    demos = demo_io.load(args.data, need=("actions", "obs"))
    hold_columns = [int(c) for c in args.hold_columns.split(",") if c != ""]
    order = rng.permutation(len(demos))
    n_val = int(round(args.val_fraction * len(demos))) if len(demos) > 1 else 0
    val_demos = [demos[i] for i in order[:n_val]]
    train_demos = [demos[i] for i in order[n_val:]]
    obs, chunks = build_samples(train_demos, args.horizon, hold_columns, args.prev_action, args.rel_objects)
    n, horizon, dim = chunks.shape
    all_actions = np.concatenate([d.actions for d in train_demos], 0)
    act_stats = flow_model.action_stats(all_actions)
    obs_mean = obs.mean(0)
    obs_std = np.maximum(obs.std(0), OBS_STD_FLOOR)
    norm = flow_model.ActionNormalizer(args.norm, act_stats)
    target = norm.normalize(chunks).astype(np.float32)

    if args.arch == "objects":
        if obs.shape[1] != 32:
            raise SystemExit("train_policy: --arch objects reads the 32-float packing observation "
                             "(no --prev-action / --rel-objects)")
        model = flow_model.FlowObjects(horizon, dim, args.hidden, args.time_dim)
        model.set_feature_stats(torch.from_numpy(obs))
    else:
        model = flow_model.FlowMLP(obs.shape[1], horizon, dim, args.hidden, args.depth, args.time_dim)
    model.obs_mean.copy_(torch.from_numpy(obs_mean.astype(np.float32)))
    model.obs_std.copy_(torch.from_numpy(obs_std.astype(np.float32)))
    params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    warmup = max(1, min(500, args.steps // 10))
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + np.cos(np.pi * min(s, args.steps) / args.steps)))
    beta = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0))
    obs_t, target_t = torch.from_numpy(obs), torch.from_numpy(target)

    def loss_on(o, a0, gen):
        t = beta.sample((a0.shape[0],)) * 0.999 + 0.001
        eps = torch.randn(a0.shape, generator=gen)
        tt = t.reshape(-1, 1, 1)
        a_t = tt * eps + (1 - tt) * a0
        return ((model(o, a_t, t, fast=True) - (eps - a0)) ** 2).mean()

    val = None
    if val_demos:
        vo, vc = build_samples(val_demos, args.horizon, hold_columns, args.prev_action, args.rel_objects)
        val = (torch.from_numpy(vo), torch.from_numpy(norm.normalize(vc).astype(np.float32)))

    def val_loss():
        if val is None:
            return float("nan")
        g = torch.Generator().manual_seed(12345)
        state = torch.random.get_rng_state()
        torch.manual_seed(12345)
        with torch.no_grad():
            out = float(loss_on(val[0], val[1], g))
        torch.random.set_rng_state(state)
        return out

    print(f"train_policy: {len(train_demos)} train demos ({n} samples), {len(val_demos)} val demos, "
          f"obs {obs.shape[1]}, H {horizon}, d {dim}, {params} parameters", flush=True)
    gen = torch.Generator().manual_seed(args.seed + 1)
    start = time.time()
    ema = None
    for step in range(args.steps):
        idx = torch.randint(0, n, (args.batch_size,), generator=gen)
        loss = loss_on(obs_t[idx], target_t[idx], gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        ema = float(loss) if ema is None else 0.98 * ema + 0.02 * float(loss)
        if args.log_every and ((step + 1) % args.log_every == 0 or step + 1 == args.steps):
            print(f"step {step + 1} loss {ema:.4f} val {val_loss():.4f} ({time.time() - start:.0f} s)", flush=True)
    elapsed = time.time() - start
    final_val = val_loss()

    stats_json = flow_model.norm_stats_json(obs_mean, obs_std, act_stats)
    provenance = {
        "training.script": "sim/training/train_policy.py",
        "training.args": json.dumps({k: v for k, v in vars(args).items() if k not in ("out",)}, sort_keys=True),
        "training.data_sha256": ",".join(file_sha256(p) for p in args.data),
        "training.train_loss_ema": f"{ema:.6f}" if ema is not None else "nan",
        "training.val_loss": f"{final_val:.6f}",
        "training.torch": torch.__version__,
    }
    save = flow_model.save_objects if args.arch == "objects" else flow_model.save
    sha = save(args.out, model, args.norm, stats_json, provenance)
    print(json.dumps({"out": args.out, "sha256": sha, "parameters": params, "steps": args.steps,
                      "train_loss_ema": ema, "val_loss": final_val, "seconds": round(elapsed, 1),
                      "train_demos": len(train_demos), "val_demos": len(val_demos), "samples": n}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
