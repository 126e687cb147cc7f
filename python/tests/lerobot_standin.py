"""A stand-in for LeRobot's flow-matching policies, shaped as lerobot 7427f31 has them
(LeRobot cannot be installed here). The modeling module's names are those a policy module
imports and TraceFlow patches:

- `euler_integrate(denoise_fn, noise, num_steps, *, rtc_processor, rtc_enabled,
  inference_delay, prev_chunk_left_over, execution_horizon, hard_prefix, hard_prefix_mask)`:
  src/lerobot/policies/common/flow_matching.py's loop, with its real-time-chunking branch
  (the velocity through `rtc_processor.denoise_step(x_t=, prev_chunk_left_over=,
  inference_delay=, time=, original_denoise_step_partial=, execution_horizon=)`, `time` the
  Python float) and its hard-prefix branch (x_t clamped before and after each step, the time
  B × H with the prefix rows at 0);
- `RTCProcessor`: src/lerobot/policies/rtc/modeling_rtc.py's denoise_step (the leftover
  right-padded with zeros, the execution horizon capped at its length, the prefix weights,
  the correction by autograd in LeRobot's order: v computed before x_t requires grad, so the
  correction is the weighted error itself; the guidance weight from τ = 1 − time, capped at
  max_guidance_weight) and get_prefix_weights (ZEROS, ONES, LINEAR);
- `FlowModel.sample_actions(state, noise=None, num_steps=None, **kwargs)`: PI0Pytorch's and
  PI05Pytorch's call of this module's `euler_integrate` (a global looked up at call time)
  with the RTC kwargs; mode "trained" builds PI05's hard prefix from the leftover;
- `FlowPolicy`: PI0Policy's `predict_action_chunk(batch, **kwargs)` (the model's chunk, cut to
  the action dim), `select_action(batch)` (refuses RTC, samples only when its queue is empty)
  and `reset()`.

The velocity is the torch mock's exact mixture field (traceflow.mock). Each test loads its
own copy of this module (so patching `euler_integrate` stays within the test).
"""

import collections
import dataclasses
from typing import Optional

import torch

from traceflow.mock import Mixture, mixture_velocity


def euler_integrate(denoise_fn, noise, num_steps, *, rtc_processor=None, rtc_enabled=False, inference_delay=None,
                    prev_chunk_left_over=None, execution_horizon=None, hard_prefix=None, hard_prefix_mask=None):
    bsize = noise.shape[0]
    dt = -1.0 / num_steps
    x_t = noise
    for step in range(num_steps):
        time = 1.0 + step * dt
        time_tensor = torch.tensor(time, dtype=torch.float32, device=noise.device).expand(bsize)
        if hard_prefix is not None:
            x_t = torch.where(hard_prefix_mask, hard_prefix, x_t)
            time_tensor = time_tensor[:, None].expand(bsize, x_t.shape[1]).clone()
            time_tensor[hard_prefix_mask[..., 0]] = 0.0

        def partial(input_x_t, current_timestep=time_tensor):
            return denoise_fn(input_x_t, current_timestep)

        if rtc_enabled:
            v_t = rtc_processor.denoise_step(x_t=x_t, prev_chunk_left_over=prev_chunk_left_over,
                                             inference_delay=inference_delay, time=time,
                                             original_denoise_step_partial=partial,
                                             execution_horizon=execution_horizon)
        else:
            v_t = partial(x_t)
        x_t = x_t + dt * v_t
        if hard_prefix is not None:
            x_t = torch.where(hard_prefix_mask, hard_prefix, x_t)
        if rtc_processor is not None and rtc_processor.is_debug_enabled():
            rtc_processor.track(time=time, x_t=x_t, v_t=v_t)
    return x_t


@dataclasses.dataclass
class RTCConfig:
    enabled: bool = True
    mode: str = "guided"
    prefix_attention_schedule: str = "linear"
    max_guidance_weight: float = 10.0
    execution_horizon: int = 10


