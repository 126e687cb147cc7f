"""The JAX guidance of docs/python.md, tested as far as numpy allows (issue 28, item 4).

JAX cannot be installed here. The doc's snippet (between its markers) uses only functions
numpy has under the same names, so it is read from the doc and run with `jnp` bound to
numpy; it must equal the C++ field on the comparison cases (guidance_cases.py, ≤ 1e-5
relative, exactly zero where the field is). `numpy_guidance_constants` / `numpy_guidance`
below are the same code transcribed by hand, line by line, into numpy; they must give what
the doc's snippet gives (so neither drifts from the other unnoticed). What this cannot
show: jit tracing, and JAX's float32 default (the cases run in float64, as with
jax_enable_x64).
"""

import os
import re

import numpy as np
import pytest

import traceflow
from traceflow.guidance import GuidanceConfig, log_softmax_prior

from guidance_cases import cases

DOC = os.path.join(os.path.dirname(__file__), "..", "..", "docs", "python.md")
CASES = cases(400)
RTOL = 1e-5


def _doc_snippet():
    with open(DOC, encoding="utf-8") as f:
        text = f.read()
    m = re.search(r"<!-- snippet: jax guidance[^\n]*-->\n```python\n(.*?)```\n<!-- snippet end -->", text, re.S)
    assert m, f"no jax guidance snippet in {DOC}"
    code = m.group(1)
    assert code.count("import jax.numpy as jnp\n") == 1 and "import" not in code.replace("import jax.numpy as jnp", "")
    namespace = {}
    exec(compile(code.replace("import jax.numpy as jnp", "import numpy as jnp"), DOC, "exec"), namespace)
    return namespace["guidance_constants"], namespace["guidance"]


DOC_CONSTANTS, DOC_GUIDANCE = _doc_snippet()


# ---- The hand transcription (numpy), line by line from the doc's snippet.

def numpy_guidance_constants(success, success_log_prior, failure, cfg, robot_dim, k_pos, k_neg):
    h = success.shape[1] if success.shape[0] else failure.shape[1]
    n = h * robot_dim

    def stack(windows, log_w, k):
        w = np.asarray(windows)[:, :, :robot_dim].reshape(-1, n)
        pad = k - w.shape[0]
        return (np.concatenate([w, np.zeros((pad, n), w.dtype)]),
                np.concatenate([np.asarray(log_w, w.dtype), np.full((pad,), -np.inf, w.dtype)]))

    w_pos, logw_pos = stack(success, success_log_prior, k_pos)
    w_neg, logw_neg = stack(failure, np.full((failure.shape[0],), -np.log(max(failure.shape[0], 1))), k_neg)
    real = np.concatenate([np.isfinite(logw_pos), np.isfinite(logw_neg)])
    both = np.concatenate([w_pos, w_neg])
    centre = np.where(real[:, None], both, 0.0).sum(0) / max(int(real.sum()), 1)
    c = {"centre": centre.reshape(h, robot_dim)}
    coef, caps = [], []
    for y, w, log_w, sigma, weight, cap in (("pos", w_pos, logw_pos, cfg.sigma_pos, -1.0, cfg.c_pos),
                                            ("neg", w_neg, logw_neg, cfg.sigma_neg, cfg.beta_neg, cfg.c_neg)):
        inv_var = 1.0 / sigma ** 2
        has = bool(np.isfinite(log_w).any()) and weight != 0.0
        centred = w - centre
        c["w_" + y] = centred
        c["b_" + y] = log_w - 0.5 * inv_var * (centred * centred).sum(-1)
        c["inv_var_" + y] = inv_var
        c["has_" + y] = has
        coef.append(weight * inv_var if has else 0.0)
        caps.append(cap / abs(weight * inv_var) if has else 0.0)
    c["coef"] = np.asarray(coef)
    c["cap_scale"] = np.asarray(caps + [cfg.c_total])
    return c


def numpy_guidance(x_t, time, v_t, c, cfg, robot_dim):
    b, h, d = x_t.shape
    a = (x_t[..., :robot_dim] - c["centre"]).reshape(b, -1)
    tiny = np.finfo(a.dtype).tiny

    def score(w, offsets, inv_var, has):
        logits = offsets + inv_var * np.einsum("kn,bn->bk", w, a)
        logits = np.where(has, logits, 0.0)
        r = np.exp(logits - logits.max(-1, keepdims=True))
        r = r / r.sum(-1, keepdims=True)
        return np.einsum("bk,kn->bn", r, w) - a

    u = np.stack([score(c["w_pos"], c["b_pos"], c["inv_var_pos"], c["has_pos"]),
                  score(c["w_neg"], c["b_neg"], c["inv_var_neg"], c["has_neg"])], 1)
    ramp = (np.asarray(time, np.float32) - np.float32(cfg.t_cut)) * (cfg.lambda_max / (1.0 - np.float32(cfg.t_cut)))
    lam = np.broadcast_to(np.maximum(ramp, 0.0).reshape(-1, 1), (b, 1))
    if cfg.mode == "direct":
        g = np.sum((c["coef"] * lam)[..., None] * u, 1)
    else:
        v_norm = np.linalg.norm(v_t[..., :robot_dim].reshape(b, -1), axis=-1, keepdims=True)
        limits = v_norm * c["cap_scale"]
        ratio = limits[:, :2] / np.maximum(np.linalg.norm(u, axis=-1), tiny)
        g = np.sum((np.minimum(ratio, lam) * c["coef"])[..., None] * u, 1)
        g = g * np.minimum(limits[:, 2:] / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), tiny), 1.0)
    g = g.reshape(b, h, robot_dim).astype(x_t.dtype)
    return np.concatenate([g, np.zeros((b, h, d - robot_dim), x_t.dtype)], -1)


