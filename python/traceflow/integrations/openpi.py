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

import json
import os

import numpy as np

from traceflow.integrations.hook import GuidanceHook

__all__ = ["guide_openpi_model", "compiled_original", "openpi_action_transforms", "openpi_normalizer",
           "openpi_sidecar_sections", "openpi_state_fn"]

# aloha_policy._joint_flip_mask() at openpi 15a9616.
ALOHA_JOINT_FLIP = [1, -1, -1, 1, 1, 1, 1, 1, -1, -1, 1, 1, 1, 1]
ALOHA_GRIPPERS = [6, 13]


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


# ---- the policy's action space (docs/python.md, "openpi configs in a delta action space") ----

def _flatten(transform):
    """The transforms of an openpi CompositeTransform (`.transforms`), nested ones flattened;
    None when `transform` is not one."""
    inner = getattr(transform, "transforms", None)
    if inner is None:
        return None
    out = []
    for t in inner:
        nested = _flatten(t)
        out.extend(nested if nested is not None else [t])
    return out


def _data_transforms(policy):
    """The input transforms of an openpi Policy (`policy._input_transform`, what
    create_trained_policy composed: repack, prompt, data_transforms.inputs, Normalize,
    model_transforms.inputs), or None when the policy keeps none."""
    return _flatten(getattr(policy, "_input_transform", None))


def openpi_action_transforms(policy):
    """The sidecar config's "action_transforms" section, read from an openpi Policy's own
    input transforms (the instances in `policy._input_transform`, up to its Normalize):
    `AlohaInputs(adapt_to_pi=True)` gives ALOHA's joint flip and gripper maps,
    `DeltaActions(mask)` the delta mask (openpi's `make_bool_mask` output, as the data config
    built it: use_delta_joint_actions, extra_delta_transform, DROID's JOINT_POSITION). Returns
    {} when none of these is there, None when the policy has no readable transforms. Transforms
    of other types are not understood (a custom one that changes the actions is not seen)."""
    transforms = _data_transforms(policy)
    if transforms is None:
        return None
    out = {}
    for t in transforms:
        name = type(t).__name__
        if name == "Normalize":
            break  # the action transforms the sidecar mirrors are those before the normalizer
        if name == "AlohaInputs" and bool(getattr(t, "adapt_to_pi", False)):
            out["sign_flip"] = list(ALOHA_JOINT_FLIP)
            out["aloha_gripper"] = list(ALOHA_GRIPPERS)
        elif name == "DeltaActions" and getattr(t, "mask", None) is not None:
            out["delta_mask"] = [bool(m) for m in t.mask]
    return out


def openpi_normalizer(policy):
    """(kind, norm_stats document) of the policy's own Normalize transform: kind "quantile" or
    "zscore" (its `use_quantiles`), the document in openpi's norm_stats.json format holding
    the "actions" entry; None when the policy has no Normalize with action statistics."""
    for t in _data_transforms(policy) or []:
        if type(t).__name__ != "Normalize":
            continue
        stats = (getattr(t, "norm_stats", None) or {}).get("actions")
        if stats is None:
            return None
        entry = {}
        for field in ("mean", "std", "q01", "q99"):
            value = getattr(stats, field, None)
            entry[field] = None if value is None else np.asarray(value, np.float64).reshape(-1).tolist()
        return ("quantile" if getattr(t, "use_quantiles", False) else "zscore"), {"norm_stats": {"actions": entry}}
    return None


def openpi_sidecar_sections(policy, norm_stats_path):
    """The sidecar config sections that make its action map the policy's own:
    {"normalizer": {...}, "action_transforms": {...}} (each present when read; the norm stats
    are written to `norm_stats_path`, openpi's format). Merge them into the sidecar config."""
    out = {}
    normalizer = openpi_normalizer(policy)
    if normalizer is not None:
        kind, doc = normalizer
        with open(norm_stats_path, "w") as f:
            json.dump(doc, f)
        out["normalizer"] = {"kind": kind, "norm_stats": os.fspath(norm_stats_path)}
    transforms = openpi_action_transforms(policy)
    if transforms:
        out["action_transforms"] = transforms
    return out


def _droid_state(obs):
    gripper = np.asarray(obs["observation/gripper_position"], np.float32).reshape(-1)
    return np.concatenate([np.asarray(obs["observation/joint_position"], np.float32).reshape(-1), gripper])


def openpi_state_fn(policy):
    """obs -> the robot's state as the policy's own Inputs transform reads it (AlohaInputs:
    obs["state"]; DroidInputs: obs["observation/joint_position"] ++ obs["observation/gripper_position"];
    LiberoInputs: obs["observation/state"]); for another policy the first of obs["state"],
    obs["observation/state"] present. The function returns None when the observation has none."""
    names = {type(t).__name__ for t in _data_transforms(policy) or []}
    if "DroidInputs" in names:
        return lambda obs: _droid_state(obs) if "observation/joint_position" in obs else None
    keys = ("state",) if "AlohaInputs" in names else ("observation/state",) if "LiberoInputs" in names else (
        "state", "observation/state")

    def state_of(obs):
        for k in keys:
            if k in obs:
                return np.ascontiguousarray(np.asarray(obs[k], np.float32).reshape(-1))
        return None

    return state_of
