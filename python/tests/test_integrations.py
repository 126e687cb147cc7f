"""The drop-in integrations on the torch mixture mock (no bank needed here).

- the mock's velocity is the exact mixture field: its Euler samples land on the modes;
- openpi: the wrapped denoise_step, run by the model's own openpi-style while loop, gives
  the chunk of an independent guided Euler loop A ← A − Δt (v + g) written here with
  numpy guidance; unguided calls are bit-identical to the unwrapped model;
- LeRobot: euler_integrate (LeRobot's loop, copied below from
  lerobot/policies/common/flow_matching.py without its RTC branches) with a wrapped
  denoise_fn, and with guide_euler_integrate on a module, gives the same chunk;
- the hook reconstructs the loop's final chunk exactly;
- a compiled-before-wrapping model (a loop that never calls the wrapper) is detected;
- with the bank down, TraceFlowPolicy runs the base policy within the retrieval deadline.
"""

import types

import numpy as np
import pytest
import torch

from traceflow.guidance import GuidanceConfig, NumpyGuidance
from traceflow.integrations import GuidanceHook, guide_euler_integrate, guide_openpi_model, guided_velocity
from traceflow.mock import Mixture, MixtureFlowModel, mixture_velocity
from traceflow.torch import TorchGuidance

H, D, DR = 10, 8, 3


def lerobot_euler_integrate(denoise_fn, noise, num_steps):
    """LeRobot's loop (flow_matching.euler_integrate) without real-time chunking."""
    bsize = noise.shape[0]
    device = noise.device
    dt = -1.0 / num_steps
    x_t = noise
    for step in range(num_steps):
        time = 1.0 + step * dt
        time_tensor = torch.tensor(time, dtype=torch.float32, device=device).expand(bsize)

        def denoise_step_partial_call(input_x_t, current_timestep=time_tensor):
            return denoise_fn(input_x_t, current_timestep)

        v_t = denoise_step_partial_call(x_t)
        x_t = x_t + dt * v_t
    return x_t


def _setup_rng(seed=0, mode="bounded"):
    """The mixture, windows and noise of _setup, with the generator and the mode means
    (test_lerobot.py draws more from them)."""
    rng = np.random.default_rng(seed)
    means = np.zeros((3, H, D), np.float32)
    means[:, :, :DR] = rng.normal(size=(3, H, DR))
    mixture = Mixture(means, [1.0, 1.0, 1.0], 0.05)
    # Success windows near mode 2, failures near mode 0: guidance pulls toward mode 2.
    success = (means[2] + 0.05 * rng.normal(size=(6, H, D))).astype(np.float32)
    success[:, :, DR:] = 0.0
    failure = (means[0] + 0.05 * rng.normal(size=(4, H, D))).astype(np.float32)
    failure[:, :, DR:] = 0.0
    config = GuidanceConfig(mode=mode, lambda_max=1.0, sigma_pos=1.0, sigma_neg=1.0)
    kw = dict(success_windows=success, success_similarities=rng.uniform(0.5, 1.0, 6), failure_windows=failure,
              robot_dim=DR)
    noise = torch.from_numpy(rng.normal(size=(1, H, D)).astype(np.float32))
    return rng, means, mixture, config, kw, noise


def _setup(seed=0, mode="bounded"):
    return _setup_rng(seed, mode)[2:]


def _reference_loop(mixture, config, kw, noise, steps=10):
    """SPEC §2.5 written independently: A ← A − Δt (v + g) at t_k = (steps − k)/steps."""
    field = NumpyGuidance(config, **kw)
    prefix = mixture.as_prefix(1, "cpu")
    a = noise[0].numpy().astype(np.float32)
    for k in range(steps):
        t = (steps - k) / steps
        v = mixture_velocity(torch.from_numpy(a)[None], torch.tensor([t]), prefix)[0].numpy()
        a = (a - (1.0 / steps) * (v + field.compute(a, t, v))).astype(np.float32)
    return a


