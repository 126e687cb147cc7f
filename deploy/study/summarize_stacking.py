#!/usr/bin/python3
"""Pools the stacking histories of the MuJoCo study (docs/evaluation.md, "Stacking from an
empty bank"): for each admission rule, TSR per round summed over its histories with a
Wilson interval, the last round against Base (exact McNemar on TSR and WS, sign test on
CSR, per history, from the evaluator's results.json), and one PNG of TSR per round.

  summarize_stacking.py DIR [DIR ...] --png stacking.png
Each DIR is one traceflow-eval --out-dir of a stacking run (rounds.csv, results.json); its
admission rule is read from the stacking arm's name.
"""
import argparse
import csv
import json
import math
import os
import subprocess
import sys
import tempfile


def wilson(k, n, z=1.959963984540054):
    if n == 0:
        return (0.0, 0.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def exact_mcnemar(b, c):
    """Exact two-sided McNemar p: the binomial test of b successes in b + c at 1/2."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", help="traceflow-eval --out-dir of each stacking history")
    ap.add_argument("--png", help="write TSR per round (pooled per rule, Wilson 95 %%) here (needs gnuplot)")
    a = ap.parse_args(argv)
    pooled = {}  # rule -> round -> [k, n]
    pairs = {}   # rule -> metric -> [b, c] (last round vs Base, summed over the histories)
    rows = []
    for d in a.dirs:
        path = os.path.join(d, "results.json")
        if not os.path.isfile(path):
            raise SystemExit(f"summarize_stacking: {path}: not found (pass the histories' --out-dir folders)")
        with open(path) as f:
            res = json.load(f)
        arms = {x["kind"]: x for x in res["arms"]}
        if "stacking" not in arms:
            raise SystemExit(f"{d}: no stacking arm in results.json")
        st, base = arms["stacking"], arms["base"]
        rule = st["name"].split()[-2]
        with open(os.path.join(d, "rounds.csv")) as f:
            for r in csv.DictReader(f):
                if r["arm"] != st["name"]:
                    continue
                k, n = pooled.setdefault(rule, {}).setdefault(int(r["round"]), [0, 0])
                pooled[rule][int(r["round"])] = [k + int(r["tsr"]), n + int(r["n"])]
        admitted = [s["admitted"] for s in st.get("stacked", [])]
        for metric, key in (("TSR", "mcnemar_tsr"), ("WS", "mcnemar_ws"), ("CSR", "sign_test_csr")):
            b, c = pairs.setdefault(rule, {}).setdefault(metric, [0, 0])
            pairs[rule][metric] = [b + st[key]["b"], c + st[key]["c"]]
        rows.append((rule, os.path.basename(d.rstrip("/")), res["run_seeds"][0], res["run_seeds"][-1],
                     base["tsr"], st["tsr"], st["mcnemar_tsr"]["p"], base["ws"], st["ws"], st["mcnemar_ws"]["p"],
                     base["stages"], st["stages"], st["sign_test_csr"]["p"], st["n"], admitted))
    print("| rule | history | seeds | TSR Base → R5 (p) | WS Base → R5 (p) | CSR Base → R5 (p) | admitted per round |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]}–{r[3]} | {r[4]} → {r[5]} of {r[13]} ({r[6]:.2g}) | {r[7]} → {r[8]} ({r[9]:.2g}) "
              f"| {r[10]} → {r[11]} of {4 * r[13]} ({r[12]:.2g}) | {', '.join(map(str, r[14]))} |")
    print()
    rounds = sorted({k for v in pooled.values() for k in v})
    print("| rule | " + " | ".join(f"round {k}" for k in rounds) + " |")
    print("|---|" + "---|" * len(rounds))
    for rule, per in pooled.items():
        cells = []
        for k in rounds:
            t, n = per.get(k, [0, 0])
            lo, hi = wilson(t, n)
            cells.append(f"{t}/{n} [{100 * lo:.1f}, {100 * hi:.1f}]")
        print(f"| {rule} | " + " | ".join(cells) + " |")
    print()
    print("Last round vs Base, pooled over each rule's histories (b: episodes where the last round has the event (TSR, WS) or more stages (CSR) and Base not, c: the reverse; exact two-sided p):")
    for rule, per in pairs.items():
        print(f"- {rule}: " + "; ".join(f"{m} b {b} c {c} p {exact_mcnemar(b, c):.2g}" for m, (b, c) in per.items()))
    if a.png:
        with tempfile.TemporaryDirectory() as tmp:
            plots = []
            for i, (rule, per) in enumerate(pooled.items()):
                path = os.path.join(tmp, f"{rule}.dat")
                with open(path, "w") as f:
                    for k in rounds:
                        t, n = per.get(k, [0, 0])
                        lo, hi = wilson(t, n)
                        f.write(f"{k + 0.08 * (i - 1)} {100 * t / max(n, 1)} {100 * lo} {100 * hi}\n")
                plots.append(f"'{path}' using 1:2:3:4 with yerrorlines lw 2 pt 7 title '{rule} (pooled)'")
            script = (f"set terminal pngcairo size 900,500 font ',11'\nset output '{a.png}'\n"
                      "set title 'Stacking from an empty bank (MuJoCo, TEST): TSR per round, 95% Wilson'\n"
                      "set xlabel 'round'\nset ylabel 'TSR %'\nset yrange [0:*]\nset grid ytics\n"
                      "set key outside right\nplot " + ", ".join(plots) + "\n")
            subprocess.run(["gnuplot"], input=script, text=True, check=True)
        print(f"\nwrote {a.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
