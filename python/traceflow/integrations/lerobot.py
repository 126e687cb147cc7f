"""LeRobot: guide the flow-matching policies that integrate with
`lerobot.policies.common.flow_matching.euler_integrate(denoise_fn, noise, num_steps, ...)`
(pi0, pi05, smolvla, eo1). That loop is openpi's: dt = −1/num_steps, time = 1 + step·dt,
`v_t = denoise_fn(x_t, time_tensor)`, `x_t = x_t + dt * v_t`.

Two ways in:
- `guided_velocity(denoise_fn, guidance)` (traceflow.integrations.hook) wraps one
  denoise_fn: where you call euler_integrate yourself, pass the wrapped function.
- `guide_euler_integrate(module)` replaces `module.euler_integrate`, the name a policy's
  modeling module imported (`from lerobot.policies.common.flow_matching import
  euler_integrate`), with one that wraps every denoise_fn it receives; the returned hook
  holds the current query's guidance. Apply it before torch.compile, as for openpi.

With real-time chunking's hard prefix, LeRobot passes a B × H time tensor whose prefix rows
are 0; the guidance then uses each batch row's largest time (the solver time).
"""

from __future__ import annotations

import functools

from traceflow.integrations.hook import GuidanceHook, guided_velocity

__all__ = ["guide_euler_integrate", "guided_velocity"]


def guide_euler_integrate(module, hook: GuidanceHook = None) -> GuidanceHook:
    """Replaces `module.euler_integrate` (once) and returns the hook of its guidance."""
    existing = getattr(module, "_traceflow_hook", None)
    if existing is not None:
        return existing
    hook = hook or GuidanceHook()
    original = module.euler_integrate

    @functools.wraps(original)
    def euler_integrate(denoise_fn, noise, num_steps, *args, **kwargs):
        return original(guided_velocity(denoise_fn, hook), noise, num_steps, *args, **kwargs)

    module.euler_integrate = euler_integrate
    module._traceflow_hook = hook
    return hook
