#!/usr/bin/env python3
"""Paired comparison of lag-1 arms with their lag-0 twins from traceflow-eval results.json.

Usage: paired_arms.py results.json [results.json ...]
Several files (the same arms on disjoint run seeds) are pooled episode by episode. Per arm:
TSR and WS with 95 % Wilson intervals; for every arm whose name ends in ", lag 1)", exact
two-sided McNemar tests on TSR and WS against the arm of the same name without the lag
(results.json's episode_success / episode_wrong_order, paired by episode).
"""
import json
import math
import sys

Z = 1.959963984540054


def wilson(k, n):
    if n == 0:
        return 0.0, 1.0
    p = k / n
    c = (p + Z * Z / (2 * n)) / (1 + Z * Z / n)
    h = Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / (1 + Z * Z / n)
    return max(0.0, c - h), min(1.0, c + h)


def mcnemar(b, c):
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1))
    return min(1.0, 2.0 * tail / 2.0 ** n)


def main(paths):
    arms = {}
    for path in paths:
        for a in json.load(open(path))["arms"]:
            if not a.get("ran"):
                continue
            pooled = arms.setdefault(a["name"], {"episode_success": [], "episode_wrong_order": []})
            for key in ("episode_success", "episode_wrong_order"):
                pooled[key] += a[key]
    for name, arm in arms.items():
        parts = []
        for key, label in (("episode_success", "TSR"), ("episode_wrong_order", "WS")):
            k, n = sum(arm[key]), len(arm[key])
            lo, hi = wilson(k, n)
            parts.append(f"{label} {k}/{n} {100 * k / n:.1f}% [{100 * lo:.1f},{100 * hi:.1f}]")
        print(f"{name:40s} " + "   ".join(parts))
    for name, arm in arms.items():
        if not name.endswith(", lag 1)"):
            continue
        ref = arms.get(name[: -len(", lag 1)")] + ")")
        if ref is None:
            continue
        for key, label in (("episode_success", "TSR"), ("episode_wrong_order", "WS")):
            x, y = arm[key], ref[key]
            b = sum(1 for i, j in zip(x, y) if i and not j)
            c = sum(1 for i, j in zip(x, y) if j and not i)
            print(f"{name} vs lag 0: {label} {sum(x)}/{len(x)} vs {sum(y)}/{len(y)}, lag 1 only {b}, "
                  f"lag 0 only {c}, exact McNemar p = {mcnemar(b, c):.4g}")


if __name__ == "__main__":
    main(sys.argv[1:])
