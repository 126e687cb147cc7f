"""TraceFlow guidance in numpy: SPEC §2's g(A_t, t, v), as guidance/guidance_field.cc computes it.

    g+ = -λ(t) s^+,   g- = λ(t) β- s^-,
    bounded: g+ capped at c_pos‖v‖, g- at c_neg‖v‖, then g = g+ + g- capped at c_total‖v‖;
    direct:  g = g+ + g-.

`GuidanceConfig` (traceflow.config, re-exported here) is the one Python definition of the
guidance parameters and their defaults (the paper's reference bounded configuration); its
field names are the C++ struct's (guidance/guidance_config.h). `NumpyGuidance` is the field of one query: built
once from the retrieved windows (already in the policy's normalized coordinates, padded
to the model's d), evaluated at every Euler step. The torch version is `traceflow.torch`.

Numerics follow the C++ field: windows are centred on their mean once per query, squared
distances are ‖A'‖² − 2A'·C_i + ‖C_i‖² (clamped at 0), responsibilities by log-sum-exp.
numpy works in float64 internally and returns float32. λ(t) is the C++ Lambda (cfg.lam).

A field is immutable after construction; `compute` allocates its outputs, so one field
may serve several threads. NaN/Inf in windows, similarities, A_t, v or t, or a window, A_t or
v beyond ±1e9 (the C++ field's range), raises traceflow.errors.InvalidArgumentError (a
TraceFlowError "INVALID_ARGUMENT" and a ValueError), and no guidance is returned.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Optional

import numpy as np

from traceflow.config import GuidanceConfig  # the one definition of the parameters and defaults
from traceflow.errors import InvalidArgumentError

# Inputs beyond ±MAX_MAGNITUDE are refused, as the C++ field refuses them
# (kMaxGuidanceMagnitude, guidance/guidance_field.h): within it no float32 quantity of the
# field overflows.
MAX_MAGNITUDE = 1e9

__all__ = ["GuidanceConfig", "NumpyGuidance", "log_softmax_prior", "guidance_config_from", "config_dict"]


def config_dict(config: GuidanceConfig) -> dict:
    """The fields as a plain dict (SPEC §11's metadata "guidance" map, config files)."""
    return dataclasses.asdict(config)


def guidance_config_from(obj: Any) -> GuidanceConfig:
    """A GuidanceConfig from a GuidanceConfig, a mapping of its fields, or any object with
    the same attribute names (e.g. the C++ binding's config); unknown mapping keys raise."""
    if isinstance(obj, GuidanceConfig):
        obj.validate()
        return obj
    names = [f.name for f in dataclasses.fields(GuidanceConfig)]
    if isinstance(obj, Mapping):
        unknown = sorted(set(obj) - set(names))
        if unknown:
            raise InvalidArgumentError(f"guidance config: unknown keys {unknown}")
        config = GuidanceConfig(**dict(obj))
        config.validate()
        return config
    values = {}
    for name in names:
        if hasattr(obj, name):
            value = getattr(obj, name)
            if name == "mode" and not isinstance(value, str):
                # An enum (e.g. GuidanceMode.kBounded): its name says which.
                value = "direct" if "direct" in str(value).lower() else "bounded"
            values[name] = value
    config = GuidanceConfig(**values)
    config.validate()
    return config


def log_softmax_prior(similarities: np.ndarray, temperature: float) -> np.ndarray:
    """log softmax_i(temperature · a_i), the success prior (float64)."""
    logits = float(temperature) * np.asarray(similarities, dtype=np.float64)
    if logits.size == 0:
        return logits
    top = logits.max()
    return logits - (top + np.log(np.exp(logits - top).sum()))


def _check_finite(name: str, x: np.ndarray) -> None:
    if not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))[0]
        raise InvalidArgumentError(f"{name} holds a non-finite value at index {tuple(int(i) for i in bad)}")


def _check_range(name: str, x: np.ndarray) -> None:
    if x.size and np.abs(x).max() > MAX_MAGNITUDE:
        raise InvalidArgumentError(f"{name} holds a value beyond the guidance range ±{MAX_MAGNITUDE:g}")


