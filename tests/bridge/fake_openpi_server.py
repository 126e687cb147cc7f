"""A policy server written from SPEC §11's wire format alone (websockets + msgpack, arrays as
msgpack_numpy maps), for the bridge's WebSocket connection test. Prints "port N" once it
listens. Each reply's actions echo what the request carried, so the test can check the
bridge's encoding:
  row 0 = [n_exec, sum of traceflow/executed_actions, number of observation/* keys]
  row 1 = [1 if traceflow/episode is a str, 1 if prompt is a str, observation/x[0]]
  rows 2, 3 = zeros
A request with observation/delay_ms sleeps that long; one with observation/fail set gets a
text frame (openpi's error reply) and the connection closes. traceflow/control
"end_episode" answers {"traceflow": {...}} without actions. With a second argument
"refuse", every request gets the text frame and the close (a server that accepts
connections and refuses each request).
"""
import asyncio
import sys

import msgpack
import numpy as np
import websockets


def unpack(obj):
    if isinstance(obj, dict) and b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    return obj


def pack(obj):
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    return obj


EPISODES = {}
REFUSE_ALL = len(sys.argv) > 2 and sys.argv[2] == "refuse"


async def handler(ws, path=None):
    meta = {"action_horizon": 4, "action_dim": 3, "traceflow": {"version": 1, "bank": "fake", "action_horizon": 4,
                                                                  "action_dim": 3, "guidance": {}}}
    await ws.send(msgpack.packb(meta, default=pack))
    episode_ids = {}
    async for message in ws:
        req = msgpack.unpackb(message, object_hook=unpack)
        if REFUSE_ALL:
            await ws.send("Traceback: ValueError: observation/state is missing")
            await ws.close()
            return
        key = req.get("traceflow/episode")
        if key not in episode_ids:
            episode_ids[key] = 100 + len(EPISODES)
            EPISODES[key] = True
        tf = {"episode_id": episode_ids[key], "guided": True, "reason": "ok", "retrieval_ms": 1.5,
              "success_windows": 1, "failure_windows": 0, "progress": None}
        if req.get("traceflow/control") == "end_episode":
            allowed = {"traceflow/control", "traceflow/episode", "traceflow/n_exec", "traceflow/executed_actions"}
            extra = sorted(k for k in req if k not in allowed)
            if extra:  # SPEC §11: a control message holds no observation and no other traceflow/* keys
                await ws.send(f"{extra[0]} is not part of an end_episode")
                await ws.close()
                return
            await ws.send(msgpack.packb({"traceflow": tf}, default=pack))
            continue
        if "observation/delay_ms" in req:
            await asyncio.sleep(float(np.asarray(req["observation/delay_ms"]).reshape(-1)[0]) / 1000.0)
        if "observation/fail" in req:
            await ws.send("Traceback: the policy failed")
            await ws.close()
            return
        executed = req.get("traceflow/executed_actions")
        total = float(np.asarray(executed, dtype=np.float64).sum()) if executed is not None else 0.0
        obs_keys = [k for k in req if isinstance(k, str) and k.startswith("observation/")]
        x = req.get("observation/x")
        actions = np.zeros((4, 3), dtype=np.float32)
        actions[0] = [req.get("traceflow/n_exec", -1), total, len(obs_keys)]
        actions[1] = [isinstance(key, str), isinstance(req.get("prompt"), str),
                      float(np.asarray(x).reshape(-1)[0]) if x is not None else -1.0]
        reply = {"actions": actions, "policy_timing": {"infer_ms": 0.1}, "server_timing": {"infer_ms": 0.2},
                 "traceflow": tf}
        await ws.send(msgpack.packb(reply, default=pack))


async def main():
    port = int(sys.argv[1]) if len(sys.argv) > 1 else 0
    async with websockets.serve(handler, "127.0.0.1", port, compression=None) as server:
        print("port", server.sockets[0].getsockname()[1], flush=True)
        await asyncio.Future()


if __name__ == "__main__":
    asyncio.run(main())
