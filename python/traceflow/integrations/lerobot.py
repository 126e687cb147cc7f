"""LeRobot: guide the flow-matching policies that integrate with
`lerobot.policies.common.flow_matching.euler_integrate(denoise_fn, noise, num_steps, ...)`
(pi0, pi05, smolvla, eo1; read at lerobot 7427f31). That loop is openpi's: dt = −1/num_steps,
time = 1 + step·dt, `v_t = denoise_fn(x_t, time_tensor)`, `x_t = x_t + dt * v_t`. A policy
samples through `predict_action_chunk(batch, **rtc_kwargs)` (`select_action` only samples
when its action queue is empty and refuses RTC).

Two ways in:
- `guide_euler_integrate(module)` replaces `module.euler_integrate`, the name a policy's
  modeling module imported (`from lerobot.policies.common.flow_matching import
  euler_integrate`), with one that guides every loop it runs; the returned hook holds the
  current query's guidance and, after the call, the loop's own result (`final_chunk()`).
- `guided_velocity(denoise_fn, guidance)` (traceflow.integrations.hook) wraps one
  denoise_fn, where you call euler_integrate yourself without RTC.

Real-time chunking (RTC), guided mode (`rtc_enabled`): LeRobot routes each velocity through
`RTCProcessor.denoise_step`, which returns v_RTC = v − w(τ)·W ⊙ (Y − (x_t − t·v)) (Y the
previous chunk's leftover, W the prefix weights, w(τ) ≤ max_guidance_weight; the correction
is the error itself, since v is computed before x_t requires grad). A guided denoise_fn
inside it would make that v + g, so g would come out scaled by 1 − w·t·W on the prefix rows
(w·t = (t² + (1 − t)²)/(1 − t), capped at w = 10: the factor is −9 at the first step, t = 1,
and 0 at t = 0.5). Here RTC gets the policy's own velocity, unchanged, and g is added to
what RTC returns: the loop integrates v_RTC + g(x_t, t, v_RTC), TraceFlow's
`v → v + g` with RTC's velocity as the base (the caps are relative to it). RTC's debug
tracking sees v_RTC + g, the velocity the loop integrates.

Trained mode (pi05's hard prefix, `hard_prefix`): x_t's prefix rows are clamped to the
prefix before and after every step (g on them has no effect); their time is 0, and the
final chunk comes back from the loop itself, exact on those rows.
"""

from __future__ import annotations

import functools

from traceflow.integrations.hook import GuidanceHook, guided_velocity

__all__ = ["guide_euler_integrate", "guided_velocity", "GuidedRTCProcessor"]


class GuidedRTCProcessor:
    """An RTCProcessor whose denoise_step returns RTC's velocity plus the hook's guidance,
    g(x_t, t, v_RTC); everything else (is_debug_enabled, track, rtc_config, ...) is the
    wrapped processor's."""

    def __init__(self, processor, hook: GuidanceHook):
        self._processor = processor
        self._hook = hook

    def denoise_step(self, x_t, prev_chunk_left_over, inference_delay, time, original_denoise_step_partial,
                     execution_horizon=None):
        v_rtc = self._processor.denoise_step(x_t=x_t, prev_chunk_left_over=prev_chunk_left_over,
                                             inference_delay=inference_delay, time=time,
                                             original_denoise_step_partial=original_denoise_step_partial,
                                             execution_horizon=execution_horizon)
        return self._hook.apply(x_t, time, v_rtc)

    def __getattr__(self, name):
        return getattr(self._processor, name)


def guide_euler_integrate(module, hook: GuidanceHook = None) -> GuidanceHook:
    """Replaces `module.euler_integrate` (once) and returns the hook of its guidance."""
    existing = getattr(module, "_traceflow_hook", None)
    if existing is not None:
        return existing
    hook = hook or GuidanceHook()
    original = module.euler_integrate

    @functools.wraps(original)
    def euler_integrate(denoise_fn, noise, num_steps, *args, **kwargs):
        processor = kwargs.get("rtc_processor")
        if kwargs.get("rtc_enabled") and processor is not None:
            # RTC's correction on the policy's own velocity, g added to RTC's result.
            kwargs["rtc_processor"] = GuidedRTCProcessor(processor, hook)
            result = original(denoise_fn, noise, num_steps, *args, **kwargs)
        else:
            result = original(guided_velocity(denoise_fn, hook), noise, num_steps, *args, **kwargs)
        hook.last_result = result
        return result

    module.euler_integrate = euler_integrate
    module._traceflow_hook = hook
    return hook
