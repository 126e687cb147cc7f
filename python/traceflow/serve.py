"""traceflow.serve: an openpi-compatible policy server with TraceFlow inside (SPEC §11).

    /usr/bin/python3 -m traceflow.serve --sidecar-config sidecar.json [--port 8000]

openpi's serving protocol, unchanged, so an unmodified openpi client works against it:
WebSocket (websockets' asyncio server), binary frames of msgpack with openpi's
msgpack_numpy array maps {"__ndarray__": True, "data": bytes, "dtype": str, "shape": [...]}
(object, void and complex dtypes refused); on connect the server first sends its metadata
map (with SPEC §11's "traceflow" entry); `GET /healthz` answers 200; a request that fails
gets a text frame with the error and then the connection closes (code 1011).

Each connection gets its own TraceFlowPolicy and its own Sidecar (episodes belong to their
connection); the policy itself is shared and its calls take turns. A connection's requests
run on that connection's worker thread, so a slow inference never stalls the event loop
(health checks, other connections). When a connection closes, its open episode is ended.

The default policy is the torch mixture mock (traceflow.mock) shaped by the sidecar
config's chunk; `--policy packing` serves the packing task's mock over the keys the robot
bridge's simulated scene sends (traceflow.packing); `--policy module:function` serves any openpi-style policy the function
returns (called once with no arguments; it must keep its model as `_model` or the function
must return (policy, model)).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import functools
import http
import json
import os
import signal
import sys
import time
import traceback
from typing import Any, Callable, Optional

import msgpack
import numpy as np

__all__ = ["packb", "unpackb", "decode_request", "MAX_MESSAGE_BYTES", "PolicyServer", "main"]

# The decode limits, the same as the C++ policy server's (proto/openpi/openpi_wire.h
# DecodeLimits, docs/policy-server.md): a frame over MAX_MESSAGE_BYTES is refused by the
# WebSocket layer from its header, before its payload is read or decoded.
MAX_MESSAGE_BYTES = 64 << 20
MAX_STRING_BYTES = 1 << 20
MAX_CONTAINER = 1 << 20
MAX_ARRAY_DIMS = 8

# numpy kinds the wire carries: bool, signed and unsigned ints, floats. Object, void,
# complex, string and datetime arrays are refused.
_ACCEPTED_KINDS = ("b", "i", "u", "f")


def _pack_array(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind not in _ACCEPTED_KINDS:
        raise ValueError(f"unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _field(obj: dict, name: str):
    key = name.encode()
    if key in obj:
        return obj[key]
    if name in obj:
        return obj[name]
    raise ValueError(f"numpy map without {name!r}")


def _dtype(obj) -> np.dtype:
    name = _field(obj, "dtype")
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    if not isinstance(name, str):
        raise ValueError(f"ndarray dtype must be a string, got {type(name).__name__}")
    try:
        dtype = np.dtype(name)
    except (TypeError, ValueError) as e:
        raise ValueError(f"unsupported dtype {name!r}") from e
    if dtype.kind not in _ACCEPTED_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise ValueError(f"unsupported dtype: {dtype}")
    return dtype


def _unpack_array(obj):
    """openpi's msgpack_numpy maps, checked: numpy itself would take a shape of [-1] (it
    infers the length) and data longer than the shape needs; both are refused here, as the
    C++ decoder refuses them."""
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        dtype = _dtype(obj)
        data, shape = _field(obj, "data"), _field(obj, "shape")
        if not isinstance(data, (bytes, bytearray)):
            raise ValueError("ndarray 'data' must be bytes")
        if not isinstance(shape, (list, tuple)) or len(shape) > MAX_ARRAY_DIMS:
            raise ValueError(f"ndarray 'shape' must be a list of at most {MAX_ARRAY_DIMS} ints")
        elements = 1
        for d in shape:
            if not isinstance(d, int) or isinstance(d, bool) or d < 0:
                raise ValueError(f"ndarray shape entries must be non-negative ints, got {shape!r}")
            elements *= d
        if elements * dtype.itemsize != len(data):
            raise ValueError(f"ndarray data has {len(data)} bytes, its shape {list(shape)} and dtype {dtype} "
                             f"need {elements * dtype.itemsize}")
        return np.ndarray(buffer=data, dtype=dtype, shape=tuple(shape))
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        dtype = _dtype(obj)
        data = _field(obj, "data")
        if isinstance(data, bool) or not isinstance(data, (int, float)):
            if not (dtype.kind == "b" and isinstance(data, bool)):
                raise ValueError("numpy scalar 'data' must be a number")
        if dtype.kind in "iu" and not isinstance(data, int):
            raise ValueError("numpy scalar of an integer dtype carries a non-integer")
        try:
            with np.errstate(over="ignore"):  # a float beyond float32 becomes Inf, as in C++
                return dtype.type(data)
        except (OverflowError, ValueError, TypeError) as e:
            raise ValueError(f"numpy scalar {data!r} does not fit {dtype}") from e
    return obj


packb = functools.partial(msgpack.packb, default=_pack_array)
# The caller checks the message size first (MAX_MESSAGE_BYTES); msgpack's own limits bound
# each string, bin and container within it.
unpackb = functools.partial(msgpack.unpackb, object_hook=_unpack_array, max_str_len=MAX_STRING_BYTES,
                            max_bin_len=MAX_MESSAGE_BYTES, max_array_len=MAX_CONTAINER,
                            max_map_len=MAX_CONTAINER, max_ext_len=0)


def decode_request(message) -> dict:
    """One request frame as the observation map; ValueError (naming what is wrong) for a
    text frame, a frame over MAX_MESSAGE_BYTES, malformed msgpack, a refused array, or a
    message that is not a map."""
    if isinstance(message, str):
        raise ValueError("requests are binary msgpack frames, got a text frame")
    if len(message) > MAX_MESSAGE_BYTES:
        raise ValueError(f"request of {len(message)} bytes exceeds the limit of {MAX_MESSAGE_BYTES}")
    try:
        obs = unpackb(message)
    except ValueError:
        raise
    except Exception as e:  # msgpack's own errors (ExtraData, FormatError, StackError, ...)
        raise ValueError(f"malformed msgpack request: {type(e).__name__}: {e}") from e
    if not isinstance(obs, dict):
        raise ValueError(f"a request is a msgpack map, got {type(obs).__name__}")
    for key in obs:
        if not isinstance(key, str):
            raise ValueError(f"request keys are strings, got {type(key).__name__}")
    return obs


# --- the server --------------------------------------------------------------------------

class PolicyServer:
    """Serves `make_session()` objects (infer(obs) -> dict, close(), metadata) over openpi's
    WebSocket protocol; one session per connection."""

    def __init__(self, make_session: Callable[[], Any], host: str = "127.0.0.1", port: int = 8000):
        self._make_session = make_session
        self._host = host
        self._port = port
        self.bound_port: Optional[int] = None

    async def _health(self, path, request_headers):
        if path == "/healthz":
            return http.HTTPStatus.OK, [("Content-Type", "text/plain")], b"OK\n"
        return None

    async def _handler(self, websocket, path=None):
        import websockets

        loop = asyncio.get_running_loop()
        worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="traceflow-conn")
        session = None
        try:
            try:
                session = await loop.run_in_executor(worker, self._make_session)
                await websocket.send(packb(session.metadata))
            except websockets.ConnectionClosed:
                return
            except Exception:
                await self._fail(websocket)
                return
            prev_total = None
            while True:
                try:
                    message = await websocket.recv()
                except websockets.ConnectionClosed:
                    break
                start = time.monotonic()
                try:
                    obs = decode_request(message)
                    infer_start = time.monotonic()
                    reply = await loop.run_in_executor(worker, session.infer, obs)
                    reply["server_timing"] = {"infer_ms": (time.monotonic() - infer_start) * 1000.0}
                    if prev_total is not None:
                        reply["server_timing"]["prev_total_ms"] = prev_total * 1000.0
                    data = packb(reply)
                except Exception:
                    await self._fail(websocket)
                    break
                try:
                    await websocket.send(data)
                except websockets.ConnectionClosed:
                    break
                prev_total = time.monotonic() - start
        finally:
            if session is not None:
                try:
                    await loop.run_in_executor(worker, session.close)
                except Exception:
                    traceback.print_exc()
            worker.shutdown(wait=False)

    async def _fail(self, websocket):
        """openpi's behaviour: the traceback as a text frame, then close with 1011."""
        import websockets

        text = traceback.format_exc()
        error = sys.exc_info()[1]
        if _is_refusal(error):
            # A request the checks refused (bad input): one line in the server's log; the
            # client still gets the whole traceback, as openpi's server sends it.
            print(f"traceflow.serve: request refused: {type(error).__name__}: {error}", file=sys.stderr, flush=True)
        else:
            print(f"traceflow.serve: request failed:\n{text}", file=sys.stderr, flush=True)
        try:
            await websocket.send(text)
            await websocket.close(code=1011, reason="Internal server error. Traceback included in previous frame.")
        except websockets.ConnectionClosed:
            pass

    async def run(self, ready: Optional[Callable[[int], None]] = None, stop: Optional[asyncio.Future] = None):
        """Serves until `stop` completes (default: SIGINT / SIGTERM)."""
        import websockets

        loop = asyncio.get_running_loop()
        if stop is None:
            stop = loop.create_future()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
        server = await websockets.serve(self._handler, self._host, self._port, process_request=self._health,
                                        compression=None, max_size=MAX_MESSAGE_BYTES)
        self.bound_port = server.sockets[0].getsockname()[1]
        if ready is not None:
            ready(self.bound_port)
        try:
            await stop
        finally:
            server.close()
            await server.wait_closed()