def test_mock_samples_the_mixture():
    rng = np.random.default_rng(5)
    means = rng.normal(size=(3, H, D)).astype(np.float32)
    model = MixtureFlowModel(H, D, Mixture(means, [0.5, 0.3, 0.2], 0.03))
    x = model.sample_actions("cpu", {}, noise=torch.from_numpy(rng.normal(size=(600, H, D)).astype(np.float32)),
                             num_steps=50).numpy()
    d2 = ((x[:, None] - means[None]) ** 2).sum((2, 3))
    nearest = d2.argmin(1)
    # Every sample sits on a mode (within a few mode widths over H·D dims) in the right proportions.
    assert np.sqrt(d2.min(1)).max() < 0.03 * np.sqrt(H * D) * 2.0
    fractions = np.bincount(nearest, minlength=3) / len(nearest)
    assert np.allclose(fractions, [0.5, 0.3, 0.2], atol=0.06), fractions


@pytest.mark.parametrize("mode", ["bounded", "direct"])
def test_openpi_wrapper_equals_the_guided_euler_loop(mode):
    mixture, config, kw, noise = _setup(mode=mode)
    model = MixtureFlowModel(H, D, mixture)
    base = model.sample_actions("cpu", {}, noise=noise.clone())
    hook = guide_openpi_model(model)
    assert guide_openpi_model(model) is hook  # idempotent
    with hook.installed(None):
        unguided = model.sample_actions("cpu", {}, noise=noise.clone())
    assert torch.equal(unguided, base)
    with hook.installed(TorchGuidance(config, **kw)):
        guided = model.sample_actions("cpu", {}, noise=noise.clone())
        final = hook.final_chunk()
    assert hook.steps == 10
    reference = _reference_loop(mixture, config, kw, noise)
    assert np.abs(guided[0].numpy() - reference).max() < 1e-4
    assert np.abs(guided[0].numpy() - base[0].numpy()).max() > 1e-2  # guidance did something
    assert torch.all(guided[0, :, DR:] == base[0, :, DR:])            # padded columns untouched
    assert torch.allclose(final, guided, atol=1e-6)


def test_lerobot_wrappers_equal_the_openpi_wrapper():
    mixture, config, kw, noise = _setup(seed=1)
    prefix = mixture.as_prefix(1, "cpu")
    guidance = TorchGuidance(config, **kw)

    def denoise_fn(x_t, timestep):
        return mixture_velocity(x_t, timestep, prefix)

    wrapped = lerobot_euler_integrate(guided_velocity(denoise_fn, guidance), noise.clone(), 10)
    module = types.SimpleNamespace(euler_integrate=lerobot_euler_integrate)
    hook = guide_euler_integrate(module)
    with hook.installed(guidance):
        patched = module.euler_integrate(denoise_fn, noise.clone(), 10)
    with hook.installed(None):
        unguided = module.euler_integrate(denoise_fn, noise.clone(), 10)
    model = MixtureFlowModel(H, D, mixture)
    openpi_hook = guide_openpi_model(model)
    with openpi_hook.installed(guidance):
        openpi = model.sample_actions("cpu", {}, noise=noise.clone())
    assert torch.allclose(wrapped, openpi, atol=1e-5)
    assert torch.equal(wrapped, patched)
    assert torch.allclose(unguided, lerobot_euler_integrate(denoise_fn, noise.clone(), 10), atol=0)
    assert (wrapped - unguided).abs().max() > 1e-3


def test_guidance_is_exactly_zero_below_t_cut_inside_the_loop():
    mixture, config, kw, noise = _setup(seed=2)
    guidance = TorchGuidance(config, **kw)
    seen = []

    class Recorder:
        def __call__(self, x_t, t, v):
            g = guidance(x_t, t, v)
            seen.append((float(t.reshape(-1)[0]), float(g.abs().max())))
            return g

    model = MixtureFlowModel(H, D, mixture)
    hook = guide_openpi_model(model)
    with hook.installed(Recorder()):
        model.sample_actions("cpu", {}, noise=noise)
    assert len(seen) == 10
    for t, g in seen:
        assert (g == 0.0) == (t <= config.t_cut + 1e-6), (t, g)


