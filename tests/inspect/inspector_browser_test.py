"""tracebank-inspect in a real browser (docs/inspector.md).

A real tracebank-server on a free loopback port with a temporary database; a bank built
with the Python client (round 0 imported, episodes collected under rounds 0 and 1, one of
them admitted by a stack); tracebank-inspect on a free port (--port 0, --port-file); one
headless Chromium (selenium) for the module, driven through every page. Each page: no
console errors, the numbers equal the bank's (the Python client's GetInfo/ListEpisodes),
a non-blank screenshot, no http(s) URL but the inspector's own. Then keyboard navigation
of the header, and the status codes of bad input, other methods and a server that is down
(urllib). Every wait is bounded; every process is stopped when the module ends.

Environment (ctest sets the first three): TRACEFLOW_SERVER, TRACEFLOW_INSPECT (binaries),
PYTHONPATH (the traceflow package); TRACEFLOW_INSPECT_SCREENSHOTS: a folder for the PNGs
(default: a temporary folder).
"""

import math
import os
import re
import socket
import struct
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
import zlib

import numpy as np
import pytest

import traceflow
from traceflow.v1 import tracebank_pb2 as pb

from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support.ui import WebDriverWait

STARTUP_TIMEOUT_S = 20.0
PAGE_SIZE = 3
BANK = "demo"
KEY_DIM, ACTION_DIM, STRIDE = 4, 3, 2


def free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def binary(var):
    path = os.environ.get(var, "")
    if not path or not os.access(path, os.X_OK):
        raise RuntimeError(f"set {var} to the binary (ctest does)")
    return path


def stop(proc):
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def unit_keys(rng, n):
    k = rng.standard_normal((n, KEY_DIM)).astype(np.float32)
    return k / np.linalg.norm(k, axis=1, keepdims=True)


# --- PNG decoding (no PIL on the machine): enough to tell a rendered page from a blank one.

