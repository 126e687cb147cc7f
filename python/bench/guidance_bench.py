#!/usr/bin/env python3
"""Per-step guidance cost, side by side in one run: the C++ field (the traceflow.GuidanceField
binding of traceflow._core), traceflow.guidance (numpy), the torch guidance before issue 28
(BaselineTorchGuidance, a verbatim copy kept in this file only), traceflow.torch.TorchGuidance's
fused torch expression (backend="torch", what an accelerator runs) and its native CPU step
(backend="auto", the CPU default: the fused step in C++ on the tensors' memory), on the CPU;
on CUDA too when torch has one (else a line says so).

    PYTHONPATH=python:build/python /usr/bin/python3 python/bench/guidance_bench.py [--repeats N]

One "step" is g(A_t, t, v) at an active solver time (t = 0.9, bounded mode, caps as they
fall) for one chunk, with the windows prepared once (as per query): B = 1, H = 50, d = 32,
K+ = 16, K− = 8, at d_robot = 32 and 14 (pi0's shape; bench/guidance_bench.cc's large
workload). The paths are timed in interleaved blocks (each block runs every path once, so a
change in the shared machine's load hits all of them alike); the table gives the median and
the 10th/90th percentiles per call in microseconds over all blocks, the ratio of medians to
the C++ field, and the kernels (torch operations that compute, views and host reads not
counted) one step dispatches, counted with TorchDispatchMode, and each path's g against the C++
field's (max |g − g_C++| / max |g_C++|). CUDA figures include a
synchronize per step (the latency a policy loop sees) and take t as a device tensor.
"""

import argparse
import functools
import math
import statistics
import time
from typing import Optional, Union

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from traceflow.errors import InvalidArgumentError
from traceflow.guidance import MAX_MAGNITUDE, GuidanceConfig, NumpyGuidance, _as_windows, _common_shape, \
    _success_log_prior, guidance_config_from
from traceflow.torch import TORCH_COMPILE, TorchGuidance, _to_numpy

TimeLike = Union[float, torch.Tensor]


# ---- BASELINE: traceflow/torch.py's TorchGuidance before issue 28 (commit f90fde3), verbatim
# but for the names (BaselineTorchGuidance, _baseline_active, _baseline_cap). Not used by the
# package; here only so that every run measures the old and the fused version side by side.

def _baseline_active(windows: np.ndarray, robot_dim: int) -> np.ndarray:
    """The active H × d_robot blocks of K × H × d windows, flattened (K × N, float64)."""
    return windows[:, :, :robot_dim].reshape(windows.shape[0], windows.shape[1] * robot_dim).astype(np.float64)


def _baseline_cap(x: torch.Tensor, limit: torch.Tensor) -> torch.Tensor:
    """x · min(1, limit/‖x‖) per batch row; a zero norm never divides."""
    norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    scale = torch.where((norm > limit) & (norm > 0), limit / norm.clamp_min(torch.finfo(x.dtype).tiny),
                        torch.ones_like(norm))
    return x * scale


class BaselineTorchGuidance:
    """BASELINE, not the package's code: traceflow.torch.TorchGuidance as it was before issue 28
    (commit f90fde3), copied verbatim (renamed) so that one bench run times it beside the
    fused version. The guidance field of one query on torch tensors.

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
        self._windows = as_tensor(np.concatenate([_baseline_active(pos, self.robot_dim), _baseline_active(neg, self.robot_dim)]))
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
            terms = _baseline_cap(terms, (v_norm * self._caps)[..., None])
            g = _baseline_cap(terms.sum(1), cfg.c_total * v_norm)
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



# ---- end of BASELINE


class _KernelCount(TorchDispatchMode):
    """Counts the aten operations a call dispatches that compute something: views, in-place
    aliases' metadata and host reads (_local_scalar_dense) are left out."""

    def __init__(self):
        super().__init__()
        self.kernels, self.host_reads = 0, 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        view = any(r.alias_info is not None and not r.alias_info.is_write for r in func._schema.returns)
        if name == "_local_scalar_dense":
            self.host_reads += 1
        elif not view and not name.startswith("empty"):
            self.kernels += 1
        return func(*args, **(kwargs or {}))


def kernels_per_step(fn):
    """(kernels, host reads) of one call of fn."""
    fn()
    with _KernelCount() as count:
        fn()
    return count.kernels, count.host_reads