# ---- Tests

def _cpp(c):
    field = traceflow.GuidanceField(c["config"], traceflow.ChunkShape(c["H"], c["d"], c["robot_dim"]),
                                    success_windows=c["success"], success_similarities=c["similarities"],
                                    failure_windows=c["failure"])
    return field.guidance_record(c["a_t"], c["t"], c["v"])[0]


def _constants(fn, c, extra_pad=0):
    """Windows in float64 (jax_enable_x64), padded to the config's K+/K− (plus extra_pad rows)."""
    prior = log_softmax_prior(c["similarities"], c["config"].temperature)
    k_pos, k_neg = max(c["config"].k_pos, len(c["success"])), max(c["config"].k_neg, len(c["failure"]))
    return fn(c["success"].astype(np.float64), prior, c["failure"].astype(np.float64), c["config"], c["robot_dim"],
              k_pos + extra_pad, k_neg + extra_pad)


def _assert_close(g, reference, what):
    scale = float(np.abs(reference).max())
    if scale == 0.0:
        assert np.all(g == 0.0), f"{what}: the C++ field is exactly zero, got max |g| = {np.abs(g).max()}"
        return
    err = float(np.abs(g - reference).max()) / scale
    assert err <= RTOL, f"{what}: relative error {err:.3g}"


def test_the_cases_pad_windows():
    """The padded rows are exercised: most cases have fewer windows than K+ / K−."""
    assert sum(len(c["success"]) < c["config"].k_pos for c in CASES) >= 200
    assert sum(len(c["failure"]) < c["config"].k_neg for c in CASES) >= 200


@pytest.mark.parametrize("index", range(len(CASES)))
def test_the_doc_jax_snippet_run_in_numpy_equals_the_cpp_field(index):
    c = CASES[index]
    g_cpp = _cpp(c)
    with np.errstate(invalid="raise", divide="raise", over="ignore"):  # no NaN on the way (an Inf ratio is clamped)
        consts = _constants(DOC_CONSTANTS, c, extra_pad=index % 3)
        g_doc = DOC_GUIDANCE(c["a_t"][None], c["t"], c["v"][None], consts, c["config"], c["robot_dim"])[0]
    assert g_doc.dtype == np.float32 and g_doc.shape == (c["H"], c["d"])
    _assert_close(g_doc, g_cpp, "doc snippet (numpy)")
    assert np.all(g_doc[:, c["robot_dim"]:] == 0.0)
    with np.errstate(over="ignore"):
        g_hand = numpy_guidance(c["a_t"][None], c["t"], c["v"][None],
                                _constants(numpy_guidance_constants, c, extra_pad=index % 3), c["config"],
                                c["robot_dim"])[0]
    np.testing.assert_array_equal(g_hand, g_doc)


@pytest.mark.parametrize("mode", ["bounded", "direct"])
def test_the_doc_jax_snippet_batches_rows_with_their_own_times(mode):
    """B = 4 rows with a B-vector time (openpi's expanded time), one of them at t_cut."""
    rng = np.random.default_rng(4)
    h, d, dr = 50, 32, 14
    base = rng.normal(size=(h, d)).astype(np.float32)
    success = (base + 0.02 * rng.normal(size=(10, h, d))).astype(np.float32)
    failure = (base + 0.02 * rng.normal(size=(3, h, d))).astype(np.float32)
    sims = rng.uniform(0.2, 1.0, 10).astype(np.float32)
    config = GuidanceConfig(mode=mode, beta_neg=0.3)
    field = traceflow.GuidanceField(config, traceflow.ChunkShape(h, d, dr), success_windows=success,
                                    success_similarities=sims, failure_windows=failure)
    consts = DOC_CONSTANTS(success.astype(np.float64), log_softmax_prior(sims, config.temperature),
                           failure.astype(np.float64), config, dr, config.k_pos, config.k_neg)
    times = np.array([1.0, 0.3, 0.6, 0.9], np.float32)
    a = (base + 0.02 * rng.normal(size=(4, h, d))).astype(np.float32)
    v = (rng.uniform(0.05, 5.0, size=(4, 1, 1)) * rng.normal(size=(4, h, d))).astype(np.float32)
    with np.errstate(over="ignore"):
        g = DOC_GUIDANCE(a, times, v, consts, config, dr)
    for i, t in enumerate(times):
        g_cpp = field.guidance_record(a[i], float(t), v[i])[0]
        _assert_close(g[i], g_cpp, f"row {i}")
        assert (np.abs(g[i]).max() > 0) == (config.lam(float(t)) > 0)