def png_pixels(data):
    """(width, height, channels, rows as bytes) of an 8-bit RGB or RGBA PNG."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    pos, idat, width = 8, b"", None
    while pos < len(data):
        (length,), kind = struct.unpack(">I", data[pos:pos + 4]), data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        if kind == b"IHDR":
            width, height, depth, colour = struct.unpack(">IIBB", body[:10])
            assert depth == 8 and colour in (2, 6), (depth, colour)
            channels = 3 if colour == 2 else 4
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    raw, stride, rows, prev = zlib.decompress(idat), width * channels, [], bytearray(width * channels)
    for y in range(height):
        f, line = raw[y * (stride + 1)], bytearray(raw[y * (stride + 1) + 1:(y + 1) * (stride + 1)])
        for i in range(stride):
            a = line[i - channels] if i >= channels else 0
            b, c = prev[i], prev[i - channels] if i >= channels else 0
            if f == 1:
                line[i] = (line[i] + a) & 255
            elif f == 2:
                line[i] = (line[i] + b) & 255
            elif f == 3:
                line[i] = (line[i] + (a + b) // 2) & 255
            elif f == 4:
                p = a + b - c
                pa, pb_, pc = abs(p - a), abs(p - b), abs(p - c)
                line[i] = (line[i] + (a if pa <= pb_ and pa <= pc else b if pb_ <= pc else c)) & 255
        rows.append(bytes(line))
        prev = line
    return width, height, channels, rows


def assert_not_blank(png):
    width, height, channels, rows = png_pixels(png)
    assert width >= 400 and height >= 300, (width, height)
    counts = {}
    for row in rows[::4]:
        for x in range(0, width * channels, channels * 4):
            px = row[x:x + 3]
            counts[px] = counts.get(px, 0) + 1
    seen, background = sum(counts.values()), max(counts.values())
    # A blank page is one colour; a rendered one has text, a header bar and table borders.
    assert len(counts) >= 8, f"{len(counts)} colours"
    assert (seen - background) / seen > 0.01, f"{seen - background}/{seen} pixels differ from the background"


# --- The bank, the server and the inspector.

@pytest.fixture(scope="module")
def world():
    tmp = tempfile.TemporaryDirectory(prefix="inspector-test-")
    procs = []
    try:
        port = free_port()
        endpoint = f"tcp://127.0.0.1:{port}"
        server_log = open(os.path.join(tmp.name, "server.log"), "wb")
        server = subprocess.Popen(
            [binary("TRACEFLOW_SERVER"), "--db", os.path.join(tmp.name, "bank.db"), "--bind", endpoint,
             "--threads", "2", "--log-level", "warn"], stdout=server_log, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL)
        procs.append(server)
        client = traceflow.Client(endpoint, deadline_ms=5000)
        end = time.monotonic() + STARTUP_TIMEOUT_S
        while True:
            assert server.poll() is None, "tracebank-server exited"
            try:
                if traceflow.Client(endpoint, deadline_ms=200, retries=0).health().status == "SERVING":
                    break
            except traceflow.TraceFlowError:
                pass
            assert time.monotonic() < end, "tracebank-server not healthy in time"
        episodes = build_bank(client)
        writes_before = write_counts(client)

        port_file = os.path.join(tmp.name, "inspect.port")
        inspect_log = open(os.path.join(tmp.name, "inspect.log"), "wb")
        inspect = subprocess.Popen(
            [binary("TRACEFLOW_INSPECT"), "--server", endpoint, "--bind", "127.0.0.1:0", "--port-file", port_file,
             "--page-size", str(PAGE_SIZE), "--deadline-ms", "500"],
            stdout=inspect_log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        procs.append(inspect)
        end = time.monotonic() + STARTUP_TIMEOUT_S
        while not os.path.exists(port_file):
            assert inspect.poll() is None, "tracebank-inspect exited"
            assert time.monotonic() < end, "tracebank-inspect wrote no port file in time"
            time.sleep(0.02)
        with open(port_file) as f:
            http_port = int(f.read())
        yield {"client": client, "server": server, "base": f"http://127.0.0.1:{http_port}", "episodes": episodes,
               "tmp": tmp.name, "writes_before": writes_before}
    finally:
        for p in reversed(procs):
            stop(p)
        tmp.cleanup()


WRITES = ("CreateBank", "ImportTraces", "OpenSession", "CloseSession", "RecordSteps", "FinishEpisode", "StackRound",
          "PinRound", "ForkBank", "Backup", "Retrieve", "Verify")
# Retrieves the inspector's explain pages send (stateless) and the ones this test sends
# itself to compare: test_the_inspector_issued_no_other_call accounts for both.
RETRIEVES = {"inspector": 0, "test": 0}


def write_counts(client):
    """Requests of every call that is not one of the inspector's read calls, by method."""
    by_method = {m.method: m.requests for m in client.get_stats().methods}
    return {w: by_method.get("traceflow.v1.TraceBank/" + w, 0) for w in WRITES}


def record_episode(client, rng, success, *, finish=True, truncated=False, steps=10):
    opened = client.open_session(bank=BANK, task="pick", record=True)
    actions = rng.standard_normal((steps, ACTION_DIM)).astype(np.float32)
    client.record_steps(episode_id=opened.episode_id, first_step=0, actions=actions, keys=unit_keys(rng, steps))
    if not finish:
        return opened.episode_id  # still recording; its session stays open
    client.close_session(opened.session_id)
    fields = {"truncated": True, "truncated_reason": "operator stop"} if truncated else {}
    client.finish_episode(episode_id=opened.episode_id, success=success, metadata_json='{"operator": "<anna>"}',
                          **fields)
    return opened.episode_id


def build_bank(client):
    """Round 0: three imported traces. Episodes under round 0: one success, two failures;
    stacked with the success rule: the success is admitted (round 1), the failures
    rejected. Under round 1: two successes, a failure, a truncated failure (labeled, not
    stacked) and one still recording."""
    rng = np.random.default_rng(7)
    client.create_bank(name=BANK, key_dim=KEY_DIM, action_dim=ACTION_DIM, anchor_stride=STRIDE)
    client.import_traces(bank=BANK, traces=[
        {"task": "pick", "success": s, "keys": unit_keys(rng, 20),
         "actions": rng.standard_normal((20, ACTION_DIM)).astype(np.float32)} for s in (True, True, False)])
    ids = {"admitted": record_episode(client, rng, True, steps=14)}
    ids["rejected"] = record_episode(client, rng, False)
    record_episode(client, rng, False)
    stacked = client.stack_round(bank=BANK, rule=pb.ADMISSION_RULE_SUCCESS, expected_round=0)
    assert stacked.committed and stacked.round == 1
    ids["labeled"] = record_episode(client, rng, True)
    record_episode(client, rng, True)
    record_episode(client, rng, False)
    ids["truncated"] = record_episode(client, rng, False, truncated=True)
    ids["recording"] = record_episode(client, rng, None, finish=False)
    with pytest.raises(traceflow.TraceFlowError):  # one error for /live's errors by code
        client.get_info(bank="missing")
    listed = {e.episode_id: e for e in client.list_episodes(bank=BANK).episodes}
    assert listed[ids["admitted"]].state == pb.EPISODE_STATE_ADMITTED and listed[ids["admitted"]].trace_id != 0
    return ids


