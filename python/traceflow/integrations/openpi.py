"""openpi PyTorch: guide a PI0Pytorch / PI05 model through its own Euler loop.

openpi's `PI0Pytorch.sample_actions` runs, in a Python while loop from t = 1 to 0 with
dt = −1/num_steps,

    v_t = self.denoise_step(state, prefix_pad_masks, past_key_values, x_t, expanded_time)
    x_t = x_t + dt * v_t

`guide_openpi_model(model)` replaces the INSTANCE's `denoise_step` with one that returns
v_t + g(x_t, t, v_t) while the returned hook holds a guidance, so that
x_{t+dt} = x_t + dt (v_t + g) = A_t − Δt (v + g): SPEC §2.5 exactly, nothing else in the
model changes. Apply it BEFORE any torch.compile of the model or of sample_actions
(openpi's `pytorch_compile_mode`): a compiled graph has already inlined the original
denoise_step and would never call the wrapper.
"""

from __future__ import annotations

from traceflow.integrations.hook import GuidanceHook

__all__ = ["guide_openpi_model"]


def guide_openpi_model(model, hook: GuidanceHook = None) -> GuidanceHook:
    """Wraps `model.denoise_step` (once; a second call returns the same hook) and returns
    the hook through which each call's guidance is installed."""
    existing = getattr(model, "_traceflow_hook", None)
    if existing is not None:
        return existing
    if getattr(model, "_compiled_call_impl", None) is not None or type(model).__name__ == "OptimizedModule":
        raise ValueError("guide_openpi_model: the model is already torch.compile'd; wrap it before compiling")
    hook = hook or GuidanceHook()
    original = model.denoise_step

    def denoise_step(state, prefix_pad_masks, past_key_values, x_t, timestep):
        v_t = original(state, prefix_pad_masks, past_key_values, x_t, timestep)
        return hook.apply(x_t, timestep, v_t)

    model.denoise_step = denoise_step
    model._traceflow_hook = hook
    return hook
