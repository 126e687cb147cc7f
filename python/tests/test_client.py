"""traceflow.Client against a real tracebank-server: every TraceBank RPC round-trips with
real values (the client does not make them up: windows equal imported actions, recorded
steps come back in ExportTraces after stacking), errors carry the gRPC code name and the
server's message, and the Client has one method per RPC of the .proto service."""

import os
import re

import numpy as np
import pytest

import traceflow
from traceflow.v1 import tracebank_pb2 as pb

from conftest import ServerProcess, make_bank, rate_while_waiting, server_binary, unit_keys

KEY_DIM, ACTION_DIM, STRIDE, H = 4, 3, 2, 5


def snake(name):
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def test_one_method_per_rpc_of_the_service():
    service = pb.DESCRIPTOR.services_by_name["TraceBank"]
    names = [m.name for m in service.methods]
    assert len(names) == 18
    assert sorted(names) == sorted(traceflow._core._rpc_names())
    for name in names:
        assert callable(getattr(traceflow.Client, snake(name))), name


def test_every_rpc_round_trips(server, client, tmp_path):
    rng = np.random.default_rng(7)
    assert client.health().status == "SERVING"

    created = client.create_bank(name="b", key_dim=KEY_DIM, action_dim=ACTION_DIM, anchor_stride=STRIDE)
    assert (created.bank.name, created.bank.key_dim, created.bank.action_dim) == ("b", KEY_DIM, ACTION_DIM)
    keys = unit_keys(rng, 20, KEY_DIM)
    actions = rng.standard_normal((20, ACTION_DIM)).astype(np.float32)
    fail_actions = actions - 3.0
    imported = client.import_traces(bank="b", traces=[
        {"task": "pick", "success": True, "keys": keys, "actions": actions},
        {"task": "pick", "success": False, "keys": keys, "actions": fail_actions}])
    assert len(imported.trace_ids) == 2

    info = client.get_info(bank="b")
    assert [b.name for b in info.banks] == ["b"]
    assert info.banks[0].traces.success == 1 and info.banks[0].traces.failure == 1

    # Stateless Retrieve with the anchor key of step 4: the success window starts there.
    reply = client.retrieve(bank="b", token=keys[4], k_pos=1, k_neg=1, horizon=H, scope=pb.SCOPE_WHOLE_BANK)
    windows = traceflow.from_tensor(reply.success.windows)
    assert windows.shape == (1, H, ACTION_DIM) and windows.dtype == np.float32
    start = reply.success.start_step[0]
    np.testing.assert_array_equal(windows[0], actions[start:start + H])
    assert reply.success.similarity[0] == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_array_equal(traceflow.from_tensor(reply.failure.windows)[0],
                                  fail_actions[reply.failure.start_step[0]:][:H])

    # A recorded session: open, retrieve, record steps, close, label.
    opened = client.open_session(bank="b", task="pick", record=True)
    assert opened.session_id != 0 and opened.episode_id != 0
    in_session = client.retrieve(session_id=opened.session_id, token=keys[0], k_pos=1, k_neg=0, horizon=H)
    assert in_session.HasField("progress_estimate")
    steps = rng.standard_normal((12, ACTION_DIM)).astype(np.float32)
    recorded = client.record_steps(episode_id=opened.episode_id, first_step=0, actions=steps, keys=keys[:12])
    assert recorded.length == 12
    assert client.close_session(opened.session_id) is None
    finished = client.finish_episode(episode_id=opened.episode_id, success=True, metadata_json='{"run": 1}')
    assert finished.episode.state == pb.EPISODE_STATE_LABELED and finished.episode.success
    listed = client.list_episodes(bank="b")
    assert [(e.episode_id, e.length) for e in listed.episodes] == [(opened.episode_id, 12)]
    assert listed.total == 1
    page = client.list_episodes(bank="b", offset=1, limit=5, counts=True)
    assert len(page.episodes) == 0 and page.total == 1
    assert [(c.collected_round, c.state, c.success, c.count) for c in page.counts] == \
        [(0, pb.EPISODE_STATE_LABELED, True, 1)]
    got = client.get_episode(episode_id=opened.episode_id, bank="b", steps=True)
    assert got.episode.length == 12 and got.episode.success
    np.testing.assert_array_equal(traceflow.from_tensor(got.actions), steps)
    np.testing.assert_allclose(traceflow.from_tensor(got.keys), keys[:12], rtol=0, atol=0)
    assert not got.HasField("gripper")
    with pytest.raises(traceflow.TraceFlowError):
        client.get_episode(episode_id=opened.episode_id, bank="other")

    # Stacking admits the episode as a trace of round 1; pin, fork, export, backup, verify.
    dry = client.stack_round(bank="b", rule=pb.ADMISSION_RULE_SUCCESS, dry_run=True)
    assert not dry.committed and dry.round == 1
    stacked = client.stack_round(bank="b", rule=pb.ADMISSION_RULE_SUCCESS, expected_round=0)
    assert stacked.committed and stacked.round == 1
    assert [e.admitted for e in stacked.episodes] == [True]
    trace_id = stacked.episodes[0].trace_id
    pinned = client.pin_round(bank="b", round=0)
    assert pinned.bank.HasField("pinned_round") and pinned.bank.pinned_round == 0
    forked = client.fork_bank(bank="b", round=1, new_name="b2")
    assert forked.bank.name == "b2"
    exported = client.export_traces(bank="b", trace_ids=[trace_id])
    assert len(exported.traces) == 1
    got = traceflow.from_tensor(exported.traces[0].trace.actions)
    assert got.shape[1] == ACTION_DIM and got.shape[0] >= 1
    light = client.export_traces(bank="b", trace_ids=[trace_id], metadata_only=True).traces[0]
    assert light.trace_id == trace_id and light.round == exported.traces[0].round
    assert light.trace.metadata_json == exported.traces[0].trace.metadata_json and light.trace.success
    assert not light.trace.HasField("actions") and not light.trace.HasField("keys")
    backup_path = os.path.join(str(tmp_path), "backup.db")
    assert client.backup(path=backup_path).bytes > 0 and os.path.getsize(backup_path) > 0
    verified = client.verify()
    assert verified.ok, list(verified.problems)
    assert verified.banks == 2

    stats = client.get_stats()
    by_method = {m.method: m.requests for m in stats.methods}
    assert by_method["traceflow.v1.TraceBank/Retrieve"] == 2
    assert client.last_call()["method"] == "traceflow.v1.TraceBank/GetStats"

    # A request message works as well as keyword fields.
    assert client.get_info(pb.GetInfoRequest(bank="b2")).banks[0].name == "b2"


