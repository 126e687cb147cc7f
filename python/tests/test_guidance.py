"""traceflow.guidance (numpy) and traceflow.torch against the C++ GuidanceField (the
binding traceflow.GuidanceField) on random cases, and the properties SPEC §2 fixes.

Agreement: for every case, max |g − g_C++| ≤ 1e-5 · max |g_C++| (relative to the field's
own scale; elementwise rtol would be meaningless on entries that are ~0), and exactly zero
where the C++ field is exactly zero.
"""

import numpy as np
import pytest
import torch

import traceflow
from traceflow.guidance import GuidanceConfig, NumpyGuidance
from traceflow.torch import TorchGuidance

from guidance_cases import cases

CASES = cases(400)
RTOL = 1e-5


def _kwargs(c):
    return dict(success_windows=c["success"], success_similarities=c["similarities"],
                failure_windows=c["failure"], robot_dim=c["robot_dim"])


def _cpp(c):
    field = traceflow.GuidanceField(c["config"], traceflow.ChunkShape(c["H"], c["d"], c["robot_dim"]),
                                    success_windows=c["success"], success_similarities=c["similarities"],
                                    failure_windows=c["failure"])
    return field.guidance_record(c["a_t"], c["t"], c["v"])


def _assert_close(g, reference, what):
    scale = float(np.abs(reference).max())
    if scale == 0.0:
        assert np.all(g == 0.0), f"{what}: the C++ field is exactly zero, got max |g| = {np.abs(g).max()}"
        return
    err = float(np.abs(g - reference).max()) / scale
    assert err <= RTOL, f"{what}: relative error {err:.3g}"


def test_cases_cover_what_the_spec_names():
    """The case set exercises every regime (checked on the C++ field's own records)."""
    records = [_cpp(c)[1] for c in CASES]
    active = [r for r in records if r["g_norm"] > 0]
    assert len(active) >= 200
    assert sum(r["cap_pos"] or r["cap_neg"] or r["cap_total"] for r in active) >= 20
    assert sum(not (r["cap_pos"] or r["cap_neg"] or r["cap_total"]) for r in active) >= 20
    assert sum(c["config"].mode == "direct" for c in CASES) >= 50
    assert sum(c["robot_dim"] < c["d"] for c in CASES) >= 100
    assert sum(len(c["success"]) == 0 for c in CASES) >= 20
    assert sum(len(c["failure"]) == 0 for c in CASES) >= 20
    assert sum(c["t"] <= c["config"].t_cut for c in CASES) >= 20


@pytest.mark.parametrize("index", range(len(CASES)))
def test_numpy_and_torch_match_the_cpp_field(index):
    c = CASES[index]
    g_cpp, _ = _cpp(c)
    g_np = NumpyGuidance(c["config"], **_kwargs(c)).compute(c["a_t"], c["t"], c["v"])
    _assert_close(g_np, g_cpp, "numpy")
    g_torch = TorchGuidance(c["config"], **_kwargs(c))(torch.from_numpy(c["a_t"]), c["t"],
                                                       torch.from_numpy(c["v"])).numpy()
    _assert_close(g_torch, g_cpp, "torch")
    # A device-resident time (a tensor, openpi's expanded_time) takes the no-sync path.
    g_tensor_t = TorchGuidance(c["config"], **_kwargs(c))(
        torch.from_numpy(c["a_t"])[None], torch.tensor([c["t"]]), torch.from_numpy(c["v"])[None])[0].numpy()
    _assert_close(g_tensor_t, g_cpp, "torch, tensor t")


def test_torch_batches_over_the_leading_dimension():
    rows = [c for c in CASES if (c["H"], c["d"], c["robot_dim"]) == (CASES[0]["H"], CASES[0]["d"],
                                                                     CASES[0]["robot_dim"])]
    c = rows[0]
    guidance = TorchGuidance(c["config"], **_kwargs(c))
    xs = torch.stack([torch.from_numpy(r["a_t"]) for r in rows])
    vs = torch.stack([torch.from_numpy(r["v"]) for r in rows])
    ts = torch.tensor([r["t"] for r in rows])
    batched = guidance(xs, ts, vs)
    for i, r in enumerate(rows):
        single = guidance(xs[i], r["t"], vs[i])
        assert torch.allclose(batched[i], single, rtol=1e-6, atol=1e-7 * float(single.abs().max()))


