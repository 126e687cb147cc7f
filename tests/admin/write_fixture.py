#!/usr/bin/python3
"""Writes the numpy fixtures of tests/admin/trace_files_test.cc into OUT_DIR.

Usage: /usr/bin/python3 write_fixture.py OUT_DIR

Every value is a closed-form function of its indices so that the C++ test recomputes it.
Exits 3 when numpy is missing, so the test can say so.
"""
import json
import os
import sys

try:
    import numpy as np
except ImportError as e:  # the test turns this into a clear failure
    print(f"numpy is not importable by {sys.executable}: {e}", file=sys.stderr)
    sys.exit(3)

TASK = "pick up the caf\u00e9 mug \u2615"  # non-ASCII: checks '<U' -> UTF-8


def flat_arrays():
    L = 4
    t = np.arange(L, dtype=np.float64)
    return {
        "actions": np.arange(L * 2, dtype=np.float64).reshape(L, 2) * 0.5,
        "keys": np.eye(3, dtype=np.float32)[np.arange(L) % 3],
        "gripper": (t % 2).astype(np.float32),
        "progress": (t / (L - 1)).astype(np.float32),
        "success": np.bool_(False),
        "task": np.array(TASK),
        "metadata_json": np.array(json.dumps({"operator": "bob"})),
        "ignored_extra": np.zeros(3),
    }


def prefixed_arrays():
    out = {}
    for n in (10, 2, 1):  # written out of order: the reader sorts naturally
        L = 3 + n
        name = f"demo_{n}"
        out[f"{name}/actions"] = np.full((L, 2), float(n), dtype=np.float32) + np.arange(L, dtype=np.float32)[:, None]
        out[f"{name}/keys"] = np.tile(np.array([0.6, 0.8], dtype=np.float32), (L, 1))
        out[f"{name}/success"] = np.int64(n % 2)
        out[f"{name}/task"] = np.array(f"task {n}")
    return out


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    np.savez(os.path.join(out, "flat.npz"), **flat_arrays())
    np.savez_compressed(os.path.join(out, "flat_compressed.npz"), **flat_arrays())
    np.savez(os.path.join(out, "prefixed.npz"), **prefixed_arrays())
    np.savez_compressed(os.path.join(out, "prefixed_compressed.npz"), **prefixed_arrays())

    # A directory of .npy files: one trace, float64 keys, no task (the fallback is used).
    d = os.path.join(out, "npydir")
    os.makedirs(d, exist_ok=True)
    L = 5
    np.save(os.path.join(d, "actions.npy"), np.arange(L * 3, dtype=np.float32).reshape(L, 3))
    np.save(os.path.join(d, "keys.npy"), np.tile(np.array([0.0, 0.0, 1.0]), (L, 1)))
    np.save(os.path.join(d, "success.npy"), np.int32(1))

    # Header versions 2.0 and 3.0 of the same array.
    arr = np.arange(6, dtype=np.float64).reshape(2, 3) / 4
    for version in ((2, 0), (3, 0)):
        with open(os.path.join(out, f"v{version[0]}.npy"), "wb") as f:
            np.lib.format.write_array(f, arr, version=version)

    # Arrays the reader must refuse, as numpy itself writes them.
    np.save(os.path.join(out, "fortran.npy"), np.asfortranarray(np.arange(6, dtype=np.float32).reshape(2, 3)))
    np.save(os.path.join(out, "bigendian.npy"), np.arange(6, dtype=">f4").reshape(2, 3))
    bad = os.path.join(out, "npydir_fortran")
    os.makedirs(bad, exist_ok=True)
    np.save(os.path.join(bad, "actions.npy"), np.asfortranarray(np.ones((3, 2), dtype=np.float32)))
    np.save(os.path.join(bad, "keys.npy"), np.ones((3, 1), dtype=np.float32))


if __name__ == "__main__":
    main()
