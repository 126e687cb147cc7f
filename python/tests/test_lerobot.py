"""LeRobot (issue 30, item 4) on a stand-in shaped as lerobot 7427f31 (lerobot_standin.py):

- `predict_action_chunk` with `guide_euler_integrate` gives the guided Euler loop of SPEC §2.5;
  `select_action` samples only when its queue is empty (a query's guidance is not used on
  the queued steps) and refuses RTC, which is why the docs use predict_action_chunk;
- RTC guided mode: the loop integrates v_RTC + g(x_t, t, v_RTC), RTC's correction applied to
  the policy's own velocity as LeRobot applies it, checked against a loop written here from
  the formulas; a guided denoise_fn inside RTC (what guide_euler_integrate did before) gives
  the entangled v' − w W ⊙ (Y − x + t v'), v' = v + g, instead;
- the hook's final chunk is the loop's result, also on RTC rows and on trained mode's hard
  prefix rows (which hold the previous chunk's leftover exactly).
"""

import importlib.util
import itertools
import pathlib

import numpy as np
import pytest
import torch

from traceflow.guidance import NumpyGuidance
from traceflow.integrations import guide_euler_integrate, guided_velocity
from traceflow.integrations.hook import GuidanceHook
from traceflow.mock import mixture_velocity
from traceflow.torch import TorchGuidance

from test_integrations import _setup_rng

H, D, DR = 10, 8, 3
STEPS = 10
_copies = itertools.count()


