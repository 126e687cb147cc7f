"""traceflow.serve's openpi wire decoder (SPEC §11, docs/policy-server.md): refusals,
frame size limit and a fuzz run, in process and against the live server.

- ndarray maps whose data size disagrees with shape × itemsize, negative dimensions (numpy
  itself infers a [-1]), too many dimensions, object/complex/string dtypes are refused;
- a frame over MAX_MESSAGE_BYTES (64 MiB, the C++ server's limit) closes the connection
  (1009) from its header, before it is read or decoded: the server's peak RSS stays bounded;
- the decoder takes FUZZ_FRAMES (1e5; TRACEFLOW_FUZZ_FRAMES=N for a bench run) mutated
  frames in process without an exception other than ValueError and with bounded memory;
- a few hundred mutated frames over real WebSockets: each gets a text frame or a reply,
  the server never dies, and the next client is served.
"""

import asyncio
import os
import random
import resource
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest

from serving_support import env_with_pythonpath, stop_process

FUZZ_FRAMES = int(os.environ.get("TRACEFLOW_FUZZ_FRAMES", "100000"))
LIVE_FRAMES = int(os.environ.get("TRACEFLOW_FUZZ_LIVE_FRAMES", "300"))


def _nd(data, dtype, shape):
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def _request(rng):
    state = np.asarray(rng.standard_normal(16), np.float32)
    return msgpack.packb({
        "observation/state": _nd(state.tobytes(), "<f4", [16]),
        "observation/image": _nd(bytes(range(12)), "|u1", [2, 2, 3]),
        "prompt": "pack the box",
        "traceflow/episode": "fuzz-1",
        "traceflow/n_exec": 0,
        "traceflow/executed_actions": _nd(b"", "<f4", [0, 3]),
        "traceflow/guidance": "on",
        "nested": [1, -2, 2.5, None, True, {"k": [b"\x00", "x"]}],
        "scalar": {b"__npgeneric__": True, b"data": 0.5, b"dtype": "<f4"},
    })


# Bytes that make msgpack interesting: type markers of every family, 32-bit length prefixes.
_MARKERS = [0x00, 0x7F, 0x80, 0x8F, 0x90, 0x9F, 0xA0, 0xBF, 0xC0, 0xC1, 0xC2, 0xC3, 0xC4, 0xC5, 0xC6,
            0xC7, 0xCA, 0xCB, 0xCC, 0xCF, 0xD0, 0xD3, 0xD4, 0xD9, 0xDB, 0xDC, 0xDD, 0xDE, 0xDF, 0xE0, 0xFF]