def test_errors_carry_the_code_and_the_servers_message(server, client):
    make_bank(client, "b")
    with pytest.raises(traceflow.TraceFlowError) as e:
        client.create_bank(name="b", key_dim=KEY_DIM, action_dim=ACTION_DIM, anchor_stride=STRIDE)
    assert e.value.code() == "ALREADY_EXISTS"
    assert "b" in e.value.details() and str(e.value).startswith("ALREADY_EXISTS: ")
    nan_token = np.array([np.nan, 0, 0, 1], np.float32)
    with pytest.raises(traceflow.TraceFlowError) as e:
        client.retrieve(bank="b", token=nan_token, scope=pb.SCOPE_WHOLE_BANK)
    assert e.value.code() == "INVALID_ARGUMENT"
    with pytest.raises(traceflow.TraceFlowError) as e:
        client.retrieve(session_id=12345, token=np.array([1, 0, 0, 0], np.float32))
    assert e.value.code() == "NOT_FOUND"
    with pytest.raises(TypeError):
        client.get_info(no_such_field=1)
    assert client.health().status == "SERVING"


def test_a_server_that_is_down_is_unavailable_within_the_deadline(server):
    server.stop()
    c = traceflow.Client(server.endpoint, deadline_ms=100, retries=0)
    with pytest.raises(traceflow.TraceFlowError) as e:
        c.health()
    assert e.value.code() == "UNAVAILABLE"
    assert c.last_call()["elapsed_us"] < 100_000 + 5_000


def test_a_call_waiting_on_a_stopped_server_releases_the_gil(server):
    c = traceflow.Client(server.endpoint, deadline_ms=300, retries=0)
    assert c.health().status == "SERVING"
    server.pause()
    try:
        def call():
            try:
                c.health()
            except traceflow.TraceFlowError as e:
                return e.code()
            return "OK"

        code, rate, alone_rate, counted_s = rate_while_waiting(call)
        assert code == "DEADLINE_EXCEEDED"
        assert counted_s > 0.25, counted_s
        assert rate > 0.5 * alone_rate, (rate, alone_rate)
    finally:
        server.resume()


def test_a_list_of_replicas_moves_calls_to_the_next_when_one_is_gone(server, tmp_path):
    (tmp_path / "other").mkdir()
    other = ServerProcess(server_binary(), tmp_path / "other")
    try:
        c = traceflow.Client([server.endpoint, other.endpoint], deadline_ms=3000, retries=4)
        c.health()
        assert c.current_endpoint == server.endpoint
        assert c.failovers == 0
        server.stop()
        c.health()  # retried: answered by the other replica within this call
        assert c.current_endpoint == other.endpoint
        assert c.failovers == 1
        joined = traceflow.Client(f"{other.endpoint},{server.endpoint}")
        assert joined.current_endpoint == other.endpoint
        with pytest.raises(traceflow.TraceFlowError) as e:
            traceflow.Client(f"{other.endpoint},,")
        assert e.value.code() == "INVALID_ARGUMENT"
    finally:
        other.stop()