# --- the command line --------------------------------------------------------------------

def _is_refusal(error) -> bool:
    """A request refused by the checks (ValueError, or TraceFlowError INVALID_ARGUMENT /
    FAILED_PRECONDITION), as opposed to a failure of the server or the policy."""
    from traceflow.errors import TraceFlowError

    if isinstance(error, ValueError):
        return True
    return isinstance(error, TraceFlowError) and error.code() in ("INVALID_ARGUMENT", "FAILED_PRECONDITION")


def _load_policy(spec: Optional[str], chunk: dict, seed: int, device: str):
    """(policy, model): the mock by default, else module:function's result."""
    if spec in (None, "mock"):
        from traceflow.mock import MockPolicy

        policy = MockPolicy.demo(horizon=int(chunk.get("horizon", 10)), dim=int(chunk.get("dim", 3)),
                                 robot_dim=int(chunk.get("robot_dim", chunk.get("dim", 3))), seed=seed,
                                 device=device)
        return policy, policy._model
    if spec == "packing":
        from traceflow.packing import PackingPolicy

        policy = PackingPolicy(seed=seed, device=device)
        return policy, policy._model
    module_name, _, function = spec.partition(":")
    if not function:
        raise SystemExit(f"traceflow.serve: --policy must be 'mock', 'packing' or 'module:function', got {spec!r}")
    import importlib

    made = getattr(importlib.import_module(module_name), function)()
    return made if isinstance(made, tuple) else (made, getattr(made, "_model", None))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python3 -m traceflow.serve",
        description="openpi-compatible policy server (WebSocket + msgpack_numpy) with TraceFlow guidance "
                    "inside (SPEC §11). Each connection is its own stream of episodes.")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; 0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000; 0 picks a free one, printed)")
    p.add_argument("--sidecar-config", default=None,
                   help="the sidecar's JSON config (docs/sidecar.md); without it the policy runs unguided "
                        "and nothing is recorded")
    p.add_argument("--policy", default="mock",
                   help="'mock' (default: the torch mixture mock shaped by the config's chunk), 'packing' "
                        "(traceflow.packing: the packing task's mock over the robot bridge's observation keys) "
                        "or module:function returning an openpi-style policy (or (policy, model))")
    p.add_argument("--replan-interval", type=int, default=5,
                   help="n_exec assumed for requests without traceflow/* keys (default 5)")
    p.add_argument("--key", choices=("head_input", "token"), default="head_input",
                   help="how the mock's observation/state is sent to the bank: as the head's raw input "
                        "(default; the bank applies its head) or as a ready token (a bank without a head)")
    p.add_argument("--seed", type=int, default=0, help="the mock's mixture and noise seed (default 0)")
    p.add_argument("--device", default="cpu", help="torch device of the mock and of guidance (default cpu)")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.port < 0 or args.port > 65535:
        raise SystemExit(f"traceflow.serve: --port must be in [0, 65535], got {args.port}")
    config_text, chunk = None, {}
    if args.sidecar_config is not None:
        with open(args.sidecar_config, encoding="utf-8") as f:
            config_text = f.read()
        config = json.loads(config_text)
        chunk = config.get("chunk", {})
        kind = config.get("normalizer", {}).get("kind", "identity")
        if args.policy == "mock" and kind != "identity":
            raise SystemExit("traceflow.serve: the mock policy works in robot units: use the identity normalizer")
    policy, model = _load_policy(args.policy, chunk, args.seed, args.device)
    from traceflow.integrations import TraceFlowPolicy

    base_dir = os.path.dirname(os.path.abspath(args.sidecar_config)) if args.sidecar_config else "."

    def make_session():
        sidecar = None
        if config_text is not None:
            import traceflow

            sidecar = traceflow.Sidecar.from_json(config_text, base_dir=base_dir)
        key_fn = getattr(policy, "head_input", None)
        keys = {"token_fn": key_fn} if args.key == "token" else {"head_input_fn": key_fn}
        return TraceFlowPolicy(policy, sidecar, model=model, replan_interval=args.replan_interval,
                               device=args.device, **keys)

    server = PolicyServer(make_session, host=args.host, port=args.port)

    def ready(port):
        print(f"traceflow.serve: listening on ws://{args.host}:{port}", flush=True)

    asyncio.run(server.run(ready=ready))
    return 0


if __name__ == "__main__":
    sys.exit(main())