@pytest.fixture(scope="module")
def driver(world):
    options = webdriver.ChromeOptions()
    options.binary_location = "/usr/bin/chromium"
    profile = os.path.join(world["tmp"], "chromium-profile")
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--disable-dev-shm-usage", "--window-size=1280,1000", f"--user-data-dir={profile}"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(executable_path="/usr/bin/chromedriver"), options=options)
    d.set_page_load_timeout(20)
    try:
        yield d
    finally:
        d.quit()


@pytest.fixture(scope="module")
def shots():
    folder = os.environ.get("TRACEFLOW_INSPECT_SCREENSHOTS")
    if folder:
        os.makedirs(folder, exist_ok=True)
        yield folder
    else:
        with tempfile.TemporaryDirectory(prefix="inspector-shots-") as t:
            yield t


def visit(driver, world, shots, path, shot_name, status=200):
    """Loads a page and checks what every page must hold; returns its source. An error
    page (status != 200) is logged by the browser as a failed load of itself, and only that."""
    driver.get(world["base"] + path)
    assert "tracebank-inspect" in driver.title
    assert driver.find_element(By.TAG_NAME, "h1").text.strip()
    assert driver.find_element(By.TAG_NAME, "html").get_attribute("lang") == "en"
    header_links = [a.get_attribute("href") for a in driver.find_elements(By.CSS_SELECTOR, "header nav a")]
    assert world["base"] + "/" in header_links and world["base"] + "/live" in header_links
    own_status = f"{world['base']}{path} - Failed to load resource: the server responded with a status of {status} "
    severe = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"
              and not (status != 200 and e["message"].startswith(own_status))]
    assert not severe, severe
    source = driver.page_source
    urls = set(re.findall(r"https?://[^\s\"'<>]+", source))
    assert all(u.startswith(world["base"] + "/") or u == world["base"] for u in urls), urls
    assert "<script" not in source
    png = driver.get_screenshot_as_png()
    assert_not_blank(png)
    with open(os.path.join(shots, shot_name + ".png"), "wb") as f:
        f.write(png)
    return source


def cell(driver, selector):
    return driver.find_element(By.CSS_SELECTOR, selector).text.strip()


def test_banks_page(world, driver, shots):
    visit(driver, world, shots, "/", "banks")
    info = world["client"].get_info(bank=BANK).banks[0]
    row = f"tr[data-bank='{BANK}']"
    assert cell(driver, row + " td.latest") == str(info.latest_round) == "1"
    assert cell(driver, row + " td.pinned") == "latest"
    assert cell(driver, row + " td.ts") == str(info.traces.success)
    assert cell(driver, row + " td.tf") == str(info.traces.failure)
    assert cell(driver, row + " td.as") == str(info.anchors.success)
    assert cell(driver, row + " td.af") == str(info.anchors.failure)
    assert cell(driver, row + " td.trunc") == str(info.truncated_episodes)
    assert info.traces.success == 3 and info.traces.failure == 1


