"""traceflow.Sidecar against a real tracebank-server (and against one that is paused or gone):
retrieve() gives the bank's windows normalized and padded with SPEC §2's prior
log-weights; commit_chunk() makes the next query record the chunk's executed rows; a bank
that is down or slow makes retrieve() unguided within deadline + 5 ms; the GIL is released
while retrieve() waits; unusable input raises INVALID_ARGUMENT and records nothing; query()
runs the C++ loop around a Python velocity and equals retrieve() + the C++ field + Euler."""

import json
import time

import numpy as np
import pytest

import traceflow
from traceflow.v1 import tracebank_pb2 as pb

from conftest import make_bank, rate_while_waiting, time_call, unit_keys

KEY_DIM, D_ROBOT, D, H, STRIDE = 4, 3, 5, 6, 2
SLACK_MS = 5.0  # back within deadline + 5 ms
MEAN = [0.5, -1.0, 2.0]
STD = [2.0, 0.5, 1.0]


def config(endpoint, deadline_ms=500, **over):
    c = {"endpoint": endpoint, "bank": "b", "task": "pick", "deadline_ms": deadline_ms,
         "session_deadline_ms": 500, "chunk": {"horizon": H, "dim": D, "robot_dim": D_ROBOT},
         "guidance": {"k_pos": 2, "k_neg": 1}}
    c.update(over)
    return c


@pytest.fixture
def bank(client):
    rng = np.random.default_rng(3)
    keys = unit_keys(rng, 30, KEY_DIM)
    good = (rng.standard_normal((30, D_ROBOT)) + 1.0).astype(np.float32)
    bad = (rng.standard_normal((30, D_ROBOT)) - 1.0).astype(np.float32)
    make_bank(client, "b", key_dim=KEY_DIM, action_dim=D_ROBOT, stride=STRIDE, traces=[
        {"success": True, "keys": keys, "actions": good},
        {"success": True, "keys": keys[::-1].copy(), "actions": good[::-1].copy()},
        {"success": False, "keys": keys, "actions": bad}])
    return {"keys": keys, "good": good, "bad": bad}


def stats_file(tmp_path):
    path = tmp_path / "norm_stats.json"
    path.write_text(json.dumps({"norm_stats": {"actions": {"mean": MEAN, "std": STD}}}))
    return path


def test_retrieve_gives_normalized_padded_windows_and_prior_log_weights(server, client, bank, tmp_path):
    stats_file(tmp_path)
    cfg = config(server.endpoint, normalizer={"kind": "zscore", "norm_stats": "norm_stats.json"},
                 scope="whole_bank", use_session=False, record=False)
    cfg["guidance"]["temperature"] = 7.0
    path = tmp_path / "sidecar.json"
    path.write_text(json.dumps(cfg))
    sidecar = traceflow.Sidecar.from_config(path)  # relative norm stats resolve against its folder
    assert sidecar.shape == traceflow.ChunkShape(H, D, D_ROBOT)
    assert sidecar.guidance_config.temperature == 7.0 and sidecar.normalization == "zscore"

    token = bank["keys"][6]
    r = sidecar.retrieve(token=token)
    assert r.guided and r.reason == "none", r.status
    assert (r.success_count, r.failure_count) == (2, 1)
    assert r.success_windows.shape == (2, H, D) and r.success_windows.dtype == np.float32
    assert r.failure_windows.shape == (1, H, D)
    # The same windows the bank sends (robot units), mapped by z-score, padded with zeros.
    raw = client.retrieve(bank="b", token=token, k_pos=2, k_neg=1, horizon=H, scope=pb.SCOPE_WHOLE_BANK)
    want = (traceflow.from_tensor(raw.success.windows) - np.array(MEAN, np.float32)) / (np.array(STD, np.float32) + 1e-6)
    np.testing.assert_allclose(r.success_windows[..., :D_ROBOT], want, rtol=1e-5, atol=1e-5)
    assert not r.success_windows[..., D_ROBOT:].any()
    np.testing.assert_allclose(sidecar.unnormalize(r.failure_windows[0]),
                               traceflow.from_tensor(raw.failure.windows)[0], rtol=1e-5, atol=1e-5)
    # Priors: log softmax(temperature · similarity); failures uniform log(1/K−).
    sims = np.array(raw.success.similarity, np.float64)
    np.testing.assert_allclose(r.success_similarities, sims, rtol=1e-6)
    logits = 7.0 * sims
    want_lw = logits - (logits.max() + np.log(np.exp(logits - logits.max()).sum()))
    np.testing.assert_allclose(r.success_log_weights, want_lw, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.exp(r.success_log_weights).sum(), 1.0, rtol=1e-6)
    np.testing.assert_array_equal(r.failure_log_weights, [0.0])
    assert not r.success_windows.flags.writeable
    # from_json (a dict) reads the same config.
    again = traceflow.Sidecar.from_json(cfg, base_dir=tmp_path).retrieve(token=token)
    np.testing.assert_array_equal(again.success_windows, r.success_windows)