def test_a_loop_that_bypasses_the_wrapper_is_reported():
    from traceflow.integrations import TraceFlowPolicy
    from traceflow.mock import MockPolicy

    policy = MockPolicy.demo(horizon=H, dim=D, robot_dim=DR)

    class Compiled:  # a policy whose sampling no longer goes through model.denoise_step
        metadata = {}
        _model = policy._model

        def infer(self, obs):
            return {"actions": np.zeros((H, DR), np.float32)}

    wrapper = TraceFlowPolicy(Compiled(), None)
    with pytest.raises(RuntimeError, match="denoise_step"):
        wrapper.infer({})
    out = TraceFlowPolicy(policy, None).infer({"prompt": "p"})
    assert out["actions"].shape == (H, DR) and out["traceflow"]["guided"] is False


def test_hook_final_chunk_with_batch_times():
    hook = GuidanceHook()
    with hook.installed(None):
        x = torch.ones(2, 3, 4)
        hook.apply(x, torch.tensor([0.1, 0.1]), torch.full((2, 3, 4), 2.0))
        assert torch.allclose(hook.final_chunk(), torch.full((2, 3, 4), 0.8))
        # LeRobot's hard prefix: B × H times whose prefix rows are 0. Those rows hold the clamped
        # prefix and the loop clamps them again after its step: x_0 = x_last there (issue 30:
        # the solver time of the whole batch row gave them x_last − t·v).
        hook.apply(x, torch.tensor([[0.0, 0.1, 0.1], [0.0, 0.0, 0.1]]), torch.full((2, 3, 4), 2.0))
        expected = torch.full((2, 3, 4), 0.8)
        expected[0, 0] = expected[1, :2] = 1.0
        assert torch.allclose(hook.final_chunk(), expected)


def test_guidance_with_lerobot_prefix_times_uses_the_solver_time():
    mixture, config, kw, noise = _setup(seed=4)
    guidance = TorchGuidance(config, **kw)
    x = noise.expand(2, -1, -1).clone()
    v = torch.ones_like(x)
    rows = torch.tensor([[0.0] * 3 + [0.8] * (H - 3), [0.8] * H])
    assert torch.allclose(guidance(x, rows, v), guidance(x, torch.tensor([0.8, 0.8]), v))


def test_traceflow_policy_with_the_bank_down_runs_unguided_within_the_deadline():
    """SPEC §10 through the Python path: no bank at the endpoint, every query runs the base
    policy (same chunk as without a sidecar), says why, and returns promptly."""
    import time

    import traceflow
    from conftest import free_port
    from traceflow.integrations import TraceFlowPolicy
    from traceflow.mock import MockPolicy

    sidecar = traceflow.Sidecar.from_json({
        "endpoint": f"tcp://127.0.0.1:{free_port()}", "bank": "absent", "task": "t", "deadline_ms": 20,
        "session_deadline_ms": 50, "chunk": {"horizon": H, "dim": D, "robot_dim": DR}})
    guided = TraceFlowPolicy(MockPolicy.demo(horizon=H, dim=D, robot_dim=DR), sidecar,
                             head_input_fn=lambda obs: obs["observation/state"])
    plain = TraceFlowPolicy(MockPolicy.demo(horizon=H, dim=D, robot_dim=DR), None)
    noise = np.random.default_rng(9).normal(size=(H, D)).astype(np.float32)
    for q in range(3):
        obs = {"observation/state": np.ones(4, np.float32), "mock/noise": noise, "traceflow/episode": "e",
               "traceflow/n_exec": 0 if q == 0 else 5}
        start = time.monotonic()
        reply = guided.infer(obs)
        retrieval_ms = reply["traceflow"]["retrieval_ms"]
        assert reply["traceflow"]["guided"] is False and reply["traceflow"]["reason"] in ("unavailable", "deadline")
        # The first query opens the session inside its own deadline (the episode began without
        # waiting, docs/python.md): it waits the deadline, in wall time on shared CI cores.
        assert retrieval_ms <= 20 + (15 if q == 0 else 5), (q, retrieval_ms)
        assert time.monotonic() - start < 5.0
        base = plain.infer({k: v for k, v in obs.items() if not k.startswith("traceflow/")})
        assert np.array_equal(reply["actions"], base["actions"])
    end = guided.infer({"traceflow/control": "end_episode", "traceflow/n_exec": 5})
    assert end["traceflow"]["ended"] is True


