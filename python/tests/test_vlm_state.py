"""The VLM state captured from the policy's own prefix pass (traceflow.integrations.vlm_state),
on the openpi stand-in (openpi_standin.py: openpi 15a9616's module tree and call order):

(a) the captured state equals an explicit second prefix pass on the same inputs (<= 1e-6
    relative), float32 and bf16 models, and a masked mean written independently;
(b) actions are bit-identical with the capture and the guidance hook installed, guidance off
    (bare model, TraceFlowPolicy without a sidecar, and against a bank with guidance "off");
(c) batches: each row equals that observation alone; padded prompt tokens and absent cameras
    change nothing;
(d) remove() leaves the model as it was;
(e) bad shapes and widths: clear errors;
and the timing: vlm_timing="first_step" retrieves with this query's state (the chunk equals
the one a user-written key of that state gives), "lag" with the previous query's.
"""

import numpy as np
import pytest
import torch

from openpi_standin import OpenpiPolicy, PI0Pytorch, Pi0Config, make_observation
from serving_support import HORIZON, KEY_DIM, ROBOT_DIM, make_bank, sidecar_config, write_head

from traceflow.integrations import TraceFlowPolicy, guide_openpi_model
from traceflow.integrations.vlm_state import VlmStateCapture, capture_vlm_state, masked_mean


@torch.no_grad()
def explicit_state(model, observation):
    """A second, explicit prefix pass (the model's own classes, not the capture) pooled by a
    masked mean in float64 written here: the reference."""
    images, img_masks, tokens, masks, _ = model._preprocess_observation(observation, train=False)
    embs, pad, att = type(model).embed_prefix(model, images, img_masks, tokens, masks)   # not the wrapper
    from openpi_standin import make_att_2d_masks
    att4 = model._prepare_attention_masks_4d(make_att_2d_masks(pad, att))
    (prefix_out, _), _ = model.paligemma_with_expert.forward(attention_mask=att4, position_ids=torch.cumsum(pad, 1) - 1,
                                                              past_key_values=None, inputs_embeds=[embs, None],
                                                              use_cache=True)
    rows = []
    for b in range(prefix_out.shape[0]):
        valid = prefix_out[b][pad[b]].double()
        rows.append(valid.mean(0))
    return torch.stack(rows), prefix_out, pad


def rel(a, b):
    a, b = torch.as_tensor(a).double(), torch.as_tensor(b).double()
    return float((a - b).abs().max() / b.abs().max())


def batch(config, seed=0):
    rng = np.random.default_rng(seed)
    return make_observation(config, rng.normal(size=(3, config.action_dim)), [6, 3, 1],
                            image_present=[[True, True], [True, False], [False, True]], seed=seed)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_captured_state_equals_an_explicit_second_pass(dtype):
    config = Pi0Config(dtype=dtype)
    model = PI0Pytorch(config)
    capture = capture_vlm_state(model)
    assert capture.path == "paligemma_with_expert.paligemma.language_model.norm" and capture.width == config.width
    obs = batch(config)
    model.sample_actions("cpu", obs, noise=torch.randn(3, config.action_horizon, config.action_dim))
    state = capture.state()
    assert state.shape == (3, config.width) and state.dtype == torch.float32 and not state.requires_grad
    assert capture.captures == 1  # the prefix pass only: the denoising passes never call that norm
    reference, prefix_out, pad = explicit_state(model, obs)
    assert prefix_out.dtype == (torch.bfloat16 if dtype == "bfloat16" else torch.float32)
    assert rel(state, reference) <= 1e-6
    assert torch.equal(state, masked_mean(prefix_out, pad))  # the same pass, the same pooling: equal bits
    assert capture.captures == 1  # the explicit pass (no embed_prefix wrapper) was not taken for a query


def test_actions_are_bit_identical_with_the_hooks_installed_and_guidance_off():
    config = Pi0Config()
    obs = batch(config, seed=4)
    noise = torch.randn(3, config.action_horizon, config.action_dim)
    bare = PI0Pytorch(config, seed=7).sample_actions("cpu", obs, noise=noise)
    model = PI0Pytorch(config, seed=7)
    hook = guide_openpi_model(model)
    capture = capture_vlm_state(model)
    with hook.installed(None):
        hooked = model.sample_actions("cpu", obs, noise=noise)
    assert torch.equal(bare, hooked) and capture.captured and hook.steps == 10


