"""python/bench/guidance_bench.py runs (a short run) and prints every path side by side: the
C++ field, numpy, the torch baseline of before issue 28, TorchGuidance's fused torch
expression and its native CPU step, each with its g within 1e-5 of the C++ field's and the
torch paths with their kernel counts (0 for the native step)."""

import os
import re
import subprocess
import sys

BENCH = os.path.join(os.path.dirname(__file__), "..", "bench", "guidance_bench.py")


def test_the_bench_prints_all_paths_side_by_side_and_they_agree():
    done = subprocess.run([sys.executable, BENCH, "--repeats", "20", "--blocks", "2"], capture_output=True,
                          text=True, timeout=300, env=dict(os.environ))
    assert done.returncode == 0, done.stderr
    out = done.stdout
    assert "CUDA: " in out
    for d_robot in (32, 14):
        section = out.split(f"d_robot = {d_robot}\n")[1].split("\n\n")[0]
        rows = {}
        for line in section.splitlines()[1:]:
            if line.startswith("  TorchGuidance on the CPU: native"):
                continue
            m = re.match(r"\s+(.+?)\s{2,}([\d.]+)\s+\[.*\]\s+([\d.]+)x\s+(\S+)(?: \(\d+\))?\s+([\d.e+-]+)$", line)
            assert m, line
            rows[m.group(1)] = (float(m.group(2)), m.group(4), float(m.group(5)))
        assert set(rows) >= {"C++ GuidanceField (binding, incl. call)", "numpy NumpyGuidance (float64 inside)",
                             "torch baseline (before issue 28), cpu", "torch fused TorchGuidance, cpu",
                             "TorchGuidance native (auto), cpu", "native, dtype=float32, cpu"}
        for name, (median, kernels, diff) in rows.items():
            assert median > 0 and diff <= (1e-5 if "float32" not in name else 1e-4), (name, diff)
        assert rows["torch baseline (before issue 28), cpu"][1] == "56"
        assert rows["torch fused TorchGuidance, cpu"][1] == ("32" if d_robot == 32 else "33")
        assert rows["TorchGuidance native (auto), cpu"][1] == "0" and rows["native, dtype=float32, cpu"][1] == "0"
        assert "TorchGuidance on the CPU: native" in section