def test_committed_chunks_are_recorded_and_the_episode_is_labeled(server, client, bank):
    sidecar = traceflow.Sidecar.from_json(config(server.endpoint))
    sidecar.begin_episode()
    assert sidecar.session_id != 0 and sidecar.episode_id != 0
    rng = np.random.default_rng(5)
    chunks = []
    n_exec = [0, 3, 2]
    for i, n in enumerate(n_exec):
        r = sidecar.retrieve(token=bank["keys"][2 * i], n_exec=n)
        assert r.guided, r.status
        assert r.progress_estimate is not None
        chunk = rng.standard_normal((H, D)).astype(np.float32)
        sidecar.commit_chunk(chunk)
        chunks.append(chunk)
    assert sidecar.recorded_steps == 5
    sidecar.end_episode(final_n_exec=4)
    sidecar.label_episode(True, {"note": "py"})
    assert sidecar.recorded_steps == 9
    episodes = client.list_episodes(bank="b").episodes
    assert [(e.episode_id, e.length, e.success) for e in episodes] == [(sidecar.episode_id, 9, True)]
    # What was recorded: the first n_exec rows of each committed chunk, in robot units.
    stacked = client.stack_round(bank="b", rule=pb.ADMISSION_RULE_SUCCESS)
    assert stacked.committed
    trace = client.export_traces(bank="b", trace_ids=[stacked.episodes[0].trace_id]).traces[0].trace
    assert traceflow.from_tensor(trace.actions).shape[1] == D_ROBOT
    counters = sidecar.counters()
    assert counters["queries"] == 3 and counters["guided"] == 3 and counters["steps_recorded"] == 9
    with pytest.raises(traceflow.TraceFlowError) as e:
        sidecar.commit_chunk(chunks[0])
    assert e.value.code() == "FAILED_PRECONDITION"


def test_recorded_rows_are_the_committed_chunks(server, client, bank):
    sidecar = traceflow.Sidecar.from_json(config(server.endpoint))
    sidecar.begin_episode()
    chunk = np.arange(H * D, dtype=np.float32).reshape(H, D) / 10.0
    sidecar.retrieve(token=bank["keys"][0])
    sidecar.commit_chunk(chunk)
    executed = np.full((2, D_ROBOT), 0.25, np.float32)
    sidecar.retrieve(token=bank["keys"][1], n_exec=2, executed_actions=executed)
    sidecar.commit_chunk(chunk + 1.0)
    sidecar.end_episode(final_n_exec=3)
    import sqlite3
    db = sqlite3.connect(f"file:{server.db}?mode=ro", uri=True)
    try:
        cols = [r[1] for r in db.execute("PRAGMA table_info(episode_steps)")]
        assert "actions" in cols or "action" in cols, cols
        col = "actions" if "actions" in cols else "action"
        rows = db.execute(f"SELECT {col} FROM episode_steps WHERE episode_id = ? ORDER BY step",
                          (sidecar.episode_id,)).fetchall()
    finally:
        db.close()
    got = np.stack([np.frombuffer(r[0], "<f4") for r in rows])
    np.testing.assert_array_equal(got[:2], executed)  # the robot's own report, exactly
    np.testing.assert_allclose(got[2:], (chunk + 1.0)[:3, :D_ROBOT], rtol=1e-6)  # identity normalizer


def test_a_bank_that_is_down_is_unguided_within_the_deadline(server, bank):
    sidecar = traceflow.Sidecar.from_json(config(server.endpoint, deadline_ms=20))
    server.stop()
    token = np.array([1, 0, 0, 0], np.float32)
    for _ in range(3):
        r, wall_ms, charged_ms = time_call(lambda: sidecar.retrieve(token=token))
        assert not r.guided and r.reason in ("unavailable", "deadline"), r.reason
        assert charged_ms < 20 + SLACK_MS, (wall_ms, charged_ms)
        assert r.success_windows.shape == (0, H, D)
    assert sidecar.counters()["misses"] == 3


