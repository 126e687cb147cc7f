"""TraceFlow guidance on torch tensors: SPEC §2's g(A_t, t, v), batched, on the tensors' device.

The same field as traceflow.guidance.NumpyGuidance and the C++ GuidanceField (log-sum-exp
responsibilities, success prior softmax(temperature·a), uniform failure prior, caps in
bounded mode, none in direct mode), written for a policy's own Euler loop:

- batched over a leading batch dimension: A_t and v are B × H × d (or H × d);
- windows are copied to the policy's device once per query (at construction); a step then
  runs on that device with no host round trip: λ(t) is a tensor when t is one;
- under torch.no_grad: guidance is not part of any autograd graph;
- exactly zero for t <= t_cut (and with no windows): when t is a Python number or a CPU
  tensor no kernel math runs at all; for a device tensor t the math runs and λ = 0 makes
  every term exactly zero (no host sync to decide);
- only the first robot_dim columns are guided; padded columns are exactly zero.

This module imports torch; the rest of the package (the bank client, numpy guidance) does
not, so client-only users never need it.

Checks (the C++ GuidanceField's and NumpyGuidance's, docs/python.md): every error is
traceflow.errors.InvalidArgumentError (a TraceFlowError with code "INVALID_ARGUMENT", also a
ValueError). At construction: windows finite and within ±1e9. Per step, always (no data is
read): A_t and v float32 or float64 (integer and half tensors are refused, never truncated),
their shapes, a Python-number t finite. Per step on CPU tensors, whatever t is (also at
t <= t_cut): t, A_t and v finite and A_t, v within ±1e9. On an accelerator those value
checks would cost a host sync per step, so there they run on the device instead: a step
whose t, A_t or v is non-finite or out of range returns g = NaN everywhere (no sync), which
TraceFlowPolicy (traceflow.integrations) rejects in the final chunk before any robot sees it.

A TorchGuidance is immutable after construction and keeps no scratch: one instance may
serve several threads.
"""

from __future__ import annotations

import functools
import math
from typing import Optional, Union

import numpy as np
import torch

from traceflow.errors import InvalidArgumentError
from traceflow.guidance import MAX_MAGNITUDE, GuidanceConfig, _as_windows, _common_shape, _success_log_prior, \
    guidance_config_from

__all__ = ["TorchGuidance"]

TimeLike = Union[float, torch.Tensor]


def _active(windows: np.ndarray, robot_dim: int) -> np.ndarray:
    """The active H × d_robot blocks of K × H × d windows, flattened (K × N, float64)."""
    return windows[:, :, :robot_dim].reshape(windows.shape[0], windows.shape[1] * robot_dim).astype(np.float64)


def _cap(x: torch.Tensor, limit: torch.Tensor) -> torch.Tensor:
    """x · min(1, limit/‖x‖) per batch row; a zero norm never divides."""
    norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    scale = torch.where((norm > limit) & (norm > 0), limit / norm.clamp_min(torch.finfo(x.dtype).tiny),
                        torch.ones_like(norm))
    return x * scale