def test_zero_at_and_below_t_cut_and_on_padded_columns():
    rng = np.random.default_rng(3)
    h, d, dr = 50, 32, 14
    config = GuidanceConfig(mode="direct")
    windows = rng.normal(size=(16, h, d)).astype(np.float32)
    kw = dict(success_windows=windows, success_similarities=rng.uniform(size=16), failure_windows=windows[:8],
              robot_dim=dr)
    a, v = rng.normal(size=(h, d)).astype(np.float32), rng.normal(size=(h, d)).astype(np.float32)
    numpy_field, torch_field = NumpyGuidance(config, **kw), TorchGuidance(config, **kw)
    for t in (0.3, np.nextafter(np.float32(0.3), np.float32(0)), 0.1, 0.0):
        assert np.all(numpy_field.compute(a, float(t), v) == 0.0)
        assert torch.all(torch_field(torch.from_numpy(a), float(t), torch.from_numpy(v)) == 0.0)
        assert torch.all(torch_field(torch.from_numpy(a), torch.tensor([float(t)]), torch.from_numpy(v)) == 0.0)
    g = numpy_field.compute(a, 0.9, v)
    assert np.all(g[:, dr:] == 0.0) and np.abs(g[:, :dr]).max() > 0.0
    g = torch_field(torch.from_numpy(a), 0.9, torch.from_numpy(v))
    assert torch.all(g[:, dr:] == 0.0) and g[:, :dr].abs().max() > 0.0


def test_empty_sets_give_zero():
    a = np.ones((10, 3), np.float32)
    assert np.all(NumpyGuidance(horizon=10, dim=3).compute(a, 0.9, a) == 0.0)
    assert torch.all(TorchGuidance(horizon=10, dim=3)(torch.from_numpy(a), 0.9, torch.from_numpy(a)) == 0.0)


def test_non_finite_input_is_rejected():
    w = np.zeros((2, 4, 3), np.float32)
    bad = w.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        NumpyGuidance(success_windows=bad, success_similarities=[1.0, 1.0])
    with pytest.raises(ValueError, match="non-finite"):
        TorchGuidance(failure_windows=bad)
    field = NumpyGuidance(success_windows=w, success_similarities=[1.0, 1.0])
    a = np.zeros((4, 3), np.float32)
    a[0, 0] = np.inf
    with pytest.raises(ValueError, match="A_t"):
        field.compute(a, 0.9, np.ones((4, 3), np.float32))
    with pytest.raises(ValueError, match="A_t"):
        TorchGuidance(success_windows=w, success_similarities=[1.0, 1.0])(torch.from_numpy(a), 0.9,
                                                                           torch.ones(4, 3))


def test_config_defaults_and_validation():
    c = GuidanceConfig()
    assert (c.steps, c.k_pos, c.k_neg, c.sigma_pos, c.lambda_max, c.beta_neg, c.t_cut, c.c_pos, c.c_neg,
            c.c_total, c.temperature, c.mode) == (10, 16, 8, 0.30, 0.20, 0.10, 0.30, 0.20, 0.10, 0.20, 10.0,
                                                  "bounded")
    assert c.lam(0.3) == 0.0 and abs(c.lam(1.0) - 0.2) < 1e-7
    w = np.zeros((1, 4, 3), np.float32)
    for bad in (dict(sigma_pos=0.0), dict(t_cut=1.0), dict(mode="soft"), dict(steps=0), dict(c_total=float("nan"))):
        with pytest.raises(traceflow.TraceFlowError, match="INVALID_ARGUMENT"):
            NumpyGuidance(GuidanceConfig(**bad), success_windows=w, success_similarities=[1.0])
        with pytest.raises(traceflow.TraceFlowError, match="INVALID_ARGUMENT"):
            TorchGuidance(c.replace(**bad), failure_windows=w)


def test_torch_checks_what_numpy_and_cpp_check():
    """Issue 25: TorchGuidance was quieter than numpy and C++ about bad input: NaN t gave
    zeros, +Inf t NaN, NaN in A_t at t <= t_cut passed, finite 1e20 inputs gave NaN, integer
    tensors came back truncated to zeros. Now each raises the package's one error type
    (TraceFlowError, code INVALID_ARGUMENT) where numpy and C++ raise it too."""
    rng = np.random.default_rng(2)
    h, d = 4, 3
    w = rng.normal(size=(2, h, d)).astype(np.float32)
    kw = dict(success_windows=w, success_similarities=[0.9, 0.8], failure_windows=w[:1])
    config = GuidanceConfig()
    a = rng.normal(size=(h, d)).astype(np.float32)
    v = rng.normal(size=(h, d)).astype(np.float32)
    nan_a = a.copy()
    nan_a[1, 1] = np.nan
    big = np.full((h, d), 1e20, np.float32)
    cpp = traceflow.GuidanceField(config, traceflow.ChunkShape(h, d, d), **kw)
    numpy_field = NumpyGuidance(config, **kw)
    torch_field = TorchGuidance(config, **kw)
    bad_inputs = {
        "NaN t": (a, float("nan"), v),
        "+Inf t": (a, float("inf"), v),
        "NaN in A_t at t <= t_cut": (nan_a, 0.2, v),
        "1e20 A_t": (big, 0.9, v),
        "1e30 v": (a, 0.9, np.full((h, d), 1e30, np.float32)),
    }
    for what, (x, t, vv) in bad_inputs.items():
        for name, call in (("C++", lambda: cpp.guidance_record(x, t, vv)),
                           ("numpy", lambda: numpy_field.compute(x, t, vv)),
                           ("torch", lambda: torch_field(torch.from_numpy(x), t, torch.from_numpy(vv))),
                           ("torch, CPU tensor t", lambda: torch_field(torch.from_numpy(x)[None],
                                                                       torch.tensor([t]), torch.from_numpy(vv)[None]))):
            with pytest.raises(traceflow.TraceFlowError) as e:
                call()
            assert e.value.code() == "INVALID_ARGUMENT", (what, name)
    # Integer (and half) tensors are refused, not truncated; float64 works.
    for dtype in (torch.int64, torch.int32, torch.float16):
        with pytest.raises(traceflow.TraceFlowError) as e:
            torch_field(torch.ones(h, d, dtype=dtype), 0.9, torch.ones(h, d, dtype=dtype))
        assert e.value.code() == "INVALID_ARGUMENT" and isinstance(e.value, ValueError)
    g64 = torch_field(torch.from_numpy(a).double(), 0.9, torch.from_numpy(v).double())
    assert g64.dtype == torch.float64 and torch.isfinite(g64).all() and g64.abs().max() > 0
    with pytest.raises(traceflow.TraceFlowError):
        TorchGuidance(config, success_windows=np.full((1, h, d), 1e20, np.float32), success_similarities=[1.0])
    with pytest.raises(traceflow.TraceFlowError):
        TorchGuidance(config, **kw, dtype=torch.int32)