def _policy_on(endpoint, deadline_ms=20, session_deadline_ms=1000):
    import traceflow
    from traceflow.integrations import TraceFlowPolicy
    from traceflow.mock import MockPolicy

    sidecar = traceflow.Sidecar.from_json({
        "endpoint": endpoint, "bank": "b", "task": "t", "deadline_ms": deadline_ms,
        "session_deadline_ms": session_deadline_ms, "chunk": {"horizon": H, "dim": D, "robot_dim": DR}})
    policy = TraceFlowPolicy(MockPolicy.demo(horizon=H, dim=D, robot_dim=DR), sidecar,
                             token_fn=lambda obs: obs["key"])
    return sidecar, policy


def _obs(key, episode, n_exec, **extra):
    obs = {"key": np.asarray(key, np.float32), "mock/noise": np.zeros((H, D), np.float32),
           "traceflow/episode": episode, "traceflow/n_exec": n_exec}
    obs.update(extra)
    return obs


def test_the_first_infer_of_an_episode_keeps_the_query_deadline_with_the_bank_unreachable():
    """Issue 25: the first infer of an episode opened the session inside the call and waited
    the session deadline when the bank was unreachable (1003 ms with a 1 s session deadline
    at a 20 ms query deadline), also for the next episode. Now the session opens inside the
    first query's own deadline."""
    import time

    from conftest import free_port

    sidecar, policy = _policy_on(f"tcp://127.0.0.1:{free_port()}")
    key = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
    for episode in ("e1", "e2"):
        for q in range(2):
            start = time.monotonic()
            reply = policy.infer(_obs(key, episode, 0 if q == 0 else 3))
            took_ms = (time.monotonic() - start) * 1000.0
            assert reply["traceflow"]["guided"] is False
            assert took_ms < 20 + 150, (episode, q, took_ms)  # the deadline, plus the policy and CI noise
        policy.infer({"traceflow/control": "end_episode", "traceflow/n_exec": 3})


def test_a_query_that_begins_an_episode_ends_the_last_one_within_the_query_deadline(server, client):
    """Issue 25: a request that begins a new episode ends the open one inside the query; that
    end (flush and close) waited up to the session deadline (1 s here) when the bank hung.
    Now it is bounded by the query deadline: the steps it could not flush are missing from
    that episode (its label would mark it truncated), and the query keeps its budget."""
    import time

    from conftest import make_bank, unit_keys

    rng = np.random.default_rng(6)
    keys = unit_keys(rng, 20, 4)
    make_bank(client, "b", key_dim=4, action_dim=DR, stride=2, traces=[
        {"success": True, "keys": keys, "actions": rng.standard_normal((20, DR)).astype(np.float32)}], task="t")
    sidecar, policy = _policy_on(server.endpoint, deadline_ms=20, session_deadline_ms=1000)
    policy.infer(_obs(keys[0], "e1", 0))
    assert sidecar.session_id != 0
    server.pause()  # the bank hangs: connected, never answering
    try:
        for episode, n_exec in (("e1", 3), ("e2", 0), ("e2", 3)):
            start = time.monotonic()
            reply = policy.infer(_obs(keys[1], episode, n_exec))
            took_ms = (time.monotonic() - start) * 1000.0
            assert reply["traceflow"]["guided"] is False
            # the ended episode's flush and close, then the new session's open: each inside
            # the query's 20 ms, plus the policy and CI noise; never the 1 s session deadline
            assert took_ms < 3 * 20 + 250, (episode, n_exec, took_ms)
        assert policy.last_episode_error.startswith("end_episode:")
    finally:
        server.resume()


