#!/usr/bin/python3
"""Summarizes the regime map (deploy/study/regime_map.sh): one Markdown row per cell and arm
(TSR, WS, CSR with 95 % Wilson intervals, exact paired p against Base, and the guidance
diagnostics that explain the row), one PNG of WS against the layout regime per base, preset
and arm (intervals), and the bank-size curve (WS against the round-0 demos per layout and
arm: a table, and a PNG with --bank-png), from each cell's results.json.

  /usr/bin/python3 deploy/study/summarize_regimes.py DIR [--png DIR/regime_map.png]
      [--bank-png DIR/bank_size.png]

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


# Regime name -> (x position on the plot, label). Cells of regime_map.sh's "map" stage
# (map-<base>-<regime>, reference preset) and "realmap" stage (real-ordered-<regime>, with
# the t2 cell as its J = 3 cm point; realworld preset, T-Dense5 head).
REGIMES = {"continuous": (8.0, "continuous"), "J1": (1.0, "J = 1 cm"), "J3": (3.0, "J = 3 cm"), "J6": (6.0, "J = 6 cm")}
MAP_ARMS = ("Base", "TraceFlow (bounded)", "TraceFlow (direct)", "TraceFlow (bounded, sim. caps)",
            "TraceFlow + 1 joint round")
# The bank-size curve: bank-<layout>-d<N> cells, with the 50-demo point from these cells.
BANK_50 = {"regions": "t2", "continuous": "map-indifferent-continuous"}
BANK_ARMS = ("Base", "TraceFlow (bounded)", "TraceFlow (direct)")


def map_series(name):
    """(base, preset, regime) of a regime-map cell, or None. The joint stage's cells
    (joint-<base>-<regime>, joint-real-ordered-<regime>) add the map's "+1 joint round"."""
    if name.startswith("joint-"):
        name = name[len("joint-"):]
        name = name if name.startswith("real-") else "map-" + name
    parts = name.split("-")
    if name == "t2":
        return ("ordered", "realworld", "J3")
    if len(parts) == 3 and parts[0] in ("map", "real") and parts[2] in REGIMES:
        return (parts[1], "reference" if parts[0] == "map" else "realworld", parts[2])
    return None


def bank_point(name):
    """(layout, demos) of a bank-size cell, or None."""
    for layout, cell_name in BANK_50.items():
        if name == cell_name:
            return (layout, 50)
    parts = name.split("-")
    if len(parts) == 3 and parts[0] == "bank" and parts[1] in BANK_50 and parts[2].startswith("d"):
        return (parts[1], int(parts[2][1:]))
    return None


