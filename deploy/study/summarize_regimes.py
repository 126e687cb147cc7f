#!/usr/bin/python3
"""Summarizes the regime map (deploy/study/regime_map.sh): one Markdown row per cell and arm
(TSR, WS, CSR with 95 % Wilson intervals, exact paired p against Base, and the guidance
diagnostics that explain the row), and one PNG of WS against the layout regime per base and
arm (intervals), from each cell's results.json.

  /usr/bin/python3 deploy/study/summarize_regimes.py DIR [--png DIR/regime_map.png]

DIR holds one folder per cell (traceflow-eval --out-dir); folders without results.json are
skipped with a note. Needs gnuplot for the PNG.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import tempfile


def wilson(k, n, z=1.959963984540054):
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def cell(k, n):
    lo, hi = wilson(k, n)
    return f"{k}/{n} [{100 * lo:.0f}, {100 * hi:.0f}]"


# Cell name -> (base, x position on the plot, label). Cells of regime_map.sh's "map" stage.
REGIMES = {"continuous": (8.0, "continuous"), "J1": (1.0, "J = 1 cm"), "J3": (3.0, "J = 3 cm"), "J6": (6.0, "J = 6 cm")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", help="the regime map's output folder (one sub-folder per cell)")
    ap.add_argument("--png", help="write WS against the regime per base and arm here (needs gnuplot)")
    a = ap.parse_args(argv)
    if not os.path.isdir(a.dir):
        raise SystemExit(f"summarize_regimes: {a.dir}: no such folder")
    cells = sorted(d for d in os.listdir(a.dir) if os.path.isdir(os.path.join(a.dir, d)))
    print("| cell | arm | TSR [95 %] | WS [95 %] | CSR [95 %] | p TSR | p WS | p CSR | caps bind | cap × | ‖g‖/‖v‖ "
          "| sim. | moved | target changed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    series = {}
    seeds = set()
    for name in cells:
        path = os.path.join(a.dir, name, "results.json")
        if not os.path.exists(path):
            print(f"| {name} | (no results.json) |||||||||||||")
            continue
        with open(path) as f:
            res = json.load(f)
        seeds.add((res["split"], res["run_seeds"][0], res["run_seeds"][-1]))
        for arm in res["arms"]:
            if not arm["ran"]:
                continue
            base = arm["kind"] == "base"
            d = arm.get("diagnostics", {})
            diag = ("| - | - | - | - | - | - |" if base or not d.get("active_steps") else
                    f"| {100 * d['cap_binding_share']:.0f} % | {d.get('cap_scale_mean', 1):.2f} | {d['g_over_v_mean']:.3f} "
                    f"| {d.get('success_similarity_mean', 0):.3f} | {d['chunk_shift_mean']:.3f} "
                    f"| {100 * d['target_changed_share']:.1f} % |")
            p = ("| - | - | - " if base else
                 f"| {arm['mcnemar_tsr']['p']:.2g} | {arm['mcnemar_ws']['p']:.2g} | {arm['sign_test_csr']['p']:.2g} ")
            print(f"| {name} | {arm['name']} | {cell(arm['tsr'], arm['n'])} | {cell(arm['ws'], arm['n'])} "
                  f"| {cell(arm['stages'], arm['stages_total'])} {p}{diag}")
            parts = name.split("-")
            if len(parts) == 3 and parts[0] == "map" and parts[2] in REGIMES:
                series.setdefault((parts[1], arm["name"]), []).append((REGIMES[parts[2]][0], arm["ws"], arm["n"]))
    print()
    print("Seeds: " + "; ".join(f"{s} {lo}..{hi}" for s, lo, hi in sorted(seeds)))
    if a.png and series:
        with tempfile.TemporaryDirectory() as tmp:
            plots = []
            for i, ((base, arm), points) in enumerate(sorted(series.items())):
                dat = os.path.join(tmp, f"s{i}.dat")
                with open(dat, "w") as f:
                    for x, ws, n in sorted(points):
                        lo, hi = wilson(ws, n)
                        f.write(f"{x + 0.06 * (i % 4 - 1.5)} {100 * ws / max(n, 1)} {100 * lo} {100 * hi}\n")
                dash = 1 if base == "ordered" else 2
                plots.append(f"'{dat}' using 1:2:3:4 with yerrorlines lw 2 dt {dash} pt {7 + i % 4} "
                             f"title '{base} base: {arm}'")
            xtics = ", ".join(f"'{label}' {x}" for x, label in REGIMES.values())
            script = (f"set terminal pngcairo size 1100,560 font ',11'\nset output '{a.png}'\n"
                      f"set title 'Where TraceFlow helps (MuJoCo, {'/'.join(sorted({x[0] for x in seeds})).upper()}, "
                      "reference preset): WS per layout regime, 95% Wilson'\n"
                      f"set xtics ({xtics})\nset xrange [0:9]\nset ylabel 'WS % (down)'\nset yrange [0:105]\n"
                      "set grid ytics\nset key outside right\nplot " + ", ".join(plots) + "\n")
            subprocess.run(["gnuplot"], input=script, text=True, check=True)
        print(f"\nwrote {a.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
