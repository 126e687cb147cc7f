"""traceflow.guidance (numpy) and traceflow.torch against the C++ GuidanceField (the
binding traceflow.GuidanceField) on random cases, and the properties SPEC §2 fixes.

Agreement: for every case, max |g − g_C++| ≤ 1e-5 · max |g_C++| (relative to the field's
own scale; elementwise rtol would be meaningless on entries that are ~0), and exactly zero
where the C++ field is exactly zero.

TorchGuidance has two CPU formulations (issue 28): backend="native" (the C++ fused step on
the tensors' memory, what "auto" picks on the CPU) and backend="torch" (the fused torch
expression, what every other device runs). The tests of TorchGuidance's behaviour run on
both (the BACKEND parameter), so the accelerator formulation stays tested here too.
"""

import functools
import threading

import numpy as np
import pytest
import torch

import traceflow
from traceflow.guidance import GuidanceConfig, NumpyGuidance
from traceflow.torch import TorchGuidance

from guidance_cases import cases

CASES = cases(400)
RTOL = 1e-5
BACKEND = pytest.mark.parametrize("backend", ["native", "torch"])


def _on(backend):
    """TorchGuidance with backend= set (the tests' switch between the two CPU formulations)."""
    return functools.partial(TorchGuidance, backend=backend)


def _kwargs(c):
    return dict(success_windows=c["success"], success_similarities=c["similarities"],
                failure_windows=c["failure"], robot_dim=c["robot_dim"])


def _cpp(c):
    field = traceflow.GuidanceField(c["config"], traceflow.ChunkShape(c["H"], c["d"], c["robot_dim"]),
                                    success_windows=c["success"], success_similarities=c["similarities"],
                                    failure_windows=c["failure"])
    return field.guidance_record(c["a_t"], c["t"], c["v"])


def _assert_close(g, reference, what, rtol=RTOL):
    scale = float(np.abs(reference).max())
    if scale == 0.0:
        assert np.all(g == 0.0), f"{what}: the C++ field is exactly zero, got max |g| = {np.abs(g).max()}"
        return
    err = float(np.abs(g - reference).max()) / scale
    assert err <= rtol, f"{what}: relative error {err:.3g}"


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
    default = TorchGuidance(c["config"], **_kwargs(c))
    assert default.backend == "native"  # "auto" on the CPU
    outputs = {}
    for backend in ("native", "torch"):
        field = TorchGuidance(c["config"], backend=backend, **_kwargs(c))
        g_torch = field(torch.from_numpy(c["a_t"]), c["t"], torch.from_numpy(c["v"])).numpy()
        _assert_close(g_torch, g_cpp, f"torch, backend={backend}")
        _assert_close(g_torch, g_np, f"torch, backend={backend}, against numpy")
        # A device-resident time (a tensor, openpi's expanded_time) takes the no-sync path.
        g_tensor_t = field(torch.from_numpy(c["a_t"])[None], torch.tensor([c["t"]]),
                           torch.from_numpy(c["v"])[None])[0].numpy()
        _assert_close(g_tensor_t, g_cpp, f"torch, backend={backend}, tensor t")
        outputs[backend] = g_torch
    # The two formulations are the same float64 computation but for the order of sums.
    _assert_close(outputs["native"], outputs["torch"], "native against the torch expression", rtol=1e-10)
    assert np.array_equal(default(torch.from_numpy(c["a_t"]), c["t"], torch.from_numpy(c["v"])).numpy(),
                          outputs["native"])


@BACKEND
def test_torch_batches_over_the_leading_dimension(backend):
    rows = [c for c in CASES if (c["H"], c["d"], c["robot_dim"]) == (CASES[0]["H"], CASES[0]["d"],
                                                                     CASES[0]["robot_dim"])]
    c = rows[0]
    guidance = _on(backend)(c["config"], **_kwargs(c))
    xs = torch.stack([torch.from_numpy(r["a_t"]) for r in rows])
    vs = torch.stack([torch.from_numpy(r["v"]) for r in rows])
    ts = torch.tensor([r["t"] for r in rows])
    batched = guidance(xs, ts, vs)
    for i, r in enumerate(rows):
        single = guidance(xs[i], r["t"], vs[i])
        assert torch.allclose(batched[i], single, rtol=1e-6, atol=1e-7 * float(single.abs().max()))