def test_a_first_request_whose_inference_fails_after_retrieval_leaves_no_episode(server, client):
    """Issue 25: the first request's retrieve opened the session (a pending episode on the
    bank), the policy's inference then failed, the connection ended with 0 steps recorded,
    and the 0-step episode stayed on the bank. The bank now discards a recording session's
    episode that has no step when the session closes."""
    import traceflow
    from conftest import make_bank, unit_keys
    from traceflow.integrations import TraceFlowPolicy
    from traceflow.mock import MockPolicy

    rng = np.random.default_rng(8)
    keys = unit_keys(rng, 20, 4)
    make_bank(client, "b", key_dim=4, action_dim=DR, stride=2, traces=[
        {"success": True, "keys": keys, "actions": rng.standard_normal((20, DR)).astype(np.float32)}], task="t")
    inner = MockPolicy.demo(horizon=H, dim=D, robot_dim=DR)

    class Failing:
        metadata = inner.metadata

        def infer(self, obs):
            raise RuntimeError("the model failed")

    sidecar = traceflow.Sidecar.from_json({
        "endpoint": server.endpoint, "bank": "b", "task": "t", "deadline_ms": 500, "session_deadline_ms": 2000,
        "chunk": {"horizon": H, "dim": D, "robot_dim": DR}})
    policy = TraceFlowPolicy(Failing(), sidecar, model=inner._model, token_fn=lambda obs: obs["key"])
    with pytest.raises(RuntimeError):
        policy.infer(_obs(keys[0], "a", 0))
    assert sidecar.session_id != 0 and sidecar.episode_id != 0  # the retrieve opened it
    assert len(client.list_episodes(bank="b").episodes) == 1
    policy.close()  # the connection ends (traceflow.serve closes its policy)
    assert len(client.list_episodes(bank="b").episodes) == 0


def test_a_wrong_size_key_before_any_session_is_refused_and_leaves_no_episode(server, client):
    """Issue 25: before any session has told the bank's sizes, check_input cannot judge a
    key's size; the first request's own session does, and that request used to run unguided
    (invalid_input) on an episode that could never be recorded. Now it is refused as any bad
    key is, and the episode its session opened (no step) is gone when the session closes."""
    import traceflow
    from conftest import make_bank, unit_keys

    rng = np.random.default_rng(9)
    keys = unit_keys(rng, 20, 4)
    make_bank(client, "b", key_dim=4, action_dim=DR, stride=2, traces=[
        {"success": True, "keys": keys, "actions": rng.standard_normal((20, DR)).astype(np.float32)}], task="t")
    sidecar, policy = _policy_on(server.endpoint, deadline_ms=500)
    wrong = np.array([0.6, 0.8, 0.0], np.float32)  # a unit token of 3 floats; the bank's are 4
    with pytest.raises(traceflow.TraceFlowError) as refused:
        policy.infer(_obs(wrong, "a", 0))
    assert refused.value.code() == "INVALID_ARGUMENT" and "key_dim 4" in refused.value.details()
    policy.close()
    assert len(client.list_episodes(bank="b").episodes) == 0
    # The next request with a good key is served, guided, on a new episode.
    assert policy.infer(_obs(keys[0], "b", 0))["traceflow"]["guided"]


def test_a_request_is_checked_before_it_changes_the_episode(server, client):
    """Issue 25: TraceFlowPolicy closed the open episode or opened a new one before it found
    that the same request was invalid, and a connection whose first request failed left a
    0-step episode. Now every part of a request is checked first."""
    import traceflow
    from conftest import make_bank, unit_keys

    rng = np.random.default_rng(4)
    keys = unit_keys(rng, 20, 4)
    make_bank(client, "b", key_dim=4, action_dim=DR, stride=2, traces=[
        {"success": True, "keys": keys, "actions": rng.standard_normal((20, DR)).astype(np.float32)}], task="t")
    sidecar, policy = _policy_on(server.endpoint, deadline_ms=500)
    # A first request that fails leaves no episode on the bank.
    for bad in (_obs(keys[0] * 2.0, "a", 0), _obs(keys[0], "a", -1), _obs(keys[0], "a", 0, **{"traceflow/guidance": "x"})):
        with pytest.raises((ValueError, traceflow.TraceFlowError)):
            policy.infer(bad)
    assert sidecar.episode_id == 0 and len(client.list_episodes(bank="b").episodes) == 0
    assert policy.infer(_obs(keys[0], "a", 0))["traceflow"]["guided"]
    episode = sidecar.episode_id
    assert episode != 0
    # A request for a new episode that is invalid leaves episode "a" open and untouched.
    bad_new = [
        _obs(keys[1], "b", 0, **{"traceflow/guidance": "maybe"}),
        _obs(np.zeros(4), "b", 0),
        _obs(keys[1][:3], "b", 0),
        _obs(keys[1], "b", 2, **{"traceflow/executed_actions": np.full((2, DR), np.nan, np.float32)}),
    ]
    for bad in bad_new:
        with pytest.raises((ValueError, traceflow.TraceFlowError)):
            policy.infer(bad)
        assert sidecar.episode_id == episode and sidecar.session_id != 0
    # end_episode with NaN rows is refused like retrieve: nothing changes.
    with pytest.raises((ValueError, traceflow.TraceFlowError)):
        policy.infer({"traceflow/control": "end_episode", "traceflow/n_exec": 2,
                      "traceflow/executed_actions": np.full((2, DR), np.nan, np.float32)})
    assert sidecar.session_id != 0
    assert policy.infer(_obs(keys[1], "a", 3))["traceflow"]["guided"]
    end = policy.infer({"traceflow/control": "end_episode", "traceflow/n_exec": 2})
    assert end["traceflow"]["episode_id"] == episode and "error" not in end["traceflow"]
    assert sidecar.recorded_steps == 5 and sidecar.counters()["episodes_abandoned"] == 0
    assert [e.length for e in client.list_episodes(bank="b").episodes] == [5]