class _Density:
    """One outcome's kernel density over the active block (kernel_density.cc)."""

    def __init__(self, windows: np.ndarray, log_prior: np.ndarray, sigma: float, robot_dim: int):
        active = windows[:, :, :robot_dim].reshape(windows.shape[0], windows.shape[1] * robot_dim).astype(np.float64)
        self.count = active.shape[0]
        self.log_prior = log_prior.astype(np.float64)
        self.sigma = float(sigma)
        self.mean = active.mean(axis=0) if self.count else np.zeros(active.shape[1])
        self.centred = active - self.mean                      # C_i = A_i − μ
        self.sq_norm = np.einsum("kn,kn->k", self.centred, self.centred)

    def responsibilities(self, a_active: np.ndarray) -> np.ndarray:
        a_c = a_active - self.mean
        sq = np.maximum(0.0, a_c @ a_c - 2.0 * (self.centred @ a_c) + self.sq_norm)
        logits = self.log_prior - sq / (2.0 * self.sigma * self.sigma)
        r = np.exp(logits - logits.max())
        return r / r.sum()

    def score(self, a_active: np.ndarray) -> np.ndarray:
        """s^y over the active block (flat); zeros when empty."""
        if self.count == 0:
            return np.zeros_like(a_active)
        r = self.responsibilities(a_active)
        # Σ r_i A_i − A = Σ r_i C_i − A' since Σ r_i = 1.
        return (r @ self.centred - (a_active - self.mean)) / (self.sigma * self.sigma)


def _cap(x: np.ndarray, limit: float) -> tuple[np.ndarray, float, bool]:
    norm = float(np.sqrt(np.sum(x * x)))
    if norm <= limit or norm == 0.0:
        return x, norm, False
    return x * (limit / norm), limit, True


