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

The fused formulation (issue 28; docs/python.md, "Guidance on the policy's tensors"). At
construction each outcome's windows are stacked into one tensor of their active blocks,
W+ (K+ × N) and W− (K− × N), N = H·d_robot, centred on the mean c of all windows, with
everything that does not depend on A_t precomputed: the logit offsets
b_i = log w_i − ‖W_i − c‖²/(2σ²) (log prior: log softmax(temperature·a) or log 1/K−) and the
per-outcome coefficients (−1/σ+², β−/σ−²) and caps. A step is then one batched expression,
the same on every device, with no Python loop over windows, steps or batch rows:

    a  = A_t[..., :d_robot] − c                                   B × N
    r  = softmax(b + (W·a)/σ², over the window axis)              B × K   (per outcome)
    u  = r W − a                                                  B × N   (per outcome: Σ r_i A_i − A_t)
    f  = coef · min(λ, cap'‖v‖/‖u‖)   (bounded; direct: coef · λ)   B × 2
    g  = Σ f u,  then  g · min(1, c_total‖v‖/‖g‖)  (bounded)      B × N

(the ‖a‖² of ‖W_i − a‖² is the same for every window and cancels in the softmax; the
per-outcome cap min(1, c‖v‖/‖λ coef u‖) times λ is min(λ, c‖v‖/(|coef|‖u‖)); a zero norm
never divides: norms are clamped at the dtype's smallest normal, which leaves a zero term
zero). Kernels per step (torch operations that compute; views and host reads not counted),
with both outcomes, counted with TorchDispatchMode (tests/test_guidance.py pins them; the
count does not grow with K): on the CPU 32 in bounded mode (33 when d_robot < d: the zero
padding), 21 in direct mode (22), of which 2 are the value checks (plus their 4 host reads);
on an accelerator, where those checks run on the device instead, 38 (bounded, Python-number
t) or 45 (bounded, device tensor t: λ and t's check on the device too), and no host read.
On a CPU each is a few µs of dispatch, so that count, not arithmetic, is most of the cost
(docs/python.md, "Benchmark"). `compile=True` wraps the expression in torch.compile where
torch has it (torch >= 2.0; TORCH_COMPILE says whether it does): optional,
never required (Debian's torch 1.13 has none, and then it runs eagerly; so that path is
untested here). A Python-number t is a constant to the compiler (a graph per distinct λ, at
most `steps`); a device tensor t compiles once.

Backends (issue 28, item 3): `backend="torch"` runs the expression above on any device;
`backend="native"` runs the same formulation, from the same constants in the same working
dtype, as one C++ call per step for the whole batch (traceflow._core._FusedStep,
python/src/fused_step.cc) on the CPU tensors' own memory: float32 or float64 A_t and v, any
strides (no copy), g returned as a new tensor of A_t's dtype; λ is the C++ Lambda; the same
checks with the same messages; no torch kernel and no host read at all; the GIL released
during the step. `backend="auto"` (the default) is native when the guidance lives on the CPU
(device None or "cpu"), torch elsewhere; so every CPU policy gets the native step and every
accelerator the torch expression, whose kernels stay on the device. A native TorchGuidance
takes only dense CPU tensors (InvalidArgumentError otherwise: build it on the policy's
device). Both give the same g within 1e-10 relative (the order of sums differs; tested on
the 400 comparison cases), and both keep the float64 default's precision.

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

A TorchGuidance is immutable after construction: the torch backend keeps no scratch, the
native step's scratch is thread-local; either way one instance may serve several threads.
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

__all__ = ["TorchGuidance", "TORCH_COMPILE", "BACKENDS"]

# TorchGuidance(backend=...): "native" runs each step in C++ on the tensors' CPU memory,
# "torch" the fused torch expression (any device), "auto" native on the CPU, torch elsewhere.
BACKENDS = ("auto", "native", "torch")

TimeLike = Union[float, torch.Tensor]

# Whether this torch has torch.compile (2.0 and later); TorchGuidance(compile=True) uses it then.
TORCH_COMPILE = callable(getattr(torch, "compile", None))


def _active(windows: np.ndarray, robot_dim: int) -> np.ndarray:
    """The active H × d_robot blocks of K × H × d windows, flattened (K × N, float64)."""
    return windows[:, :, :robot_dim].reshape(windows.shape[0], windows.shape[1] * robot_dim).astype(np.float64)


def _fused_step(a: torch.Tensor, v: Optional[torch.Tensor], lam: Union[float, torch.Tensor], sets: tuple,
                coef: torch.Tensor, cap_scale: torch.Tensor, bounded: bool, tiny: float) -> torch.Tensor:
    """The field's step on the centred active block a = A_t[..., :d_robot] − c (B × N, the
    working dtype): v is B × H × d_robot (v's active block, any float dtype; unused in direct
    mode), lam a number or a B × 1 tensor; sets: per outcome present (W: K × N centred
    windows, b: K logit offsets, 1/σ²). Returns g, B × N in the working dtype."""
    us = []
    for w, b, inv_var in sets:  # the outcomes present (at most two), each one batched expression
        r = torch.softmax(torch.add(b, (w * a[:, None, :]).sum(-1), alpha=inv_var), dim=-1)   # B × K
        us.append((r[:, :, None] * w).sum(1))                              # B × N: Σ r_i (A_i − c)
    u = torch.stack(us, 1) - a[:, None, :]                                  # B × Y × N: Σ r_i A_i − A_t
    if not bounded:
        return ((coef * lam)[..., None] * u).sum(1)
    v_norm = torch.linalg.vector_norm(v, dim=(-2, -1), dtype=a.dtype).unsqueeze(-1)             # B × 1
    limits = v_norm * cap_scale                                                                  # B × (Y + 1)
    ratio = limits[:, :-1] / torch.linalg.vector_norm(u, dim=-1).clamp_min(tiny)
    f = (ratio.clamp_max(lam) if not isinstance(lam, torch.Tensor) else torch.minimum(ratio, lam)) * coef
    g = (f[:, :, None] * u).sum(1)                                                               # B × N
    total = (limits[:, -1:] / torch.linalg.vector_norm(g, dim=-1, keepdim=True).clamp_min(tiny)).clamp_max(1.0)
    return g * total


class TorchGuidance:
    """The guidance field of one query on torch tensors.

    success_windows: K+ × H × d (numpy or tensor; normalized, padded to the model's d) with
    success_similarities (K+) or success_log_prior (K+); failure_windows: K- × H × d. Either
    may be empty or None. robot_dim: the guided columns (default d). device / dtype: where
    and in what precision the steps run (default: CPU; pass the policy's device). dtype None
    (the default) is float64 where the device has it (CPU, CUDA): the logits, their
    log-sum-exp and the score then carry no float32 rounding, and g is returned in A_t's
    dtype (docs/guidance.md, "Precision"); float32 elsewhere (e.g. MPS), or when asked.
    compile: run the torch backend's step through torch.compile where torch has it
    (TORCH_COMPILE; else eagerly, `compiled` says which). backend: "auto" (native on the CPU,
    torch elsewhere), "native" (CPU only) or "torch"; `backend` then says which runs.
    Call it as g = guidance(x_t, t, v).
    """

    def __init__(self, config: Optional[GuidanceConfig] = None, *,
                 success_windows=None, success_similarities=None, success_log_prior=None,
                 failure_windows=None, horizon: Optional[int] = None, dim: Optional[int] = None,
                 robot_dim: Optional[int] = None, device=None, dtype: Optional[torch.dtype] = None,
                 compile: bool = False, backend: str = "auto"):
        self.config = guidance_config_from(config if config is not None else GuidanceConfig())
        pos, neg = _as_windows(_to_numpy(success_windows)), _as_windows(_to_numpy(failure_windows))
        self.horizon, self.dim = _common_shape(pos, neg, horizon, dim)
        shape = self._hd = (self.horizon, self.dim)
        self.robot_dim = self.dim if robot_dim is None else int(robot_dim)
        if not 1 <= self.robot_dim <= self.dim:
            raise InvalidArgumentError(f"robot_dim must be in [1, d={self.dim}], got {self.robot_dim}")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        if backend not in BACKENDS:
            raise InvalidArgumentError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "native" and self.device.type != "cpu":
            raise InvalidArgumentError(f"backend 'native' runs on the CPU, not on device {self.device}")
        # auto: the native step wherever the windows live on the CPU, the fused torch
        # expression on any other device.
        self.backend = "native" if backend == "native" or (backend == "auto" and self.device.type == "cpu") \
            else "torch"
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
        self.k_pos, self.k_neg = pos.shape[0], neg.shape[0]
        cfg = self.config
        self._bounded = cfg.mode == "bounded"
        self._tiny = torch.finfo(dtype).tiny
        # Per outcome present: centred windows K × N, logit offsets b_i = log w_i − ‖W_i − c‖²/(2σ²),
        # 1/σ² (the alpha of W·a); its score coefficient (−1/σ+², β−/σ−²) and cap c/|coef|.
        # A failure set with β− = 0 contributes exactly zero and is left out.
        active_pos, active_neg = _active(pos, self.robot_dim), _active(neg, self.robot_dim)
        both = np.concatenate([active_pos, active_neg])
        # The centre is a float32 value (any centre is exact in the math): W_i − c is then exact
        # in float64 before the cast, and A_t − c consistent with it in a float32 working dtype.
        centre = (both.mean(axis=0) if both.shape[0] else np.zeros(self.horizon * self.robot_dim)).astype(
            np.float32).astype(np.float64)
        as_tensor = functools.partial(torch.as_tensor, dtype=dtype, device=self.device)
        sets, coef, caps = [], [], []
        outcomes = ((active_pos, log_prior, cfg.sigma_pos, -1.0, cfg.c_pos),
                    (active_neg, np.full(self.k_neg, -np.log(max(self.k_neg, 1))), cfg.sigma_neg, cfg.beta_neg,
                     cfg.c_neg))
        for windows, prior, sigma, weight, cap in outcomes:
            if windows.shape[0] == 0 or weight == 0.0:
                continue
            inv_var = 1.0 / float(np.float32(sigma)) ** 2
            centred = windows - centre
            offsets = prior - 0.5 * inv_var * np.einsum("kn,kn->k", centred, centred)
            sets.append((centred, offsets, inv_var))
            coef.append(weight * inv_var)
            caps.append(cap / abs(weight * inv_var))
        self._sets = tuple((as_tensor(w), as_tensor(b), inv_var) for w, b, inv_var in sets)
        self._centre = as_tensor(centre.reshape(self.horizon, self.robot_dim))
        self._coef = as_tensor(coef)
        self._cap_scale = as_tensor(caps + [cfg.c_total])
        # The native step: the same constants, in the same working dtype, packed once into
        # the C++ object (traceflow._core._FusedStep, python/src/fused_step.cc).
        self._native = None
        if self.backend == "native":
            from traceflow import _core
            self._native = _core._FusedStep(cfg, list(sets), np.asarray(coef, np.float64),
                                            np.asarray(caps + [cfg.c_total], np.float64), centre, self.horizon,
                                            self.dim, self.robot_dim, self._bounded, dtype == torch.float64)
        self.compiled = bool(compile) and TORCH_COMPILE and self.backend == "torch"
        self._step = torch.compile(_fused_step) if self.compiled else _fused_step

    @property
    def empty(self) -> bool:
        """True when there is no window at all (g is then always zero)."""
        return self.k_pos == 0 and self.k_neg == 0

    def lambda_of(self, t: TimeLike, batch: int) -> Union[float, torch.Tensor]:
        """λ(t): a float for a Python number, else a B-vector on the guidance's device."""
        return self._lambda(t, batch)[0]

    def _lambda(self, t: TimeLike, batch: int):
        """(λ, ramp): λ(t) as lambda_of; for a tensor t also the unclamped ramp, which is
        finite exactly where t is (the device path's check of t)."""
        cfg = self.config
        if not isinstance(t, torch.Tensor):
            return cfg.lam(float(t)), None
        t = t.to(device=self.device)
        if t.dim() >= 2:  # LeRobot's hard prefix: B × H times, prefix rows 0; the solver time is the largest
            t = t.reshape(t.shape[0], -1).amax(-1)
        # In float32, as the C++ Lambda computes it (t and t_cut floats): a float32 time of 0.3
        # is at t_cut = 0.3, not 1.2e-8 above it. The ramp is <= 0 exactly for t <= t_cut, so
        # clamping it at 0 gives λ = 0 there (and g exactly zero).
        cut = float(np.float32(cfg.t_cut))
        ramp = (t.reshape(-1).expand(batch).to(torch.float32) - cut) * (float(np.float32(cfg.lambda_max)) / (1.0 - cut))
        return ramp.clamp_min(0.0), ramp

    def __call__(self, x_t: torch.Tensor, t: TimeLike, v: torch.Tensor) -> torch.Tensor:
        """g(A_t, t, v) with A_t's shape (B × H × d or H × d), dtype and device. t: a number,
        a 0-d tensor or a B-vector (openpi passes the time expanded to the batch)."""
        if self._native is not None:  # no autograd to switch off: torch computes nothing
            return self._native_call(x_t, t, v)
        return self._torch_call(x_t, t, v)

    @torch.no_grad()
    def _torch_call(self, x_t: torch.Tensor, t: TimeLike, v: torch.Tensor) -> torch.Tensor:
        """__call__ on the torch backend: the fused expression."""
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
        on_cpu = x.device.type == "cpu" and vb.device.type == "cpu"
        if isinstance(t, torch.Tensor) and t.device.type == "cpu":
            if not torch.isfinite(t).all():
                raise InvalidArgumentError("solver time t must be finite")
            t = float(t.reshape(-1)[0]) if t.numel() == 1 else t
        elif not isinstance(t, torch.Tensor) and not math.isfinite(float(t)):
            raise InvalidArgumentError("solver time t must be finite")
        if on_cpu:  # checked at every step, λ = 0 or not, as the C++ field does: one min/max pass each
            for name, tensor in (("A_t", x), ("v", vb)):
                low, high = (float(m) for m in torch.aminmax(tensor))
                if not (-MAX_MAGNITUDE <= low and high <= MAX_MAGNITUDE):  # NaN fails both
                    if not torch.isfinite(tensor).all():
                        raise InvalidArgumentError(f"{name} holds a non-finite value")
                    raise InvalidArgumentError(f"{name} holds a value beyond the guidance range ±{MAX_MAGNITUDE:g}")
        lam, ramp = self._lambda(t, batch)
        if not self._sets or (not isinstance(lam, torch.Tensor) and lam == 0.0):
            out = torch.zeros_like(x)
            return out.squeeze(0) if unbatched else out
        # Centring, the cut to the active columns and the cast to the working dtype in one op.
        a = torch.sub(x[..., :dr], self._centre)
        if a.dtype != self.dtype:
            a = a.to(self.dtype)
        a = a.reshape(batch, h * dr)
        v_active = vb[..., :dr]
        lam_arg = lam[:, None] if isinstance(lam, torch.Tensor) else lam
        g = self._step(a, v_active, lam_arg, self._sets, self._coef, self._cap_scale, self._bounded, self._tiny)
        if not on_cpu:
            # The value checks without a host sync: a bad step poisons its whole g (NaN), which
            # the final chunk's finiteness check catches (TraceFlowPolicy). A non-finite value
            # has a NaN or Inf max (NaN <= 1e9 is false).
            top = torch.maximum(x[..., :dr].abs().amax((-2, -1)), v_active.abs().amax((-2, -1)))
            ok = top <= MAX_MAGNITUDE
            if ramp is not None:  # t finite: the ramp is (NaN and ±Inf are not < Inf)
                ok &= (ramp.abs() < math.inf).all()
            g = torch.where(ok[:, None], g, torch.full_like(g, float("nan")))
        g = g.reshape(batch, h, dr)
        if dr == d:
            out = g.to(x.dtype)
        else:
            out = torch.zeros_like(x)
            out[..., :dr] = g
        return out.squeeze(0) if unbatched else out

    def _native_call(self, x_t: torch.Tensor, t: TimeLike, v: torch.Tensor) -> torch.Tensor:
        """__call__ on the native backend: the same checks, in the same order and with the same
        messages, reading no tensor through torch (no kernel, no host read), then one call of
        the C++ step for the whole batch on A_t's and v's own memory (any strides)."""
        x_shape, v_shape = x_t.shape, v.shape
        xb = (1,) + x_shape if len(x_shape) == 2 else x_shape
        vb = (1,) + v_shape if len(v_shape) == 2 else v_shape
        if xb[1:] != self._hd or vb != xb:
            raise InvalidArgumentError(f"A_t and v must be B × {self.horizon} × {self.dim}, got {tuple(x_shape)} "
                                       f"and {tuple(v_shape)}")
        x_f64, v_f64 = x_t.dtype == torch.float64, v.dtype == torch.float64
        if not (x_f64 or x_t.dtype == torch.float32) or not (v_f64 or v.dtype == torch.float32):
            name, tensor = ("A_t", x_t) if not (x_f64 or x_t.dtype == torch.float32) else ("v", v)
            raise InvalidArgumentError(f"{name} must be float32 or float64, got {tensor.dtype}")
        if not (x_t.is_cpu and v.is_cpu) or x_t.layout != torch.strided or v.layout != torch.strided:
            raise InvalidArgumentError(f"the native backend takes dense CPU tensors, got A_t on {x_t.device} "
                                       f"({x_t.layout}) and v on {v.device} ({v.layout}); build TorchGuidance with "
                                       f"the policy's device")
        batch = xb[0]
        rows = None  # per-row float32 times, λ of each computed by the C++ Lambda
        if isinstance(t, torch.Tensor):
            times = t.detach().cpu().numpy()
            if not np.isfinite(times).all():
                raise InvalidArgumentError("solver time t must be finite")
            if times.size == 1:
                t = float(times.reshape(-1)[0])
            else:
                if times.ndim >= 2:  # LeRobot's hard prefix: each row's largest time (as _lambda)
                    times = times.reshape(times.shape[0], -1).max(-1)
                if times.size != batch:
                    raise InvalidArgumentError(f"t must be a number or one time per batch row ({batch}), "
                                               f"got {times.size}")
                rows = np.ascontiguousarray(times.reshape(-1), dtype=np.float32)
                t = 0.0
        elif not math.isfinite(float(t)):
            raise InvalidArgumentError("solver time t must be finite")
        xs, vs = x_t.stride(), v.stride()
        if len(xs) == 2:
            xs = (0,) + xs
        if len(vs) == 2:
            vs = (0,) + vs
        g = self._native.run(x_t.data_ptr(), x_f64, xs[0], xs[1], xs[2], v.data_ptr(), v_f64, vs[0], vs[1], vs[2],
                             batch, float(t), 0 if rows is None else rows.ctypes.data, len(x_shape) == 2)
        if type(g) is int:  # the step's value check failed: nothing was computed
            name = "A_t" if g <= 2 else "v"
            if g % 2:
                raise InvalidArgumentError(f"{name} holds a non-finite value")
            raise InvalidArgumentError(f"{name} holds a value beyond the guidance range ±{MAX_MAGNITUDE:g}")
        return torch.from_numpy(g)


def _to_numpy(x):
    if x is None or isinstance(x, np.ndarray):
        return x
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)
