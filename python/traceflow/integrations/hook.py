"""GuidanceHook: where a framework's velocity wrapper finds the guidance of the current query.

A wrapped velocity function (openpi's denoise_step, LeRobot's denoise_fn) returns
v_t + g(x_t, t, v_t) while a hook holds a guidance, and v_t unchanged otherwise. The hook
also keeps what the last guided loop needs afterwards: the final chunk of the Euler loop,
reconstructed from its last step (x_0 = x_last − t_last (v + g)_last, exact for openpi's
uniform loop; with LeRobot's B × H times each chunk row uses its own time, so hard-prefix rows,
whose time is 0, come back as the prefix itself), or the loop's own result where the
integration handed it back (`guide_euler_integrate`), so that the sidecar can record it.

Under torch.compile (torch >= 2.0) the guidance step runs outside the compiled graph
(`torch.compiler.disable`): dynamo compiles the wrapped velocity function (openpi's
denoise_step) up to the guidance call, then calls the step eagerly, so the guidance object
of a query never becomes part of a graph's guards (no recompilation per query) and the
hook's bookkeeping runs as plain Python. With torch 1.x (no torch.compile) it is a plain call.

Thread safety: `installed(...)` holds the hook's lock for the whole call, so concurrent
callers of one model take turns (a policy model serves one inference at a time anyway).
"""

from __future__ import annotations

import contextlib
import threading
from typing import Callable, Optional

import torch

__all__ = ["GuidanceHook", "guided_velocity", "outside_compile"]


def outside_compile(fn: Callable) -> Callable:
    """`fn` as a function torch.compile never traces (torch.compiler.disable, or
    torch._dynamo.disable on torch 2.0); `fn` itself where torch has no compiler (1.x)."""
    compiler = getattr(torch, "compiler", None)
    disable = getattr(compiler, "disable", None)
    if disable is None:
        dynamo = getattr(torch, "_dynamo", None)
        disable = getattr(dynamo, "disable", None)
    return fn if disable is None else disable(fn)


class GuidanceHook:
    """The guidance in force for the current inference call (None: the base policy)."""

    def __init__(self) -> None:
        self.guidance: Optional[Callable] = None
        # Called once, at the first step, when set: returns the call's guidance (or None).
        # TraceFlowPolicy retrieves there with the VLM state the policy's own prefix pass
        # has just computed (traceflow.integrations.vlm_state).
        self.pending: Optional[Callable[[], Optional[Callable]]] = None
        self.lock = threading.RLock()
        self.steps = 0                         # velocity calls since installed()
        self.last_x: Optional[torch.Tensor] = None
        self.last_t: Optional[torch.Tensor] = None
        self.last_velocity: Optional[torch.Tensor] = None
        self.last_result: Optional[torch.Tensor] = None  # the loop's own x_0, where the integration gives it
        self.compiled_sample_actions = False  # guide_openpi_model: the model's sample_actions was torch.compile'd
        self.compile_mode: Optional[str] = None
        # The step every wrapper calls: outside any compiled graph (module docstring).
        self.apply = outside_compile(self._apply)

    @contextlib.contextmanager
    def installed(self, guidance: Optional[Callable], pending: Optional[Callable[[], Optional[Callable]]] = None):
        """Holds `guidance` (a TorchGuidance, or None for an unguided call) for one call.
        `pending` instead: a function called once, at the loop's first step, before any
        guidance is added, that returns the call's guidance (or None); an exception it
        raises leaves the loop."""
        if guidance is not None and pending is not None:
            raise ValueError("GuidanceHook.installed: pass a guidance or a pending function, not both")
        with self.lock:
            self.guidance = guidance
            self.pending = pending
            self.steps = 0
            self.last_x = self.last_t = self.last_velocity = self.last_result = None
            try:
                yield self
            finally:
                self.guidance = None
                self.pending = None

    def _apply(self, x_t: torch.Tensor, timestep, v_t: torch.Tensor) -> torch.Tensor:
        """v_t + g(x_t, t, v_t) (v_t itself with no guidance), and notes the step.
        Called as `hook.apply(...)` (this step, kept out of torch.compile)."""
        if self.pending is not None:
            pending, self.pending = self.pending, None
            self.guidance = pending()
        guidance = self.guidance
        out = v_t if guidance is None else v_t + guidance(x_t, timestep, v_t)
        self.steps += 1
        # openpi's loop advances `time` in place after the call, and expanded_time is a view
        # of it: keep a copy of this step's time.
        self.last_t = timestep.clone() if isinstance(timestep, torch.Tensor) else timestep
        self.last_x, self.last_velocity = x_t, out
        return out

    def final_chunk(self) -> Optional[torch.Tensor]:
        """The loop's result x_0 (B × H × d), None before a step: the result the integration
        handed back if it did (`last_result`), else x_last − t_last · v_last, with the time of
        each chunk row where the loop gave B × H times (LeRobot's hard prefix: rows at time 0
        are the clamped prefix, x_0 = x_last there)."""
        if self.last_result is not None:
            return self.last_result
        if self.last_x is None:
            return None
        x = self.last_x
        t = torch.as_tensor(self.last_t, dtype=x.dtype, device=x.device)
        if t.dim() >= 2:  # LeRobot's B × H times: each chunk row at its own time
            t = t.reshape(t.shape + (1,) * (x.dim() - t.dim()))
        elif t.numel() > 1:  # B times
            t = t.reshape((t.shape[0],) + (1,) * (x.dim() - 1))
        else:
            t = t.reshape(())
        return x - t * self.last_velocity


def guided_velocity(velocity: Callable, guidance_or_hook) -> Callable:
    """velocity(x_t, t) -> v_t wrapped to return v_t + g(x_t, t, v_t): LeRobot's denoise_fn
    signature. `guidance_or_hook` is a TorchGuidance (fixed for the wrapper's life) or a
    GuidanceHook (whatever it holds at each call). For a loop without LeRobot's real-time
    chunking: under RTC's guided mode (`rtc_enabled`) RTC's correction would rescale g by
    1 − w·t·W per row (docs/python.md); `guide_euler_integrate` composes the two instead."""
    hook = guidance_or_hook
    if not isinstance(hook, GuidanceHook):
        hook = GuidanceHook()
        hook.guidance = guidance_or_hook

    def denoise_fn(x_t, timestep, *args, **kwargs):
        v_t = velocity(x_t, timestep, *args, **kwargs)
        return hook.apply(x_t, timestep, v_t)

    denoise_fn.traceflow_hook = hook
    return denoise_fn