def _interleaved(paths, repeats, blocks):
    """Median, p10, p90 (µs) per path; every block runs each path repeats/blocks times."""
    per_block = max(1, repeats // blocks)
    samples = {name: [] for name, _, _ in paths}
    for name, fn, sync in paths:  # warm-up
        for _ in range(max(10, per_block // 10)):
            fn()
        if sync:
            sync()
    for _ in range(blocks):
        for name, fn, sync in paths:
            out = samples[name]
            for _ in range(per_block):
                start = time.perf_counter()
                fn()
                if sync:
                    sync()
                out.append((time.perf_counter() - start) * 1e6)
    result = {}
    for name, s in samples.items():
        s.sort()
        result[name] = (statistics.median(s), s[len(s) // 10], s[(9 * len(s)) // 10])
    return result


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3000, help="calls per path (default 3000)")
    ap.add_argument("--blocks", type=int, default=10, help="interleaved blocks (default 10)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: one core)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    h, d, k_pos, k_neg = 50, 32, 16, 8
    config = GuidanceConfig()
    rng = np.random.default_rng(0)
    print(f"guidance per step, B=1 H={h} d={d} K+={k_pos} K-={k_neg}, bounded, t=0.9; median [p10, p90] us "
          f"over {args.repeats} calls per path in {args.blocks} interleaved blocks; torch {torch.__version__}, "
          f"threads={args.threads}")
    print("CUDA: " + ("available, " + torch.cuda.get_device_name(0) if torch.cuda.is_available() else
                      "not available (torch.cuda.is_available() is False): no GPU figure in this run"))
    if not TORCH_COMPILE:
        print(f"torch.compile: not in torch {torch.__version__}, the compiled variant is not timed")
    try:
        import traceflow
        cpp_available = hasattr(traceflow, "GuidanceField")
    except ImportError:
        cpp_available = False
    for robot_dim in (32, 14):
        base = rng.normal(size=(h, d)).astype(np.float32)
        success = (base + 0.05 * rng.normal(size=(k_pos, h, d))).astype(np.float32)
        failure = (base + 0.05 * rng.normal(size=(k_neg, h, d))).astype(np.float32)
        sims = rng.uniform(0.5, 1.0, k_pos).astype(np.float32)
        a = (base + 0.05 * rng.normal(size=(h, d))).astype(np.float32)
        v = rng.normal(size=(h, d)).astype(np.float32)
        kw = dict(success_windows=success, success_similarities=sims, failure_windows=failure, robot_dim=robot_dim)
        ta, tv = torch.from_numpy(a)[None], torch.from_numpy(v)[None]
        paths, kernels = [], {}
        cpp_name = "C++ GuidanceField (binding, incl. call)"
        if cpp_available:
            cpp = traceflow.GuidanceField(config, traceflow.ChunkShape(h, d, robot_dim), success_windows=success,
                                          success_similarities=sims, failure_windows=failure)
            paths.append((cpp_name, functools.partial(cpp.guidance, a, 0.9, v), None))
        numpy_field = NumpyGuidance(config, **kw)
        paths.append(("numpy NumpyGuidance (float64 inside)", functools.partial(numpy_field.compute, a, 0.9, v), None))
        torch_paths = [("torch baseline (before issue 28), cpu", BaselineTorchGuidance(config, **kw)),
                       ("torch fused TorchGuidance, cpu", TorchGuidance(config, backend="torch", **kw)),
                       ("torch fused, dtype=float32, cpu", TorchGuidance(config, backend="torch", dtype=torch.float32,
                                                                         **kw)),
                       ("TorchGuidance native (auto), cpu", TorchGuidance(config, **kw)),
                       ("native, dtype=float32, cpu", TorchGuidance(config, dtype=torch.float32, **kw))]
        assert torch_paths[3][1].backend == "native"
        if TORCH_COMPILE:
            torch_paths.append(("torch fused, torch.compile, cpu", TorchGuidance(config, backend="torch",
                                                                                 compile=True, **kw)))
        for name, field in torch_paths:
            fn = functools.partial(field, ta, 0.9, tv)
            paths.append((name, fn, None))
            if not getattr(field, "compiled", False):  # a compiled graph is not counted op by op
                kernels[name] = kernels_per_step(fn)
        if torch.cuda.is_available():
            ca, cv, ct = ta.cuda(), tv.cuda(), torch.tensor([0.9], device="cuda")
            for name, cls in (("torch baseline (before issue 28), cuda", BaselineTorchGuidance),
                              ("torch fused TorchGuidance, cuda", TorchGuidance)):
                field = cls(config, device="cuda", **kw)
                fn = functools.partial(field, ca, ct, cv)
                paths.append((name, fn, torch.cuda.synchronize))
                kernels[name] = kernels_per_step(fn)
        results = _interleaved(paths, args.repeats, args.blocks)
        reference = results[cpp_name][0] if cpp_name in results else None
        # Every path's g against the C++ field's (or numpy's): max |g − g_ref| / max |g_ref|.
        outputs = {name: np.asarray(torch.as_tensor(fn()).cpu()).reshape(h, d) for name, fn, _ in paths}
        g_ref = outputs.get(cpp_name, outputs["numpy NumpyGuidance (float64 inside)"])
        print(f"\nd_robot = {robot_dim}")
        print(f"  {'path':42s} {'median':>9s}  {'[p10, p90]':18s} {'vs C++':>7s}  kernels (host reads)  rel. diff")
        for name, _, _ in paths:
            med, p10, p90 = results[name]
            ratio = f"{med / reference:6.1f}x" if reference else "     -"
            k = kernels.get(name)
            diff = float(np.abs(outputs[name] - g_ref).max() / np.abs(g_ref).max())
            print(f"  {name:42s} {med:9.1f}  [{p10:.1f}, {p90:.1f}]".ljust(75) + f" {ratio}  " +
                  (f"{k[0]} ({k[1]})" if k else "-").ljust(20) + f" {diff:.1e}")
        native_name, fused_name = "TorchGuidance native (auto), cpu", "torch fused TorchGuidance, cpu"
        if reference:
            print(f"  TorchGuidance on the CPU: native {results[native_name][0] / reference:.1f}x the C++ field "
                  f"(issue 28: within 3x), the torch expression {results[fused_name][0] / reference:.1f}x; native "
                  f"{results[fused_name][0] / results[native_name][0]:.1f}x faster than the torch expression")
        if not cpp_available:
            print("  C++ GuidanceField: unavailable (build the traceflow_python target)")


if __name__ == "__main__":
    main()
