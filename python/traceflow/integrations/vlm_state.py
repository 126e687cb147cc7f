"""The VLM state (SPEC §8's head input), captured from the prefix pass the policy already runs.

pi0 / pi0.5 run their vision-language model once per query, over the prefix (image and
language tokens; pi0.5 adds the discretized state), and keep its KV cache for the Euler
loop. The state TraceFlow's retrieval head reads is taken from that pass:

- layer: the language model's final norm output (`last_hidden_state`, B × L × width; 2048
  for PaliGemma's gemma_2b, bf16 by default in openpi);
- tokens: the prefix's valid tokens, `prefix_pad_masks` (B × L) as `embed_prefix` returns it
  (padded prompt tokens and absent cameras left out);
- pooling: their mean, in float32: s_b = Σ_l m_bl h_bl / max(1, Σ_l m_bl), B × width.

Capture points (read at openpi 15a9616 and lerobot 7427f31, docs/python.md):
- openpi `PI0Pytorch` and LeRobot `PI0Pytorch` / `PI05Pytorch` (`PI0Policy.model`,
  `PI05Policy.model`): a forward hook on `paligemma_with_expert.paligemma.language_model.norm`
  (`paligemma.language_model` is a property for `paligemma.model.language_model`, one
  module). Hooks on `paligemma_with_expert` or `language_model` never fire: both are called
  as explicit `.forward(...)`; the norm is called as `self.norm(hidden, cond)` and returns
  `(output, gate)`.
- LeRobot SmolVLA (`VLAFlowMatching`, `SmolVLAPolicy.model`): `vlm_with_expert.vlm.model.
  text_model.norm`, called on the prefix once per `sample_actions` (the denoising passes
  give it None and skip it); it returns the tensor itself.
The pad mask comes from the instance's `embed_prefix` (wrapped to note its second result;
sample_actions calls it as `self.embed_prefix(...)`). The first call of the norm after
`embed_prefix` is the prefix pass; later calls (none in sample_actions) are ignored.

Nothing runs a second pass and nothing leaves the device here: the pooled state is
computed inside the hook (a few kernels on the model's device, no host sync), detached,
float32, B × width. Reading it on the host (one device-to-host copy) is the caller's choice
(`TraceFlowPolicy` does it at the first Euler step, docs/python.md "The VLM state").

T-input heads: nothing is kept here. The bank keeps a session's state history (one
retrieval = one frame) and builds the concatenation itself; the caller sends the current
state once per query.

Thread safety: one capture per model; a model serves one inference at a time.
"""

from __future__ import annotations

from typing import Optional

import torch

__all__ = ["VlmStateCapture", "capture_vlm_state", "masked_mean", "PREFIX_NORM_PATHS", "find_prefix_norm"]

# Where each framework's prefix pass ends, relative to the flow model (PI0Pytorch & co).
PREFIX_NORM_PATHS = (
    "paligemma_with_expert.paligemma.language_model.norm",        # openpi PI0Pytorch; LeRobot pi0 / pi05
    "paligemma_with_expert.paligemma.model.language_model.norm",  # the same module, transformers' real path
    "vlm_with_expert.vlm.model.text_model.norm",                  # LeRobot SmolVLA (VLAFlowMatching)
)


def _resolve(root, path: str):
    obj = root
    for name in path.split("."):
        obj = getattr(obj, name, None)
        if obj is None:
            return None
    return obj


def find_prefix_norm(model):
    """(flow model, path, norm module) for a flow model or a policy holding one (openpi's
    `Policy._model`, LeRobot's `policy.model`); ValueError naming the paths tried."""
    for candidate in (model, getattr(model, "_model", None), getattr(model, "model", None)):
        if candidate is None:
            continue
        for path in PREFIX_NORM_PATHS:
            norm = _resolve(candidate, path)
            if isinstance(norm, torch.nn.Module):
                if not callable(getattr(candidate, "embed_prefix", None)):
                    raise ValueError(f"capture_vlm_state: {type(candidate).__name__} has {path} but no embed_prefix, "
                                     "which gives the prefix's pad mask")
                return candidate, path, norm
    raise ValueError(f"capture_vlm_state: {type(model).__name__} has none of the prefix norms {list(PREFIX_NORM_PATHS)} "
                     "(an openpi PI0Pytorch, a LeRobot PI0/PI05/SmolVLA policy or its .model); pass head_input_fn= "
                     "with your own VLM state instead")


def _width_of(norm) -> Optional[int]:
    dim = getattr(norm, "dim", None)
    if isinstance(dim, int):
        return dim
    weight = getattr(norm, "weight", None)
    if isinstance(weight, torch.Tensor) and weight.dim() == 1:
        return int(weight.shape[0])
    return None


