"""VLM-state functions and small demo files of test_build_bank.py (named to build_bank as
`build_bank_support:<function>`; the tests run with this folder as the working directory and
on sys.path).

- `head_inputs`: the state the file already holds (obs/head_inputs), from every dataset of
  `obs` (no `datasets` attribute), so that the frames it gets can be checked.
- `die_at_call`: the same, but SIGKILLs its own process at call $BB_KILL_AT_CALL (1-based):
  a run killed mid-file, at a known demo.
- `slow_head_inputs`: the same, $BB_SLEEP_S seconds per call (a run to be killed from outside).
- `aloha_state`: a state of ALOHA frames (qpos and a camera's mean colour).
"""

import json
import os
import signal
import time

import h5py
import numpy as np

STATE_DIM = 16
ACTION_DIM = 3
CALLS = {"n": 0}
SEEN = []  # (sorted frame names, rows, task) of each call of head_inputs


def head_inputs(frames, task):
    SEEN.append((sorted(frames), len(frames["obs/head_inputs"]), task))
    return frames["obs/head_inputs"]


def die_at_call(frames, task):
    CALLS["n"] += 1
    if CALLS["n"] == int(os.environ.get("BB_KILL_AT_CALL", "0")):
        os.kill(os.getpid(), signal.SIGKILL)
    return frames["obs/head_inputs"]


def slow_head_inputs(frames, task):
    time.sleep(float(os.environ.get("BB_SLEEP_S", "0.2")))
    return frames["obs/head_inputs"]


def aloha_state(frames, task):
    qpos = np.asarray(frames["observations/qpos"], np.float32)          # B x 14
    image = np.asarray(frames["observations/images/cam_high"], np.float32)  # B x H x W x 3
    colour = image.mean(axis=(1, 2)) / 255.0                              # B x 3
    return np.concatenate([qpos[:, :13], colour], axis=1)                 # B x 16


def states(demo, length):
    t = np.arange(length, dtype=np.float64)[:, None]
    k = np.arange(STATE_DIM)[None, :]
    return np.cos(0.1 * t * (1 + k % 3) + 0.7 * demo + 0.3 * k).astype(np.float32)


def write_demos(path, n_demos=5, length=12, nan_at=None, nan_in="obs/head_inputs", task="pick the cup"):
    """A robomimic-layout file: demo_i with actions, obs/head_inputs, obs/extra, gripper;
    `nan_at` = (demo, step) puts a NaN into dataset `nan_in` there."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["task"] = task
        for i in range(n_demos):
            g = data.create_group(f"demo_{i}")
            L = length + i
            t = np.arange(L, dtype=np.float64)
            actions = np.stack([0.01 * t + i, np.sin(t), -t], axis=1)
            head = states(i, L)
            gripper = (t % 2 == 0).astype(np.float64)
            if nan_at is not None and nan_at[0] == i:
                {"actions": actions, "obs/head_inputs": head, "gripper": gripper}[nan_in][nan_at[1]] = np.nan
            g.create_dataset("actions", data=actions)
            g.create_dataset("obs/head_inputs", data=head)
            g.create_dataset("obs/extra", data=np.zeros((L, 2), np.float32))
            g.create_dataset("gripper", data=gripper)
            g.attrs["success"] = i % 2 == 0
            g.attrs["metadata_json"] = json.dumps({"take": i})


def write_aloha(path, length=9, task=None):
    """One ALOHA episode (ACT's recorder layout): action, observations/{qpos, qvel, images/cam_high}."""
    rng = np.random.default_rng(3)
    with h5py.File(path, "w") as f:
        f.attrs["sim"] = True
        if task is not None:
            f.attrs["task"] = task
        f.create_dataset("action", data=rng.standard_normal((length, 14)).astype(np.float32))
        obs = f.create_group("observations")
        obs.create_dataset("qpos", data=rng.standard_normal((length, 14)).astype(np.float32))
        obs.create_dataset("qvel", data=rng.standard_normal((length, 14)).astype(np.float32))
        obs.create_dataset("images/cam_high", data=rng.integers(0, 255, (length, 6, 8, 3), dtype=np.uint8))
