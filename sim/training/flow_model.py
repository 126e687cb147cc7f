"""The flow-matching policy network (torch side of sim/policy/flow_policy.h).

    v(obs, A_t, t) = L_{n-1}(GELU(... GELU(L_0([z(obs), vec(A_t), temb(t)]))))

openpi's path and time convention: A_t = t·eps + (1 - t)·A_0 (t = 1 noise, t = 0 action),
target velocity eps - A_0, sampling A <- A - dt·v from t = 1 to 0. Observations are
z-scored with the "state" stats, actions with the "actions" stats (z-score or quantile),
both stored in the weights file's metadata as openpi norm_stats.json text.
"""
import json
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import safetensors_io

ARCH = "flow_mlp"
EPS = 1e-6  # openpi's normalizer epsilon


def linear(x, layer, fast):
    """layer(x); with fast, the same product as a 1x1 convolution, which runs on oneDNN
    (~6x faster than Debian's reference BLAS behind nn.Linear on this machine)."""
    if not fast:
        return layer(x)
    return F.conv2d(x[:, :, None, None], layer.weight[:, :, None, None], layer.bias)[:, :, 0, 0]


def time_embedding(t, dim, min_period=4e-3, max_period=4.0):
    """openpi's posemb_sincos, computed in float64 and rounded once to float32 (as in C++)."""
    t = t.to(torch.float64).reshape(-1, 1)
    half = dim // 2
    fraction = torch.linspace(0.0, 1.0, half, dtype=torch.float64) if half > 1 else torch.zeros(1, dtype=torch.float64)
    period = torch.tensor([min_period * (max_period / min_period) ** float(f) for f in fraction], dtype=torch.float64)
    x = 2.0 * math.pi * t / period.reshape(1, -1)
    return torch.cat([torch.sin(x), torch.cos(x)], dim=1).to(torch.float32)


class FlowMLP(nn.Module):
    def __init__(self, obs_dim, horizon, action_dim, hidden_dim=256, depth=4, time_dim=32,
                 time_min_period=4e-3, time_max_period=4.0):
        super().__init__()
        if depth < 2 or time_dim % 2:
            raise ValueError("depth must be >= 2 and time_dim even")
        self.obs_dim, self.horizon, self.action_dim = obs_dim, horizon, action_dim
        self.hidden_dim, self.depth, self.time_dim = hidden_dim, depth, time_dim
        self.time_min_period, self.time_max_period = time_min_period, time_max_period
        dims = [obs_dim + horizon * action_dim + time_dim] + [hidden_dim] * (depth - 1) + [horizon * action_dim]
        self.layers = nn.ModuleList(nn.Linear(dims[i], dims[i + 1]) for i in range(depth))
        self.act = nn.GELU()  # erf variant, as the C++ net
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def forward(self, obs, a_t, t, fast=False):
        """obs: raw (B, obs_dim); a_t: normalized (B, H, d); t: (B,). Returns (B, H, d).
        fast: the Linear layers run as 1x1 convolutions (training; same math)."""
        z = (obs - self.obs_mean) / (self.obs_std + EPS)
        temb = time_embedding(t, self.time_dim, self.time_min_period, self.time_max_period)
        h = torch.cat([z, a_t.reshape(a_t.shape[0], -1), temb], dim=1)
        for i, layer in enumerate(self.layers):
            h = linear(h, layer, fast)
            if i + 1 < self.depth:
                h = self.act(h)
        return h.reshape(-1, self.horizon, self.action_dim)

    @torch.no_grad()
    def sample(self, obs, noise, steps=10):
        """Euler from t = 1 (noise) to t = 0; returns the normalized chunk."""
        a = noise.clone()
        dt = 1.0 / steps
        for k in range(steps):
            t = torch.full((a.shape[0],), (steps - k) / steps)
            a = a - dt * self(obs, a, t)
        return a


def norm_stats_json(obs_mean, obs_std, act):
    """openpi norm_stats.json text; `act` has mean/std/q01/q99 lists."""
    f = lambda x: [float(np.float32(v)) for v in x]  # noqa: E731 - exact float32 round trip
    return json.dumps({"norm_stats": {
        "actions": {k: f(act[k]) for k in ("mean", "std", "q01", "q99")},
        "state": {"mean": f(obs_mean), "std": f(obs_std), "q01": None, "q99": None},
    }}, separators=(",", ":"))


def action_stats(actions):
    return {"mean": actions.mean(0), "std": actions.std(0),
            "q01": np.quantile(actions, 0.01, axis=0), "q99": np.quantile(actions, 0.99, axis=0)}


class ActionNormalizer:
    def __init__(self, kind, stats):
        self.kind = kind
        if kind == "zscore":
            self.offset = np.asarray(stats["mean"], np.float32)
            self.denom = np.asarray(stats["std"], np.float32) + EPS
            self.scale, self.shift = 1.0, 0.0
        elif kind == "quantile":
            self.offset = np.asarray(stats["q01"], np.float32)
            self.denom = np.asarray(stats["q99"], np.float32) - self.offset + EPS
            self.scale, self.shift = 2.0, -1.0
        else:
            raise ValueError(f"action normalization {kind!r}: expected zscore or quantile")

    def normalize(self, x):
        return self.scale * (x - self.offset) / self.denom + self.shift

    def unnormalize(self, y):
        return (y - self.shift) / self.scale * self.denom + self.offset


def save(path, model, action_norm, stats_json, extra_metadata=None):
    tensors = {k: v.detach().cpu().numpy() for k, v in model.state_dict().items() if k.startswith("layers.")}
    meta = {
        "traceflow.arch": ARCH,
        "traceflow.obs_dim": str(model.obs_dim),
        "traceflow.horizon": str(model.horizon),
        "traceflow.action_dim": str(model.action_dim),
        "traceflow.hidden_dim": str(model.hidden_dim),
        "traceflow.depth": str(model.depth),
        "traceflow.time_dim": str(model.time_dim),
        "traceflow.time_min_period": repr(float(model.time_min_period)),
        "traceflow.time_max_period": repr(float(model.time_max_period)),
        "traceflow.gelu": "erf",
        "traceflow.action_norm": action_norm,
        "traceflow.norm_stats": stats_json,
    }
    meta.update(extra_metadata or {})
    return safetensors_io.write(path, tensors, meta)


def load(path):
    """Returns (model, metadata, sha256)."""
    tensors, meta, sha = safetensors_io.read(path)
    if meta.get("traceflow.arch") != ARCH:
        raise ValueError(f"{path}: traceflow.arch is {meta.get('traceflow.arch')!r}, expected {ARCH}")
    model = FlowMLP(int(meta["traceflow.obs_dim"]), int(meta["traceflow.horizon"]),
                    int(meta["traceflow.action_dim"]), int(meta["traceflow.hidden_dim"]),
                    int(meta["traceflow.depth"]), int(meta["traceflow.time_dim"]),
                    float(meta["traceflow.time_min_period"]), float(meta["traceflow.time_max_period"]))
    stats = json.loads(meta["traceflow.norm_stats"])["norm_stats"]
    state = {k: torch.from_numpy(v.copy()) for k, v in tensors.items()}
    state["obs_mean"] = torch.tensor(stats["state"]["mean"], dtype=torch.float32)
    state["obs_std"] = torch.tensor(stats["state"]["std"], dtype=torch.float32)
    model.load_state_dict(state)
    model.eval()
    return model, meta, sha