def masked_mean(hidden: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of `hidden` (B × L × D) over the tokens where `mask` (B × L) is true, in float32:
    B × D. A row without a valid token gives zeros (which the bank refuses as a key)."""
    if hidden.dim() != 3:
        raise ValueError(f"VLM state: the prefix output must be B × L × D, got shape {tuple(hidden.shape)}")
    if mask.dim() != 2 or tuple(mask.shape) != tuple(hidden.shape[:2]):
        raise ValueError(f"VLM state: prefix_pad_masks must be B × L = {tuple(hidden.shape[:2])} "
                         f"(the prefix output's first two sizes), got shape {tuple(mask.shape)}")
    m = mask.to(device=hidden.device, dtype=torch.float32).unsqueeze(-1)
    total = (hidden.to(torch.float32) * m).sum(dim=1)
    return total / m.sum(dim=1).clamp(min=1.0)


class VlmStateCapture:
    """Holds the VLM state of the model's latest prefix pass (`state()`), from a forward hook
    on the prefix's final norm and the pad mask of `embed_prefix`; `remove()` undoes both."""

    def __init__(self, model, *, state_dim: Optional[int] = None):
        self.model, self.path, self.norm = find_prefix_norm(model)
        self.width = _width_of(self.norm)
        if state_dim is not None and self.width is not None and int(state_dim) != self.width:
            raise ValueError(f"capture_vlm_state: the model's prefix width is {self.width} ({self.path}), the retrieval "
                             f"head's state_dim is {int(state_dim)}: a head trained on this model's VLM state takes "
                             f"{self.width} floats per state (no projection is applied)")
        self.state_dim = int(state_dim) if state_dim is not None else self.width
        self.captures = 0                     # prefix passes seen
        self._state: Optional[torch.Tensor] = None
        self._mask: Optional[torch.Tensor] = None
        self._armed = False
        if "embed_prefix" in getattr(self.model, "__dict__", {}):
            raise ValueError("capture_vlm_state: the model's embed_prefix is already wrapped (a second capture?)")
        original = self.model.embed_prefix

        def embed_prefix(*args, **kwargs):
            result = original(*args, **kwargs)
            self._on_prefix(result)
            return result

        self.model.embed_prefix = embed_prefix
        self._handle = self.norm.register_forward_hook(self._on_norm)
        self.model._traceflow_vlm_capture = self

    def _on_prefix(self, result) -> None:
        if not isinstance(result, (tuple, list)) or len(result) < 2 or not isinstance(result[1], torch.Tensor):
            raise ValueError("VLM state: embed_prefix must return (embs, pad_masks, att_masks), got "
                             f"{type(result).__name__}")
        self._mask, self._state, self._armed = result[1], None, True

    def _on_norm(self, module, inputs, output) -> None:
        if not self._armed:
            return  # not the first norm call after embed_prefix: not the prefix pass
        self._armed = False
        hidden = output[0] if isinstance(output, (tuple, list)) else output
        if not isinstance(hidden, torch.Tensor):
            raise ValueError(f"VLM state: {self.path} returned {type(output).__name__}, not a tensor")
        if hidden.dim() == 3 and self.state_dim is not None and hidden.shape[-1] != self.state_dim:
            raise ValueError(f"VLM state: the prefix output is {tuple(hidden.shape)}, the head's state_dim is "
                             f"{self.state_dim}")
        with torch.no_grad():
            self._state = masked_mean(hidden.detach(), self._mask)
        self.captures += 1

    def reset(self) -> None:
        """Forgets the last state (TraceFlowPolicy: before each inference)."""
        self._state, self._armed = None, False

    @property
    def captured(self) -> bool:
        """Whether a prefix pass was seen since the last reset()."""
        return self._state is not None

    def state(self) -> torch.Tensor:
        """B × width float32 on the model's device, detached: the latest prefix pass's state.
        RuntimeError when no prefix pass ran since the last reset()."""
        if self._state is None:
            raise RuntimeError(f"VLM state: no prefix pass was seen (the forward hook on {self.path} did not fire "
                               "after embed_prefix; a compiled graph that drops module hooks?)")
        return self._state

    def remove(self) -> None:
        """Removes the forward hook and restores the model's own embed_prefix."""
        self._handle.remove()
        self.model.__dict__.pop("embed_prefix", None)
        if getattr(self.model, "_traceflow_vlm_capture", None) is self:
            del self.model._traceflow_vlm_capture
        self.reset()
        self._mask = None


def capture_vlm_state(model, *, state_dim: Optional[int] = None) -> VlmStateCapture:
    """The model's capture (made once; a second call returns the same one, whose state_dim
    must agree). `model`: an openpi PI0Pytorch, a LeRobot PI0/PI05/SmolVLA flow model, or a
    policy holding one (`_model`, `model`). `state_dim`: the head's state size, checked against
    the model's prefix width (ValueError when they differ)."""
    flow, _, _ = find_prefix_norm(model)
    existing = getattr(flow, "_traceflow_vlm_capture", None)
    if existing is not None:
        if state_dim is not None and existing.state_dim is not None and int(state_dim) != existing.state_dim:
            raise ValueError(f"capture_vlm_state: the model's capture has state_dim {existing.state_dim}, "
                             f"asked for {int(state_dim)}")
        return existing
    return VlmStateCapture(flow, state_dim=state_dim)