def test_batched_rows_equal_each_observation_alone_and_padding_is_ignored():
    config = Pi0Config()
    model = PI0Pytorch(config)
    capture = capture_vlm_state(model)
    obs = batch(config, seed=2)
    model.sample_actions("cpu", obs)
    batched = capture.state().clone()
    for b in range(3):
        one = type(obs)(images={k: v[b:b + 1] for k, v in obs.images.items()},
                        image_masks={k: v[b:b + 1] for k, v in obs.image_masks.items()}, state=obs.state[b:b + 1],
                        tokenized_prompt=obs.tokenized_prompt[b:b + 1],
                        tokenized_prompt_mask=obs.tokenized_prompt_mask[b:b + 1])
        model.sample_actions("cpu", one)
        assert rel(capture.state()[0], batched[b]) <= 1e-6
    # Padded prompt tokens and an absent camera's pixels: the state does not move.
    changed = type(obs)(images={k: v.clone() for k, v in obs.images.items()}, image_masks=obs.image_masks,
                        state=obs.state, tokenized_prompt=obs.tokenized_prompt.clone(),
                        tokenized_prompt_mask=obs.tokenized_prompt_mask)
    changed.tokenized_prompt[~obs.tokenized_prompt_mask] = 7
    changed.images["cam1"][1] += 3.0   # row 1 has no cam1
    changed.images["cam0"][2] -= 2.0   # row 2 has no cam0
    model.sample_actions("cpu", changed)
    assert rel(capture.state(), batched) <= 1e-6
    # ... while a valid token does move it (the check can fail).
    changed.tokenized_prompt[0, 0] = (int(changed.tokenized_prompt[0, 0]) + 1) % config.vocab
    model.sample_actions("cpu", changed)
    assert rel(capture.state()[0], batched[0]) > 1e-4


def test_remove_restores_the_model():
    model = PI0Pytorch(Pi0Config())
    norm = model.paligemma_with_expert.paligemma.language_model.norm
    capture = capture_vlm_state(model)
    assert capture_vlm_state(model) is capture and len(norm._forward_hooks) == 1
    assert "embed_prefix" in model.__dict__
    capture.remove()
    assert len(norm._forward_hooks) == 0 and "embed_prefix" not in model.__dict__
    assert not hasattr(model, "_traceflow_vlm_capture") and not capture.captured
    model.sample_actions("cpu", batch(Pi0Config()))
    assert capture.captures == 0
    with pytest.raises(RuntimeError, match="no prefix pass"):
        capture.state()
    again = capture_vlm_state(model)
    assert again is not capture
    model.sample_actions("cpu", batch(Pi0Config()))
    assert again.captures == 1


