"""A torch flow-matching mock policy with an exact Gaussian-mixture velocity (docs/mock-policy.md).

The same field as sim/packing_mock/mixture_policy.{h,cc}: the chunk A_0 ∈ R^D (D = H·d)
follows Σ_k w_k N(μ_k, s_k² I), the flow is openpi's linear path A_t = t·ε + (1−t)·A_0, and

    v(A_t, t) = Σ_k r_k (E[ε | A_t, k] − E[A_0 | A_t, k]),   var_k = (1−t)² s_k² + t²,
    log r_k = log w_k − (D/2) log var_k − ‖A_t − (1−t)μ_k‖² / (2 var_k)   (log-sum-exp),

in float64, float32 in and out. The model is shaped like openpi's PI0Pytorch, so that the
integrations in traceflow.integrations run on it unchanged:

- `MixtureFlowModel.sample_actions(device, observation, noise=None, num_steps=10)` is
  openpi's loop, line for line: the "prefix" (here: the mixture's parameters, standing in
  for the VLM's KV cache) is computed once from the observation, then
  `while time >= -dt / 2: v_t = self.denoise_step(...); x_t = x_t + dt * v_t; time += dt`.
- `MixtureFlowModel.denoise_step(state, prefix_pad_masks, past_key_values, x_t, timestep)`
  has openpi's signature; `past_key_values` carries the mixture (means, log-weights, stds).
- `MockPolicy` plays openpi's `Policy`: `infer(obs, *, noise=None) -> {"actions", "policy_timing"}` and
  `metadata`; it unnormalizes the model's chunk (z-score, openpi's convention) and keeps
  the model as `_model`, where openpi keeps it.

Observations: a mapping with "mock/mixture" (a `Mixture`), or with "mock/mixture_means"
(K × H × d, normalized), "mock/mixture_weights" (K) and optionally "mock/mixture_stds"
(K); without either the model's default mixture is used. "mock/noise" (H × d) fixes the
flow's A_1 of one call (MockPolicy).
`packing_mixture` builds the packing task's base-policy mixture from an observation, as
sim/packing_mock/packing_policy.cc does.

Thread safety: the model is immutable after construction; calls may run concurrently.
"""

from __future__ import annotations

import dataclasses
import math
import time as _time
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import torch

__all__ = ["Mixture", "MixtureFlowModel", "MockPolicy", "mixture_velocity", "plan_carry", "packing_mixture",
           "PackingConfig"]


@dataclasses.dataclass(frozen=True)
class Mixture:
    """A Gaussian mixture over H × d chunks (the policy's normalized coordinates)."""

    means: np.ndarray      # K × H × d
    weights: np.ndarray    # K, > 0, unnormalized
    stds: np.ndarray       # K, > 0

    def __post_init__(self):
        means = np.asarray(self.means, np.float32)
        weights = np.asarray(self.weights, np.float64).reshape(-1)
        stds = np.broadcast_to(np.asarray(self.stds, np.float64), weights.shape).copy()
        if means.ndim != 3 or means.shape[0] != weights.shape[0] or means.shape[0] == 0:
            raise ValueError(f"mixture: means must be K × H × d with K = len(weights) > 0, got {means.shape}")
        if not np.all(np.isfinite(means)):
            raise ValueError("mixture: means hold NaN/Inf")
        if not (np.all(np.isfinite(weights)) and np.all(weights > 0)):
            raise ValueError("mixture: weights must be finite and > 0")
        if not (np.all(np.isfinite(stds)) and np.all(stds > 0)):
            raise ValueError("mixture: stds must be finite and > 0")
        object.__setattr__(self, "means", means)
        object.__setattr__(self, "weights", weights / weights.sum())
        object.__setattr__(self, "stds", stds)

    def as_prefix(self, batch: int, device) -> tuple:
        """(means B×K×D, log-weights B×K, stds B×K) as float64 tensors: the 'KV cache'."""
        k = self.means.shape[0]
        mu = torch.as_tensor(self.means.reshape(k, -1), dtype=torch.float64, device=device)
        logw = torch.as_tensor(np.log(self.weights), dtype=torch.float64, device=device)
        s = torch.as_tensor(self.stds, dtype=torch.float64, device=device)
        return (mu.expand(batch, -1, -1), logw.expand(batch, -1), s.expand(batch, -1))


