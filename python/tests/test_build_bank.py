"""traceflow.build_bank (docs/python.md "Round 0 from demonstration files") against the real
server: the same bank as the C++ importer on the MuJoCo demo files, resuming after a kill
without a duplicate, the ALOHA layout, and one-line errors for bad inputs."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from traceflow import from_tensor
from traceflow.build_bank import BuildBankError, BuildOptions, build_bank, dataset_state, load_vlm_state

import build_bank_support as support
from conftest import free_port
from serving_support import write_head

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
MUJOCO_HEAD = os.path.join(REPO, "sim", "policy", "weights", "retrieval_head.safetensors")  # 128 -> 64
MUJOCO_T5_HEAD = os.path.join(REPO, "sim", "policy", "weights", "retrieval_head_t5.safetensors")  # 3 x 128 -> 64


def tool(name):
    path = os.environ.get(name, "")
    if not path or not os.access(path, os.X_OK):
        pytest.skip(f"{name} is not set to a built binary (ctest sets it when the target is built)")
    return path


def run_cli(*args, env=None, timeout=60):
    full_env = dict(os.environ, TRACEFLOW_PROGRESS="off", **(env or {}))
    return subprocess.run([sys.executable, "-m", "traceflow.build_bank", *args], cwd=HERE, env=full_env,
                          capture_output=True, text=True, timeout=timeout)


def round0(client, bank):
    reply = client.export_traces(bank=bank, round=0, max_traces=1000, deadline_ms=20000)
    return sorted(reply.traces, key=lambda st: st.trace_id)


def demo_names(client, bank):
    return [json.loads(st.trace.metadata_json)["demo"] for st in round0(client, bank)]


@pytest.fixture
def small_bank(client, tmp_path):
    """A bank with a random S head over support.STATE_DIM-float states and 3-float actions."""
    head = str(tmp_path / "head.safetensors")
    write_head(head, in_dim=support.STATE_DIM)

    def make(name="demos"):
        client.create_bank(name=name, action_dim=support.ACTION_DIM, anchor_stride=2, head_path=head)
        return name
    return make


@pytest.fixture(scope="module")
def mujoco_demos(tmp_path_factory):
    """Three scripted MuJoCo packing episodes (docs/mujoco-packing.md), written once."""
    binary = tool("TRACEFLOW_SIM_DEMOS")
    path = str(tmp_path_factory.mktemp("mujoco") / "bank.hdf5")
    subprocess.run([binary, "--out", path, "--episodes", "3", "--seed", "2001", "--order", "0213"],
                   check=True, capture_output=True, timeout=100)
    return path


def test_mujoco_demos_give_the_cpp_importers_bank(server, client, mujoco_demos):
    admin = tool("TRACEFLOW_ADMIN")
    for bank in ("cxx", "py", "py_batched"):
        client.create_bank(name=bank, action_dim=4, anchor_stride=5, head_path=MUJOCO_HEAD)
    subprocess.run([admin, "--server", server.endpoint, "--progress-mode", "off", "import", mujoco_demos,
                    "--bank", "cxx", "--head-inputs", "obs/head_inputs", "--gripper", "gripper",
                    "--progress", "progress"], check=True, capture_output=True, timeout=60)
    done = run_cli("--server", server.endpoint, "--bank", "py", "--vlm-state", "dataset:obs/head_inputs",
                   "--gripper", "gripper", "--progress", "progress", mujoco_demos)
    assert done.returncode == 0, done.stderr
    assert "imported 3 traces" in done.stdout and "0 demos already in the bank skipped" in done.stdout
    # A user function over every dataset of obs, 7 frames a call (the last call of a demo is shorter).
    support.SEEN.clear()
    summary = build_bank(client, "py_batched", [mujoco_demos], support.head_inputs, spec="support:head_inputs",
                         options=BuildOptions(gripper="gripper", progress="progress", batch_size=7, import_batch=2))
    assert summary.imported == 3 and summary.skipped == 0
    assert all(rows <= 7 for _, rows, _ in support.SEEN)
    assert support.SEEN[0][0] == ["obs/head_inputs", "obs/object_pos", "obs/policy_obs", "obs/stage"]

    cxx = round0(client, "cxx")
    assert len(cxx) == 3
    for bank in ("py", "py_batched"):
        ours = round0(client, bank)
        assert len(ours) == len(cxx)
        for a, b in zip(cxx, ours):
            ta, tb = a.trace, b.trace
            assert (ta.task, ta.success, ta.rollout) == (tb.task, tb.success, tb.rollout)
            for field in ("actions", "progress", "gripper"):
                np.testing.assert_array_equal(from_tensor(getattr(ta, field)), from_tensor(getattr(tb, field)))
            for field in ("keys", "head_inputs"):
                x, y = from_tensor(getattr(ta, field)), from_tensor(getattr(tb, field))
                assert x.shape == y.shape and x.size > 0
                np.testing.assert_allclose(y, x, rtol=0, atol=1e-6)
            meta_a, meta_b = json.loads(ta.metadata_json), json.loads(tb.metadata_json)
            entry = meta_b.pop("build_bank")
            assert meta_a == meta_b
            assert entry["demo"] == meta_a["demo"] and len(entry["file_sha256"]) == 64
    # A T-input head (frame offsets -20, -10, 0): each step's head input is the three states,
    # clipped to the demo's start, as the evaluator builds them (client/eval/mujoco).
    client.create_bank(name="py_t5", action_dim=4, anchor_stride=5, head_path=MUJOCO_T5_HEAD)
    with pytest.raises(BuildBankError, match=r"takes 384 \(if it is a T-input head of 3 states: name its 3 "):
        build_bank(client, "py_t5", [mujoco_demos], dataset_state("obs/head_inputs"),
                   options=BuildOptions(frame_offsets=(-10, 0)))
    assert build_bank(client, "py_t5", [mujoco_demos], dataset_state("obs/head_inputs")).imported == 3
    for a, t in zip(cxx, round0(client, "py_t5")):
        s = from_tensor(a.trace.head_inputs)
        L = len(s)
        expected = np.concatenate([s[np.clip(np.arange(L) + o, 0, L - 1)] for o in (-20, -10, 0)], axis=1)
        np.testing.assert_array_equal(from_tensor(t.trace.head_inputs), expected)
        assert from_tensor(t.trace.keys).shape == (L, 64)
        assert json.loads(t.trace.metadata_json)["build_bank"]["frame_offsets"] == [-20, -10, 0]
    # A rerun imports nothing.
    again = run_cli("--server", server.endpoint, "--bank", "py", "--vlm-state", "dataset:obs/head_inputs",
                    "--gripper", "gripper", "--progress", "progress", mujoco_demos)
    assert again.returncode == 0, again.stderr
    assert "imported 0 traces" in again.stdout and "3 demos already in the bank skipped" in again.stdout
    assert len(round0(client, "py")) == 3


def test_a_run_killed_mid_file_resumes_without_a_duplicate(server, client, small_bank, tmp_path):
    bank = small_bank()
    path = str(tmp_path / "demos.hdf5")
    support.write_demos(path, n_demos=5)
    dry = run_cli("--server", server.endpoint, "--bank", bank, "--vlm-state", "dataset:obs/head_inputs", "--dry-run",
                  path)
    assert dry.returncode == 0, dry.stderr
    assert "checked 5 traces (70 steps) from 1 file(s) for 'demos'" in dry.stdout and round0(client, bank) == []
    # SIGKILL while the third demo's states are computed: demo_0 and demo_1 are in the bank.
    killed = run_cli("--server", server.endpoint, "--bank", bank, "--vlm-state", "build_bank_support:die_at_call",
                     "--import-batch", "1", "--gripper", "gripper", path, env={"BB_KILL_AT_CALL": "3"})
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    assert demo_names(client, bank) == ["demo_0", "demo_1"]
    resumed = run_cli("--server", server.endpoint, "--bank", bank, "--vlm-state", "build_bank_support:die_at_call",
                      "--gripper", "gripper", path)
    assert resumed.returncode == 0, resumed.stderr
    assert "imported 3 traces" in resumed.stdout and "2 demos already in the bank skipped" in resumed.stdout
    assert demo_names(client, bank) == [f"demo_{i}" for i in range(5)]
    # The key is the file's content: a renamed copy, or the file named twice, adds nothing.
    copy = str(tmp_path / "copy_of_demos.hdf5")
    with open(path, "rb") as src, open(copy, "wb") as dst:
        dst.write(src.read())
    again = run_cli("--server", server.endpoint, "--bank", bank, "--vlm-state", "dataset:obs/head_inputs",
                    path, copy)
    assert again.returncode == 0, again.stderr
    assert "imported 0 traces" in again.stdout and "10 demos already in the bank skipped" in again.stdout
    # Each demo's trace holds its own data, once.
    for st in round0(client, bank):
        i = int(json.loads(st.trace.metadata_json)["demo"].split("_")[1])
        np.testing.assert_array_equal(from_tensor(st.trace.head_inputs), support.states(i, 12 + i))
        assert st.trace.success == (i % 2 == 0)
        np.testing.assert_array_equal(from_tensor(st.trace.gripper), (np.arange(12 + i) % 2 == 0).astype(np.float32))


def test_a_run_killed_from_outside_at_any_point_resumes_without_a_duplicate(server, client, small_bank, tmp_path):
    bank = small_bank()
    path = str(tmp_path / "demos.hdf5")
    support.write_demos(path, n_demos=6)
    env = dict(os.environ, TRACEFLOW_PROGRESS="off", BB_SLEEP_S="0.3")
    proc = subprocess.Popen([sys.executable, "-m", "traceflow.build_bank", "--server", server.endpoint, "--bank", bank,
                             "--vlm-state", "build_bank_support:slow_head_inputs", "--import-batch", "1", path],
                            cwd=HERE, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        end = time.monotonic() + 30
        while time.monotonic() < end and proc.poll() is None:
            counts = client.get_info(bank=bank).banks[0].traces
            if counts.success + counts.failure > 0:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()
    landed = demo_names(client, bank)
    assert 1 <= len(landed) < 6
    resumed = run_cli("--server", server.endpoint, "--bank", bank, "--vlm-state", "dataset:obs/head_inputs", path)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{len(landed)} demos already in the bank skipped" in resumed.stdout
    assert demo_names(client, bank) == [f"demo_{i}" for i in range(6)]


def test_aloha_episode_files(client, tmp_path):
    client.create_bank(name="aloha", action_dim=14, anchor_stride=2,
                       head_path=str(write_head_file(tmp_path)))
    files = [str(tmp_path / f"episode_{i}.hdf5") for i in range(2)]
    for i, f in enumerate(files):
        support.write_aloha(f, length=9 + i)
    summary = build_bank(client, "aloha", files, support.aloha_state, spec="support:aloha_state",
                         options=BuildOptions(task="fold the towel", gripper="observations/qpos", gripper_column=6,
                                              batch_size=4))
    assert summary.imported == 2 and summary.steps == 19
    traces = round0(client, "aloha")
    assert [json.loads(st.trace.metadata_json)["demo"] for st in traces] == ["episode_0", "episode_1"]
    import h5py

    with h5py.File(files[1], "r") as f:
        t = traces[1].trace
        assert t.task == "fold the towel" and t.success
        np.testing.assert_array_equal(from_tensor(t.actions), f["action"][()])
        np.testing.assert_array_equal(from_tensor(t.gripper), f["observations/qpos"][:, 6])
        np.testing.assert_allclose(from_tensor(t.head_inputs), support.aloha_state(
            {"observations/qpos": f["observations/qpos"][()],
             "observations/images/cam_high": f["observations/images/cam_high"][()]}, ""), rtol=0, atol=1e-6)
    with pytest.raises(BuildBankError, match=r"episode_0\.hdf5: no task name"):
        build_bank(client, "aloha", files, support.aloha_state)


def test_openpi_vlm_state_is_the_models_own_prefix_state(client, tmp_path):
    torch = pytest.importorskip("torch")
    import h5py

    import openpi_standin as op
    from traceflow.build_bank import openpi_vlm_state
    from traceflow.integrations import capture_vlm_state

    config = op.Pi0Config()  # width 16 = support.STATE_DIM, action_dim 8
    model = op.PI0Pytorch(config, seed=5).eval()
    path = str(tmp_path / "pi0_demos.hdf5")
    rng = np.random.default_rng(11)
    with h5py.File(path, "w") as f:
        for i, L in enumerate((7, 8)):
            g = f.create_group(f"data/demo_{i}")
            g.create_dataset("actions", data=rng.standard_normal((L, support.ACTION_DIM)))
            g.create_dataset("obs/state", data=rng.standard_normal((L, config.action_dim)).astype(np.float32))
            g.create_dataset("obs/image", data=rng.uniform(-1, 1, (L, 3, 8, 8)).astype(np.float32))
            g.create_dataset("obs/ignored", data=np.zeros((L, 1)))
            g.attrs["task"] = "stack the blocks"

    def make_observation(frames, task):  # what openpi's input transforms would give, batched
        state = torch.as_tensor(frames["obs/state"])
        b = state.shape[0]
        tokens = torch.tensor([[3, 1, 4, 1, 5, 9]] * b)
        return op.Observation(images={"cam0": torch.as_tensor(frames["obs/image"])},
                              image_masks={"cam0": torch.ones(b, dtype=torch.bool)}, state=state,
                              tokenized_prompt=tokens, tokenized_prompt_mask=torch.arange(6)[None, :].expand(b, 6) < 4)

    head = str(tmp_path / "head.safetensors")
    write_head(head, in_dim=config.width)
    client.create_bank(name="pi0", action_dim=support.ACTION_DIM, anchor_stride=2, head_path=head)
    fn = openpi_vlm_state(model, make_observation, datasets=("obs/state", "obs/image"), state_dim=config.width)
    summary = build_bank(client, "pi0", [path], fn, spec="openpi_vlm_state", options=BuildOptions(batch_size=3))
    assert summary.imported == 2 and fn.capture.captures == 3 + 3  # ceil(7/3) + ceil(8/3) prefix passes
    fn.capture.remove()
    # A second, explicit forward: the whole demo in one batch, openpi's 10 Euler steps.
    capture = capture_vlm_state(model)
    with h5py.File(path, "r") as f:
        for st in round0(client, "pi0"):
            g = f["data/" + json.loads(st.trace.metadata_json)["demo"]]
            with torch.no_grad():
                model.sample_actions("cpu", make_observation({"obs/state": g["obs/state"][()],
                                                              "obs/image": g["obs/image"][()]}, ""), num_steps=10)
            expected = capture.state().numpy()
            got = from_tensor(st.trace.head_inputs)
            assert got.shape == expected.shape == (len(g["actions"]), config.width)
            np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6 * np.abs(expected).max())
    capture.remove()


def write_head_file(tmp_path):
    path = tmp_path / "aloha_head.safetensors"
    write_head(str(path), in_dim=support.STATE_DIM)
    return path


def test_bad_inputs_are_one_line_errors(server, client, small_bank, tmp_path):
    bank = small_bank()
    good = str(tmp_path / "good.hdf5")
    support.write_demos(good, n_demos=2)
    base = ("--server", server.endpoint, "--bank", bank, "--vlm-state", "dataset:obs/head_inputs")

    def fails(*args, match):
        r = run_cli(*args)
        assert r.returncode == 1, (r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("build_bank: "), r.stderr
        assert match in lines[0], lines[0]

    fails(*base, str(tmp_path / "missing.hdf5"), match="missing.hdf5: no such file")
    fails(*base, str(tmp_path), match="not a file")
    fails(*base, "--gripper", "obs/grip", good, match="good.hdf5: no demo has the gripper dataset 'obs/grip'")
    fails(*base, "--demo", "demo_7", good, match="good.hdf5: no demo 'data/demo_7'")
    fails("--server", f"tcp://127.0.0.1:{free_port()}", "--connect-deadline-ms", "300", "--bank", bank,
          "--vlm-state", "dataset:obs/head_inputs", good, match="is tracebank-server running there?")
    fails("--server", server.endpoint, "--bank", "nope", "--vlm-state", "dataset:obs/head_inputs", good,
          match="no bank 'nope'")
    fails("--server", server.endpoint, "--bank", bank, "--vlm-state", "dataset:obs/nope", good,
          match="demo demo_0: no dataset 'obs/nope'")
    fails("--server", server.endpoint, "--bank", bank, "--vlm-state", "no_such_module:f", good,
          match="cannot import module 'no_such_module'")
    not_hdf5 = tmp_path / "notes.hdf5"
    not_hdf5.write_text("hello")
    fails(*base, str(not_hdf5), match="notes.hdf5: not an HDF5 file")

    nan_state = str(tmp_path / "nan_state.hdf5")
    support.write_demos(nan_state, n_demos=3, nan_at=(1, 4))
    fails(*base, nan_state, match="nan_state.hdf5: demo demo_1: the VLM state (dataset:obs/head_inputs) is not "
                                  "finite (nan) at step 4")
    nan_action = str(tmp_path / "nan_action.hdf5")
    support.write_demos(nan_action, n_demos=2, nan_at=(0, 7), nan_in="actions")
    fails(*base, nan_action, match="nan_action.hdf5: demo demo_0: dataset 'actions' is not finite (nan) at step 7")
    assert round0(client, bank) == []  # nothing of a refused batch was sent

    fn = dataset_state("obs/head_inputs")
    with pytest.raises(BuildBankError, match=r"demo demo_0: the VLM-state function flat returned shape \(12,\)"):
        build_bank(client, bank, [good], lambda frames, task: np.zeros(len(frames["obs/head_inputs"])), spec="flat")
    with pytest.raises(BuildBankError, match=r"the VLM state has 2 floats, the bank's head takes 16 \(if it is a "
                                             r"T-input head of 8 states: name its 8 --frame-offsets\)"):
        two = lambda frames, task: frames["obs/extra"]  # noqa: E731
        two.datasets = ("obs/extra",)
        build_bank(client, bank, [good], two)
    with pytest.raises(BuildBankError, match=r"failed on steps 0\.\.31: RuntimeError: boom"):
        def boom(frames, task):
            raise RuntimeError("boom")
        support.write_demos(str(tmp_path / "long.hdf5"), n_demos=1, length=40)
        build_bank(client, bank, [str(tmp_path / "long.hdf5")], boom)
    client.create_bank(name="headless", key_dim=4, action_dim=3)
    with pytest.raises(BuildBankError, match="bank 'headless' has no retrieval head"):
        build_bank(client, "headless", [good], fn)
    with pytest.raises(BuildBankError, match="--vlm-state must be"):
        load_vlm_state("nonsense")
    assert round0(client, bank) == []


def test_help_and_progress_lines(server, client, small_bank, tmp_path):
    r = run_cli("--help")
    assert r.returncode == 0 and "--vlm-state" in r.stdout and "resum" in r.stdout.lower()
    bank = small_bank()
    path = str(tmp_path / "demos.hdf5")
    support.write_demos(path, n_demos=3)
    # plain mode: no carriage return; a slow run (> the 1 s delay) ends with a final line.
    r = run_cli("--server", server.endpoint, "--bank", bank, "--vlm-state", "build_bank_support:slow_head_inputs",
                "--progress-mode", "plain", path, env={"BB_SLEEP_S": "0.4"})
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("build_bank demos.hdf5: 3/3 demos (39 frames) in ")


def test_progress_line_text():
    from traceflow.progress import ProgressLine, format_duration, parse_mode

    assert [format_duration(x) for x in (0.4, 26, 250, 7500, -1, float("nan"))] == \
        ["0 s", "26 s", "4 min 10 s", "2 h 05 min", "?", "?"]
    assert parse_mode("plain") == "plain" and parse_mode("off") == "off"
    with pytest.raises(ValueError):
        parse_mode("loud")
    now = [0.0]
    out = []

    class Out:
        def write(self, text):
            out.append(text)

        def flush(self):
            pass

    line = ProgressLine("build_bank a.hdf5", 4, mode="tty", unit="demos", second_unit="frames", out=Out(),
                        clock=lambda: now[0])
    line.add(0, 10)  # within the 1 s delay: silent
    assert out == []
    now[0] = 2.0
    line.add(1, 5)
    assert out[-1] == "\rbuild_bank a.hdf5: 1/4 demos (15 frames), 0.5 demos/s, ETA 6 s\x1b[K"
    now[0] = 4.0
    line.add(3)
    line.finish()
    assert out[-1] == "\rbuild_bank a.hdf5: 4/4 demos (15 frames) in 4.0 s, 1.0 demos/s\x1b[K\n"
    plain = []
    line = ProgressLine("x", 0, mode="plain", out=type("O", (), {"write": lambda self, t: plain.append(t),
                                                                 "flush": lambda self: None})(),
                        clock=lambda: now[0])
    now[0] = 15.0
    line.tick()
    line.finish()
    assert plain == ["x: running, 11 s elapsed\n", "x: done in 11.0 s\n"]
