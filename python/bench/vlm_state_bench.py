"""What capturing the VLM state costs on the policy's own step (issue 28: < 2 %).

Times openpi's `sample_actions` (prefix pass + 10 Euler steps) on the openpi stand-in
(python/tests/openpi_standin.py: openpi 15a9616's module tree and call order, random
weights) three ways, interleaved call by call so that a change of the shared machine's load
hits all alike: the bare model; with TraceFlow's denoise_step wrapper installed, guidance
off (what every TraceFlowPolicy query pays already); and with the VLM-state capture added
(the forward hook on the prefix's final norm, the embed_prefix wrapper, the masked mean on
the device) plus the one device-to-host copy of the state TraceFlowPolicy makes at the first
step. Prints median [p10, p90] ms per call, side by side, and the capture's extra time
relative to the wrapped step (median of the paired per-round differences), plus the
capture's own work timed alone, per model size.

    PYTHONPATH=python:build/python /usr/bin/python3 python/bench/vlm_state_bench.py [--calls N] [--device cuda]
"""

import argparse
import os
import pathlib
import statistics
import sys
import time

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

from openpi_standin import PI0Pytorch, Pi0Config, make_observation  # noqa: E402

from traceflow.integrations import capture_vlm_state, guide_openpi_model  # noqa: E402

SIZES = {
    # name: (config, cameras, prompt tokens)
    "tiny (width 16, 2 layers, 14 prefix tokens, H 10 x d 8)": (Pi0Config(), 2, 6),
    "small (width 128, 2 layers, 3 x 16 image + 24 prompt tokens, H 50 x d 32)":
        (Pi0Config(width=128, expert_width=64, depth=2, image_size=16, patch=4, action_dim=32, action_horizon=50), 3, 24),
}


def percentile(values, q):
    values = sorted(values)
    return values[min(len(values) - 1, int(q * len(values)))]


def run(name, config, cameras, prompt, calls, device):
    models = {k: PI0Pytorch(config, seed=1).to(device) for k in ("bare", "wrapped", "capture")}
    hooks = {k: guide_openpi_model(models[k]) for k in ("wrapped", "capture")}
    capture = capture_vlm_state(models["capture"])
    obs = make_observation(config, torch.zeros(1, config.action_dim).numpy(), [prompt // 2], images=cameras,
                           prompt_len=prompt, device=device)
    noise = torch.randn(1, config.action_horizon, config.action_dim, device=device)
    sync = torch.cuda.synchronize if str(device).startswith("cuda") else (lambda: None)

    def read_state():  # what TraceFlowPolicy does at the first step, less the bank's RPC
        capture.state()[0].cpu().numpy()
        return None  # guidance off

    def call(kind):
        model = models[kind]
        if kind == "bare":
            return model.sample_actions(device, obs, noise=noise)
        pending = read_state if kind == "capture" else None
        with hooks[kind].installed(None, pending=pending):
            return model.sample_actions(device, obs, noise=noise)

    times = {k: [] for k in models}
    kinds = list(models)
    for _ in range(3):  # warm-up
        for kind in kinds:
            call(kind)
    outs = {k: call(k) for k in models}
    assert torch.equal(outs["bare"], outs["wrapped"]) and torch.equal(outs["bare"], outs["capture"])
    # Interleaved call by call, in a rotating order, so that a change of the shared machine's
    # load hits every path alike; the capture's extra time is the median of the paired
    # differences (capture − wrapped) of each round.
    for i in range(calls):
        order = kinds[i % 3:] + kinds[:i % 3]
        for kind in order:
            sync()
            start = time.perf_counter()
            call(kind)
            sync()
            times[kind].append((time.perf_counter() - start) * 1e3)
    paired = [c - w for c, w in zip(times["capture"], times["wrapped"])]
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"\n{name}, {device}, {len(times['bare'])} calls per path")
    print(f"  {'path':<44} {'median ms':>10} {'[p10, p90]':>20}")
    for kind, label in (("bare", "sample_actions, bare"), ("wrapped", "+ denoise_step wrapper (guidance off)"),
                        ("capture", "+ VLM-state capture and its host copy")):
        v = times[kind]
        print(f"  {label:<44} {med[kind]:>10.3f} [{percentile(v, 0.1):.3f}, {percentile(v, 0.9):.3f}]")
    extra = statistics.median(paired) / med["wrapped"] * 100.0
    # The capture's own work, timed alone on the same tensors (the difference of two noisy
    # medians above cannot resolve it): the hook's call, the masked mean, the host copy.
    hidden = torch.randn(1, capture._mask.shape[1], capture.width, device=device)
    out = (hidden, None)
    alone = []
    for _ in range(2000):
        sync()
        start = time.perf_counter()
        capture._on_prefix((None, capture._mask, None))
        capture._on_norm(capture.norm, (), out)
        capture.state()[0].cpu().numpy()
        alone.append((time.perf_counter() - start) * 1e3)
    work = statistics.median(alone)
    print(f"  capture's extra time (median of paired differences): {extra:+.2f} % of the wrapped step; its work alone (hook, masked mean over "
          f"1 x {hidden.shape[1]} x {capture.width}, host copy): {work * 1e3:.1f} us = "
          f"{work / med['wrapped'] * 100.0:.2f} % of the wrapped step")
    return extra


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=int(os.environ.get("TRACEFLOW_BENCH_CALLS", 400)))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s); CUDA {'available' if torch.cuda.is_available() else 'not available'}")
    for name, (config, cameras, prompt) in SIZES.items():
        calls = args.calls if config.width < 100 else max(2, args.calls // 4)
        run(name, config, cameras, prompt, calls, args.device)


if __name__ == "__main__":
    main()