# --- issue 30, item 2: torch.compile as openpi ships it ----------------------------------------

def dynamo_compiled(fn):
    """Shaped as torch 2.x's torch.compile(fn) of a function or bound method
    (torch/_dynamo/eval_frame.py, _TorchDynamoContext.__call__): a functools.wraps(fn)
    function carrying `_torchdynamo_inline` and `_torchdynamo_orig_callable` (both fn) and
    `get_compiler_config`. Calling it runs fn, which is what dynamo does with openpi's
    sample_actions: its tensor while-condition is a graph break in a loop, on which dynamo
    skips the frame and runs it eagerly (nested calls still compiled)."""
    import functools

    @functools.wraps(fn)
    def _fn(*args, **kwargs):
        return fn(*args, **kwargs)

    _fn._torchdynamo_inline = fn
    _fn._torchdynamo_orig_callable = fn
    _fn.get_compiler_config = lambda: None
    return _fn


def dynamo_disabled(fn, calls=None):
    """Shaped as torch.compiler.disable(fn) (DisableContext.__call__): functools.wraps(fn),
    `_torchdynamo_disable` True, `_torchdynamo_orig_callable` fn; counts calls in `calls`."""
    import functools

    @functools.wraps(fn)
    def _fn(*args, **kwargs):
        if calls is not None:
            calls.append(1)
        return fn(*args, **kwargs)

    _fn._torchdynamo_disable = True
    _fn._torchdynamo_orig_callable = fn
    return _fn


class CompiledInInit(MixtureFlowModel):
    """The tail of openpi's PI0Pytorch.__init__ (openpi 15a9616):
    `if config.pytorch_compile_mode is not None: self.sample_actions = torch.compile(self.sample_actions, mode=...)`."""

    def __init__(self, horizon, dim, mixture, mode="max-autotune"):
        super().__init__(horizon, dim, mixture)
        self.config = types.SimpleNamespace(action_horizon=horizon, action_dim=dim, pytorch_compile_mode=mode)
        if mode is not None:
            self.sample_actions = dynamo_compiled(self.sample_actions)


def test_openpi_sample_actions_compiled_in_init_is_guided():
    mixture, config, kw, noise = _setup(seed=11)
    model = CompiledInInit(H, D, mixture)
    compiled = model.sample_actions
    base = model.sample_actions("cpu", {}, noise=noise.clone())
    hook = guide_openpi_model(model)
    assert hook.compiled_sample_actions is True and hook.compile_mode == "max-autotune"
    assert model.sample_actions is compiled  # kept compiled: nothing recompiled or uncompiled
    with hook.installed(None):
        assert torch.equal(model.sample_actions("cpu", {}, noise=noise.clone()), base)
    with hook.installed(TorchGuidance(config, **kw)):
        guided = model.sample_actions("cpu", {}, noise=noise.clone())
    assert hook.steps == 10
    assert np.abs(guided[0].numpy() - _reference_loop(mixture, config, kw, noise)).max() < 1e-4
    plain = guide_openpi_model(MixtureFlowModel(H, D, mixture))
    assert plain.compiled_sample_actions is False and plain.compile_mode is None


