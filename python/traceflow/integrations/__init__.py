"""Drop-in TraceFlow guidance for Python policy runtimes (docs/python.md).

- `guide_openpi_model(model)`: openpi PyTorch (PI0Pytorch / PI05): wraps the instance's
  denoise_step so that it returns v_t + g; a sample_actions torch.compile'd in __init__
  (openpi's default) stays compiled and is guided, the forms it cannot guide are refused.
- `guide_euler_integrate(module)` / `guided_velocity(denoise_fn, guidance)`: LeRobot's
  `euler_integrate(denoise_fn, noise, num_steps, ...)`, called by `predict_action_chunk`
  (with real-time chunking: g added to RTC's velocity).
- `capture_vlm_state(model)`: the VLM state (SPEC §8's head input) from the prefix pass the
  policy already runs (a forward hook on the prefix's final norm, masked mean over the valid
  prefix tokens, float32), openpi PI0Pytorch and LeRobot pi0 / pi05 / SmolVLA.
- `openpi_sidecar_sections(policy, path)` (and `openpi_action_transforms`, `openpi_state_fn`):
  the sidecar config's normalizer and action_transforms read from an openpi Policy's own
  input transforms (delta configs: ALOHA, DROID joint position, pi0_libero).
- `TraceFlowPolicy(policy, sidecar)`: any openpi-style policy (`infer(obs) -> dict`,
  `metadata`): one retrieval per infer, guidance installed for that call, executed steps
  recorded, SPEC §11's request keys and reply fields.

Importing this package imports torch (the guidance runs on the policy's device).
"""

from traceflow.integrations.hook import GuidanceHook, guided_velocity
from traceflow.integrations.lerobot import guide_euler_integrate
from traceflow.integrations.openpi import (guide_openpi_model, openpi_action_transforms, openpi_sidecar_sections,
                                           openpi_state_fn)
from traceflow.integrations.policy import TRACEFLOW_KEYS, TraceFlowPolicy
from traceflow.integrations.vlm_state import VlmStateCapture, capture_vlm_state

__all__ = ["GuidanceHook", "guided_velocity", "guide_euler_integrate", "guide_openpi_model", "TraceFlowPolicy",
           "TRACEFLOW_KEYS", "VlmStateCapture", "capture_vlm_state", "openpi_action_transforms",
           "openpi_sidecar_sections", "openpi_state_fn"]