class RTCProcessor:
    def __init__(self, rtc_config: RTCConfig):
        self.rtc_config = rtc_config
        self.tracked = []

    def is_debug_enabled(self):
        return False

    def track(self, **kwargs):
        self.tracked.append(kwargs)

    def denoise_step(self, x_t, prev_chunk_left_over, inference_delay, time, original_denoise_step_partial,
                     execution_horizon=None):
        tau = 1 - time
        if prev_chunk_left_over is None:
            return original_denoise_step_partial(x_t)
        x_t = x_t.clone().detach()
        if execution_horizon is None:
            execution_horizon = self.rtc_config.execution_horizon
        execution_horizon = min(execution_horizon, prev_chunk_left_over.shape[1])
        batch, chunk, dim = x_t.shape
        if prev_chunk_left_over.shape[1] < chunk or prev_chunk_left_over.shape[2] < dim:
            padded = torch.zeros(batch, chunk, dim).to(x_t.device)
            padded[:, : prev_chunk_left_over.shape[1], : prev_chunk_left_over.shape[2]] = prev_chunk_left_over
            prev_chunk_left_over = padded
        weights = self.get_prefix_weights(inference_delay, execution_horizon, chunk).to(x_t.device)[None, :, None]
        with torch.enable_grad():
            v_t = original_denoise_step_partial(x_t)
            x_t.requires_grad_(True)
            x1_t = x_t - time * v_t
            err = (prev_chunk_left_over - x1_t) * weights
            correction = torch.autograd.grad(x1_t, x_t, err.clone().detach(), retain_graph=False)[0]
        max_weight = torch.as_tensor(self.rtc_config.max_guidance_weight)
        tau_tensor = torch.as_tensor(tau)
        one_minus_tau_sq = (1 - tau_tensor) ** 2
        inv_r2 = (one_minus_tau_sq + tau_tensor ** 2) / one_minus_tau_sq
        c = torch.nan_to_num((1 - tau_tensor) / tau_tensor, posinf=max_weight)
        guidance_weight = torch.minimum(torch.nan_to_num(c * inv_r2, posinf=max_weight), max_weight)
        return v_t - guidance_weight * correction

    def get_prefix_weights(self, start, end, total):
        start = min(start, end)
        schedule = self.rtc_config.prefix_attention_schedule
        if schedule == "zeros":
            weights = torch.zeros(total)
            weights[:start] = 1.0
        elif schedule == "ones":
            weights = torch.ones(total)
            weights[end:] = 0.0
        elif schedule == "linear":
            steps = total - max(total - end, 0) - start
            lin = torch.tensor([]) if end <= start or steps <= 0 else torch.linspace(1, 0, steps + 2)[1:-1]
            if total - end > 0:
                lin = torch.cat([lin, torch.zeros(total - end)])
            weights = torch.cat([torch.ones(min(start, total)), lin]) if min(start, total) > 0 else lin
        else:
            raise ValueError(schedule)
        return weights


def trained_prefix(noise, prev_chunk_left_over, inference_delay):
    """PI05's hard prefix for RTC mode "trained": the leftover's first `inference_delay` rows."""
    if prev_chunk_left_over is None or inference_delay <= 0:
        return None, None
    prefix = torch.zeros_like(noise)
    rows = min(prev_chunk_left_over.shape[1], noise.shape[1])
    prefix[:, :rows, : prev_chunk_left_over.shape[2]] = prev_chunk_left_over[:, :rows]
    mask = torch.zeros_like(noise, dtype=torch.bool)
    mask[:, :inference_delay] = True
    return prefix, mask


def velocity(x_t, timestep, prefix):
    """The mixture's velocity; with trained mode's B × H times (the prefix rows at 0, which the
    loop clamps anyway) at each batch row's solver time: the mock's field takes one time per
    chunk, where PI05 embeds a time per row."""
    if timestep.dim() == 2:
        timestep = timestep.amax(-1)
    return mixture_velocity(x_t, timestep, prefix)