def test_openpi_compiled_forms_that_cannot_be_guided_are_refused():
    from traceflow.integrations.openpi import compiled_original

    mixture, config, kw, noise = _setup(seed=12)
    model = MixtureFlowModel(H, D, mixture)

    def traced(device, observation, noise=None, num_steps=10):  # a graph that inlined the class's denoise_step
        x, prefix = noise, mixture.as_prefix(noise.shape[0], device)
        for k in range(num_steps):
            x = x - (1.0 / num_steps) * MixtureFlowModel.denoise_step(model, None, None, prefix, x,
                                                                       torch.tensor([1.0 - k / num_steps]))
        return x

    model.sample_actions = dynamo_compiled(traced)
    assert compiled_original(model.sample_actions) is traced
    with pytest.raises(ValueError, match="pytorch_compile_mode=None"):
        guide_openpi_model(model)
    assert "denoise_step" not in model.__dict__  # nothing was wrapped

    class OptimizedModule(torch.nn.Module):  # torch.compile(model): torch/_dynamo/eval_frame.py's class
        def __init__(self, mod):
            super().__init__()
            self._orig_mod = mod

    with pytest.raises(ValueError, match="OptimizedModule"):
        guide_openpi_model(OptimizedModule(MixtureFlowModel(H, D, mixture)))
    # A torch.compiler.disable'd sample_actions is not compiled: guided as usual.
    eager = MixtureFlowModel(H, D, mixture)
    eager.sample_actions = dynamo_disabled(eager.sample_actions)
    hook = guide_openpi_model(eager)
    assert hook.compiled_sample_actions is False
    with hook.installed(TorchGuidance(config, **kw)):
        eager.sample_actions("cpu", {}, noise=noise.clone())
    assert hook.steps == 10


def test_the_guidance_step_runs_outside_torch_compile(monkeypatch):
    """With a torch that has torch.compiler (here a stand-in of its `disable`), every wrapper
    calls the guidance through a disabled function: dynamo graph-breaks there and runs it
    eagerly, so the query's guidance object is never part of a compiled graph's guards."""
    from traceflow.integrations.openpi import compiled_original

    calls = []
    monkeypatch.setattr(torch, "compiler", types.SimpleNamespace(disable=lambda fn: dynamo_disabled(fn, calls)),
                        raising=False)
    mixture, config, kw, noise = _setup(seed=13)
    model = CompiledInInit(H, D, mixture)
    hook = guide_openpi_model(model)
    assert hook.apply._torchdynamo_disable is True and compiled_original(hook.apply) is None
    with hook.installed(TorchGuidance(config, **kw)):
        guided = model.sample_actions("cpu", {}, noise=noise.clone())
    assert len(calls) == hook.steps == 10
    assert np.abs(guided[0].numpy() - _reference_loop(mixture, config, kw, noise)).max() < 1e-4
    calls.clear()
    velocity = guided_velocity(lambda x, t: mixture_velocity(x, t, mixture.as_prefix(1, "cpu")), TorchGuidance(config, **kw))
    lerobot_euler_integrate(velocity, noise.clone(), 10)
    assert len(calls) == 10

# --- issue 30, item 4: TraceFlowPolicy's reset(), noise, openpi's device attribute -------------

class OpenpiLikePolicy:
    """openpi's Policy for a PyTorch model, as far as TraceFlow meets it: the model as
    `_model`, `_pytorch_device`, `_sample_actions = model.sample_actions` taken at
    construction, `infer(obs, *, noise=None)` (H × d noise gets a batch dimension)."""

    metadata = {}

    def __init__(self, model, device="cpu"):
        self._model = model
        self._pytorch_device = device
        self._sample_actions = model.sample_actions
        self.resets = 0

    def infer(self, obs, *, noise=None):
        kwargs = {}
        if noise is not None:
            noise = torch.from_numpy(noise).to(self._pytorch_device)
            kwargs["noise"] = noise[None] if noise.ndim == 2 else noise
        actions = self._sample_actions(self._pytorch_device, obs, **kwargs)
        return {"actions": np.asarray(actions[0, :, :DR].detach().cpu())}

    def reset(self):
        self.resets += 1


