"""The sidecar's action transforms side by side with openpi's own (openpi_transforms_reference,
transcribed at openpi 15a9616), per stock config family (ALOHA, DROID joint position, LIBERO
with the extra delta): Sidecar.normalize/unnormalize with the state equal openpi's input and
output pipelines; the committed fixture is what the reference generates; against a real bank
the windows arrive relative to the query's state and recorded rows are absolute; the openpi
integration reads the chain from the policy's own transforms, passes the state, refuses a
sidecar whose chain differs and an observation without a state."""

import json
import sqlite3

import numpy as np
import pytest

import openpi_transforms_reference as ref
import traceflow
from conftest import make_bank, unit_keys
from traceflow.v1 import tracebank_pb2 as pb

FAMILIES = list(ref.FAMILIES)


def fixture():
    with open(ref.FIXTURE) as f:
        return json.load(f)


def norm_stats_of(case):
    return {k: ref.NormStats(**{f: np.asarray(v[f], np.float64) for f in ("mean", "std", "q01", "q99")})
            for k, v in case["norm_stats"]["norm_stats"].items()}


def recorded_rows(db_path, episode_id=None):
    """The actions of recorded steps, in step order (one episode, or all)."""
    db = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    try:
        cols = [r[1] for r in db.execute("PRAGMA table_info(episode_steps)")]
        col = "actions" if "actions" in cols else "action"
        where = "" if episode_id is None else f" WHERE episode_id = {int(episode_id)}"
        rows = db.execute(f"SELECT {col} FROM episode_steps{where} ORDER BY step").fetchall()
    finally:
        db.close()
    return np.stack([np.frombuffer(r[0], "<f4") for r in rows])


def sidecar_for(case, tmp_path, endpoint="tcp://127.0.0.1:1", horizon=None, **over):
    path = tmp_path / f"{case['family']}_norm_stats.json"
    path.write_text(json.dumps(case["norm_stats"]))
    cfg = {"endpoint": endpoint, "bank": "b", "task": "pick",
           "chunk": {"horizon": horizon or ref.ROWS, "dim": case["dim"], "robot_dim": case["robot_dim"]},
           "normalizer": {"kind": case["normalization"], "norm_stats": str(path)},
           "action_transforms": {"openpi_config_family": case["family"]}}
    cfg.update(over)
    return traceflow.Sidecar.from_json(cfg)