def wilson(k, n, z=1.959964):
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def test_rounds_page(world, driver, shots):
    visit(driver, world, shots, f"/banks/{BANK}", "rounds")
    info = world["client"].get_info(bank=BANK).banks[0]
    assert len(info.rounds) == 2
    for r in info.rounds:
        row = f"#rounds tr[data-round='{r.round}']"
        assert cell(driver, row + " td.ts") == str(r.traces.success)
        assert cell(driver, row + " td.tf") == str(r.traces.failure)
    episodes = world["client"].list_episodes(bank=BANK).episodes
    stacked_or_labeled = (pb.EPISODE_STATE_LABELED, pb.EPISODE_STATE_ADMITTED, pb.EPISODE_STATE_REJECTED)
    for rnd in (0, 1):
        mine = [e for e in episodes if e.collected_round == rnd]
        labeled = [e for e in mine if e.state in stacked_or_labeled and e.HasField("success")]
        k, n = sum(e.success for e in labeled), len(labeled)
        row = f"#tsr tr[data-round='{rnd}']"
        assert cell(driver, row + " td.labeled") == str(n)
        assert cell(driver, row + " td.successes") == str(k)
        assert cell(driver, row + " td.tsr") == f"{k / n:.3f}"
        low, high = wilson(k, n)
        cells = driver.find_elements(By.CSS_SELECTOR, row + " td")
        assert [c.text for c in cells[4:6]] == [f"{low:.3f}", f"{high:.3f}"]
        for state, name in ((pb.EPISODE_STATE_RECORDING, "recording"), (pb.EPISODE_STATE_LABELED, "labeled"),
                            (pb.EPISODE_STATE_ADMITTED, "admitted"), (pb.EPISODE_STATE_REJECTED, "rejected")):
            assert cell(driver, f"#states tr[data-round='{rnd}'] td.{name}") == str(
                sum(e.state == state for e in mine))
    assert (1, 3) == (sum(e.success for e in episodes if e.collected_round == 0 and e.HasField("success")),
                      sum(1 for e in episodes if e.collected_round == 0))
    # The TSR plot: one interval (a circle) per collected round.
    assert len(driver.find_elements(By.CSS_SELECTOR, "figure svg g.interval circle")) == 2