def mutate(seed: bytes, rng: random.Random) -> bytes:
    """One to four byte-level mutations: flips, markers, huge length prefixes, cuts, splices."""
    data = bytearray(seed)
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(7)
        i = rng.randrange(len(data)) if data else 0
        if op == 0 and data:
            data[i] ^= 1 << rng.randrange(8)
        elif op == 1 and data:
            data[i] = rng.choice(_MARKERS)
        elif op == 2:
            data[i:i] = bytes([rng.choice((0xC6, 0xDB, 0xDD, 0xDF))]) + b"\xff\xff\xff" + bytes([rng.randrange(256)])
        elif op == 3:
            del data[rng.randrange(len(data) + 1):]
        elif op == 4 and data:
            j = rng.randrange(len(data))
            data[i:i] = data[j:j + rng.randint(1, 32)]
        elif op == 5 and data:
            del data[i:i + rng.randint(1, 16)]
        else:
            data[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
    return bytes(data)


def _bad_arrays():
    f4 = np.arange(4, dtype=np.float32).tobytes()
    return [
        ("negative dimension", _nd(f4, "<f4", [-1])),
        ("data longer than the shape", _nd(f4 + f4, "<f4", [4])),
        ("data shorter than the shape", _nd(f4[:12], "<f4", [4])),
        ("too many dimensions", _nd(b"\0" * 4, "<f4", [1] * 9)),
        ("a bool dimension", _nd(f4, "<f4", [True, 4])),
        ("a float dimension", _nd(f4, "<f4", [4.0])),
        ("object dtype", _nd(b"\0" * 8, "|O", [1])),
        ("complex dtype", _nd(b"\0" * 8, "<c8", [1])),
        ("string dtype", _nd(b"\0" * 4, "<U1", [1])),
        ("structured dtype", _nd(b"\0" * 8, [("a", "<f4"), ("b", "<f4")], [1])),
    ]


def test_decoder_refuses_inconsistent_arrays():
    from traceflow.serve import decode_request

    ok = decode_request(msgpack.packb({"x": _nd(np.arange(4, dtype=np.float32).tobytes(), "<f4", [2, 2])}))
    assert ok["x"].shape == (2, 2) and ok["x"].dtype == np.float32
    for what, bad in _bad_arrays():
        try:
            frame = msgpack.packb({"x": bad})
        except TypeError:
            continue  # not even packable (the structured dtype's list)
        with pytest.raises(ValueError):
            decode_request(frame)
            pytest.fail(f"accepted an array with {what}")
    with pytest.raises(ValueError):
        decode_request(b"\x00" * (64 << 20) + b"\x00")  # over the limit: refused by its length alone
    with pytest.raises(ValueError):
        decode_request(msgpack.packb([1, 2]))


def test_fuzz_decoder_in_process():
    from traceflow.serve import decode_request

    rng = random.Random(25)
    nprng = np.random.default_rng(25)
    seeds = [_request(nprng) for _ in range(4)] + [msgpack.packb({"x": bad}) for _, bad in _bad_arrays()[:6]]
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    accepted = refused = 0
    start = time.monotonic()
    for n in range(FUZZ_FRAMES):
        frame = mutate(seeds[n % len(seeds)], rng)
        try:
            decode_request(frame)
            accepted += 1
        except ValueError:
            refused += 1
    elapsed = time.monotonic() - start
    growth_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before) / 1024.0
    assert accepted + refused == FUZZ_FRAMES
    assert refused > FUZZ_FRAMES // 10 and accepted > 0, (accepted, refused)
    assert growth_mb < 64, f"peak RSS grew by {growth_mb:.0f} MB over {FUZZ_FRAMES} frames"
    print(f"{FUZZ_FRAMES} frames in {elapsed:.1f} s: {accepted} decoded, {refused} refused")


# --- against the live server ---------------------------------------------------------------