@BACKEND
def test_zero_at_and_below_t_cut_and_on_padded_columns(backend):
    rng = np.random.default_rng(3)
    h, d, dr = 50, 32, 14
    config = GuidanceConfig(mode="direct")
    windows = rng.normal(size=(16, h, d)).astype(np.float32)
    kw = dict(success_windows=windows, success_similarities=rng.uniform(size=16), failure_windows=windows[:8],
              robot_dim=dr)
    a, v = rng.normal(size=(h, d)).astype(np.float32), rng.normal(size=(h, d)).astype(np.float32)
    numpy_field, torch_field = NumpyGuidance(config, **kw), _on(backend)(config, **kw)
    for t in (0.3, np.nextafter(np.float32(0.3), np.float32(0)), 0.1, 0.0):
        assert np.all(numpy_field.compute(a, float(t), v) == 0.0)
        assert torch.all(torch_field(torch.from_numpy(a), float(t), torch.from_numpy(v)) == 0.0)
        assert torch.all(torch_field(torch.from_numpy(a), torch.tensor([float(t)]), torch.from_numpy(v)) == 0.0)
    g = numpy_field.compute(a, 0.9, v)
    assert np.all(g[:, dr:] == 0.0) and np.abs(g[:, :dr]).max() > 0.0
    g = torch_field(torch.from_numpy(a), 0.9, torch.from_numpy(v))
    assert torch.all(g[:, dr:] == 0.0) and g[:, :dr].abs().max() > 0.0


@BACKEND
def test_empty_sets_give_zero(backend):
    a = np.ones((10, 3), np.float32)
    assert np.all(NumpyGuidance(horizon=10, dim=3).compute(a, 0.9, a) == 0.0)
    assert torch.all(_on(backend)(horizon=10, dim=3)(torch.from_numpy(a), 0.9, torch.from_numpy(a)) == 0.0)