def test_a_slow_bank_is_unguided_within_the_deadline_and_the_gil_is_free(server, bank):
    sidecar = traceflow.Sidecar.from_json(config(server.endpoint, deadline_ms=20))
    sidecar.begin_episode()
    token = bank["keys"][0]
    # The bank answers within 20 ms while it runs: a few tries, since the first call also
    # connects and a loaded machine may delay one (a CI run failed on a single try).
    assert any(sidecar.retrieve(token=token).guided for _ in range(5))
    server.pause()  # connected, never answers
    try:
        for _ in range(3):
            r, wall_ms, charged_ms = time_call(lambda: sidecar.retrieve(token=token))
            # The first miss is a deadline; later ones may see no connection (the client rebuilds
            # its socket after a timeout, and a stopped server never completes the handshake).
            assert not r.guided and r.reason in ("deadline", "unavailable"), r.status
            assert charged_ms < 20 + SLACK_MS, (wall_ms, charged_ms)

        # GIL: while one thread waits in a long retrieve, this thread keeps counting.
        slow = traceflow.Sidecar.from_json(config(server.endpoint, deadline_ms=300, use_session=False,
                                                  scope="whole_bank", record=False))

        (r, wall_ms, charged_ms), rate, alone_rate, counted_s = rate_while_waiting(
            lambda: time_call(lambda: slow.retrieve(token=token)))
        assert not r.guided and r.reason in ("deadline", "unavailable")
        # Its wall time includes GIL hand-overs back to Python (5 ms switch interval): loose.
        assert charged_ms < 300 + 4 * SLACK_MS, (wall_ms, charged_ms)
        # This thread ran for (nearly) the whole wait, at a rate like running alone.
        assert counted_s > 0.25, counted_s
        assert rate > 0.5 * alone_rate, (rate, alone_rate)
    finally:
        server.resume()


def test_unusable_input_raises_and_records_nothing(server, client, bank):
    sidecar = traceflow.Sidecar.from_json(config(server.endpoint))
    sidecar.begin_episode()
    token = bank["keys"][0]
    sidecar.retrieve(token=token)
    sidecar.commit_chunk(np.zeros((H, D), np.float32))
    before = sidecar.counters()
    retrieves = {m.method: m.requests for m in client.get_stats().methods}["traceflow.v1.TraceBank/Retrieve"]
    bad_calls = [
        dict(token=np.array([np.nan, 0, 0, 1], np.float32), n_exec=2),
        dict(token=np.array([np.inf, 0, 0, 1], np.float32), n_exec=2),
        dict(n_exec=2),  # no key
        dict(token=token, head_input=token, n_exec=2),  # both keys
        dict(token=token, n_exec=-1),
        dict(token=token, n_exec=2, executed_actions=np.zeros((3, D_ROBOT), np.float32)),  # wrong shape
        dict(token=token, n_exec=2, executed_actions=np.full((2, D_ROBOT), np.nan, np.float32)),
        dict(token=np.zeros((2, 2), np.float32), n_exec=2),  # not a vector
        dict(token="not numbers", n_exec=2),
    ]
    for kwargs in bad_calls:
        with pytest.raises(traceflow.TraceFlowError) as e:
            sidecar.retrieve(**kwargs)
        assert e.value.code() == "INVALID_ARGUMENT", kwargs
    for bad_chunk in (np.zeros((H, D + 1), np.float32), np.full((H, D), np.nan, np.float32)):
        with pytest.raises(traceflow.TraceFlowError) as e:
            sidecar.commit_chunk(bad_chunk)
        assert e.value.code() in ("INVALID_ARGUMENT", "FAILED_PRECONDITION")
    assert sidecar.counters() == before
    assert sidecar.buffered_steps == 0 and sidecar.recorded_steps == 0
    now = {m.method: m.requests for m in client.get_stats().methods}["traceflow.v1.TraceBank/Retrieve"]
    assert now == retrieves, "nothing was sent"
    # The episode is intact: the next good query records the committed chunk's 2 rows.
    assert sidecar.retrieve(token=token, n_exec=2).guided
    assert sidecar.recorded_steps == 2 and sidecar.counters()["episodes_abandoned"] == 0