class _Serve:
    """traceflow.serve without a sidecar (the mock policy, unguided); its output goes to a
    file so that hundreds of refused requests never fill a pipe."""

    def __init__(self, tmp_path):
        self.log = open(tmp_path / "serve.log", "w+")
        self.proc = subprocess.Popen([sys.executable, "-m", "traceflow.serve", "--port", "0"], stdout=self.log,
                                     stderr=subprocess.STDOUT, env=env_with_pythonpath(), text=True)
        self.port = None
        end = time.monotonic() + 60
        while time.monotonic() < end and self.port is None and self.proc.poll() is None:
            time.sleep(0.05)
            self.log.seek(0)
            for line in self.log:
                if "listening on ws://" in line:
                    self.port = int(line.rsplit(":", 1)[1])
        if self.port is None:
            self.stop()
            raise RuntimeError("traceflow.serve did not start:\n" + self.output())

    def peak_rss_mb(self):
        with open(f"/proc/{self.proc.pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
        return 0.0

    def output(self):
        self.log.seek(0)
        return self.log.read()

    def stop(self):
        code = stop_process(self.proc)
        self.log.close()
        return code


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    s = _Serve(tmp_path_factory.mktemp("wire"))
    try:
        yield s
    finally:
        s.stop()


async def _one(port, frame, timeout=10.0):
    """Sends `frame` on a new connection; returns ("reply"|"text"|"closed", close code)."""
    import websockets

    async with websockets.connect(f"ws://127.0.0.1:{port}", max_size=None, compression=None,
                                  open_timeout=timeout) as ws:
        meta = await asyncio.wait_for(ws.recv(), timeout)
        assert isinstance(meta, bytes)
        try:
            await ws.send(frame)
            answer = await asyncio.wait_for(ws.recv(), timeout)
        except websockets.ConnectionClosed as closed:
            return "closed", closed.code
        return ("reply" if isinstance(answer, bytes) else "text"), None


def _valid_frame():
    return msgpack.packb({"observation/state": _nd(np.zeros(16, np.float32).tobytes(), "<f4", [16]),
                          "prompt": "pack"})


def _close_code_for_frame_header(port, payload_length, timeout=5.0):
    """Opens a raw WebSocket, reads the metadata frame, sends only the header of a binary
    frame of `payload_length` bytes (plus 16 of them) and returns the server's close code,
    or None when it closed without one or waited (a server that reads the payload first)."""
    import base64
    import socket
    import struct

    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    try:
        key = base64.b64encode(os.urandom(16)).decode()
        sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                      f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        buf = b""
        while b"\r\n\r\n" not in buf:
            buf += sock.recv(4096)
        buf = buf.split(b"\r\n\r\n", 1)[1]

        def frame():
            nonlocal buf
            while True:
                if len(buf) >= 2:
                    n, at = buf[1] & 0x7F, 2
                    if n == 126 and len(buf) >= 4:
                        n, at = struct.unpack(">H", buf[2:4])[0], 4
                    elif n == 127 and len(buf) >= 10:
                        n, at = struct.unpack(">Q", buf[2:10])[0], 10
                    if n < 126 or at > 2:
                        if len(buf) >= at + n:
                            opcode, body, buf = buf[0] & 0x0F, buf[at:at + n], buf[at + n:]
                            return opcode, body
                chunk = sock.recv(65536)
                if not chunk:
                    return None, b""
                buf += chunk

        opcode, _ = frame()
        assert opcode == 2, opcode  # the metadata
        sock.sendall(bytes([0x82, 0x80 | 127]) + struct.pack(">Q", payload_length) + b"\0\0\0\0" + b"\0" * 16)
        try:
            opcode, body = frame()
        except socket.timeout:
            return None
        return struct.unpack(">H", body[:2])[0] if opcode == 8 and len(body) >= 2 else None
    finally:
        sock.close()


def test_oversized_frame_is_refused_before_decoding(serve):
    assert asyncio.run(_one(serve.port, _valid_frame()))[0] == "reply"
    before = serve.peak_rss_mb()
    # 70 MB announced, 16 bytes sent: refused (1009 "message too big") from the header alone.
    assert _close_code_for_frame_header(serve.port, 70_000_000) == 1009
    after = serve.peak_rss_mb()
    assert after - before < 150, f"peak RSS {before:.0f} -> {after:.0f} MB after a refused 70 MB frame"
    assert asyncio.run(_one(serve.port, _valid_frame()))[0] == "reply"


def test_bad_arrays_get_a_text_frame(serve):
    for what, bad in _bad_arrays()[:6]:
        kind, _ = asyncio.run(_one(serve.port, msgpack.packb({"observation/state": bad})))
        assert kind == "text", what


def test_fuzz_live_then_the_next_client_is_served(serve):
    rng = random.Random(7)
    seed = _valid_frame()
    kinds = {}

    async def run():
        for _ in range(LIVE_FRAMES):
            kind, _ = await _one(serve.port, mutate(seed, rng))
            kinds[kind] = kinds.get(kind, 0) + 1

    asyncio.run(run())
    assert serve.proc.poll() is None, serve.output()[-4000:]
    assert kinds.get("text", 0) > 0, kinds
    assert asyncio.run(_one(serve.port, _valid_frame()))[0] == "reply"


def test_refused_requests_log_one_line_and_failures_their_traceback():
    """A request the checks refuse (ValueError, INVALID_ARGUMENT, FAILED_PRECONDITION) is one
    line in the server's log; any other exception keeps its traceback there (the client
    gets the traceback either way, as from openpi's server)."""
    from traceflow.errors import TraceFlowError
    from traceflow.serve import _is_refusal

    assert _is_refusal(ValueError("observation key 'x' is missing"))
    assert _is_refusal(TraceFlowError("INVALID_ARGUMENT", "query token is not a unit vector"))
    assert _is_refusal(TraceFlowError("FAILED_PRECONDITION", "end_episode names another episode"))
    assert not _is_refusal(TraceFlowError("INTERNAL", "bug"))
    assert not _is_refusal(RuntimeError("the model never called its wrapped denoise_step"))
