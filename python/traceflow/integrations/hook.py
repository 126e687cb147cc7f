"""GuidanceHook: where a framework's velocity wrapper finds the guidance of the current query.

A wrapped velocity function (openpi's denoise_step, LeRobot's denoise_fn) returns
v_t + g(x_t, t, v_t) while a hook holds a guidance, and v_t unchanged otherwise. The hook
also keeps what the last guided loop needs afterwards: the final chunk of the Euler loop,
reconstructed from its last step (x_0 = x_last − t_last (v + g)_last, exact for openpi's
uniform loop), so that the sidecar can record it.

Thread safety: `installed(...)` holds the hook's lock for the whole call, so concurrent
callers of one model take turns (a policy model serves one inference at a time anyway).
"""

from __future__ import annotations

import contextlib
import threading
from typing import Callable, Optional

import torch

__all__ = ["GuidanceHook", "guided_velocity"]


class GuidanceHook:
    """The guidance in force for the current inference call (None: the base policy)."""

    def __init__(self) -> None:
        self.guidance: Optional[Callable] = None
        self.lock = threading.RLock()
        self.steps = 0                         # velocity calls since installed()
        self.last_x: Optional[torch.Tensor] = None
        self.last_t: Optional[torch.Tensor] = None
        self.last_velocity: Optional[torch.Tensor] = None

    @contextlib.contextmanager
    def installed(self, guidance: Optional[Callable]):
        """Holds `guidance` (a TorchGuidance, or None for an unguided call) for one call."""
        with self.lock:
            self.guidance = guidance
            self.steps = 0
            self.last_x = self.last_t = self.last_velocity = None
            try:
                yield self
            finally:
                self.guidance = None

    def apply(self, x_t: torch.Tensor, timestep, v_t: torch.Tensor) -> torch.Tensor:
        """v_t + g(x_t, t, v_t) (v_t itself with no guidance), and notes the step."""
        guidance = self.guidance
        out = v_t if guidance is None else v_t + guidance(x_t, timestep, v_t)
        self.steps += 1
        # openpi's loop advances `time` in place after the call, and expanded_time is a view
        # of it: keep a copy of this step's time.
        self.last_t = timestep.clone() if isinstance(timestep, torch.Tensor) else timestep
        self.last_x, self.last_velocity = x_t, out
        return out

    def final_chunk(self) -> Optional[torch.Tensor]:
        """The loop's result x_0 = x_last − t_last · v_last (B × H × d), None before a step."""
        if self.last_x is None:
            return None
        t = torch.as_tensor(self.last_t, dtype=self.last_x.dtype, device=self.last_x.device)
        if t.dim() >= 2:  # LeRobot's B × H times (hard prefix rows 0): the solver time per row
            t = t.reshape(t.shape[0], -1).amax(-1)
        t = t.reshape(-1)
        t = t.reshape((t.shape[0],) + (1,) * (self.last_x.dim() - 1)) if t.numel() > 1 else t.reshape(())
        return self.last_x - t * self.last_velocity


def guided_velocity(velocity: Callable, guidance_or_hook) -> Callable:
    """velocity(x_t, t) -> v_t wrapped to return v_t + g(x_t, t, v_t): LeRobot's denoise_fn
    signature. `guidance_or_hook` is a TorchGuidance (fixed for the wrapper's life) or a
    GuidanceHook (whatever it holds at each call)."""
    hook = guidance_or_hook
    if not isinstance(hook, GuidanceHook):
        hook = GuidanceHook()
        hook.guidance = guidance_or_hook

    def denoise_fn(x_t, timestep, *args, **kwargs):
        v_t = velocity(x_t, timestep, *args, **kwargs)
        return hook.apply(x_t, timestep, v_t)

    denoise_fn.traceflow_hook = hook
    return denoise_fn