def load_modeling():
    """A fresh copy of the stand-in modeling module (patching it stays within the test)."""
    path = pathlib.Path(__file__).with_name("lerobot_standin.py")
    spec = importlib.util.spec_from_file_location(f"lerobot_standin_{next(_copies)}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _setup(seed=0, mode="bounded"):
    # test_integrations.py's mixture and windows (the same H, D, DR), then the previous chunk.
    rng, means, mixture, config, kw, noise = _setup_rng(seed, mode)
    # The previous chunk's leftover (7 unexecuted rows, the action dims): near mode 1.
    prev = torch.from_numpy((means[1, 3:, :DR] + 0.1 * rng.normal(size=(7, DR)))[None].astype(np.float32))
    return mixture, config, kw, noise, prev


def _velocity(mixture, a, t):
    x = torch.from_numpy(a.astype(np.float32))[None]
    return mixture_velocity(x, torch.tensor([t], dtype=torch.float32), mixture.as_prefix(1, "cpu"))[0].numpy()


def _reference(modeling, mixture, config, kw, noise, prev=None, delay=0, horizon=0, max_weight=10.0,
               guided=True, entangled=False):
    """The loop written from the formulas, float64: x ← x + dt (v_RTC + g(x, t, v_RTC)) with
    v_RTC = v − w(t) W ⊙ (Y − (x − t v)) (LeRobot's correction: the weighted error); with
    `entangled`, RTC applied to v' = v + g(x, t, v) instead. No RTC when prev is None."""
    field = NumpyGuidance(config, **kw)
    if prev is not None:
        horizon = min(horizon, prev.shape[1])
        w_rows = np.asarray(modeling.linear_prefix_weights(delay, horizon, H))[:, None]
        y = np.zeros((H, D))
        y[: prev.shape[1], : prev.shape[2]] = prev[0].numpy()
    a = noise[0].numpy().astype(np.float64)
    dt = -1.0 / STEPS
    for k in range(STEPS):
        t = 1.0 + k * dt
        v = _velocity(mixture, a, t).astype(np.float64)

        def g(base):
            return field.compute(a.astype(np.float32), t, base.astype(np.float32)).astype(np.float64) if guided else 0.0

        if prev is None:
            total = v + g(v)
        elif entangled:
            v1 = v + g(v)
            total = v1 - modeling.guidance_weight(t, max_weight) * w_rows * (y - (a - t * v1))
        else:
            v_rtc = v - modeling.guidance_weight(t, max_weight) * w_rows * (y - (a - t * v))
            total = v_rtc + g(v_rtc)
        a = a + dt * total
    return a


def _policy(modeling, mixture, rtc=None):
    return modeling.FlowPolicy(modeling.FlowModel(mixture, num_steps=STEPS, rtc_config=rtc), action_dim=DR)


BATCH = {"observation.state": torch.zeros(1, 4)}


def test_predict_action_chunk_is_the_guided_euler_loop():
    modeling = load_modeling()
    mixture, config, kw, noise, _ = _setup(seed=1)
    policy = _policy(modeling, mixture)
    base = policy.predict_action_chunk(BATCH, noise=noise.clone())
    hook = guide_euler_integrate(modeling)
    assert guide_euler_integrate(modeling) is hook
    with hook.installed(None):
        assert torch.equal(policy.predict_action_chunk(BATCH, noise=noise.clone()), base)
    with hook.installed(TorchGuidance(config, **kw)):
        chunk = policy.predict_action_chunk(BATCH, noise=noise.clone())
        final = hook.final_chunk()
    assert hook.steps == STEPS and chunk.shape == (1, H, DR)
    reference = _reference(modeling, mixture, config, kw, noise)
    assert np.abs(chunk[0].numpy() - reference[:, :DR]).max() < 1e-4
    assert (chunk - base).abs().max() > 1e-3  # guidance did something (the tolerance above is 1e-4)
    assert torch.equal(final[..., :DR], chunk) and final.shape == (1, H, D)


def test_select_action_samples_only_when_its_queue_is_empty_and_refuses_rtc():
    """Why the docs use predict_action_chunk: select_action draws a chunk only when its queue
    is empty, so the guidance of a later query is never used, and it refuses RTC."""
    modeling = load_modeling()
    mixture, config, kw, noise, _ = _setup(seed=2)
    policy = _policy(modeling, mixture)
    hook = guide_euler_integrate(modeling)
    with hook.installed(TorchGuidance(config, **kw)):
        policy.select_action(BATCH)
        assert hook.steps == STEPS
    with hook.installed(TorchGuidance(config, **kw)):
        policy.select_action(BATCH)
        assert hook.steps == 0  # a queued action: nothing sampled, nothing guided
    rtc = _policy(modeling, mixture, modeling.RTCConfig())
    with pytest.raises(AssertionError, match="predict_action_chunk"):
        rtc.select_action(BATCH)


@pytest.mark.parametrize("mode", ["bounded", "direct"])
def test_rtc_guided_mode_adds_g_to_rtcs_own_velocity(mode):
    modeling = load_modeling()
    mixture, config, kw, noise, prev = _setup(seed=3, mode=mode)
    rtc = modeling.RTCConfig(execution_horizon=6, max_guidance_weight=10.0)
    policy = _policy(modeling, mixture, rtc)
    args = dict(inference_delay=3, prev_chunk_left_over=prev, execution_horizon=6)
    plain = policy.predict_action_chunk(BATCH, noise=noise.clone(), **args)     # LeRobot's RTC, no TraceFlow
    # The stand-in's RTC is the formula (W, w(t), the weighted error), within float32.
    rtc_only = _reference(modeling, mixture, config, kw, noise, prev, 3, 6, guided=False)
    assert np.abs(plain[0].numpy() - rtc_only[:, :DR]).max() < 1e-4
    # Before patching: a guided denoise_fn inside RTC is the entangled form.
    guidance = TorchGuidance(config, **kw)
    entangled = modeling.euler_integrate(
        guided_velocity(lambda x, t: mixture_velocity(x, t, mixture.as_prefix(1, "cpu")), guidance), noise.clone(),
        STEPS, rtc_processor=policy.model.rtc_processor, rtc_enabled=True, **args)
    entangled_ref = _reference(modeling, mixture, config, kw, noise, prev, 3, 6, entangled=True)
    assert np.abs(entangled[0].numpy() - entangled_ref).max() < 1e-4

    hook = guide_euler_integrate(modeling)
    with hook.installed(None):
        assert torch.equal(policy.predict_action_chunk(BATCH, noise=noise.clone(), **args), plain)
    with hook.installed(guidance):
        chunk = policy.predict_action_chunk(BATCH, noise=noise.clone(), **args)
        final = hook.final_chunk()
    assert hook.steps == STEPS
    composed = _reference(modeling, mixture, config, kw, noise, prev, 3, 6)
    assert np.abs(chunk[0].numpy() - composed[:, :DR]).max() < 1e-4
    assert (chunk - plain).abs().max() > 1e-2                           # guidance did something
    assert np.abs(composed - entangled_ref).max() > 1e-2                # and not what the entangled form does
    assert torch.equal(final[..., :DR], chunk)


def test_final_chunk_on_trained_modes_hard_prefix_rows():
    """pi05's RTC mode "trained": the prefix rows are clamped to the previous chunk's leftover
    and carry time 0. The hook's final chunk holds them exactly, from guide_euler_integrate
    (the loop's result) and from guided_velocity's reconstruction alike."""
    modeling = load_modeling()
    mixture, config, kw, noise, prev = _setup(seed=4)
    guidance = TorchGuidance(config, **kw)
    delay = 3
    hard, mask = modeling.trained_prefix(noise, prev, delay)

    own = GuidanceHook()
    with own.installed(guidance):
        result = modeling.euler_integrate(
            guided_velocity(lambda x, t: modeling.velocity(x, t, mixture.as_prefix(1, "cpu")), own), noise.clone(),
            STEPS, hard_prefix=hard, hard_prefix_mask=mask)
        reconstructed = own.final_chunk()
    assert torch.equal(result[0, :delay, :DR], prev[0, :delay])
    assert torch.allclose(reconstructed, result, atol=1e-6, rtol=0)

    policy = _policy(modeling, mixture, modeling.RTCConfig(mode="trained"))
    hook = guide_euler_integrate(modeling)
    with hook.installed(None):
        unguided = policy.predict_action_chunk(BATCH, noise=noise.clone(), inference_delay=delay,
                                               prev_chunk_left_over=prev)
    with hook.installed(guidance):
        chunk = policy.predict_action_chunk(BATCH, noise=noise.clone(), inference_delay=delay,
                                            prev_chunk_left_over=prev)
        final = hook.final_chunk()
    assert torch.equal(final[..., :DR], chunk) and torch.equal(chunk, result[..., :DR])
    assert torch.equal(chunk[0, :delay], prev[0, :delay]) and torch.equal(unguided[0, :delay], prev[0, :delay])
    assert (chunk[0, delay:] - unguided[0, delay:]).abs().max() > 1e-2