def test_torch_on_a_device_poisons_a_bad_step_without_a_host_sync():
    """Off the CPU the value checks run on the device: a bad t, A_t or v makes g NaN (caught
    in the final chunk by TraceFlowPolicy). The meta device stands in for an accelerator: a
    host read of any value (a sync) raises there, so this step reading none is shown."""
    rng = np.random.default_rng(3)
    h, d = 4, 3
    w = rng.normal(size=(2, h, d)).astype(np.float32)
    kw = dict(success_windows=w, success_similarities=[0.9, 0.8], failure_windows=w[:1])
    a = torch.from_numpy(rng.normal(size=(3, h, d)).astype(np.float32))
    v = torch.from_numpy(rng.normal(size=(3, h, d)).astype(np.float32))
    meta = TorchGuidance(GuidanceConfig(), **kw, device="meta")
    g_meta = meta(a.to("meta"), torch.full((3,), 0.9, device="meta"), v.to("meta"))  # no sync: no error
    assert g_meta.device.type == "meta" and g_meta.shape == (3, h, d)


def _tied_case(L, seed, h=50, d=32, dr=14, sigma=0.3):
    """Windows all at ‖A_i − A_t‖²/(2σ²) = L from A_t (tied logits: the responsibilities are
    as sensitive to a logit's rounding as they get), pi0's shape."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(h, d))
    base[:, dr:] = 0.0

    def windows(k):
        u = rng.normal(size=(k, h, d))
        u[:, :, dr:] = 0.0
        u /= np.linalg.norm(u.reshape(k, -1), axis=1)[:, None, None]
        return (base + sigma * np.sqrt(2.0 * L) * u).astype(np.float32)

    config = GuidanceConfig(sigma_pos=sigma, sigma_neg=sigma, mode="direct", lambda_max=1.0)
    kw = dict(success_windows=windows(16), success_similarities=rng.uniform(0.2, 1.0, 16),
              failure_windows=windows(8), robot_dim=dr)
    return config, kw, base.astype(np.float32), rng.normal(size=(h, d)).astype(np.float32)


@pytest.mark.parametrize("L", [1e2, 1e4])
def test_float32_precision_is_within_the_documented_bound(L):
    """docs/guidance.md, "Precision": against a float64 reference, the C++ field (float32
    dot products) stays within 5·u32·(1 + L) relative, L the largest ‖A_t − A_i‖²/(2σ²);
    TorchGuidance (logits, log-sum-exp and score in float64 by default) within 1e-6 at any L.
    Issue 25: TorchGuidance reached 4.5e-4 relative with large logits (its float32 default
    gives 3e-4 here at L = 1e4)."""
    config, kw, a, v = _tied_case(L, seed=0)
    dr = kw["robot_dim"]
    ref = NumpyGuidance(config, **kw).compute(a, 0.9, v).astype(np.float64)
    scale = np.abs(ref).max()
    cpp = traceflow.GuidanceField(config, traceflow.ChunkShape(a.shape[0], a.shape[1], dr),
                                  success_windows=kw["success_windows"],
                                  success_similarities=kw["success_similarities"],
                                  failure_windows=kw["failure_windows"])
    g_cpp, _ = cpp.guidance_record(a, 0.9, v)
    assert np.abs(g_cpp - ref).max() / scale <= 5 * 2.0 ** -24 * (1 + L)
    g = TorchGuidance(config, **kw)(torch.from_numpy(a), 0.9, torch.from_numpy(v))
    assert g.dtype == torch.float32  # returned in A_t's dtype
    assert np.abs(g.numpy() - ref).max() / scale <= 1e-6