def mixture_velocity(x_t: torch.Tensor, t: torch.Tensor, prefix: tuple) -> torch.Tensor:
    """v(A_t, t) for a batch: x_t B × H × d (any float dtype), t B (or a scalar)."""
    mu, logw, s = prefix
    shape = x_t.shape
    x = x_t.reshape(shape[0], -1).to(torch.float64)
    tt = torch.as_tensor(t, dtype=torch.float64, device=x.device).reshape(-1).expand(shape[0])[:, None]  # B×1
    u = 1.0 - tt
    dim = x.shape[1]
    var = u * u * s * s + tt * tt                                       # B × K
    e = x[:, None, :] - u[:, :, None] * mu                              # B × K × D
    logits = logw - 0.5 * dim * torch.log(var) - (e * e).sum(-1) / (2.0 * var)
    r = torch.softmax(logits, dim=-1)                                   # B × K
    noise = (tt / var)[:, :, None] * e
    action = mu + (u * s * s / var)[:, :, None] * e
    v = (r[:, :, None] * (noise - action)).sum(1)
    return v.to(x_t.dtype).reshape(shape)


class MixtureFlowModel(torch.nn.Module):
    """The mock "PI0Pytorch": exact mixture velocity, openpi's Euler loop."""

    def __init__(self, action_horizon: int, action_dim: int, default_mixture: Optional[Mixture] = None):
        super().__init__()
        self.config = _ModelConfig(action_horizon=action_horizon, action_dim=action_dim)
        if default_mixture is not None and default_mixture.means.shape[1:] != (action_horizon, action_dim):
            raise ValueError("default mixture's chunk shape differs from the model's")
        self.default_mixture = default_mixture

    def mixture_of(self, observation: Any) -> Mixture:
        """The mixture an observation conditions on (see the module docstring)."""
        if isinstance(observation, Mapping):
            if "mock/mixture" in observation:
                return observation["mock/mixture"]
            if "mock/mixture_means" in observation:
                return Mixture(observation["mock/mixture_means"], observation["mock/mixture_weights"],
                               observation.get("mock/mixture_stds", 0.03))
        if self.default_mixture is None:
            raise ValueError("observation names no mixture and the model has no default")
        return self.default_mixture

    def sample_noise(self, shape, device):
        return torch.normal(mean=0.0, std=1.0, size=shape, dtype=torch.float32, device=device)

    @torch.no_grad()
    def sample_actions(self, device, observation, noise=None, num_steps=10) -> torch.Tensor:
        """openpi's PI0Pytorch.sample_actions, with the mixture as the prefix."""
        bsize = 1 if noise is None else noise.shape[0]
        if noise is None:
            actions_shape = (bsize, self.config.action_horizon, self.config.action_dim)
            noise = self.sample_noise(actions_shape, device)
        state = None
        prefix_pad_masks = torch.ones(bsize, 1, dtype=torch.bool, device=device)
        past_key_values = self.mixture_of(observation).as_prefix(bsize, device)

        dt = -1.0 / num_steps
        dt = torch.tensor(dt, dtype=torch.float32, device=device)

        x_t = noise
        time = torch.tensor(1.0, dtype=torch.float32, device=device)
        while time >= -dt / 2:
            expanded_time = time.expand(bsize)
            v_t = self.denoise_step(
                state,
                prefix_pad_masks,
                past_key_values,
                x_t,
                expanded_time,
            )

            # Euler step - use new tensor assignment instead of in-place operation
            x_t = x_t + dt * v_t
            time += dt
        return x_t

    def denoise_step(self, state, prefix_pad_masks, past_key_values, x_t, timestep):
        """One velocity evaluation v_t(x_t, timestep) (openpi's signature)."""
        del state, prefix_pad_masks
        return mixture_velocity(x_t, timestep, past_key_values)