def test_bad_shapes_and_widths_are_refused_clearly():
    config = Pi0Config()
    model = PI0Pytorch(config)
    with pytest.raises(ValueError, match="prefix width is 16.*state_dim is 2048"):
        capture_vlm_state(model, state_dim=2048)
    with pytest.raises(ValueError, match="has none of the prefix norms"):
        capture_vlm_state(torch.nn.Linear(3, 3))
    with pytest.raises(ValueError, match="B × L × D"):
        masked_mean(torch.zeros(2, 16), torch.ones(2, 16, dtype=torch.bool))
    with pytest.raises(ValueError, match="prefix_pad_masks must be B × L = \\(2, 5\\)"):
        masked_mean(torch.zeros(2, 5, 16), torch.ones(2, 4, dtype=torch.bool))
    # The hook's own checks, as the norm hook meets them: a mask that does not fit the prefix
    # output, an output of another width than the head's, a non-tensor output.
    capture = capture_vlm_state(model)
    capture._on_prefix((torch.zeros(2, 5, 16), torch.ones(2, 4, dtype=torch.bool), None))
    with pytest.raises(ValueError, match="prefix_pad_masks must be B × L = \\(2, 5\\)"):
        capture._on_norm(capture.norm, (), (torch.zeros(2, 5, 16), None))
    capture._on_prefix((None, torch.ones(2, 5, dtype=torch.bool), None))
    with pytest.raises(ValueError, match="prefix output is \\(2, 5, 8\\), the head's state_dim is 16"):
        capture._on_norm(capture.norm, (), (torch.zeros(2, 5, 8), None))
    capture._on_prefix((None, torch.ones(2, 5, dtype=torch.bool), None))
    with pytest.raises(ValueError, match="not a tensor"):
        capture._on_norm(capture.norm, (), ("x", None))
    with pytest.raises(ValueError, match="must return \\(embs, pad_masks, att_masks\\)"):
        capture._on_prefix(torch.zeros(3))
    assert not capture.captured
    # Through the model: the same refusal leaves sample_actions with the message.
    capture.remove()
    original = PI0Pytorch.embed_prefix

    def other_mask(self, *args):
        embs, pad, att = original(self, *args)
        return embs, pad[:1], att[:1]  # B = 1 where the batch has 3 rows (broadcasts in the model)

    odd = type("OtherMaskPI0", (PI0Pytorch,), {"embed_prefix": other_mask})(config)
    capture = capture_vlm_state(odd)
    with pytest.raises(ValueError, match="prefix_pad_masks must be B × L"):
        odd.sample_actions("cpu", batch(config))
    assert not capture.captured


def test_capture_refuses_a_second_wrapper_and_a_mismatched_state_dim():
    model = PI0Pytorch(Pi0Config())
    capture = VlmStateCapture(model, state_dim=16)
    with pytest.raises(ValueError, match="already wrapped"):
        VlmStateCapture(model)
    with pytest.raises(ValueError, match="has state_dim 16, asked for 8"):
        capture_vlm_state(model, state_dim=8)
    assert capture_vlm_state(model, state_dim=16) is capture


# --- TraceFlowPolicy: the state as the query key, and when it is read -----------------


def policy_pair(seed=3):
    config = Pi0Config(action_dim=ROBOT_DIM, action_horizon=HORIZON, width=KEY_DIM)
    return OpenpiPolicy(PI0Pytorch(config, seed=seed), robot_dim=ROBOT_DIM), config


def observations(n):
    rng = np.random.default_rng(11)
    return [{"observation/state": rng.normal(size=ROBOT_DIM).astype(np.float32), "prompt": "pack"} for _ in range(n)]


def test_first_step_retrieval_uses_this_querys_state(server, client, tmp_path):
    import traceflow

    head = str(tmp_path / "head.safetensors")
    write_head(head)
    make_bank(client, "vlm", head)
    config_path = sidecar_config(str(tmp_path / "sidecar.json"), server.endpoint, "vlm")
    captured, _ = policy_pair()
    guided = TraceFlowPolicy(captured, traceflow.Sidecar.from_config(config_path))   # the capture by default
    assert guided._capture is not None and guided._capture.state_dim == KEY_DIM
    # The same model and noise with a user-written key: this query's state by a second pass.
    explicit_policy, _ = policy_pair()
    states = []

    def second_pass(obs):
        m = explicit_policy._model
        cfg = m.config
        state = np.zeros(cfg.action_dim, np.float32)
        state[:ROBOT_DIM] = obs["observation/state"]
        o = make_observation(cfg, state[None], [4], seed=explicit_policy._calls)
        states.append(explicit_state(m, o)[0][0].float().numpy())
        return states[-1]

    explicit = TraceFlowPolicy(explicit_policy, traceflow.Sidecar.from_config(config_path), head_input_fn=second_pass,
                               vlm_state=False)
    for i, obs in enumerate(observations(3)):
        noise = np.random.default_rng(i).normal(size=(HORIZON, ROBOT_DIM)).astype(np.float32)
        a = guided.infer({**obs, "traceflow/episode": "a", "traceflow/n_exec": 0 if i == 0 else 5}, noise=noise)
        b = explicit.infer({**obs, "traceflow/episode": "b", "traceflow/n_exec": 0 if i == 0 else 5}, noise=noise)
        assert a["traceflow"]["guided"] and b["traceflow"]["guided"]
        ref = explicit_state(captured._model, captured.last_observation)[0][0]
        assert rel(guided.last_vlm_state, ref) <= 1e-6
        assert rel(guided.last_vlm_state, states[-1]) <= 1e-6
        np.testing.assert_allclose(a["actions"], b["actions"], rtol=0, atol=1e-5)
    guided.close()
    explicit.close()