def test_keys_the_bank_would_refuse_raise_before_anything_is_sent(server, client, bank):
    """Issue 25: a token of norm 1.01 or 2, a zero token, a token or head input of the wrong
    size, a head input to a bank without a head went to the bank, came back unguided
    (bank_error), and the next query recorded the executed steps under the bad key: the bank
    refused them and the recording was abandoned (3 of 8 rows stored). Now each is refused
    with INVALID_ARGUMENT before anything is sent, counted or recorded; an oversized key in
    microseconds; and the episode keeps every executed row."""
    sidecar = traceflow.Sidecar.from_json(config(server.endpoint, deadline_ms=20))
    sidecar.begin_episode()
    keys = bank["keys"]
    sidecar.retrieve(token=keys[0])
    sidecar.commit_chunk(np.zeros((H, D), np.float32))
    before = sidecar.counters()
    retrieves = {m.method: m.requests for m in client.get_stats().methods}["traceflow.v1.TraceBank/Retrieve"]
    unit3 = np.array([0.6, 0.8, 0.0], np.float32)
    bad_calls = {
        "norm 1.01": dict(token=keys[1] * 1.01),
        "norm 2": dict(token=keys[1] * 2.0),
        "zero token": dict(token=np.zeros(KEY_DIM, np.float32)),
        "unit token of 3 floats (key_dim 4)": dict(token=unit3),
        "head input to a bank without a head": dict(head_input=np.ones(8, np.float32)),
    }
    for what, kwargs in bad_calls.items():
        with pytest.raises(traceflow.TraceFlowError) as e:
            sidecar.retrieve(n_exec=2, **kwargs)
        assert e.value.code() == "INVALID_ARGUMENT", what
        with pytest.raises(traceflow.TraceFlowError):
            sidecar.check_input(n_exec=2, **kwargs)
    named = traceflow.Sidecar.from_json(config(server.endpoint, token_fingerprint="ab" * 32, record=False))
    named.begin_episode()
    with pytest.raises(traceflow.TraceFlowError) as e:
        named.retrieve(token=keys[1])
    assert e.value.code() == "INVALID_ARGUMENT" and "head" in e.value.details()
    def refusal_ms(big):
        took = []
        for _ in range(3):  # the best of 3: the shared CI cores may hold one call up
            start = time.perf_counter()
            with pytest.raises(traceflow.TraceFlowError) as e:
                sidecar.retrieve(token=big, n_exec=2)
            took.append((time.perf_counter() - start) * 1000.0)
            assert e.value.code() == "INVALID_ARGUMENT"
        return min(took)

    for n in (1 << 20, 16 << 20):
        big = np.full(n, 1e-3, np.float32)
        assert refusal_ms(big) < 5.0, n  # it was 50-84 ms (1M) and 438-616 ms (16M) at a 20 ms deadline
        assert refusal_ms(big.astype(np.float64)) < 5.0, n  # refused before its conversion
    assert sidecar.counters() == before, "nothing counted"
    now = {m.method: m.requests for m in client.get_stats().methods}["traceflow.v1.TraceBank/Retrieve"]
    assert now == retrieves, "nothing was sent"
    # The episode goes on and keeps every executed row: 2 + 3 + 3.
    for i, n in enumerate((2, 3)):
        assert sidecar.retrieve(token=keys[2 + i], n_exec=n).guided
        sidecar.commit_chunk(np.zeros((H, D), np.float32))
    sidecar.end_episode(final_n_exec=3)
    assert sidecar.recorded_steps == 8 and sidecar.counters()["episodes_abandoned"] == 0
    sidecar.label_episode(True)
    assert [e.length for e in client.list_episodes(bank="b").episodes] == [8]


def test_end_episode_with_nan_rows_is_refused_like_retrieve(server, client, bank):
    """Issue 25: end_episode with NaN executed actions abandoned the episode where retrieve
    with the same input changed nothing. Now it raises INVALID_ARGUMENT and the episode stays
    open; the end with good rows records them."""
    sidecar = traceflow.Sidecar.from_json(config(server.endpoint))
    sidecar.begin_episode()
    sidecar.retrieve(token=bank["keys"][0])
    sidecar.commit_chunk(np.zeros((H, D), np.float32))
    nan_rows = np.full((2, D_ROBOT), np.nan, np.float32)
    for call in (lambda: sidecar.retrieve(token=bank["keys"][1], n_exec=2, executed_actions=nan_rows),
                 lambda: sidecar.end_episode(2, nan_rows)):
        with pytest.raises(traceflow.TraceFlowError) as e:
            call()
        assert e.value.code() == "INVALID_ARGUMENT"
    assert sidecar.session_id != 0 and sidecar.counters()["episodes_abandoned"] == 0
    sidecar.end_episode(2, np.ones((2, D_ROBOT), np.float32))
    sidecar.label_episode(False)
    assert [e.length for e in client.list_episodes(bank="b").episodes] == [2]