def test_traceflow_policy_passes_noise_and_finds_openpis_device():
    from traceflow.integrations import TraceFlowPolicy
    from traceflow.mock import MockPolicy

    rng = np.random.default_rng(14)
    n1, n2 = (rng.normal(size=(H, D)).astype(np.float32) for _ in range(2))
    wrapped = TraceFlowPolicy(MockPolicy.demo(horizon=H, dim=D, robot_dim=DR), None)
    a1 = wrapped.infer({"prompt": "p"}, noise=n1)["actions"]
    assert np.array_equal(a1, wrapped.infer({"prompt": "p", "mock/noise": n1})["actions"])
    assert np.abs(a1 - wrapped.infer({"prompt": "p"}, noise=n2)["actions"]).max() > 1e-3
    # openpi's Policy (compiled in __init__, _sample_actions taken before the wrap): noise through
    # infer(obs, noise=...) into sample_actions, guided steps counted.
    mixture, config, kw, _ = _setup(seed=14)
    model = CompiledInInit(H, D, mixture)
    openpi_like = OpenpiLikePolicy(model)
    guided = TraceFlowPolicy(openpi_like, None)
    out = guided.infer({}, noise=n1)
    expected = model.sample_actions("cpu", {}, noise=torch.from_numpy(n1)[None])[0, :, :DR].numpy()
    assert np.array_equal(out["actions"], expected)
    # The device: the model's parameters, else openpi's _pytorch_device, else _device.
    assert TraceFlowPolicy(OpenpiLikePolicy(MixtureFlowModel(H, D, mixture), device="meta"), None).device == "meta"
    assert str(TraceFlowPolicy(MockPolicy.demo(horizon=H, dim=D, robot_dim=DR), None).device) == "cpu"
    with_params = MixtureFlowModel(H, D, mixture)
    with_params.proj = torch.nn.Linear(2, 2).to("meta")
    assert TraceFlowPolicy(OpenpiLikePolicy(with_params, device="cpu"), None).device == torch.device("meta")


def test_reset_ends_the_episode_and_the_next_infer_begins_a_new_one(server, client):
    """openpi's runtime calls policy.reset() before every episode. TraceFlowPolicy.reset ends
    the open episode (recorded, within the session deadline), the next infer begins a new one
    at n_exec 0, and the wrapped policy is reset too."""
    import traceflow
    from conftest import make_bank, unit_keys
    from traceflow.integrations import TraceFlowPolicy
    from traceflow.mock import MockPolicy

    rng = np.random.default_rng(15)
    keys = unit_keys(rng, 20, 4)
    make_bank(client, "b", key_dim=4, action_dim=DR, stride=2, traces=[
        {"success": True, "keys": keys, "actions": rng.standard_normal((20, DR)).astype(np.float32)}], task="t")
    inner = MockPolicy.demo(horizon=H, dim=D, robot_dim=DR)
    resets = []
    inner.reset = lambda: resets.append(1)
    sidecar = traceflow.Sidecar.from_json({
        "endpoint": server.endpoint, "bank": "b", "task": "t", "deadline_ms": 500, "session_deadline_ms": 2000,
        "chunk": {"horizon": H, "dim": D, "robot_dim": DR}})
    policy = TraceFlowPolicy(inner, sidecar, token_fn=lambda obs: obs["key"], replan_interval=4)
    obs = {"key": keys[0], "mock/noise": np.zeros((H, D), np.float32)}  # no traceflow/* key: one stream
    for _ in range(3):
        assert policy.infer(obs)["traceflow"]["guided"]  # n_exec 0, 4, 4
    first = sidecar.episode_id
    policy.reset()
    assert resets == [1]
    assert [e.length for e in client.list_episodes(bank="b").episodes] == [8]
    assert policy.infer(obs)["traceflow"]["episode_id"] != first  # a new episode, n_exec 0
    policy.infer(obs)                                            # n_exec 4
    policy.reset()
    policy.reset()  # nothing open: only the wrapped policy is reset
    assert resets == [1, 1, 1]
    assert sorted(e.length for e in client.list_episodes(bank="b").episodes) == [4, 8]
