#!/usr/bin/env python3
"""tracebank-server's /metrics read by the reference parser of the Prometheus text format.

Runs the end-to-end GoogleTest MetricsEndpoint.CountersMoveWithTheRequestsSent
(tests/server/server_metrics_test.cc: a real tracebank-server on loopback, requests sent
with the C++ client, /metrics fetched before and after) with TRACEFLOW_METRICS_DUMP_DIR
set, then parses both scrapes with prometheus_client.parser.text_string_to_metric_families
(Debian's python3-prometheus-client) and checks that the request counters moved by exactly
the requests the test sent, that every histogram's buckets are cumulative with +Inf equal
to _count, and that _count equals the method's request counter.

  metrics_format_test.py --test-binary build/ci/tests/server_metrics_test
"""
import argparse
import math
import os
import subprocess
import sys
import tempfile

from prometheus_client.parser import text_string_to_metric_families

TEST = "MetricsEndpoint.CountersMoveWithTheRequestsSent"


def parse(text):
    """{family name: family}, every family typed and named once."""
    families = {}
    for family in text_string_to_metric_families(text):
        assert family.name not in families, f"family {family.name} twice"
        families[family.name] = family
    return families


def samples(families, family, sample_name):
    """{frozenset(labels): value} of one sample name in one family (empty when absent)."""
    if family not in families:
        return {}
    return {frozenset(s.labels.items()): s.value for s in families[family].samples if s.name == sample_name}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--test-binary", required=True)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="metrics-format-") as tmp:
        env = dict(os.environ, TRACEFLOW_METRICS_DUMP_DIR=tmp)
        run = subprocess.run([os.path.abspath(args.test_binary), f"--gtest_filter={TEST}"], env=env, cwd=tmp,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=120)
        if run.returncode != 0:
            print(run.stdout)
            print(f"FAIL: {TEST} exited {run.returncode}")
            return 1
        with open(os.path.join(tmp, "before.txt"), encoding="utf-8") as f:
            before = parse(f.read())
        with open(os.path.join(tmp, "after.txt"), encoding="utf-8") as f:
            after_text = f.read()
            after = parse(after_text)
        with open(os.path.join(tmp, "sent.txt"), encoding="utf-8") as f:
            sent = [(m, c, int(n)) for m, c, n in (line.split() for line in f if line.strip())]

    # The parser names a counter's family without "_total"; its samples keep it.
    expected_types = {
        "tracebank_requests": "counter",
        "tracebank_request_duration_seconds": "histogram",
        "tracebank_open_sessions": "gauge",
        "tracebank_banks": "gauge",
        "tracebank_anchors": "gauge",
        "tracebank_traces": "gauge",
        "tracebank_uptime_seconds": "gauge",
        "tracebank_build_info": "gauge",
        "tracebank_late_reads": "counter",
        "tracebank_malformed_requests": "counter",
        "tracebank_store_errors": "counter",
        "tracebank_sidecar_breaker_state": "gauge",
        "tracebank_sidecar_breaker_trips": "counter",
        "tracebank_sidecar_breaker_skips": "counter",
        "tracebank_sidecar_queries": "counter",
        "tracebank_sidecar_guided_queries": "counter",
        "tracebank_sidecar_report_age_seconds": "gauge",
        "tracebank_sidecar_reports_ignored": "counter",
    }
    for name, kind in expected_types.items():
        assert name in after, f"no family {name}; families: {sorted(after)}"
        assert after[name].type == kind, f"{name} is {after[name].type}, not {kind}"
        assert after[name].documentation, f"{name} has no HELP"

    # The counters moved by exactly the requests sent, and nothing else moved.
    req_before = samples(before, "tracebank_requests", "tracebank_requests_total")
    req_after = samples(after, "tracebank_requests", "tracebank_requests_total")
    for method, code, count in sent:
        key = frozenset({"method": method, "code": code}.items())
        moved = req_after.get(key, 0) - req_before.get(key, 0)
        assert moved == count, f"requests_total{{method={method},code={code}}} moved by {moved}, sent {count}"
    total_moved = sum(v - req_before.get(k, 0) for k, v in req_after.items())
    assert total_moved == sum(n for _, _, n in sent), f"requests_total moved by {total_moved} in all"

    # Every histogram: cumulative buckets by le, +Inf = _count = the method's request count.
    hist = "tracebank_request_duration_seconds"
    buckets = {}
    for s in after[hist].samples:
        if s.name == hist + "_bucket":
            labels = dict(s.labels)
            le = float(labels.pop("le"))
            buckets.setdefault(labels["method"], []).append((le, s.value))
    counts = samples(after, hist, hist + "_count")
    sums = samples(after, hist, hist + "_sum")
    assert buckets, "no histogram buckets"
    for method, series in buckets.items():
        series.sort()
        values = [v for _, v in series]
        assert values == sorted(values), f"{method}: buckets are not cumulative: {series}"
        assert math.isinf(series[-1][0]), f"{method}: no +Inf bucket"
        key = frozenset({"method": method}.items())
        assert series[-1][1] == counts[key], f"{method}: +Inf {series[-1][1]} != _count {counts[key]}"
        requests = sum(v for k, v in req_after.items() if dict(k)["method"] == method)
        assert counts[key] == requests, f"{method}: _count {counts[key]} != requests_total {requests}"
        assert sums[key] >= 0, f"{method}: negative _sum"
    count_before = samples(before, hist, hist + "_count")
    for method in {m for m, _, _ in sent}:
        key = frozenset({"method": method}.items())
        moved = counts[key] - count_before.get(key, 0)
        want = sum(n for m, _, n in sent if m == method)
        assert moved == want, f"{method}: _count moved by {moved}, sent {want}"

    banks = samples(after, "tracebank_banks", "tracebank_banks")
    assert banks == {frozenset(): 1.0}, banks
    anchors = samples(after, "tracebank_anchors", "tracebank_anchors")
    assert set(anchors) == {frozenset({"bank": "metrics-bank", "outcome": o}.items()) for o in ("success", "failure")}
    # The sidecar's report, as the parser reads it (one client; the malformed one ignored).
    client = {"client": "robot-7/1234"}
    state = samples(after, "tracebank_sidecar_breaker_state", "tracebank_sidecar_breaker_state")
    assert state == {frozenset(dict(client, state=s).items()): float(s == "half_open")
                     for s in ("closed", "open", "half_open")}, state
    for family, want in (("tracebank_sidecar_breaker_trips", 3), ("tracebank_sidecar_breaker_skips", 5),
                         ("tracebank_sidecar_queries", 40), ("tracebank_sidecar_guided_queries", 30)):
        got = samples(after, family, family + "_total")
        assert got == {frozenset(client.items()): float(want)}, (family, got)
    ignored = samples(after, "tracebank_sidecar_reports_ignored", "tracebank_sidecar_reports_ignored_total")
    assert ignored == {frozenset(): 1.0}, ignored
    assert samples(before, "tracebank_sidecar_queries", "tracebank_sidecar_queries_total") == {}
    print(f"ok: {len(after)} families, {sum(len(f.samples) for f in after.values())} samples, "
          f"{len(after_text)} bytes parsed by prometheus_client")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except AssertionError as e:
        print(f"FAIL: {e}")
        sys.exit(1)