class TorchGuidance:
    """The guidance field of one query on torch tensors.

    success_windows: K+ × H × d (numpy or tensor; normalized, padded to the model's d) with
    success_similarities (K+) or success_log_prior (K+); failure_windows: K- × H × d. Either
    may be empty or None. robot_dim: the guided columns (default d). device / dtype: where
    and in what precision the steps run (default: CPU; pass the policy's device). dtype None
    (the default) is float64 where the device has it (CPU, CUDA): the logits, their
    log-sum-exp and the score then carry no float32 rounding, and g is returned in A_t's
    dtype (docs/guidance.md, "Precision"); float32 elsewhere (e.g. MPS), or when asked.
    Call it as g = guidance(x_t, t, v).
    """

    def __init__(self, config: Optional[GuidanceConfig] = None, *,
                 success_windows=None, success_similarities=None, success_log_prior=None,
                 failure_windows=None, horizon: Optional[int] = None, dim: Optional[int] = None,
                 robot_dim: Optional[int] = None, device=None, dtype: Optional[torch.dtype] = None):
        self.config = guidance_config_from(config if config is not None else GuidanceConfig())
        pos, neg = _as_windows(_to_numpy(success_windows)), _as_windows(_to_numpy(failure_windows))
        self.horizon, self.dim = _common_shape(pos, neg, horizon, dim)
        shape = (self.horizon, self.dim)
        self.robot_dim = self.dim if robot_dim is None else int(robot_dim)
        if not 1 <= self.robot_dim <= self.dim:
            raise InvalidArgumentError(f"robot_dim must be in [1, d={self.dim}], got {self.robot_dim}")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        if dtype is None:
            dtype = torch.float64 if self.device.type in ("cpu", "cuda", "meta") else torch.float32
        if dtype not in (torch.float32, torch.float64):
            raise InvalidArgumentError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        pos = pos if pos is not None else np.zeros((0,) + shape, np.float32)
        neg = neg if neg is not None else np.zeros((0,) + shape, np.float32)
        for name, w in (("success windows", pos), ("failure windows", neg)):
            if not np.all(np.isfinite(w)):
                raise InvalidArgumentError(f"{name} hold a non-finite value")
            if w.size and np.abs(w).max() > MAX_MAGNITUDE:
                raise InvalidArgumentError(f"{name} hold a value beyond the guidance range ±{MAX_MAGNITUDE:g}")
        log_prior = _success_log_prior(pos.shape[0], _to_numpy(success_similarities),
                                       _to_numpy(success_log_prior), self.config.temperature)
        self.dtype = dtype
        # Both outcomes' windows in one K × N block (K = K+ + K−), so that a step is a handful
        # of batched operations (on an accelerator: a handful of kernel launches). Squared
        # distances and scores come from the differences A_i − A_t themselves, which lose
        # nothing to cancellation (the C++ density centres on the windows' mean instead).
        self.k_pos, self.k_neg = pos.shape[0], neg.shape[0]
        inv_pos = 1.0 / float(np.float32(self.config.sigma_pos)) ** 2
        inv_neg = 1.0 / float(np.float32(self.config.sigma_neg)) ** 2
        self._inv_var = (inv_pos, inv_neg)
        as_tensor = functools.partial(torch.as_tensor, dtype=dtype, device=self.device)
        self._windows = as_tensor(np.concatenate([_active(pos, self.robot_dim), _active(neg, self.robot_dim)]))
        self._log_prior = as_tensor(np.concatenate([log_prior, np.full(self.k_neg, -np.log(max(self.k_neg, 1)))]))
        self._half_inv_var = as_tensor(np.concatenate([np.full(self.k_pos, 0.5 * inv_pos),
                                                       np.full(self.k_neg, 0.5 * inv_neg)]))
        self._caps = as_tensor([self.config.c_pos, self.config.c_neg])

    @property
    def empty(self) -> bool:
        """True when there is no window at all (g is then always zero)."""
        return self.k_pos == 0 and self.k_neg == 0

    def lambda_of(self, t: TimeLike, batch: int) -> Union[float, torch.Tensor]:
        """λ(t): a float for a Python number, else a B-vector on the guidance's device."""
        cfg = self.config
        if not isinstance(t, torch.Tensor):
            return cfg.lam(float(t))
        t = t.to(device=self.device, dtype=self.dtype)
        if t.dim() >= 2:  # LeRobot's hard prefix: B × H times, prefix rows 0; the solver time is the largest
            t = t.reshape(t.shape[0], -1).amax(-1)
        t = t.reshape(-1).expand(batch)
        ramp = cfg.lambda_max * (t - cfg.t_cut) / (1.0 - cfg.t_cut)
        return torch.where(t > cfg.t_cut, ramp, torch.zeros_like(ramp))

    @torch.no_grad()
    def __call__(self, x_t: torch.Tensor, t: TimeLike, v: torch.Tensor) -> torch.Tensor:
        """g(A_t, t, v) with A_t's shape (B × H × d or H × d), dtype and device. t: a number,
        a 0-d tensor or a B-vector (openpi passes the time expanded to the batch)."""
        h, d, dr = self.horizon, self.dim, self.robot_dim
        unbatched = x_t.dim() == 2
        x = x_t.unsqueeze(0) if unbatched else x_t
        vb = v.unsqueeze(0) if v.dim() == 2 else v
        if x.shape[1:] != (h, d) or vb.shape != x.shape:
            raise InvalidArgumentError(f"A_t and v must be B × {h} × {d}, got {tuple(x_t.shape)} and {tuple(v.shape)}")
        for name, tensor in (("A_t", x), ("v", vb)):
            if tensor.dtype not in (torch.float32, torch.float64):
                raise InvalidArgumentError(f"{name} must be float32 or float64, got {tensor.dtype}")
        batch = x.shape[0]
        out = torch.zeros_like(x)
        on_cpu = x.device.type == "cpu" and vb.device.type == "cpu"
        if isinstance(t, torch.Tensor) and t.device.type == "cpu":
            if not torch.isfinite(t).all():
                raise InvalidArgumentError("solver time t must be finite")
            t = float(t.reshape(-1)[0]) if t.numel() == 1 else t
        elif not isinstance(t, torch.Tensor) and not math.isfinite(float(t)):
            raise InvalidArgumentError("solver time t must be finite")
        if on_cpu:  # checked at every step, λ = 0 or not, as the C++ field does
            for name, tensor in (("A_t", x), ("v", vb)):
                if not torch.isfinite(tensor).all():
                    raise InvalidArgumentError(f"{name} holds a non-finite value")
                if tensor.abs().max() > MAX_MAGNITUDE:
                    raise InvalidArgumentError(f"{name} holds a value beyond the guidance range ±{MAX_MAGNITUDE:g}")
        lam = self.lambda_of(t, batch)
        if self.empty or (not isinstance(lam, torch.Tensor) and lam == 0.0):
            return out.squeeze(0) if unbatched else out
        cfg = self.config
        kp = self.k_pos
        a = x[..., :dr].to(self.dtype).reshape(batch, h * dr)
        va = vb[..., :dr].to(self.dtype).reshape(batch, h * dr)
        lam_col = lam.reshape(batch, 1) if isinstance(lam, torch.Tensor) else lam
        diff = self._windows - a[:, None, :]                                   # B × K × N: A_i − A_t
        logits = self._log_prior - (diff * diff).sum(-1) * self._half_inv_var  # B × K
        # Row 0: g+ = −λ s+ = −λ/σ+² Σ r_i (A_i − A_t); row 1: g− = λβ− s− (responsibilities
        # by softmax = log-sum-exp, per outcome).
        weights = torch.zeros((batch, 2, logits.shape[1]), dtype=self.dtype, device=self.device)
        if kp:
            weights[:, 0, :kp] = torch.softmax(logits[:, :kp], dim=-1) * (-lam_col * self._inv_var[0])
        if self.k_neg:
            weights[:, 1, kp:] = torch.softmax(logits[:, kp:], dim=-1) * (lam_col * cfg.beta_neg * self._inv_var[1])
        terms = torch.bmm(weights, diff)                                       # B × 2 × N
        if cfg.mode == "bounded":
            v_norm = torch.linalg.vector_norm(va, dim=-1, keepdim=True)
            terms = _cap(terms, (v_norm * self._caps)[..., None])
            g = _cap(terms.sum(1), cfg.c_total * v_norm)
        else:
            g = terms.sum(1)
        if not on_cpu or isinstance(t, torch.Tensor):
            # The value checks without a host sync: a bad step poisons its whole g (NaN), which
            # the final chunk's finiteness check catches (TraceFlowPolicy).
            ok = torch.isfinite(a).all(-1) & torch.isfinite(va).all(-1)
            ok &= (a.abs().amax(-1) <= MAX_MAGNITUDE) & (va.abs().amax(-1) <= MAX_MAGNITUDE)
            if isinstance(t, torch.Tensor):
                ok &= torch.isfinite(t.to(device=self.device).reshape(-1)).all()
            g = torch.where(ok[:, None], g, torch.full_like(g, float("nan")))
        out[..., :dr] = g.reshape(batch, h, dr).to(out.dtype)
        return out.squeeze(0) if unbatched else out


def _to_numpy(x):
    if x is None or isinstance(x, np.ndarray):
        return x
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)