@BACKEND
def test_non_finite_input_is_rejected(backend):
    w = np.zeros((2, 4, 3), np.float32)
    bad = w.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        NumpyGuidance(success_windows=bad, success_similarities=[1.0, 1.0])
    with pytest.raises(ValueError, match="non-finite"):
        _on(backend)(failure_windows=bad)
    field = NumpyGuidance(success_windows=w, success_similarities=[1.0, 1.0])
    a = np.zeros((4, 3), np.float32)
    a[0, 0] = np.inf
    with pytest.raises(ValueError, match="A_t"):
        field.compute(a, 0.9, np.ones((4, 3), np.float32))
    with pytest.raises(ValueError, match="A_t"):
        _on(backend)(success_windows=w, success_similarities=[1.0, 1.0])(torch.from_numpy(a), 0.9,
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


@BACKEND
def test_torch_checks_what_numpy_and_cpp_check(backend):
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
    torch_field = _on(backend)(config, **kw)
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
        _on(backend)(config, success_windows=np.full((1, h, d), 1e20, np.float32), success_similarities=[1.0])
    with pytest.raises(traceflow.TraceFlowError):
        _on(backend)(config, **kw, dtype=torch.int32)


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


@BACKEND
@pytest.mark.parametrize("L", [1e2, 1e4])
def test_float32_precision_is_within_the_documented_bound(L, backend):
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
    g = _on(backend)(config, **kw)(torch.from_numpy(a), 0.9, torch.from_numpy(v))
    assert g.dtype == torch.float32  # returned in A_t's dtype
    assert np.abs(g.numpy() - ref).max() / scale <= 1e-6


# ---- The fused formulation (issue 28): cases the random set does not stress.

def _field_pair(config, h, d, dr, success, sims, failure, **torch_kw):
    cpp = traceflow.GuidanceField(config, traceflow.ChunkShape(h, d, dr), success_windows=success,
                                  success_similarities=sims, failure_windows=failure)
    fused = TorchGuidance(config, success_windows=success, success_similarities=sims, failure_windows=failure,
                          robot_dim=dr, **torch_kw)
    return cpp, fused


@BACKEND
@pytest.mark.parametrize("k_pos,k_neg", [(64, 1), (1, 40), (37, 23), (1, 0), (0, 1), (64, 32)])
def test_fused_many_windows_and_unequal_sets_match_the_cpp_field(k_pos, k_neg, backend):
    """Success and failure stacks of very different sizes (the fused path stacks each outcome
    separately; a mix-up of the two would show here), pi0's shape with padded columns."""
    rng = np.random.default_rng(k_pos * 100 + k_neg)
    h, d, dr = 50, 32, 14
    base = rng.normal(size=(h, d)).astype(np.float32)
    spread = 0.5 * 0.3 / np.sqrt(h * dr)
    success = (base + spread * rng.normal(size=(k_pos, h, d))).astype(np.float32)
    failure = (base + spread * rng.normal(size=(k_neg, h, d))).astype(np.float32)
    sims = rng.uniform(0.2, 1.0, k_pos).astype(np.float32)
    for mode in ("bounded", "direct"):
        config = GuidanceConfig(mode=mode, lambda_max=0.8, beta_neg=0.4)
        cpp, fused = _field_pair(config, h, d, dr, success, sims, failure, backend=backend)
        for _ in range(3):
            a = (base + spread * rng.normal(size=(h, d))).astype(np.float32)
            v = (rng.uniform(0.01, 10.0) * rng.normal(size=(h, d))).astype(np.float32)
            g_cpp, record = cpp.guidance_record(a, 0.8, v)
            g = fused(torch.from_numpy(a), 0.8, torch.from_numpy(v)).numpy()
            assert record["g_norm"] > 0
            _assert_close(g, g_cpp, f"K+={k_pos} K-={k_neg} {mode}")
            assert np.all(g[:, dr:] == 0.0)


@BACKEND
@pytest.mark.parametrize("which", ["cap_pos", "cap_neg", "cap_total", "none"])
def test_fused_caps_bind_as_the_cpp_field_says(which, backend):
    """Each cap alone binding (checked on the C++ record), then the fused g equal to the field's."""
    rng = np.random.default_rng(7)
    h, d = 10, 8
    base = rng.normal(size=(h, d)).astype(np.float32)
    success = (base + 0.3 * rng.normal(size=(6, h, d))).astype(np.float32)
    failure = (base + 0.3 * rng.normal(size=(5, h, d))).astype(np.float32)
    sims = rng.uniform(0.2, 1.0, 6).astype(np.float32)
    a = (base + 0.3 * rng.normal(size=(h, d))).astype(np.float32)
    v = rng.normal(size=(h, d)).astype(np.float32)
    caps = {"cap_pos": dict(c_pos=1e-3, c_neg=1e3, c_total=1e3), "cap_neg": dict(c_pos=1e3, c_neg=1e-3, c_total=1e3),
            "cap_total": dict(c_pos=1e3, c_neg=1e3, c_total=1e-3), "none": dict(c_pos=1e3, c_neg=1e3, c_total=1e3)}
    config = GuidanceConfig(lambda_max=1.0, beta_neg=0.5, **caps[which])
    cpp, fused = _field_pair(config, h, d, d, success, sims, failure, backend=backend)
    g_cpp, record = cpp.guidance_record(a, 0.9, v)
    assert {k for k in ("cap_pos", "cap_neg", "cap_total") if record[k]} == ({which} - {"none"})
    g = fused(torch.from_numpy(a), 0.9, torch.from_numpy(v)).numpy()
    _assert_close(g, g_cpp, which)
    if which == "cap_total":  # the capped norm is c_total·‖v‖ itself
        assert np.linalg.norm(g) == pytest.approx(1e-3 * np.linalg.norm(v), rel=1e-6)


@BACKEND
@pytest.mark.parametrize("mode", ["bounded", "direct"])
def test_fused_batch_rows_with_their_own_times_match_one_row_at_a_time(mode, backend):
    """B = 5 rows, each with its own A_t, v and t (a B-vector: the tensor-λ path), two of them
    at or below t_cut: each row equals the C++ field on that row, those two exactly zero."""
    rng = np.random.default_rng(11)
    h, d, dr = 50, 32, 14
    base = rng.normal(size=(h, d)).astype(np.float32)
    success = (base + 0.01 * rng.normal(size=(16, h, d))).astype(np.float32)
    failure = (base + 0.01 * rng.normal(size=(8, h, d))).astype(np.float32)
    sims = rng.uniform(0.2, 1.0, 16).astype(np.float32)
    config = GuidanceConfig(mode=mode)
    cpp, fused = _field_pair(config, h, d, dr, success, sims, failure, backend=backend)
    times = np.array([1.0, 0.3, 0.75, 0.1, 0.5], np.float32)
    a = (base + 0.01 * rng.normal(size=(5, h, d))).astype(np.float32)
    v = (rng.uniform(0.01, 5.0, size=(5, 1, 1)) * rng.normal(size=(5, h, d))).astype(np.float32)
    g = fused(torch.from_numpy(a), torch.from_numpy(times), torch.from_numpy(v)).numpy()
    for i, t in enumerate(times):
        g_cpp, _ = cpp.guidance_record(a[i], float(t), v[i])
        _assert_close(g[i], g_cpp, f"row {i}, t={t}")
        if config.lam(float(t)) == 0.0:  # the C++ Lambda: float32 0.3 is at t_cut
            assert np.all(g[i] == 0.0)
        else:
            assert np.abs(g[i]).max() > 0
    assert sum(config.lam(float(t)) == 0.0 for t in times) == 2


@BACKEND
@pytest.mark.parametrize("index", range(0, 400, 7))
def test_fused_float64_inputs_and_float32_working_dtype(index, backend):
    """float64 A_t and v come back float64 and equal the field; dtype=torch.float32 (the
    working dtype of devices without float64) agrees with it within 1e-3 (both are then
    float32 computations, each within 5·u32·(1 + L) of the exact field)."""
    c = CASES[index]
    g_cpp, _ = _cpp(c)
    a64, v64 = torch.from_numpy(c["a_t"]).double(), torch.from_numpy(c["v"]).double()
    g64 = _on(backend)(c["config"], **_kwargs(c))(a64, c["t"], v64)
    assert g64.dtype == torch.float64
    _assert_close(g64.numpy(), g_cpp, "float64 in")
    g32 = _on(backend)(c["config"], dtype=torch.float32, **_kwargs(c))(torch.from_numpy(c["a_t"]), c["t"],
                                                                        torch.from_numpy(c["v"]))
    assert g32.dtype == torch.float32
    scale = float(np.abs(g_cpp).max())
    if scale == 0.0:
        assert torch.all(g32 == 0.0)
    else:
        assert float(np.abs(g32.numpy() - g_cpp).max()) <= 1e-3 * scale


@BACKEND
def test_fused_drops_a_failure_set_with_zero_weight_and_still_checks_it(backend):
    """β− = 0: g− is exactly zero, so the fused path leaves the failure stack out; g equals
    the field's, and a failure-only field with β− = 0 is exactly zero (A_t still checked)."""
    rng = np.random.default_rng(5)
    h, d = 4, 3
    w = rng.normal(size=(3, h, d)).astype(np.float32)
    a, v = rng.normal(size=(h, d)).astype(np.float32), rng.normal(size=(h, d)).astype(np.float32)
    config = GuidanceConfig(beta_neg=0.0, lambda_max=1.0)
    cpp, fused = _field_pair(config, h, d, d, w, [0.9, 0.5, 0.1], w[:2] + 0.1, backend=backend)
    _assert_close(fused(torch.from_numpy(a), 0.9, torch.from_numpy(v)).numpy(), cpp.guidance_record(a, 0.9, v)[0],
                  "beta 0")
    only_failures = _on(backend)(config, failure_windows=w)
    assert torch.all(only_failures(torch.from_numpy(a), 0.9, torch.from_numpy(v)) == 0.0)
    bad = a.copy()
    bad[0, 0] = np.nan
    with pytest.raises(traceflow.TraceFlowError):
        only_failures(torch.from_numpy(bad), 0.9, torch.from_numpy(v))


class _Dispatched(torch.utils._python_dispatch.TorchDispatchMode):
    """The aten operations a call dispatches: kernels (views and host reads left out) and host reads."""

    def __init__(self):
        super().__init__()
        self.kernels, self.host_reads = [], 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        view = any(r.alias_info is not None and not r.alias_info.is_write for r in func._schema.returns)
        if name == "_local_scalar_dense":
            self.host_reads += 1
        elif not view and not name.startswith("empty"):
            self.kernels.append(name)
        return func(*args, **(kwargs or {}))


# The kernels per step docs/python.md and traceflow/torch.py state: two outcomes, CPU, the
# torch expression (backend="torch"); the native step dispatches none.
KERNELS_PER_STEP = {("bounded", False): 32, ("bounded", True): 33, ("direct", False): 21, ("direct", True): 22}


@pytest.mark.parametrize("mode,padded", sorted(KERNELS_PER_STEP))
def test_fused_step_dispatches_the_documented_number_of_kernels(mode, padded):
    """The count the docs state, per step at pi0's shape with both outcomes (a change to the
    expression that adds or removes an operation must update the docs); no Python loop over
    windows: the count does not grow with K. The native backend (the CPU default) dispatches
    no torch kernel and reads nothing back through torch, with a number or a tensor t."""
    rng = np.random.default_rng(1)
    h, d = 50, 32
    dr = 14 if padded else d
    counts = []
    for k in (2, 16, 48):
        w = rng.normal(size=(k, h, d)).astype(np.float32)
        kw = dict(success_windows=w, success_similarities=rng.uniform(size=k), failure_windows=w[: k // 2] + 0.1,
                  robot_dim=dr)
        field = TorchGuidance(GuidanceConfig(mode=mode), backend="torch", **kw)
        x, v = torch.randn(1, h, d), torch.randn(1, h, d)
        with _Dispatched() as seen:
            field(x, 0.9, v)
        counts.append(len(seen.kernels))
        assert seen.host_reads == 4  # the CPU value checks: min and max of A_t and of v
        native = TorchGuidance(GuidanceConfig(mode=mode), **kw)
        assert native.backend == "native"
        for t in (0.9, torch.full((1,), 0.9), torch.tensor([0.9, 0.2])):
            xs, vs = (x, v) if t.__class__ is float or t.numel() == 1 else (x.expand(2, h, d), v.expand(2, h, d))
            with _Dispatched() as seen_native:
                g = native(xs, t, vs)
            assert seen_native.kernels == [] and seen_native.host_reads == 0, seen_native.kernels
            assert g.abs().max() > 0
    assert counts == [KERNELS_PER_STEP[(mode, padded)]] * 3, seen.kernels


def test_fused_device_step_reads_nothing_back():
    """On a device (meta stands in) with a device tensor t the step dispatches no host read,
    and the documented kernels (the value checks and λ on the device too)."""
    rng = np.random.default_rng(3)
    w = rng.normal(size=(4, 10, 8)).astype(np.float32)
    field = TorchGuidance(GuidanceConfig(), success_windows=w, success_similarities=rng.uniform(size=4),
                          failure_windows=w[:2], device="meta")
    for t, kernels in ((torch.full((2,), 0.9, device="meta"), 45), (0.9, 38)):
        with _Dispatched() as seen:
            g = field(torch.empty(2, 10, 8, device="meta"), t, torch.empty(2, 10, 8, device="meta"))
        assert g.shape == (2, 10, 8) and seen.host_reads == 0
        assert len(seen.kernels) == kernels, seen.kernels


@BACKEND
@pytest.mark.parametrize("seed", range(6))
def test_fused_float32_working_dtype_is_within_the_documented_bound_far_from_the_origin(seed, backend):
    """docs/guidance.md, "Precision": TorchGuidance(dtype=torch.float32) within 5·u32·(1 + L)
    of the float64 reference. Actions ~10 from the origin with windows close together (small
    L) are where the centring must be exact: an unrounded float64 centre, cast to float32,
    shifted A_t − c against W_i − c and gave ~90·u32·(1 + L) (guidance_precision.py)."""
    rng = np.random.default_rng(100 + seed)
    h, d, dr, sigma = 50, 32, 14, 0.3
    base = 10.0 * rng.normal(size=(h, d))
    spread = sigma / np.sqrt(h * dr)  # logits of order 1
    success = (base + spread * rng.normal(size=(16, h, d))).astype(np.float32)
    failure = (base + spread * rng.normal(size=(8, h, d))).astype(np.float32)
    a = (base + spread * rng.normal(size=(h, d))).astype(np.float32)
    v = rng.normal(size=(h, d)).astype(np.float32)
    config = GuidanceConfig(sigma_pos=sigma, sigma_neg=sigma, mode="direct", lambda_max=1.0, beta_neg=0.3)
    kw = dict(success_windows=success, success_similarities=rng.uniform(0.2, 1.0, 16), failure_windows=failure,
              robot_dim=dr)
    ref = NumpyGuidance(config, **kw).compute(a, 0.9, v).astype(np.float64)
    active = lambda w: w[..., :dr].astype(np.float64).reshape(len(w), -1)  # noqa: E731
    l_max = max(np.max(np.sum((active(w) - active(a[None])) ** 2, -1)) for w in (success, failure)) / (2 * sigma ** 2)
    g = _on(backend)(config, dtype=torch.float32, **kw)(torch.from_numpy(a), 0.9, torch.from_numpy(v)).numpy()
    assert np.abs(g - ref).max() / np.abs(ref).max() <= 5 * 2.0 ** -24 * (1 + l_max)


# ---- The native backend (issue 28): the C++ fused step on the tensors' own memory.

def _pi0_case(seed, dr=14, k_pos=16, k_neg=8):
    rng = np.random.default_rng(seed)
    h, d = 50, 32
    base = rng.normal(size=(h, d)).astype(np.float32)
    spread = 0.3 / np.sqrt(h * dr)
    kw = dict(success_windows=(base + spread * rng.normal(size=(k_pos, h, d))).astype(np.float32),
              success_similarities=rng.uniform(0.2, 1.0, k_pos), robot_dim=dr,
              failure_windows=(base + spread * rng.normal(size=(k_neg, h, d))).astype(np.float32))
    a = (base + spread * rng.normal(size=(4, h, d))).astype(np.float32)
    v = (rng.uniform(0.01, 5.0, size=(4, 1, 1)) * rng.normal(size=(4, h, d))).astype(np.float32)
    return kw, torch.from_numpy(a), torch.from_numpy(v)


@pytest.mark.parametrize("mode", ["bounded", "direct"])
def test_native_reads_any_strides_and_mixed_dtypes_as_the_torch_expression_does(mode):
    """Non-contiguous A_t and v (a transposed copy viewed back, a column slice of a wider
    tensor, a broadcast batch), float64 or mixed float32/float64 inputs, a 2-D A_t with a
    1 × H × d v: the native step reads them in place and gives the torch expression's g."""
    kw, a, v = _pi0_case(1)
    config = GuidanceConfig(mode=mode)
    native, fused = TorchGuidance(config, **kw), TorchGuidance(config, backend="torch", **kw)
    wide = torch.zeros(4, 50, 40)
    wide[:, :, 3:35] = a
    views = {
        "transposed": (a.transpose(1, 2).contiguous().transpose(1, 2), v.transpose(1, 2).contiguous().transpose(1, 2)),
        "column slice": (wide[:, :, 3:35], v),
        "broadcast row": (a[:1].expand(4, 50, 32), v[:1].expand(4, 50, 32)),
        "float64": (a.double(), v.double()),
        "mixed": (a, v.double()),
        "mixed, other way": (a.double(), v),
        "2-D A_t": (a[0], v[:1]),
    }
    for what, (x, vv) in views.items():
        assert what in ("float64", "mixed", "mixed, other way", "2-D A_t") or not (x.is_contiguous() and
                                                                                   vv.is_contiguous()), what
        for t in (0.8, torch.tensor([0.8, 0.9, 0.2, 1.0]) if x.dim() == 3 else 0.8):
            g, reference = native(x, t, vv), fused(x, t, vv)
            assert g.dtype == x.dtype and g.shape == x.shape, what
            _assert_close(g.numpy(), reference.numpy(), what, rtol=1e-10)
            assert torch.all(g[..., 14:] == 0.0)


def test_native_batch_with_lerobot_times_and_errors_on_bad_time_shapes():
    """LeRobot's B × H time (each row's largest) and openpi's B-vector give the rows the C++
    field gives one at a time; a time vector of the wrong length is an InvalidArgumentError."""
    kw, a, v = _pi0_case(2)
    config = GuidanceConfig()
    native = TorchGuidance(config, **kw)
    cpp = traceflow.GuidanceField(config, traceflow.ChunkShape(50, 32, 14), success_windows=kw["success_windows"],
                                  success_similarities=kw["success_similarities"],
                                  failure_windows=kw["failure_windows"])
    times = torch.tensor([0.9, 0.3, 0.6, 0.0])
    prefix = times[:, None].repeat(1, 50)
    prefix[:, :5] = 0.0  # the hard prefix's rows are 0
    for t in (times, prefix):
        g = native(a, t, v).numpy()
        for i, ti in enumerate(times.tolist()):
            _assert_close(g[i], cpp.guidance(a[i].numpy(), ti, v[i].numpy()), f"row {i}")
        assert np.all(g[1] == 0.0) and np.all(g[3] == 0.0)
    with pytest.raises(traceflow.errors.InvalidArgumentError, match="one time per batch row"):
        native(a, torch.tensor([0.9, 0.8]), v)


def test_native_refuses_what_it_cannot_read_and_backend_choices():
    kw, a, v = _pi0_case(3)
    with pytest.raises(traceflow.errors.InvalidArgumentError, match="backend"):
        TorchGuidance(backend="cuda", **kw)
    with pytest.raises(traceflow.errors.InvalidArgumentError, match="native"):
        TorchGuidance(backend="native", device="meta", **kw)
    assert TorchGuidance(device="meta", **kw).backend == "torch"  # auto off the CPU
    assert TorchGuidance(backend="torch", **kw).backend == "torch"
    native = TorchGuidance(**kw)
    with pytest.raises(traceflow.errors.InvalidArgumentError, match="dense CPU"):
        native(a.to("meta"), 0.9, v.to("meta"))
    with pytest.raises(traceflow.errors.InvalidArgumentError, match="dense CPU"):
        native(a.to_sparse(), 0.9, v)
    with pytest.raises(traceflow.errors.InvalidArgumentError, match="B × 50 × 32"):
        native(a, 0.9, v[:2])
    bad = v.clone()
    bad[3, 49, 31] = float("inf")  # the last entry of the last row, a padded column
    with pytest.raises(traceflow.errors.InvalidArgumentError, match="v holds a non-finite value"):
        native(a, 0.2, bad)  # t <= t_cut: still checked
    bad[3, 49, 31] = 2e9
    with pytest.raises(traceflow.errors.InvalidArgumentError, match="v holds a value beyond"):
        native(a, 0.9, bad)
    bad_a = a.clone()
    bad_a[0, 0, 0], bad_a[2, 3, 4] = 2e9, float("nan")  # NaN anywhere wins, as in the torch path
    with pytest.raises(traceflow.errors.InvalidArgumentError, match="A_t holds a non-finite value"):
        native(bad_a, 0.9, bad)
    with pytest.raises(traceflow.errors.InvalidArgumentError, match="A_t holds a value beyond"):
        native(bad_a.nan_to_num(0.0), 0.9, v)
    # The caller's tensors are read, never written; autograd tensors are fine.
    x = a.clone().requires_grad_()
    g = native(x, 0.9, v)
    assert not g.requires_grad and torch.equal(x.detach(), a)


def test_native_one_instance_serves_several_threads():
    """TorchGuidance stays immutable with the native backend (its scratch is per thread):
    four threads sharing one instance get each the result of a lone call."""
    kw, a, v = _pi0_case(4, dr=32)
    native = TorchGuidance(GuidanceConfig(), **kw)
    expected = [native(a[i], 0.9, v[i]) for i in range(4)]
    failures = []

    def work(i):
        for _ in range(200):
            if not torch.equal(native(a[i], 0.9, v[i]), expected[i]):
                failures.append(i)
                return

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert failures == []
