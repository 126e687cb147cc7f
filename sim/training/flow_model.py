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
    meta = policy_metadata(model, {"traceflow.arch": ARCH, "traceflow.depth": str(model.depth)}, action_norm,
                           stats_json, extra_metadata)
    return safetensors_io.write(path, tensors, meta)


def policy_metadata(model, arch_keys, action_norm, stats_json, extra_metadata=None):
    """The metadata every policy file has, plus the architecture's own keys and provenance."""
    meta = {
        "traceflow.obs_dim": str(model.obs_dim),
        "traceflow.horizon": str(model.horizon),
        "traceflow.action_dim": str(model.action_dim),
        "traceflow.hidden_dim": str(model.hidden_dim),
        "traceflow.time_dim": str(model.time_dim),
        "traceflow.time_min_period": repr(float(model.time_min_period)),
        "traceflow.time_max_period": repr(float(model.time_max_period)),
        "traceflow.gelu": "erf",
        "traceflow.action_norm": action_norm,
        "traceflow.norm_stats": stats_json,
    }
    meta.update(arch_keys)
    meta.update(extra_metadata or {})
    return meta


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


# ---------------------------------------------------------------------------------------
# flow_objects: an object-centric flow network for the packing task's 32-float observation
# (docs/mujoco-policy.md, "The object-centric network"). Every object is a token in the
# gripper's and the target's frame, encoded by shared weights together with the context
# (gripper, box, noisy chunk, time); an attention over the tokens picks the object the chunk
# is about and passes its features (and its raw relative position) to the output layers, so
# "go to object k" is the same function for every k and every layout.

OBJECTS_ARCH = "flow_objects"
OBS_LAYOUT = "packing32"
NUM_OBJECTS = 4
GLOBAL_DIM = 16
TOKEN_DIM = 15


def packing_features(obs):
    """obs: raw (B, 32) packing observations (policy_obs layout). Returns (global (B, 16),
    tokens (B, 4, 15)); float32 subtractions only, in the same order as the C++ net.
      global: ee(3), target(3), target-ee(3), gap, g, box-ee (xy), box-target (xy), step
      token k: obj-ee(3), obj-target(3), obj-box (xy), obj z, in_box, visible, one-hot k(4)"""
    ee, tgt = obs[:, 0:3], obs[:, 3:6]
    box = obs[:, 8:10]
    glob = torch.cat([ee, tgt, tgt - ee, obs[:, 6:8], box - ee[:, :2], box - tgt[:, :2], obs[:, 30:31]], 1)
    toks = []
    for k in range(NUM_OBJECTS):
        o = obs[:, 10 + 5 * k:13 + 5 * k]
        onehot = torch.zeros(obs.shape[0], NUM_OBJECTS, dtype=obs.dtype)
        onehot[:, k] = 1.0
        toks.append(torch.cat([o - ee, o - tgt, o[:, :2] - box, o[:, 2:3], obs[:, 13 + 5 * k:15 + 5 * k], onehot], 1))
    return glob, torch.stack(toks, 1)