@dataclasses.dataclass(frozen=True)
class _ModelConfig:
    action_horizon: int
    action_dim: int


class MockPolicy:
    """openpi's Policy around a MixtureFlowModel: infer(obs) -> {"actions": H × d_robot
    robot units, "policy_timing": {"infer_ms"}}. Normalization is a z-score over d_robot
    columns (mean/std; identity when None). Noise comes from `seed` (one stream per policy)
    unless the observation carries "mock/noise" (H × d)."""

    def __init__(self, model: MixtureFlowModel, *, robot_dim: Optional[int] = None, num_steps: int = 10,
                 norm_mean: Optional[Sequence[float]] = None, norm_std: Optional[Sequence[float]] = None,
                 seed: int = 0, device: str = "cpu", head_input_dim: int = 0):
        self._model = model
        self._num_steps = int(num_steps)
        self._device = torch.device(device)
        self.robot_dim = int(robot_dim or model.config.action_dim)
        self._mean = None if norm_mean is None else np.asarray(norm_mean, np.float32)[: self.robot_dim]
        self._std = None if norm_std is None else np.asarray(norm_std, np.float32)[: self.robot_dim]
        self._generator = torch.Generator(device=self._device)
        self._generator.manual_seed(seed)
        self._head_input_dim = head_input_dim

    @classmethod
    def demo(cls, horizon: int = 10, dim: int = 3, robot_dim: int = 3, seed: int = 0, modes: int = 3,
             device: str = "cpu") -> "MockPolicy":
        """A fixed demo policy (traceflow.serve's default): `modes` modes with means ~ N(0, 0.5²)
        on the robot columns (padded columns 0), weights ∝ 1, 2, 3..., std 0.05; identity
        normalization (robot units = the model's coordinates)."""
        rng = np.random.default_rng(seed)
        means = np.zeros((modes, horizon, dim), np.float32)
        means[:, :, :robot_dim] = 0.5 * rng.normal(size=(modes, horizon, robot_dim))
        mixture = Mixture(means, np.arange(1, modes + 1, dtype=np.float64), 0.05)
        return cls(MixtureFlowModel(horizon, dim, mixture), robot_dim=robot_dim, seed=seed, device=device)

    @property
    def metadata(self) -> dict:
        return {"policy": "traceflow.mock", "action_horizon": self._model.config.action_horizon,
                "action_dim": self._model.config.action_dim}

    def unnormalize(self, chunk: np.ndarray) -> np.ndarray:
        """Normalized H × d → robot units H × d_robot (openpi's z-score inverse)."""
        x = np.asarray(chunk, np.float32)[..., : self.robot_dim]
        if self._mean is None:
            return x.copy()
        return x * _denominator(self._std) + self._mean

    def head_input(self, obs: Mapping) -> Optional[np.ndarray]:
        """The observation's "observation/state" as the retrieval head's input (the mock's
        stand-in for a VLM state), or None."""
        state = obs.get("observation/state") if isinstance(obs, Mapping) else None
        return None if state is None else np.asarray(state, np.float32).reshape(-1)

    def infer(self, obs: Mapping, *, noise: Optional[np.ndarray] = None) -> dict:
        """openpi's Policy.infer(obs, *, noise=None): `noise` (H × d or 1 × H × d) is the
        flow's initial noise, as openpi hands it to sample_actions; else "mock/noise", else
        the policy's stream."""
        start = _time.monotonic()
        h, d = self._model.config.action_horizon, self._model.config.action_dim
        if noise is not None:
            noise = torch.as_tensor(np.asarray(noise, np.float32), device=self._device)
            noise = noise[None] if noise.dim() == 2 else noise
        elif isinstance(obs, Mapping) and "mock/noise" in obs:
            noise = torch.as_tensor(np.asarray(obs["mock/noise"], np.float32).reshape(1, h, d),
                                    device=self._device)
        else:
            noise = torch.randn((1, h, d), generator=self._generator, device=self._device, dtype=torch.float32)
        chunk = self._model.sample_actions(self._device, obs, noise=noise, num_steps=self._num_steps)
        normalized = chunk[0].cpu().numpy()
        return {"actions": self.unnormalize(normalized),
                "policy_timing": {"infer_ms": (_time.monotonic() - start) * 1000.0}}