def test_begin_episode_without_opening_waits_on_nothing(server, bank):
    """begin_episode(open_session=False) returns at once even with the bank unreachable; the
    first retrieve opens the session inside its own deadline."""
    from conftest import free_port

    absent = traceflow.Sidecar.from_json(config(f"tcp://127.0.0.1:{free_port()}", deadline_ms=20,
                                                session_deadline_ms=1000))
    start = time.monotonic()
    absent.begin_episode("pick", open_session=False)
    assert time.monotonic() - start < 0.05
    r = absent.retrieve(token=bank["keys"][0])
    assert not r.guided and (time.monotonic() - start) < 0.02 + 0.2
    up = traceflow.Sidecar.from_json(config(server.endpoint))
    up.begin_episode("pick", open_session=False)
    assert up.session_id == 0 and up.episode_id == 0
    assert up.retrieve(token=bank["keys"][0]).guided
    assert up.session_id != 0 and up.episode_id != 0


def test_query_runs_the_cpp_loop_around_a_python_velocity(server, bank):
    cfg = config(server.endpoint, use_session=False, scope="whole_bank", record=False)
    whole = traceflow.Sidecar.from_json(cfg)
    split = traceflow.Sidecar.from_json(cfg)
    target = np.linspace(-1, 1, H * D, dtype=np.float32).reshape(H, D)
    calls = []

    def velocity(a_t, t):
        calls.append(t)
        assert a_t.shape == (H, D) and a_t.dtype == np.float32
        return a_t - target  # a linear pull: early guidance shows in the end point

    noise = np.random.default_rng(1).standard_normal((H, D)).astype(np.float32)
    token = bank["keys"][4]
    chunk, info = whole.query(velocity, noise, token=token)
    steps = whole.guidance_config.steps
    assert info["guided"] and len(info["steps"]) == steps and len(calls) == steps
    assert any(s["g_norm"] > 0 for s in info["steps"])
    # The per-query summary is the steps' own figures (guidance::SummarizeSteps).
    active = [s for s in info["steps"] if s["lambda"] > 0]
    summary = info["guidance_summary"]
    assert summary["active_steps"] == len(active) > 0
    capped = sum(1 for s in active if s["cap_pos"] or s["cap_neg"] or s["cap_total"])
    assert summary["cap_binding_share"] == pytest.approx(capped / len(active))
    assert summary["g_over_v"] == pytest.approx(np.mean([s["g_norm"] / s["v_norm"] for s in active]), rel=1e-6)
    assert summary["cap_scale"] == pytest.approx(1.0)  # the paper's caps
    assert len(info["success_progress"]) == info["success_count"]

    # The same from Python: retrieve, the C++ field, an Euler loop (t: 1 -> 0).
    r = split.retrieve(token=token)
    field = traceflow.GuidanceField(split.guidance_config, split.shape, r.success_windows,
                                    r.success_similarities, r.failure_windows)
    a = noise.copy()
    dt = np.float32(1.0 / steps)
    for k in range(steps):
        t = np.float32((steps - k) / steps)
        v = velocity(a, float(t))
        a = (a - dt * (v + field.guidance(a, float(t), v))).astype(np.float32)
    np.testing.assert_allclose(chunk, a, rtol=1e-5, atol=1e-6)
    plain, plain_info = traceflow.Sidecar.from_json(dict(cfg, guidance={"k_pos": 0, "k_neg": 0})).query(
        velocity, noise, token=token)
    assert plain_info["reason"] == "disabled"
    assert np.abs(plain - chunk).max() > 1e-4

    # A velocity that raises: the Python exception comes back as is; a bad shape is INVALID_ARGUMENT.
    def broken(a_t, t):
        raise KeyError("policy crashed")

    with pytest.raises(KeyError):
        whole.query(broken, noise, token=token)
    with pytest.raises(traceflow.TraceFlowError) as e:
        whole.query(lambda a_t, t: a_t[:, :2], noise, token=token)
    assert e.value.code() == "INVALID_ARGUMENT"
    with pytest.raises(traceflow.TraceFlowError) as e:
        whole.query(velocity, np.full((H, D), np.nan, np.float32), token=token)
    assert e.value.code() == "INVALID_ARGUMENT"


def test_guidance_config_matches_the_cpp_defaults_and_checks():
    cpp = traceflow._core._default_guidance_config()
    py = traceflow.GuidanceConfig()
    for name, value in cpp.items():
        assert getattr(py, name) == pytest.approx(value, rel=1e-6), name
    assert py.lam(0.3) == 0.0 and py.lam(1.0) == pytest.approx(0.2)
    with pytest.raises(traceflow.TraceFlowError) as e:
        py.replace(sigma_pos=-1.0).validate()
    assert e.value.code() == "INVALID_ARGUMENT" and "sigma" in e.value.details()
    with pytest.raises(traceflow.TraceFlowError):
        traceflow.Sidecar.from_json({"bank": "b"})  # no chunk shape