def test_guidance_off_is_bit_identical_to_the_bare_policy(server, client, tmp_path):
    import traceflow

    head = str(tmp_path / "head.safetensors")
    write_head(head)
    make_bank(client, "off", head)
    bare, _ = policy_pair(seed=5)
    wrapped_policy, _ = policy_pair(seed=5)
    wrapped = TraceFlowPolicy(wrapped_policy, traceflow.Sidecar.from_config(
        sidecar_config(str(tmp_path / "s.json"), server.endpoint, "off")))
    unguarded = TraceFlowPolicy(*policy_pair(seed=5)[:1], None)   # no sidecar: capture, no retrieval
    bare_calls = policy_pair(seed=5)[0]
    for i, obs in enumerate(observations(3)):
        noise = np.random.default_rng(20 + i).normal(size=(HORIZON, ROBOT_DIM)).astype(np.float32)
        reply = wrapped.infer({**obs, "traceflow/episode": "e", "traceflow/guidance": "off",
                               "traceflow/n_exec": 0 if i == 0 else 5}, noise=noise)
        assert reply["traceflow"]["reason"] == "guidance_off" and wrapped.last_vlm_state is not None
        assert np.array_equal(reply["actions"], bare.infer(obs, noise=noise)["actions"])
        assert np.array_equal(unguarded.infer(obs, noise=noise)["actions"], bare_calls.infer(obs, noise=noise)["actions"])
    wrapped.close()


def test_lag_timing_keys_each_query_with_the_previous_state(server, client, tmp_path):
    import traceflow

    head = str(tmp_path / "head.safetensors")
    write_head(head)
    make_bank(client, "lag", head)
    policy, _ = policy_pair()
    guided = TraceFlowPolicy(policy, traceflow.Sidecar.from_config(
        sidecar_config(str(tmp_path / "s.json"), server.endpoint, "lag")), vlm_timing="lag")
    previous = None
    for i, obs in enumerate(observations(4)):
        reply = guided.infer({**obs, "traceflow/episode": "e", "traceflow/n_exec": 0 if i == 0 else 5})
        assert reply["traceflow"]["guided"]
        this = explicit_state(policy._model, policy.last_observation)[0][0]
        if previous is None:   # an episode's first query has no previous state: read in the loop
            assert rel(guided.last_vlm_state, this) <= 1e-6
        else:
            assert rel(guided.last_vlm_state, previous) <= 1e-6 and rel(guided.last_vlm_state, this) > 1e-4
        previous = this
    guided.infer({**observations(1)[0], "traceflow/episode": "f"})   # a new episode: no lag across episodes
    assert rel(guided.last_vlm_state, explicit_state(policy._model, policy.last_observation)[0][0]) <= 1e-6
    guided.close()
    with pytest.raises(ValueError, match="vlm_timing"):
        TraceFlowPolicy(policy, None, vlm_timing="later")