def _denominator(std) -> np.ndarray:
    """openpi's z-score denominator std + 1e-6, rounded as the C++ Normalizer rounds it."""
    return (np.asarray(std, np.float32).astype(np.float64) + 1e-6).astype(np.float32)


# --- The packing task's base policy (sim/packing_mock/packing_policy.cc) ---------------

@dataclasses.dataclass(frozen=True)
class PackingConfig:
    """The packing task's policy-side constants (PackingTaskConfig / BasePolicyConfig)."""

    horizon: int = 10
    max_speed: float = 0.05
    component_std: float = 0.03
    heading_gain: float = 6.0
    moving_threshold: float = 0.3
    distance_scale: float = 0.0

    @property
    def norm_mean(self):
        return [0.0, 0.0, 0.5]

    @property
    def norm_std(self):
        return [self.max_speed, self.max_speed, 0.5]


def plan_carry(config: PackingConfig, start, goal, before: float, after: float) -> np.ndarray:
    """PlanCarry: the H × 3 straight carry from `start` to `goal` in robot units."""
    chunk = np.zeros((config.horizon, 3), np.float32)
    px, py = float(start[0]), float(start[1])
    arrived = False
    for i in range(config.horizon):
        dx, dy = float(goal[0]) - px, float(goal[1]) - py
        dist = math.hypot(dx, dy)
        scale = config.max_speed / dist if dist > config.max_speed else 1.0
        chunk[i, 0], chunk[i, 1] = dx * scale, dy * scale
        px, py = px + dx * scale, py + dy * scale
        arrived = arrived or scale == 1.0
        chunk[i, 2] = after if arrived else before
    return chunk


def packing_mixture(config: PackingConfig, obs: Mapping) -> Mixture:
    """BasePolicyAt: the base policy's mixture at a packing observation with keys "ee" (2),
    "held" (int, −1 none), "fruit" (3 × 2), "in_box" (3 bools), "box" (2), "last_move" (2)."""
    mean = np.asarray(config.norm_mean, np.float32)
    std = np.asarray(config.norm_std, np.float32)

    def normalized(plan):
        return (plan - mean) / _denominator(std)

    ee = np.asarray(obs["ee"], np.float64)
    if int(obs["held"]) >= 0:
        return Mixture(normalized(plan_carry(config, ee, obs["box"], 1.0, 0.0))[None], [1.0],
                       [config.component_std])
    last = np.asarray(obs["last_move"], np.float64)
    speed = math.hypot(last[0], last[1])
    moving = speed > config.moving_threshold * config.max_speed
    logw, plans = [], []
    for f in range(3):
        if obs["in_box"][f]:
            continue
        fruit = np.asarray(obs["fruit"][f], np.float64)
        lw = 0.0
        dist = math.hypot(fruit[0] - ee[0], fruit[1] - ee[1])
        if config.distance_scale > 0.0:
            lw -= dist / config.distance_scale
        if moving:
            cosine = ((fruit[0] - ee[0]) * last[0] + (fruit[1] - ee[1]) * last[1]) / (dist * speed) \
                if dist > 1e-9 else 1.0
            lw += config.heading_gain * cosine
        logw.append(lw)
        plans.append(normalized(plan_carry(config, ee, fruit, 0.0, 1.0)))
    if not plans:
        raise ValueError("packing_mixture: every fruit is in the box")
    logw = np.asarray(logw)
    return Mixture(np.stack(plans), np.exp(logw - logw.max()), [config.component_std] * len(plans))