def plot(script_head, series, path, xpos, style):
    """One gnuplot PNG of series {(key...): [(x, k, n)]} with Wilson intervals."""
    with tempfile.TemporaryDirectory() as tmp:
        plots = []
        for i, (key, points) in enumerate(sorted(series.items())):
            dat = os.path.join(tmp, f"s{i}.dat")
            with open(dat, "w") as f:
                for x, k, n in sorted(points):
                    lo, hi = wilson(k, n)
                    f.write(f"{xpos(x, i)} {100 * k / max(n, 1)} {100 * lo} {100 * hi}\n")
            dash, title = style(key)
            plots.append(f"'{dat}' using 1:2:3:4 with yerrorlines lw 2 dt {dash} pt {7 + i % 4} title '{title}'")
        script = f"set terminal pngcairo size 1300,600 font ',11'\nset output '{path}'\n" + script_head + \
            "set grid ytics\nset key outside right font ',10'\nplot " + ", ".join(plots) + "\n"
        subprocess.run(["gnuplot"], input=script, text=True, check=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", help="the regime map's output folder (one sub-folder per cell)")
    ap.add_argument("--png", help="write WS against the regime per base, preset and arm here (needs gnuplot)")
    ap.add_argument("--bank-png", help="write WS against the round-0 demos per layout and arm here (needs gnuplot)")
    a = ap.parse_args(argv)
    if not os.path.isdir(a.dir):
        raise SystemExit(f"summarize_regimes: {a.dir}: no such folder")
    cells = sorted(d for d in os.listdir(a.dir) if os.path.isdir(os.path.join(a.dir, d)))
    print("| cell | arm | TSR [95 %] | WS [95 %] | CSR [95 %] | p TSR | p WS | p CSR | caps bind | cap × | ‖g‖/‖v‖ "
          "| sim. | moved | target changed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    series = {}
    bank = {}  # (layout, arm) -> [(demos, ws, n, tsr, stages, stages_total)]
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
            where = map_series(name)
            # (Base does not depend on the preset: its realworld series is the reference one.)
            repeated_base = base and (where is not None and where[1] == "realworld" or name.startswith("joint-"))
            if where is not None and arm["name"] in MAP_ARMS and not repeated_base:
                base_name, preset, regime = where
                series.setdefault((base_name, preset, arm["name"]), []).append((REGIMES[regime][0], arm["ws"], arm["n"]))
            point = bank_point(name)
            if point is not None and arm["name"] in BANK_ARMS:
                bank.setdefault((point[0], arm["name"]), []).append(
                    (point[1], arm["ws"], arm["n"], arm["tsr"], arm["stages"], arm["stages_total"]))
    print()
    print("Seeds: " + "; ".join(f"{s} {lo}..{hi}" for s, lo, hi in sorted(seeds)))
    if bank:
        demos = sorted({p[0] for v in bank.values() for p in v})
        print()
        print("Bank-size curve (TSR / WS / CSR; regions J = 3 cm: mostly-ordered base, realworld preset, T-Dense5 "
              "head; continuous: order-indifferent base, reference preset, S head):")
        print()
        print("| layout | arm | " + " | ".join(f"{d} demos" for d in demos) + " |")
        print("|---|---|" + "---|" * len(demos))
        for (layout, arm_name), points in sorted(bank.items()):
            by = {p[0]: p for p in points}
            cells_text = [f"{by[d][3]} / {by[d][1]} / {by[d][4]}" if d in by else "-" for d in demos]
            print(f"| {layout} | {arm_name} | " + " | ".join(cells_text) + " |")
    if a.png and series:
        xtics = ", ".join(f"'{label}' {x}" for x, label in REGIMES.values())
        head = (f"set title 'Where TraceFlow helps (MuJoCo, {'/'.join(sorted({x[0] for x in seeds})).upper()}): "
                "WS per layout regime, 95% Wilson'\n"
                f"set xtics ({xtics})\nset xrange [0:9]\nset ylabel 'WS % (down)'\nset yrange [0:105]\n")
        plot(head, series, a.png, lambda x, i: x + 0.05 * (i % 6 - 2.5),
             lambda key: (2 if key[0] == "indifferent" else 1 if key[1] == "reference" else 3,
                          f"{key[0]} base, {key[1]}: {key[2]}"))
        print(f"\nwrote {a.png}")
    if a.bank_png and bank:
        pts = {k: [(p[0], p[1], p[2]) for p in v] for k, v in bank.items()}
        head = ("set title 'Bank-size curve (MuJoCo, TEST): WS against round-0 demos, 95% Wilson'\n"
                "set logscale x\nset xrange [7:1400]\nset xtics (10, 50, 200, 1000)\nset xlabel 'round-0 demos'\n"
                "set ylabel 'WS % (down)'\nset yrange [0:105]\n")
        plot(head, pts, a.bank_png, lambda x, i: x * (1 + 0.03 * (i % 3 - 1)),
             lambda key: (1 if key[0] == "regions" else 2,
                          ("regions 3 cm, ordered, realworld: " if key[0] == "regions"
                           else "continuous, indifferent, reference: ") + key[1]))
        print(f"\nwrote {a.bank_png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