def test_a_t_input_head_is_fed_one_state_per_query(server, client, tmp_path):
    """T-input heads: the capture gives the current state; the bank's session keeps the history."""
    import traceflow
    import serving_support as ss

    head = str(tmp_path / "head_t.safetensors")
    rng = np.random.default_rng(5)
    tensors = {}
    for name, o, i in (("fc1", 32, 3 * KEY_DIM), ("fc2", 32, 32), ("fc3", ss.TOKEN_DIM, 32)):
        tensors[name + ".weight"] = rng.normal(size=(o, i)) / np.sqrt(i)
        tensors[name + ".bias"] = np.zeros(o)
    ss.write_safetensors(head, tensors, {"traceflow.arch": "mlp3", "traceflow.input": "T",
                                         "traceflow.state_dim": str(KEY_DIM)})
    from traceflow.v1 import tracebank_pb2 as pb
    client.create_bank(name="t", key_dim=0, action_dim=ROBOT_DIM, anchor_stride=ss.STRIDE, head_path=head)
    states = ss.trace_states(0, range(ss.TRACE_LEN))
    t_inputs = np.concatenate([states[np.maximum(np.arange(ss.TRACE_LEN) + o, 0)] for o in (-20, -10, 0)], 1)
    client.import_traces(bank="t", traces=[pb.Trace(task=ss.TASK, success=True, head_inputs=traceflow.to_tensor(t_inputs),
                                                    actions=traceflow.to_tensor(ss.trace_actions(0)))])
    policy, _ = policy_pair()
    guided = TraceFlowPolicy(policy, traceflow.Sidecar.from_config(sidecar_config(str(tmp_path / "s.json"),
                                                                                 server.endpoint, "t")))
    for i, obs in enumerate(observations(3)):
        reply = guided.infer({**obs, "traceflow/episode": "e", "traceflow/n_exec": 0 if i == 0 else 5})
        assert reply["traceflow"]["guided"] and guided.last_vlm_state.shape == (KEY_DIM,)
    guided.close()


# --- LeRobot (pi0 / pi05 share the tree; SmolVLA) ---------------------------------------


def lerobot_guidance(config, seed=1):
    from traceflow.torch import TorchGuidance

    rng = np.random.default_rng(seed)
    return TorchGuidance(success_windows=rng.normal(size=(4, config.action_horizon, config.action_dim)),
                         success_log_prior=np.full(4, -np.log(4.0)),
                         failure_windows=rng.normal(size=(2, config.action_horizon, config.action_dim)),
                         robot_dim=config.action_dim)


@pytest.mark.parametrize("family", ["pi0", "smolvla"])
def test_lerobot_state_is_read_inside_the_loop_before_its_first_guided_step(family):
    """LeRobot: capture_vlm_state(policy) finds policy.model's prefix norm; with
    guide_euler_integrate's hook a pending retrieval runs once, at the loop's first step,
    with this call's state, and the guided chunk is the one the same guidance installed up
    front gives, bit for bit; unguided, the hooks change no bit."""
    import importlib

    standin = importlib.import_module("lerobot_vlm_standin")
    from traceflow.integrations import guide_euler_integrate

    config = Pi0Config()
    make = standin.PI0Policy if family == "pi0" else standin.SmolVLAPolicy
    obs = batch(config, seed=9)
    noise = torch.randn(3, config.action_horizon, config.action_dim)
    bare = make(config, seed=2).predict_action_chunk({"observation": obs, "noise": noise})
    policy = make(config, seed=2)
    hook = guide_euler_integrate(standin)
    try:
        capture = capture_vlm_state(policy)
        assert capture.path == ("paligemma_with_expert.paligemma.language_model.norm" if family == "pi0"
                                else "vlm_with_expert.vlm.model.text_model.norm")
        with hook.installed(None):
            unguided = policy.predict_action_chunk({"observation": obs, "noise": noise})
        assert torch.equal(unguided, bare) and capture.captures == 1
        if family == "pi0":
            assert rel(capture.state(), explicit_state(policy.model, obs)[0]) <= 1e-6
        else:  # SmolVLA's prefix: images, prompt and the state token, its final norm
            m = policy.model
            images, masks = list(obs.images.values()), list(obs.image_masks.values())
            embs, pad, att = type(m).embed_prefix(m, images, masks, obs.tokenized_prompt, obs.tokenized_prompt_mask,
                                                  state=obs.state)
            with torch.no_grad():
                (out, _), _ = m.vlm_with_expert.forward(attention_mask=standin.op.make_att_2d_masks(pad, att),
                                                        inputs_embeds=[embs, None], use_cache=True)
            ref = torch.stack([out[b][pad[b]].double().mean(0) for b in range(3)])
            assert rel(capture.state(), ref) <= 1e-6
        seen = []

        def pending():
            seen.append((hook.steps, capture.state().clone()))
            return lerobot_guidance(config)

        with hook.installed(None, pending=pending):
            in_loop = policy.predict_action_chunk({"observation": obs, "noise": noise})
        with hook.installed(lerobot_guidance(config)):
            up_front = policy.predict_action_chunk({"observation": obs, "noise": noise})
        assert len(seen) == 1 and seen[0][0] == 0 and rel(seen[0][1], capture.state()) == 0.0
        assert torch.equal(in_loop, up_front) and not torch.equal(in_loop, bare)
        capture.remove()
    finally:
        standin.euler_integrate = standin.euler_integrate.__wrapped__  # functools.wraps: the original
        del standin._traceflow_hook


