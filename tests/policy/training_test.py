"""Short runs of the training scripts (sim/training/) on a tiny synthetic demo file, and
their outputs checked by the C++ loaders through flow-policy-tool (FLOW_POLICY_TOOL).
Run by ctest (test `policy_training`); seconds, not minutes."""
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TRAINING = os.path.join(ROOT, "sim", "training")
sys.path.insert(0, TRAINING)
import demos  # noqa: E402
import safetensors_io  # noqa: E402

PY = sys.executable
TOOL = os.environ.get("FLOW_POLICY_TOOL", "")


def run(*args):
    out = subprocess.run([PY, *args], check=True, capture_output=True, text=True, timeout=120)
    return out.stdout


def tool(*args):
    assert TOOL and os.path.exists(TOOL), "set FLOW_POLICY_TOOL to the flow-policy-tool binary"
    out = subprocess.run([TOOL, *args], capture_output=True, text=True, timeout=60)
    return out.returncode, out.stdout, out.stderr


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("demos") / "demos.hdf5")
    demos.synthetic(path, episodes=24, seed=5, min_len=30, max_len=40)
    return path


def train_policy(data, out, seed=0, arch="mlp"):
    stdout = run(os.path.join(TRAINING, "train_policy.py"), "--data", data, "--out", out, "--steps", "25",
                 "--batch-size", "64", "--hidden", "32", "--depth", "3", "--time-dim", "16",
                 "--seed", str(seed), "--log-every", "0", "--arch", arch)
    return json.loads(stdout.strip().splitlines()[-1])


def test_train_policy_is_deterministic_and_matches_cpp(data, tmp_path):
    a = train_policy(data, str(tmp_path / "a.safetensors"))
    b = train_policy(data, str(tmp_path / "b.safetensors"))
    c = train_policy(data, str(tmp_path / "c.safetensors"), seed=1)
    assert a["sha256"] == b["sha256"]
    assert a["sha256"] != c["sha256"]
    assert a["steps"] == 25 and a["parameters"] > 0
    _, meta, sha = safetensors_io.read(str(tmp_path / "a.safetensors"))
    assert sha == a["sha256"]
    assert meta["traceflow.arch"] == "flow_mlp" and meta["traceflow.horizon"] == "10"
    stats = json.loads(meta["traceflow.norm_stats"])["norm_stats"]
    assert len(stats["actions"]["mean"]) == 4 and len(stats["state"]["std"]) == 32

    check_cpp_matches_torch(tmp_path, a)


def check_cpp_matches_torch(tmp_path, a):
    """a.safetensors (trained as `a`) agrees with torch in C++ on a fresh fixture, and
    c.safetensors (another seed) does not: the comparison can fail."""
    fixture = str(tmp_path / "fixture.safetensors")
    run(os.path.join(TRAINING, "policy_fixture.py"), "--weights", str(tmp_path / "a.safetensors"),
        "--out", fixture, "--rows", "16")
    rc, out, err = tool("--weights", str(tmp_path / "a.safetensors"), "--fixture", fixture)
    assert rc == 0, err
    report = json.loads(out)
    assert report["sha256"] == a["sha256"] and report["parameters"] == a["parameters"]
    assert report["max_abs_error"] <= 1e-5
    rc, out, _ = tool("--weights", str(tmp_path / "c.safetensors"), "--fixture", fixture)
    assert rc == 1 and json.loads(out)["max_abs_error"] > 1e-3


def test_train_object_centric_policy_is_deterministic_and_matches_cpp(data, tmp_path):
    a = train_policy(data, str(tmp_path / "a.safetensors"), arch="objects")
    b = train_policy(data, str(tmp_path / "b.safetensors"), arch="objects")
    c = train_policy(data, str(tmp_path / "c.safetensors"), seed=1, arch="objects")
    assert a["sha256"] == b["sha256"] and a["sha256"] != c["sha256"]
    _, meta, _ = safetensors_io.read(str(tmp_path / "a.safetensors"))
    assert meta["traceflow.arch"] == "flow_objects" and meta["traceflow.obs_layout"] == "packing32"
    assert "traceflow.depth" not in meta
    check_cpp_matches_torch(tmp_path, a)


def test_policy_with_nan_weight_is_refused(data, tmp_path):
    path = str(tmp_path / "p.safetensors")
    train_policy(data, path)
    tensors, meta, _ = safetensors_io.read(path)
    tensors["layers.1.weight"][0, 0] = float("nan")
    safetensors_io.write(path, tensors, meta)
    rc, _, err = tool("--weights", path)
    assert rc == 1 and "layers.1.weight" in err


def test_train_head_loads_in_the_bank_and_beats_the_random_head(data, tmp_path):
    out = str(tmp_path / "head.safetensors")
    report_path = str(tmp_path / "report.json")
    run(os.path.join(TRAINING, "train_head.py"), "--data", data, "--out", out, "--steps", "150",
        "--batch-size", "128", "--hidden", "64", "--out-dim", "32", "--val-fraction", "0.25",
        "--log-every", "0", "--report", report_path)
    with open(report_path) as f:
        report = json.load(f)
    fixture = str(tmp_path / "head_fixture.safetensors")
    run(os.path.join(TRAINING, "policy_fixture.py"), "--weights", out, "--out", fixture, "--rows", "16")
    rc, stdout, err = tool("--head", out, "--fixture", fixture)
    assert rc == 0, err
    loaded = json.loads(stdout)
    assert loaded["sha256"] == report["sha256"]
    assert loaded["input_dim"] == 128 and loaded["output_dim"] == 32
    assert loaded["max_abs_error"] <= 1e-5
    # Loose: the trained head matches held-out steps at closer progress than the random one.
    print("head evaluation:", json.dumps({k: report[k] for k in ("trained", "random")}))
    assert report["trained"]["progress_error"] < 0.9 * report["random"]["progress_error"]


def test_train_head_t_input(data, tmp_path):
    out = str(tmp_path / "head_t.safetensors")
    run(os.path.join(TRAINING, "train_head.py"), "--data", data, "--out", out, "--steps", "5",
        "--batch-size", "64", "--hidden", "32", "--out-dim", "16", "--input", "T", "--log-every", "0")
    rc, stdout, err = tool("--head", out)
    assert rc == 0, err
    assert json.loads(stdout)["input_dim"] == 3 * 128