class FlowObjects(nn.Module):
    """v(obs, A_t, t):
        c   = GELU(ctx.1(GELU(ctx.0([zg, vec(A_t), temb(t)]))))
        e_k = GELU(tok.1(GELU(tok.0([zt_k, c]))))            k = 0..3, shared weights
        a   = softmax_k(attn(e_k))
        v   = out.1(GELU(out.0([c, sum_k a_k e_k, mean_k e_k, sum_k a_k zt_k])))
    zg, zt_k: the features of packing_features z-scored with the training data's statistics
    (token statistics shared by the four objects)."""

    def __init__(self, horizon, action_dim, hidden_dim=128, time_dim=32, time_min_period=4e-3,
                 time_max_period=4.0):
        super().__init__()
        if time_dim % 2:
            raise ValueError("time_dim must be even")
        self.obs_dim, self.horizon, self.action_dim = 32, horizon, action_dim
        self.hidden_dim, self.time_dim = hidden_dim, time_dim
        self.time_min_period, self.time_max_period = time_min_period, time_max_period
        h, chunk = hidden_dim, horizon * action_dim
        self.ctx = nn.ModuleList([nn.Linear(GLOBAL_DIM + chunk + time_dim, h), nn.Linear(h, h)])
        self.tok = nn.ModuleList([nn.Linear(TOKEN_DIM + h, h), nn.Linear(h, h)])
        self.attn = nn.Linear(h, 1)
        self.out = nn.ModuleList([nn.Linear(3 * h + TOKEN_DIM, h), nn.Linear(h, chunk)])
        self.act = nn.GELU()
        self.register_buffer("global_mean", torch.zeros(GLOBAL_DIM))
        self.register_buffer("global_std", torch.ones(GLOBAL_DIM))
        self.register_buffer("token_mean", torch.zeros(TOKEN_DIM))
        self.register_buffer("token_std", torch.ones(TOKEN_DIM))
        # Raw observation statistics (for the file's openpi "state" entry; not used here).
        self.register_buffer("obs_mean", torch.zeros(32))
        self.register_buffer("obs_std", torch.ones(32))

    def set_feature_stats(self, obs):
        glob, toks = packing_features(obs)
        self.global_mean.copy_(glob.mean(0))
        self.global_std.copy_(torch.clamp(glob.std(0, unbiased=False), min=1e-3))
        flat = toks.reshape(-1, TOKEN_DIM)
        self.token_mean.copy_(flat.mean(0))
        self.token_std.copy_(torch.clamp(flat.std(0, unbiased=False), min=1e-3))

    def forward(self, obs, a_t, t, fast=False):
        b = obs.shape[0]
        glob, toks = packing_features(obs)
        zg = (glob - self.global_mean) / (self.global_std + EPS)
        zt = (toks - self.token_mean) / (self.token_std + EPS)
        temb = time_embedding(t, self.time_dim, self.time_min_period, self.time_max_period)
        c = self.act(linear(torch.cat([zg, a_t.reshape(b, -1), temb], 1), self.ctx[0], fast))
        c = self.act(linear(c, self.ctx[1], fast))
        h = self.hidden_dim
        x = torch.cat([zt, c[:, None, :].expand(b, NUM_OBJECTS, h)], 2).reshape(b * NUM_OBJECTS, -1)
        e = self.act(linear(self.act(linear(x, self.tok[0], fast)), self.tok[1], fast))
        logits = linear(e, self.attn, fast).reshape(b, NUM_OBJECTS)
        a = torch.softmax(logits, 1)
        e = e.reshape(b, NUM_OBJECTS, h)
        pooled = (a[:, :, None] * e).sum(1)
        mean = e.mean(1)
        picked = (a[:, :, None] * zt).sum(1)
        y = self.act(linear(torch.cat([c, pooled, mean, picked], 1), self.out[0], fast))
        return linear(y, self.out[1], fast).reshape(b, self.horizon, self.action_dim)

    sample = FlowMLP.sample


def save_objects(path, model, action_norm, stats_json, extra_metadata=None):
    tensors = {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()
               if k.split(".")[0] in ("ctx", "tok", "attn", "out")}
    for k in ("global_mean", "global_std", "token_mean", "token_std"):
        tensors["features." + k] = getattr(model, k).detach().cpu().numpy()
    meta = policy_metadata(model, {"traceflow.arch": OBJECTS_ARCH, "traceflow.obs_layout": OBS_LAYOUT}, action_norm,
                           stats_json, extra_metadata)
    return safetensors_io.write(path, tensors, meta)


def load_any(path):
    """Returns (model, metadata, sha256) for a flow_mlp or a flow_objects file."""
    tensors, meta, sha = safetensors_io.read(path)
    if meta.get("traceflow.arch") == ARCH:
        return load(path)
    if meta.get("traceflow.arch") != OBJECTS_ARCH:
        raise ValueError(f"{path}: traceflow.arch is {meta.get('traceflow.arch')!r}")
    model = FlowObjects(int(meta["traceflow.horizon"]), int(meta["traceflow.action_dim"]),
                        int(meta["traceflow.hidden_dim"]), int(meta["traceflow.time_dim"]),
                        float(meta["traceflow.time_min_period"]), float(meta["traceflow.time_max_period"]))
    stats = json.loads(meta["traceflow.norm_stats"])["norm_stats"]
    state = {k: torch.from_numpy(v.copy()) for k, v in tensors.items() if not k.startswith("features.")}
    for k in ("global_mean", "global_std", "token_mean", "token_std"):
        state[k] = torch.from_numpy(tensors["features." + k].copy())
    state["obs_mean"] = torch.tensor(stats["state"]["mean"], dtype=torch.float32)
    state["obs_std"] = torch.tensor(stats["state"]["std"], dtype=torch.float32)
    model.load_state_dict(state)
    model.eval()
    return model, meta, sha