def test_the_bench_runs_and_prints_both_paths():
    """python/bench/vlm_state_bench.py, briefly: every path printed for each size (its own
    assertion checks the three paths' actions are bit-identical)."""
    import pathlib
    import subprocess
    import sys

    bench = pathlib.Path(__file__).resolve().parents[1] / "bench" / "vlm_state_bench.py"
    out = subprocess.run([sys.executable, str(bench), "--calls", "4"], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    for label in ("sample_actions, bare", "+ denoise_step wrapper (guidance off)",
                  "+ VLM-state capture and its host copy", "capture's extra time"):
        assert out.stdout.count(label) == 2, out.stdout


def test_a_bank_that_does_not_answer_leaves_the_in_loop_query_unguided(server, client, tmp_path):
    """The retrieval at the first step keeps the sidecar's deadline: a SIGSTOPped bank makes
    the query unguided (reason deadline), its actions those of the bare policy, bit for bit."""
    import traceflow

    head = str(tmp_path / "head.safetensors")
    write_head(head)
    make_bank(client, "miss", head)
    policy, _ = policy_pair(seed=8)
    bare, _ = policy_pair(seed=8)
    guided = TraceFlowPolicy(policy, traceflow.Sidecar.from_config(
        sidecar_config(str(tmp_path / "s.json"), server.endpoint, "miss", deadline_ms=100)))
    obs = observations(2)
    noise = np.random.default_rng(1).normal(size=(HORIZON, ROBOT_DIM)).astype(np.float32)
    first = guided.infer({**obs[0], "traceflow/episode": "e", "traceflow/n_exec": 0}, noise=noise)
    assert first["traceflow"]["guided"]
    bare.infer(obs[0], noise=noise)
    server.pause()
    try:
        second = guided.infer({**obs[1], "traceflow/episode": "e", "traceflow/n_exec": 5}, noise=noise)
    finally:
        server.resume()
    assert not second["traceflow"]["guided"] and second["traceflow"]["reason"] in ("deadline", "unavailable")
    assert second["traceflow"]["retrieval_ms"] < 100 + 50
    assert np.array_equal(second["actions"], bare.infer(obs[1], noise=noise)["actions"])
    guided.close()


def test_a_state_of_another_size_than_the_heads_is_refused_clearly(server, client, tmp_path):
    """The model's width (16) against a head for 8-float states: the first query (the bank's
    sizes not yet known) fails from inside the loop with the key check's message; later ones
    are refused by Sidecar.check_input before the request acts."""
    import traceflow

    head = str(tmp_path / "head8.safetensors")
    write_head(head, in_dim=8)
    client.create_bank(name="w8", key_dim=0, action_dim=ROBOT_DIM, anchor_stride=2, head_path=head)
    policy, _ = policy_pair()
    guided = TraceFlowPolicy(policy, traceflow.Sidecar.from_config(
        sidecar_config(str(tmp_path / "s.json"), server.endpoint, "w8")))
    message = "head input has 16 floats; the head of bank 'w8' takes 8"
    with pytest.raises(traceflow.TraceFlowError, match=message):
        guided.infer({**observations(1)[0], "traceflow/episode": "e"})
    calls = policy._calls
    with pytest.raises(traceflow.TraceFlowError, match=message):
        guided.infer({**observations(1)[0], "traceflow/episode": "e2"})
    assert policy._calls == calls  # refused before the policy ran
    guided.close()