class NumpyGuidance:
    """The guidance field of one query, in numpy.

    success_windows: K+ × H × d (normalized, padded), with success_similarities (K+) or
    success_log_prior (K+, log w_i, need not be normalized); failure_windows: K- × H × d
    (uniform prior). Either set may be empty (K = 0 or None). robot_dim: the guided
    columns (default d).
    """

    def __init__(self, config: Optional[GuidanceConfig] = None, *,
                 success_windows: Optional[np.ndarray] = None,
                 success_similarities: Optional[np.ndarray] = None,
                 success_log_prior: Optional[np.ndarray] = None,
                 failure_windows: Optional[np.ndarray] = None,
                 horizon: Optional[int] = None, dim: Optional[int] = None,
                 robot_dim: Optional[int] = None):
        self.config = guidance_config_from(config if config is not None else GuidanceConfig())
        pos, neg = _as_windows(success_windows), _as_windows(failure_windows)
        shape = _common_shape(pos, neg, horizon, dim)
        self.horizon, self.dim = shape
        self.robot_dim = self.dim if robot_dim is None else int(robot_dim)
        if not 1 <= self.robot_dim <= self.dim:
            raise InvalidArgumentError(f"robot_dim must be in [1, d={self.dim}], got {self.robot_dim}")
        pos = pos if pos is not None else np.zeros((0,) + shape, np.float32)
        neg = neg if neg is not None else np.zeros((0,) + shape, np.float32)
        _check_finite("success windows", pos)
        _check_finite("failure windows", neg)
        _check_range("success windows", pos)
        _check_range("failure windows", neg)
        log_prior = _success_log_prior(pos.shape[0], success_similarities, success_log_prior,
                                       self.config.temperature)
        self.success = _Density(pos, log_prior, self.config.sigma_pos, self.robot_dim)
        self.failure = _Density(neg, np.full(neg.shape[0], -np.log(max(neg.shape[0], 1))),
                                self.config.sigma_neg, self.robot_dim)
        self.last_record: dict = {}

    def compute(self, a_t: np.ndarray, t: float, v: np.ndarray) -> np.ndarray:
        """g(A_t, t, v) as float32 H × d (padded columns 0); `last_record` gets the step's
        norms and cap flags (the C++ StepRecord's fields)."""
        h, d, dr = self.horizon, self.dim, self.robot_dim
        a_t = np.asarray(a_t)
        v = np.asarray(v)
        if a_t.shape != (h, d) or v.shape != (h, d):
            raise InvalidArgumentError(f"A_t and v must be {h}×{d}, got {a_t.shape} and {v.shape}")
        if not math.isfinite(t):
            raise InvalidArgumentError("solver time t must be finite")
        _check_finite("A_t", a_t)
        _check_finite("v_base", v)
        _check_range("A_t", a_t)
        _check_range("v_base", v)
        cfg = self.config
        lam = cfg.lam(t)
        v_norm = float(np.sqrt(np.sum(v[:, :dr].astype(np.float64) ** 2)))
        rec = dict(t=float(t), **{"lambda": lam}, v_norm=v_norm, g_pos_norm=0.0, g_neg_norm=0.0,
                   g_norm=0.0, g_pos_raw_norm=0.0, g_neg_raw_norm=0.0, cap_pos=False,
                   cap_neg=False, cap_total=False)
        g = np.zeros((h, d), np.float32)
        if lam == 0.0 or (self.success.count == 0 and self.failure.count == 0):
            self.last_record = rec
            return g
        a = a_t[:, :dr].astype(np.float64).reshape(-1)
        g_pos = -lam * self.success.score(a)
        g_neg = lam * cfg.beta_neg * self.failure.score(a)
        rec["g_pos_raw_norm"] = float(np.sqrt(np.sum(g_pos * g_pos)))
        rec["g_neg_raw_norm"] = float(np.sqrt(np.sum(g_neg * g_neg)))
        unbounded = cfg.mode != "bounded"
        g_pos, rec["g_pos_norm"], rec["cap_pos"] = _cap(g_pos, math.inf if unbounded else cfg.c_pos * v_norm)
        g_neg, rec["g_neg_norm"], rec["cap_neg"] = _cap(g_neg, math.inf if unbounded else cfg.c_neg * v_norm)
        total, rec["g_norm"], rec["cap_total"] = _cap(g_pos + g_neg,
                                                      math.inf if unbounded else cfg.c_total * v_norm)
        g[:, :dr] = total.reshape(h, dr)
        self.last_record = rec
        return g


def _as_windows(w: Optional[np.ndarray]) -> Optional[np.ndarray]:
    if w is None:
        return None
    w = np.asarray(w)
    if w.ndim != 3:
        raise InvalidArgumentError(f"windows must be K × H × d, got shape {w.shape}")
    return w


def _common_shape(pos, neg, horizon, dim) -> tuple[int, int]:
    shapes = {tuple(w.shape[1:]) for w in (pos, neg) if w is not None and w.shape[0] > 0}
    if horizon is not None and dim is not None:
        shapes.add((int(horizon), int(dim)))
    if not shapes:
        shapes = {tuple(w.shape[1:]) for w in (pos, neg) if w is not None}
    if len(shapes) != 1:
        raise InvalidArgumentError(f"windows disagree on H × d (or none is given): {sorted(shapes)}")
    return shapes.pop()


def _success_log_prior(count: int, similarities, log_prior, temperature: float) -> np.ndarray:
    if similarities is not None and log_prior is not None:
        raise InvalidArgumentError("give success_similarities or success_log_prior, not both")
    if count == 0:
        return np.zeros(0)
    if similarities is None and log_prior is None:
        raise InvalidArgumentError(f"{count} success windows need success_similarities or success_log_prior")
    values = np.asarray(similarities if similarities is not None else log_prior, dtype=np.float64)
    if values.shape != (count,):
        raise InvalidArgumentError(f"want {count} success similarities / log-weights, got shape {values.shape}")
    _check_finite("success similarities" if similarities is not None else "success log prior", values)
    return log_softmax_prior(values, temperature) if similarities is not None else values