def _close(a, b, where="fixture"):
    """Equal structure, numbers within 1e-12 (libm may differ in the last bit across machines)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), where
        for k in a:
            _close(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{where}[{i}]")
    elif isinstance(a, float):
        assert abs(a - b) <= 1e-12 * max(1.0, abs(a)), where
    else:
        assert a == b, where


def test_the_committed_fixture_is_what_openpis_definitions_give():
    _close(ref.generate(), fixture())  # else rerun python/tests/openpi_transforms_reference.py


@pytest.mark.parametrize("family", FAMILIES)
def test_each_family_matches_openpis_pipelines_side_by_side(family, tmp_path):
    case = next(c for c in fixture()["cases"] if c["family"] == family)
    sidecar = sidecar_for(case, tmp_path)
    assert sidecar.action_transforms["needs_state"]
    stats, quantile = norm_stats_of(case), case["normalization"] == "quantile"
    dr, d = case["robot_dim"], case["dim"]
    rng = np.random.default_rng(7)
    for trial in range(3):  # the fixture's numbers, then fresh states and rows through both
        state = np.asarray(case["state"], np.float32)
        robot = np.asarray(case["robot_actions"], np.float32)
        chunk = np.asarray(case["model_chunk"], np.float32)
        if trial:
            state = state + rng.normal(0, 0.1, state.shape).astype(np.float32)
            robot = robot + rng.normal(0, 0.1, robot.shape).astype(np.float32)
            chunk = rng.normal(size=chunk.shape).astype(np.float32)
        obs = ref.obs_of(family, state.astype(np.float64))
        want_model = ref.input_pipeline(family, {**obs, "actions": robot.astype(np.float64)}, stats, quantile,
                                        d)["actions"]
        got_model = sidecar.normalize(robot, state=state)
        np.testing.assert_allclose(got_model[:, :dr], want_model[:, :dr], rtol=2e-5, atol=2e-5)
        assert not got_model[:, dr:].any()
        want_robot = ref.output_pipeline(family, ref.obs_of(family, state.astype(np.float64)), chunk, stats,
                                         quantile, d)
        np.testing.assert_allclose(sidecar.unnormalize(chunk, state=state), want_robot, rtol=2e-5, atol=2e-5)
        # Round trip robot -> model -> robot, float32 tolerance.
        np.testing.assert_allclose(sidecar.unnormalize(got_model, state=state), robot, rtol=4e-6, atol=4e-6)
    with pytest.raises(traceflow.TraceFlowError) as e:
        sidecar.normalize(robot)
    assert e.value.code() == "INVALID_ARGUMENT" and "state is required" in str(e.value)
    bad = np.asarray(case["state"], np.float32)
    bad[0] = np.nan
    with pytest.raises(traceflow.TraceFlowError) as e:
        sidecar.unnormalize(chunk, state=bad)
    assert e.value.code() == "INVALID_ARGUMENT"


def test_a_config_without_the_section_keeps_the_normalizer_alone(tmp_path):
    case = next(c for c in fixture()["cases"] if c["family"] == "libero")
    sidecar = sidecar_for(case, tmp_path, action_transforms={})
    assert not sidecar.action_transforms["needs_state"]
    robot = np.asarray(case["robot_actions"], np.float32)
    mean = np.asarray(case["norm_stats"]["norm_stats"]["actions"]["mean"], np.float32)
    std = np.asarray(case["norm_stats"]["norm_stats"]["actions"]["std"], np.float32)
    np.testing.assert_allclose(sidecar.normalize(robot)[:, :7], (robot - mean) / (std + 1e-6), rtol=1e-6, atol=1e-6)


def test_windows_and_recorded_rows_against_a_real_bank(server, client, tmp_path):
    """ALOHA: the bank keeps absolute robot units; retrieve(state=) maps its windows as openpi's
    input pipeline maps a chunk; the committed chunk's rows are recorded as openpi's output
    pipeline hands them to the robot, with the state of the query that produced the chunk."""
    case = next(c for c in fixture()["cases"] if c["family"] == "aloha")
    stats = norm_stats_of(case)
    h, dr, d = 5, 14, case["dim"]
    rng = np.random.default_rng(11)
    keys = unit_keys(rng, 20, 4)
    actions = (rng.normal(0, 0.3, (20, dr)) + 0.5).astype(np.float32)
    make_bank(client, "b", key_dim=4, action_dim=dr, stride=2, traces=[
        {"success": True, "keys": keys, "actions": actions},
        {"success": False, "keys": keys[::-1].copy(), "actions": -actions}])
    sidecar = sidecar_for(case, tmp_path, endpoint=server.endpoint, horizon=h, deadline_ms=500,
                          session_deadline_ms=500, guidance={"k_pos": 1, "k_neg": 1}, scope="whole_bank")
    sidecar.begin_episode()
    s1 = np.asarray(case["state"], np.float32)
    s2 = s1 + 0.05
    with pytest.raises(traceflow.TraceFlowError):
        sidecar.retrieve(token=keys[4])  # a delta config without the state
    r = sidecar.retrieve(token=keys[4], state=s1)
    assert r.guided, r.status
    raw = client.retrieve(bank="b", token=keys[4], k_pos=1, k_neg=1, horizon=h, scope=pb.SCOPE_WHOLE_BANK)
    window = traceflow.from_tensor(raw.success.windows)[0].astype(np.float64)
    want = ref.input_pipeline("aloha", {"state": s1.astype(np.float64), "actions": window}, stats, False, d)["actions"]
    np.testing.assert_allclose(r.success_windows[0, :, :dr], want[:, :dr], rtol=2e-5, atol=2e-5)
    chunk = rng.normal(size=(h, d)).astype(np.float32)
    sidecar.commit_chunk(chunk)
    sidecar.retrieve(token=keys[6], n_exec=3, state=s2)
    sidecar.end_episode()
    got = recorded_rows(server.db, sidecar.episode_id)
    sent = ref.output_pipeline("aloha", {"state": s1.astype(np.float64)}, chunk, stats, False, d)
    np.testing.assert_allclose(got, sent[:3], rtol=2e-5, atol=2e-5)


def _droid_policy(tmp_path):
    import torch

    from openpi_standin import OpenpiPolicy, PI0Pytorch, Pi0Config

    torch.manual_seed(0)
    model = PI0Pytorch(Pi0Config(action_dim=8, action_horizon=10))
    case = next(c for c in fixture()["cases"] if c["family"] == "droid_joint")
    return OpenpiPolicy(model, robot_dim=8, family="droid_joint", norm_stats=norm_stats_of(case), use_quantiles=True)


def test_the_integration_reads_the_chain_and_passes_the_state(server, client, tmp_path):
    from traceflow.integrations import TraceFlowPolicy
    from traceflow.integrations.openpi import openpi_action_transforms, openpi_sidecar_sections, openpi_state_fn

    policy = _droid_policy(tmp_path)
    assert openpi_action_transforms(policy) == {"delta_mask": [True] * 7 + [False]}
    sections = openpi_sidecar_sections(policy, tmp_path / "stats.json")
    assert sections["normalizer"]["kind"] == "quantile"
    obs = {"observation/joint_position": np.linspace(-0.5, 0.5, 7), "observation/gripper_position": [0.3],
           "prompt": "pick", "traceflow/episode": "e1"}
    np.testing.assert_allclose(openpi_state_fn(policy)(obs), np.r_[np.linspace(-0.5, 0.5, 7), 0.3], rtol=1e-6)

    rng = np.random.default_rng(12)
    keys = unit_keys(rng, 20, 4)
    make_bank(client, "b", key_dim=4, action_dim=8, stride=2, traces=[
        {"success": True, "keys": keys, "actions": rng.normal(0, 0.3, (20, 8)).astype(np.float32)}])
    base = {"endpoint": server.endpoint, "bank": "b", "task": "pick", "deadline_ms": 500, "session_deadline_ms": 500,
            "chunk": {"horizon": 10, "dim": 8, "robot_dim": 8}, "guidance": {"k_pos": 1, "k_neg": 0}}
    with pytest.raises(ValueError, match="not the policy's own"):
        TraceFlowPolicy(policy, traceflow.Sidecar.from_json(base), token_fn=lambda o: keys[0], vlm_state=False)

    class Spy:  # records what TraceFlowPolicy hands the sidecar
        def __init__(self, inner):
            self.inner, self.calls = inner, []

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def retrieve(self, **kw):
            result = self.inner.retrieve(**kw)
            self.calls.append((kw, result))
            return result

    spy = Spy(traceflow.Sidecar.from_json({**base, **sections}))
    wrapped = TraceFlowPolicy(policy, spy, token_fn=lambda o: keys[3], vlm_state=False)
    with pytest.raises(ValueError, match="need the robot's state"):
        wrapped.infer({"prompt": "pick", "traceflow/episode": "e0"})
    out = wrapped.infer(obs)
    kw, retrieval = spy.calls[-1]
    state = np.r_[np.linspace(-0.5, 0.5, 7), 0.3].astype(np.float32)
    np.testing.assert_allclose(kw["state"], state, rtol=1e-6)
    assert retrieval.guided, retrieval.status
    # The window the guidance used: openpi's input pipeline on the bank's absolute window.
    raw = client.retrieve(bank="b", token=keys[3], k_pos=1, k_neg=0, horizon=10,
                          scope=pb.SCOPE_WHOLE_BANK).success
    window = traceflow.from_tensor(raw.windows)[0].astype(np.float64)
    case = next(c for c in fixture()["cases"] if c["family"] == "droid_joint")
    want = ref.input_pipeline("droid_joint", {**ref.obs_of("droid_joint", state.astype(np.float64)),
                                              "actions": window}, norm_stats_of(case), True, 8)["actions"]
    np.testing.assert_allclose(retrieval.success_windows[0], want, rtol=2e-5, atol=2e-5)
    # The actions returned are absolute (openpi's AbsoluteActions ran); the next query records them.
    assert out["traceflow"]["guided"]
    wrapped.infer({**obs, "traceflow/n_exec": 3})
    wrapped.close()
    got = recorded_rows(server.db)
    np.testing.assert_allclose(got, out["actions"][:3], rtol=1e-6, atol=1e-6)