def test_episodes_pages_paginate_and_filter(world, driver, shots):
    episodes = world["client"].list_episodes(bank=BANK).episodes
    pages = -(-len(episodes) // PAGE_SIZE)
    visit(driver, world, shots, f"/banks/{BANK}/episodes", "episodes")
    seen = []
    for page in range(1, pages + 1):
        assert cell(driver, "#count") == str(len(episodes))
        assert cell(driver, "#page") == str(page) and cell(driver, "#pages") == str(pages)
        seen += [int(r.get_attribute("data-episode")) for r in driver.find_elements(By.CSS_SELECTOR, "#episodes tbody tr")]
        if page < pages:
            driver.find_element(By.CSS_SELECTOR, "a[rel='next']").click()
    assert seen == [e.episode_id for e in episodes]
    visit(driver, world, shots, f"/banks/{BANK}/episodes?state=labeled&round=1", "episodes-filtered")
    labeled = world["client"].list_episodes(bank=BANK, states=[pb.EPISODE_STATE_LABELED], collected_round=1).episodes
    assert cell(driver, "#count") == str(len(labeled)) == "4"
    assert all(c.text == "labeled" for c in driver.find_elements(By.CSS_SELECTOR, "#episodes td.state"))


def test_admitted_episode_shows_its_trace(world, driver, shots):
    eid = world["episodes"]["admitted"]
    e = next(x for x in world["client"].list_episodes(bank=BANK).episodes if x.episode_id == eid)
    visit(driver, world, shots, f"/banks/{BANK}/episodes/{eid}", "episode-admitted")
    text = driver.find_element(By.ID, "episode").text
    assert "admitted" in text and f"{e.length} steps" in text and str(e.trace_id) in text
    assert '"<anna>"' in cell(driver, "#metadata")
    assert len(driver.find_elements(By.CSS_SELECTOR, "#progress-chart polyline.series")) == 1
    assert len(driver.find_elements(By.CSS_SELECTOR, "#actions-chart polyline.series")) == ACTION_DIM
    trace = world["client"].export_traces(bank=BANK, trace_ids=[e.trace_id]).traces[0]
    assert f"{traceflow.from_tensor(trace.trace.actions).shape[0]} steps" in driver.page_source


def test_other_episodes_show_their_recorded_steps(world, driver, shots):
    for name in ("rejected", "truncated", "recording"):
        eid = world["episodes"][name]
        got = world["client"].get_episode(episode_id=eid, steps=True)
        actions = traceflow.from_tensor(got.actions)
        assert actions.shape == (got.episode.length, ACTION_DIM)
        visit(driver, world, shots, f"/banks/{BANK}/episodes/{eid}", "episode-" + name)
        assert f"{got.episode.length} steps recorded, {ACTION_DIM} action dimensions" in driver.page_source
        assert len(driver.find_elements(By.CSS_SELECTOR, "#steps-chart polyline.series")) == ACTION_DIM
        links = driver.find_elements(By.CSS_SELECTOR, "#explain-links a")
        assert links and links[-1].get_attribute("href").endswith(f"/explain?step={got.episode.length - 1}")
    driver.get(world["base"] + f"/banks/{BANK}/episodes/{world['episodes']['truncated']}")
    assert "yes: operator stop" in driver.find_element(By.ID, "episode").text


def test_explain_a_recorded_step(world, driver, shots):
    """The explain page's windows are those of a stateless retrieval with the step's key."""
    client = world["client"]
    eid, step = world["episodes"]["rejected"], 3
    got = client.get_episode(episode_id=eid, steps=True)
    keys, actions = traceflow.from_tensor(got.keys), traceflow.from_tensor(got.actions)
    info = client.get_info(bank=BANK).banks[0]
    # Through the page's form, as a person would: the episode page's step field.
    driver.get(world["base"] + f"/banks/{BANK}/episodes/{eid}")
    field = driver.find_element(By.CSS_SELECTOR, "form input[name='step']")
    field.clear()
    field.send_keys(str(step) + Keys.ENTER)
    RETRIEVES["inspector"] += 1
    WebDriverWait(driver, 10).until(lambda d: d.find_elements(By.ID, "diagnostics"))
    source = visit(driver, world, shots, f"/banks/{BANK}/episodes/{eid}/explain?step={step}", "explain")
    RETRIEVES["inspector"] += 1
    assert cell(driver, "#step") == str(step)
    expected = client.retrieve(bank=BANK, token=traceflow.to_tensor(keys[step]),
                               token_fingerprint=info.head_fingerprint, scope=pb.SCOPE_TASKS, tasks=["pick"],
                               as_of_round=got.episode.collected_round)
    RETRIEVES["test"] += 1
    for table, ws in (("success", expected.success), ("failure", expected.failure)):
        rows = driver.find_elements(By.CSS_SELECTOR, f"#{table} tbody tr")
        assert [int(r.get_attribute("data-trace")) for r in rows] == list(ws.trace_id)
        shown = [float(r.find_element(By.CSS_SELECTOR, "td.similarity").text) for r in rows]
        assert shown == pytest.approx(list(ws.similarity), abs=1e-4)
        # RMS of each window against the executed rows from the step on.
        windows = traceflow.from_tensor(ws.windows)
        n = min(windows.shape[1], actions.shape[0] - step)
        for r, w in zip(rows, windows):
            rms = float(np.sqrt(np.mean((w[:n] - actions[step:step + n]) ** 2)))
            assert float(r.find_elements(By.TAG_NAME, "td")[-1].text) == pytest.approx(rms, abs=1e-4)
    assert len(expected.success.trace_id) > 0
    weights = [float(c.text) for c in driver.find_elements(By.CSS_SELECTOR, "#success td.weight")]
    logits = 10.0 * np.asarray(expected.success.similarity, dtype=np.float64)
    prior = np.exp(logits - logits.max())
    assert weights == pytest.approx(list(prior / prior.sum()), abs=1e-4)
    assert len(driver.find_elements(By.CSS_SELECTOR, "figure.dim-chart")) == ACTION_DIM
    assert "<script" not in source
    for path, code in ((f"/banks/{BANK}/episodes/{eid}/explain", 400),
                       (f"/banks/{BANK}/episodes/{eid}/explain?step={got.episode.length}", 404),
                       (f"/banks/{BANK}/episodes/{eid}/explain?step=1&k_pos=0", 400),
                       (f"/banks/{BANK}/episodes/999999/explain?step=0", 404)):
        assert status(world, path)[0] == code, path


def test_live_page(world, driver, shots):
    source = visit(driver, world, shots, "/live", "live-first")
    assert 'http-equiv="refresh"' in source and 'content="2"' in source
    time.sleep(0.3)
    # The page reloads itself every 2 s: its numbers are read from one copy of its source.
    source = visit(driver, world, shots, "/live", "live")
    stats = world["client"].get_stats()
    assert re.search(r'<span id="open-sessions">(\d+)</span>', source).group(1) == str(stats.open_sessions) == "1"
    rows = dict((m, (int(n), rate)) for m, n, rate in re.findall(
        r'<tr data-method="([^"]+)"><td class="l">[^<]*</td><td class="req">(\d+)</td><td>([^<]*)</td>', source))
    by_method = {m.method: m.requests for m in stats.methods}
    assert by_method["traceflow.v1.TraceBank/RecordSteps"] == 8
    assert rows["traceflow.v1.TraceBank/RecordSteps"][0] == 8
    assert rows["traceflow.v1.TraceBank/StackRound"][0] == by_method["traceflow.v1.TraceBank/StackRound"] == 1
    errors = re.search(r'<tr data-method="traceflow.v1.TraceBank/GetInfo">.*?</tr>', source).group(0)
    assert "NOT_FOUND 1</td>" in errors
    # The second view has a rate for GetStats (the first view's call).
    assert float(rows["traceflow.v1.TraceBank/GetStats"][1]) > 0


def test_keyboard_reaches_every_header_link(world, driver):
    driver.get(world["base"] + f"/banks/{BANK}/episodes")
    wanted = {a.get_attribute("href") for a in driver.find_elements(By.CSS_SELECTOR, "header nav a")}
    assert len(wanted) == 4
    driver.execute_script("document.activeElement && document.activeElement.blur()")
    reached = set()
    for _ in range(len(wanted) + 2):
        ActionChains(driver).send_keys(Keys.TAB).perform()
        href = driver.execute_script("return document.activeElement.href || ''")
        reached.add(href)
        if wanted <= reached:
            break
    assert wanted <= reached, wanted - reached


def status(world, path, method="GET", data=None):
    req = urllib.request.Request(world["base"] + path, method=method, data=data)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


def test_status_codes(world, driver, shots):
    for path, code in ((f"/banks/{BANK}/episodes/abc", 400), (f"/banks/{BANK}/episodes/0", 400),
                       (f"/banks/{BANK}/episodes/999999", 404), ("/banks/-bad", 400), ("/banks/nope", 404),
                       ("/nowhere", 404), (f"/banks/{BANK}/episodes?page=0", 400),
                       (f"/banks/{BANK}/episodes?page=99", 404), (f"/banks/{BANK}/episodes?state=x", 400),
                       (f"/banks/{BANK}/episodes?round=-1", 400), ("/?x=1", 400)):
        got, body = status(world, path)
        assert got == code, (path, got)
        assert "<h1>" in body and "<html lang=\"en\">" in body
    assert status(world, "/", "POST", data=b"x")[0] == 405
    for method in ("POST", "PUT", "PATCH", "DELETE", "OPTIONS", "TRACE"):  # also without a body
        assert status(world, f"/banks/{BANK}", method)[0] == 405, method
    assert status(world, "/", "HEAD")[0] == 200
    # A bad id's page in the browser too.
    visit(driver, world, shots, f"/banks/{BANK}/episodes/999999", "not-found", status=404)
    assert "no episode 999999" in driver.page_source


def test_the_inspector_issued_no_other_call(world):
    # Every page has been viewed (the tests run in file order): the server saw no call from
    # the inspector but Health, GetInfo, GetStats, ListEpisodes, GetEpisode, ExportTraces and
    # the explain pages' stateless Retrieves (no session opened, nothing recorded).
    expected = dict(world["writes_before"])
    expected["Retrieve"] += RETRIEVES["inspector"] + RETRIEVES["test"]
    assert write_counts(world["client"]) == expected
    assert world["client"].get_stats().open_sessions == 1  # the recording episode's own


def test_server_down_is_503(world):
    stop(world["server"])  # the last test: the bank is gone from here on
    for path in ("/", "/live", f"/banks/{BANK}", f"/banks/{BANK}/episodes/1"):
        got, body = status(world, path)
        assert got == 503, (path, got)
        assert "down or not answering" in body
