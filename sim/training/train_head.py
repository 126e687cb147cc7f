#!/usr/bin/python3
"""Trains the retrieval head (SPEC §8) on round-0 demonstrations' VLM states
(docs/mujoco-policy.md, "Retrieval head").

Loss: a progress-aware supervised InfoNCE. For a batch of steps (task c, demo e, progress p)
with tokens z, the logits are z_i·z_j / tau over j != i; the target distribution of row i is
proportional to [c_j = c_i]·[e_j != e_i]·exp(-(p_i - p_j)² / (2 sigma_p²)): steps of the same
task at nearby progress in OTHER demonstrations are positives, other progress and other
tasks are negatives. The same demo is excluded so that the head cannot key on the layout.

The evaluation (printed, and in --report): on held-out demos, for every query step, the
most similar step of another held-out demo of the same task; figures are the mean
|progress difference| and the fraction of queries whose best match over all tasks has the
query's task, for the trained head and for the random head (N(0, 1/fan_in), zero biases).
Output: an S-input (or T-input) head file that bank::RetrievalHead loads.
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import demos as demo_io  # noqa: E402
import head_model  # noqa: E402


def head_inputs(demo, offsets):
    """Per step, the states at `offsets` concatenated (before the start: the first frame)."""
    s = demo.head_inputs
    n = s.shape[0]
    idx = [np.clip(np.arange(n) + o, 0, n - 1) for o in offsets]
    return np.concatenate([s[i] for i in idx], axis=1)


def flatten(demos, offsets, tasks):
    x, task, episode, progress = [], [], [], []
    for e, d in enumerate(demos):
        x.append(head_inputs(d, offsets))
        n = len(d)
        task += [tasks[d.task]] * n
        episode += [e] * n
        progress.append(d.progress)
    return (np.concatenate(x, 0).astype(np.float32), np.asarray(task), np.asarray(episode),
            np.concatenate(progress).astype(np.float32))


@torch.no_grad()
def evaluate(head, x, task, episode, progress, query_stride=3):
    """Mean |dp| of the best same-task match in another demo, and top-1 task accuracy."""
    z = head(torch.from_numpy(x)).numpy()
    q = np.arange(0, len(x), query_stride)
    sims = z[q] @ z.T
    other = episode[q][:, None] != episode[None, :]
    same_task = task[q][:, None] == task[None, :]
    s_task = np.where(other & same_task, sims, -np.inf)
    best = s_task.argmax(1)
    valid = np.isfinite(s_task.max(1))
    dp = np.abs(progress[q] - progress[best])[valid]
    s_any = np.where(other, sims, -np.inf)
    acc = (task[s_any.argmax(1)] == task[q]).mean()
    return {"progress_error": float(dp.mean()), "task_accuracy": float(acc), "queries": int(valid.sum())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="round-0 demo HDF5 file(s)")
    ap.add_argument("--out", required=True, help="output head .safetensors")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--out-dim", type=int, default=64, help="token dimension")
    ap.add_argument("--input", choices=("S", "T"), default="S", help="S: one state; T: states at --frame-offsets")
    ap.add_argument("--frame-offsets", default="-20,-10,0")
    ap.add_argument("--tau", type=float, default=0.1, help="InfoNCE temperature")
    ap.add_argument("--sigma-progress", type=float, default=0.05, help="progress width of a positive")
    ap.add_argument("--val-fraction", type=float, default=0.2, help="demos held out for the evaluation")
    ap.add_argument("--random-seed", type=int, default=29, help="seed of the random-head baseline")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--report", help="write the evaluation figures as JSON here")
    ap.add_argument("--log-every", type=int, default=500)
    args = ap.parse_args(argv)

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng(args.seed)
    offsets = [0] if args.input == "S" else [int(o) for o in args.frame_offsets.split(",")]

    demos = demo_io.load(args.data, need=("actions", "head_inputs"))
    tasks = {t: i for i, t in enumerate(sorted({d.task for d in demos}))}
    order = rng.permutation(len(demos))
    n_val = max(2, int(round(args.val_fraction * len(demos)))) if len(demos) >= 4 else 0
    val = [demos[i] for i in order[:n_val]]
    train = [demos[i] for i in order[n_val:]]
    x, task, episode, progress = flatten(train, offsets, tasks)
    state_dim = demos[0].head_inputs.shape[1]
    in_dim = x.shape[1]

    head = head_model.Head(in_dim, args.hidden, args.out_dim)
    opt = torch.optim.AdamW(head.parameters(), lr=args.lr, weight_decay=1e-4)
    xt = torch.from_numpy(x)
    tt, et, pt = torch.from_numpy(task), torch.from_numpy(episode), torch.from_numpy(progress)
    gen = torch.Generator().manual_seed(args.seed + 1)
    eye = torch.eye(args.batch_size, dtype=torch.bool)
    print(f"train_head: {len(train)} train demos ({len(x)} steps), {len(val)} held out, {len(tasks)} tasks, "
          f"input {args.input} ({in_dim} floats)", flush=True)
    start = time.time()
    ema = None
    for step in range(args.steps):
        idx = torch.randint(0, len(x), (args.batch_size,), generator=gen)
        z = head(xt[idx], fast=True)
        logits = (z @ z.T / args.tau).masked_fill(eye, -1e9)
        c, e, p = tt[idx], et[idx], pt[idx]
        w = ((c[:, None] == c[None, :]) & (e[:, None] != e[None, :])).float()
        w = w * torch.exp(-(p[:, None] - p[None, :]) ** 2 / (2 * args.sigma_progress ** 2))
        mass = w.sum(1)
        rows = mass > 1e-6
        if not bool(rows.any()):
            continue
        target = w[rows] / mass[rows, None]
        loss = -(target * torch.log_softmax(logits[rows], dim=1)).sum(1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema = float(loss) if ema is None else 0.98 * ema + 0.02 * float(loss)
        if args.log_every and ((step + 1) % args.log_every == 0 or step + 1 == args.steps):
            print(f"step {step + 1} loss {ema:.4f} ({time.time() - start:.0f} s)", flush=True)
    elapsed = time.time() - start
    head.eval()

    report = {"steps": args.steps, "seconds": round(elapsed, 1), "train_loss_ema": ema,
              "train_demos": len(train), "val_demos": len(val), "tasks": len(tasks), "input": args.input}
    if val:
        vx, vtask, vep, vp = flatten(val, offsets, tasks)
        rand = head_model.Head.random(in_dim, args.hidden, args.out_dim, args.random_seed)
        report["trained"] = evaluate(head, vx, vtask, vep, vp)
        report["random"] = evaluate(rand, vx, vtask, vep, vp)
    provenance = {"training.script": "sim/training/train_head.py",
                  "training.args": json.dumps({k: v for k, v in vars(args).items() if k not in ("out", "report")},
                                              sort_keys=True),
                  "training.report": json.dumps(report, sort_keys=True)}
    sha = head_model.save(args.out, head, args.input, state_dim, offsets if args.input == "T" else None, provenance)
    report["sha256"] = sha
    print(json.dumps(report), flush=True)
    if args.report:
        with open(args.report, "w") as f:
            json.dump(report, f, indent=1, sort_keys=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
