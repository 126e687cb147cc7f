"""openpi PyTorch: guide a PI0Pytorch / PI05 model through its own Euler loop.

openpi's `PI0Pytorch.sample_actions` runs, in a Python while loop from t = 1 to 0 with
dt = −1/num_steps,

    v_t = self.denoise_step(state, prefix_pad_masks, past_key_values, x_t, expanded_time)
    x_t = x_t + dt * v_t

`guide_openpi_model(model)` replaces the INSTANCE's `denoise_step` with one that returns
v_t + g(x_t, t, v_t) while the returned hook holds a guidance, so that
x_{t+dt} = x_t + dt (v_t + g) = A_t − Δt (v + g): SPEC §2.5 exactly, nothing else in the
model changes.

torch.compile as openpi ships it (read at openpi 15a9616): `PI0Pytorch.__init__` runs
`self.sample_actions = torch.compile(self.sample_actions, mode=config.pytorch_compile_mode)`
(default "max-autotune"), an instance attribute holding dynamo's wrapper function of the
bound method (`_torchdynamo_orig_callable` is the bound method). That form is guided as it
is: the loop's condition `time >= -dt / 2` is a tensor, a data-dependent jump inside a loop,
on which dynamo skips the frame ("graph break in a for/while loop") and runs sample_actions'
body eagerly; its `self.denoise_step(...)` therefore calls the instance's wrapper at every
step, and dynamo compiles the wrapper's frame (the original denoise_step, the expensive
part) up to the guidance step, which runs outside the graph (`hook.apply`,
torch.compiler.disable): the guidance never enters a guard. Nothing is recompiled or
uncompiled here. What cannot be guided is refused: a model that is itself a compiled
module (`OptimizedModule`, or compiled in place by `Module.compile`), and a compiled
`sample_actions` whose original callable is not the model's own `sample_actions` (its loop
may never call the instance's denoise_step). Either way: construct the model with
`pytorch_compile_mode=None`, or compile after `guide_openpi_model`. Should a future torch
trace the whole loop into one graph, the wrapper would be called only while tracing;
`TraceFlowPolicy` raises when an inference never called the wrapper (hook.steps == 0).
"""

from __future__ import annotations

from traceflow.integrations.hook import GuidanceHook

__all__ = ["guide_openpi_model", "compiled_original"]


def compiled_original(fn):
    """The callable torch.compile (dynamo) wrapped, following nested wrappers
    (`_torchdynamo_orig_callable`, as torch's own `innermost_fn`); None when `fn` is not a
    dynamo-compiled function. A `torch.compiler.disable` wrapper (`_torchdynamo_disable`)
    is not compiled and gives None."""
    if fn is None or not hasattr(fn, "_torchdynamo_orig_callable") or getattr(fn, "_torchdynamo_disable", False):
        return None
    inner = fn
    while hasattr(inner, "_torchdynamo_orig_callable"):
        inner = inner._torchdynamo_orig_callable
    return inner


def _refuse(message: str):
    raise ValueError(f"guide_openpi_model: {message}; construct the model with pytorch_compile_mode=None "
                     "(openpi's config), or torch.compile after guide_openpi_model")


def guide_openpi_model(model, hook: GuidanceHook = None) -> GuidanceHook:
    """Wraps `model.denoise_step` (once; a second call returns the same hook) and returns
    the hook through which each call's guidance is installed. A `sample_actions` compiled
    in `__init__` (openpi's default) is kept compiled and guided; `hook.compiled_sample_actions`
    says whether it was, `hook.compile_mode` with which mode (the model config's
    `pytorch_compile_mode`). Raises ValueError for the compiled forms it cannot guide."""
    existing = getattr(model, "_traceflow_hook", None)
    if existing is not None:
        return existing
    if type(model).__name__ == "OptimizedModule" or hasattr(model, "_orig_mod"):
        _refuse("the model is a torch.compile'd module (OptimizedModule): its graph calls the original "
                "denoise_step, never the wrapper")
    if getattr(model, "_compiled_call_impl", None) is not None:
        _refuse("the model was compiled in place (Module.compile)")
    compiled = getattr(model, "__dict__", {}).get("sample_actions")
    inner = compiled_original(compiled)
    if inner is not None:
        own = getattr(type(model), "sample_actions", None)
        if getattr(inner, "__self__", None) is not model or getattr(inner, "__func__", None) is not own:
            _refuse(f"model.sample_actions is torch.compile'd around {getattr(inner, '__qualname__', inner)!r}, "
                    "not this model's own sample_actions, so its loop may never call the wrapped denoise_step")
    hook = hook or GuidanceHook()
    original = model.denoise_step

    def denoise_step(state, prefix_pad_masks, past_key_values, x_t, timestep):
        v_t = original(state, prefix_pad_masks, past_key_values, x_t, timestep)
        return hook.apply(x_t, timestep, v_t)

    model.denoise_step = denoise_step
    model._traceflow_hook = hook
    hook.compiled_sample_actions = inner is not None
    hook.compile_mode = getattr(getattr(model, "config", None), "pytorch_compile_mode", None) if inner else None
    return hook
