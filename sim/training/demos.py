"""Demonstration files of the MuJoCo packing task (robomimic layout, see docs/mujoco-policy.md).

    data/demo_i/actions          L x d    the expert's actions = the labels (robot units)
    data/demo_i/executed_actions L x d    what ran (optional; differs from actions under DART noise)
    data/demo_i/obs/policy_obs   L x obs  policy observation before each action
    data/demo_i/obs/head_inputs  L x s    VLM state (retrieval-head input)
    data/demo_i/progress         L        step / (L - 1)
    attrs: task (str), success (int)

`synthetic` writes a small file of the same layout for tests (no physics).
"""
import h5py
import numpy as np


class Demo:
    __slots__ = ("name", "actions", "obs", "head_inputs", "progress", "task", "success", "executed")

    def __init__(self, name, actions, obs, head_inputs, progress, task, success, executed=None):
        self.name, self.actions, self.obs = name, actions, obs
        self.executed = actions if executed is None else executed
        self.head_inputs, self.progress, self.task, self.success = head_inputs, progress, task, success

    def __len__(self):
        return self.actions.shape[0]


def _attr_str(v):
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


def load(paths, need=("actions", "obs"), successful_only=True):
    """Reads every data/demo_* group of the files in `paths`, in file then index order."""
    demos = []
    for path in paths:
        with h5py.File(path, "r") as f:
            if "data" not in f:
                raise ValueError(f"{path}: no 'data' group (not a robomimic-layout demo file)")
            names = sorted(f["data"].keys(), key=lambda s: (len(s), s))
            for name in names:
                g = f["data"][name]
                success = int(g.attrs.get("success", 1))
                if successful_only and not success:
                    continue
                actions = np.asarray(g["actions"], dtype=np.float32)
                obs = np.asarray(g["obs/policy_obs"], dtype=np.float32) if "obs" in need else None
                head = np.asarray(g["obs/head_inputs"], dtype=np.float32) if "head_inputs" in need else None
                n = actions.shape[0]
                executed = np.asarray(g["executed_actions"], dtype=np.float32) if "executed_actions" in g else None
                if executed is not None and (executed.shape != actions.shape or not np.all(np.isfinite(executed))):
                    raise ValueError(f"{path}:{name}: executed_actions has shape {executed.shape} or NaN/Inf")
                if "progress" in g:
                    progress = np.asarray(g["progress"], dtype=np.float32)
                else:
                    progress = np.arange(n, dtype=np.float32) / max(n - 1, 1)
                for what, arr in (("obs/policy_obs", obs), ("obs/head_inputs", head), ("progress", progress)):
                    if arr is not None and arr.shape[0] != n:
                        raise ValueError(f"{path}:{name}: {what} has {arr.shape[0]} rows, actions {n}")
                    if arr is not None and not np.all(np.isfinite(arr)):
                        raise ValueError(f"{path}:{name}: {what} holds NaN/Inf")
                if not np.all(np.isfinite(actions)):
                    raise ValueError(f"{path}:{name}: actions hold NaN/Inf")
                demos.append(Demo(f"{path}:{name}", actions, obs, head, progress,
                                  _attr_str(g.attrs.get("task", "")), success, executed))
    if not demos:
        raise ValueError(f"no usable demos in {list(paths)}")
    return demos


def synthetic(path, episodes=24, tasks=("pack-0123", "pack-3210"), obs_dim=32, action_dim=4,
              state_dim=128, seed=0, min_len=40, max_len=60):
    """A small file in the demo layout: per-task smooth trajectories of progress plus a
    per-episode nuisance (the layout) that dominates the raw state, and noise."""
    rng = np.random.default_rng(seed)
    proj = np.random.default_rng(1234).normal(size=(state_dim, 16)) / 4.0
    phase = np.random.default_rng(99).uniform(0, 2 * np.pi, size=state_dim)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        for i in range(episodes):
            task_idx = i % len(tasks)
            n = int(rng.integers(min_len, max_len + 1))
            p = np.arange(n) / (n - 1)
            layout = rng.normal(size=6) * 2.0
            u = np.zeros((n, 16))
            u[:, 0] = np.cos(np.pi * p) * 2
            u[:, 1] = np.sin(np.pi * p) * 2
            u[:, 2] = (task_idx * 2 - 1) * np.sin(2 * np.pi * p) * 2
            u[:, 3:9] = layout
            u[:, 9:] = rng.normal(size=(n, 7)) * 0.3
            state = np.sqrt(2.0 / state_dim) * np.cos(u @ proj.T + phase) + rng.normal(size=(n, state_dim)) * 0.01
            obs = np.zeros((n, obs_dim))
            obs[:, :9] = u[:, :9]
            obs[:, 9:] = rng.normal(size=(n, obs_dim - 9)) * 0.1
            act = np.stack([np.sin(2 * np.pi * p + layout[0]), np.cos(2 * np.pi * p + layout[1]),
                            0.5 * np.sin(4 * np.pi * p), (p > 0.5).astype(float)], axis=1)[:, :action_dim] * 0.03
            act[:, -1] = (p > 0.5)
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=act.astype(np.float32))
            g.create_dataset("obs/policy_obs", data=obs.astype(np.float32))
            g.create_dataset("obs/head_inputs", data=state.astype(np.float32))
            g.create_dataset("progress", data=p.astype(np.float32))
            g.attrs["task"] = tasks[task_idx]
            g.attrs["success"] = 1


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="Write a small synthetic demo file (tests only).")
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    synthetic(a.out, episodes=a.episodes, seed=a.seed)