class FlowModel(torch.nn.Module):
    """PI0Pytorch's sampling shape: the prefix (here the mixture) once, then this module's
    euler_integrate around denoise_step."""

    def __init__(self, mixture: Mixture, num_steps: int = 10, rtc_config: Optional[RTCConfig] = None):
        super().__init__()
        self.mixture = mixture
        self.chunk_size, self.max_action_dim = mixture.means.shape[1:]
        self.num_steps = num_steps
        self.rtc_config = rtc_config
        self.rtc_processor = RTCProcessor(rtc_config) if rtc_config is not None else None

    def _rtc_enabled(self):
        return self.rtc_config is not None and self.rtc_config.enabled

    def denoise_step(self, prefix, x_t, timestep):
        return velocity(x_t, timestep, prefix)

    @torch.no_grad()
    def sample_actions(self, state, noise=None, num_steps=None, **kwargs):
        num_steps = self.num_steps if num_steps is None else num_steps
        bsize = state.shape[0]
        if noise is None:
            noise = torch.randn(bsize, self.chunk_size, self.max_action_dim)
        prefix = self.mixture.as_prefix(bsize, noise.device)
        mode = self.rtc_config.mode if self._rtc_enabled() else "guided"
        hard, mask = (None, None)
        if mode == "trained":
            hard, mask = trained_prefix(noise, kwargs.get("prev_chunk_left_over"), int(kwargs.get("inference_delay") or 0))
        return euler_integrate(
            lambda input_x_t, current_timestep: self.denoise_step(prefix, input_x_t, current_timestep),
            noise, num_steps, rtc_processor=self.rtc_processor, rtc_enabled=self._rtc_enabled() and mode == "guided",
            inference_delay=kwargs.get("inference_delay"), prev_chunk_left_over=kwargs.get("prev_chunk_left_over"),
            execution_horizon=kwargs.get("execution_horizon"), hard_prefix=hard, hard_prefix_mask=mask)


class FlowPolicy:
    """PI0Policy's inference interface around a FlowModel."""

    def __init__(self, model: FlowModel, action_dim: int, n_action_steps: int = 5):
        self.model = model
        self.action_dim = action_dim
        self.n_action_steps = n_action_steps
        self.reset()

    def reset(self):
        self._action_queue = collections.deque(maxlen=self.n_action_steps)

    @torch.no_grad()
    def select_action(self, batch):
        assert not self.model._rtc_enabled(), "RTC is not supported for select_action, use it with predict_action_chunk"
        if len(self._action_queue) == 0:
            actions = self.predict_action_chunk(batch)[:, : self.n_action_steps]
            self._action_queue.extend(actions.transpose(0, 1))
        return self._action_queue.popleft()

    @torch.no_grad()
    def predict_action_chunk(self, batch, **kwargs):
        actions = self.model.sample_actions(batch["observation.state"], **kwargs)
        return actions[:, :, : self.action_dim]


def guidance_weight(time: float, max_weight: float) -> float:
    """RTC's guidance weight at solver time `time`, written from its formula (τ = 1 − time)."""
    tau = 1.0 - time
    if tau == 0.0:
        return max_weight
    return min((1.0 - tau) / tau * ((1.0 - tau) ** 2 + tau ** 2) / (1.0 - tau) ** 2, max_weight)


def linear_prefix_weights(delay: int, horizon: int, total: int):
    """LINEAR prefix weights written from their definition: 1 on the first `delay` rows, then
    linearly down to (not including) 0 until `horizon`, 0 after."""
    weights = []
    ramp = horizon - delay
    for row in range(total):
        if row < delay:
            weights.append(1.0)
        elif row < horizon:
            weights.append(1.0 - (row - delay + 1) / (ramp + 1))
        else:
            weights.append(0.0)
    return weights

