"""Safetensors read/write by hand (Debian ships no python3-safetensors).

Layout (docs/retrieval-head.md, bank/safetensors.h): u64 little-endian header length N,
N bytes of JSON header {"name": {"dtype", "shape", "data_offsets"}, "__metadata__": {...}},
then the raw little-endian data. Like bank::WriteSafetensors: F32 only, tensors in name
order, header padded with spaces to a multiple of 8, so the same tensors and metadata give
the same bytes (hence the same SHA-256 fingerprint).
"""
import hashlib
import json
import os
import struct
import tempfile

import numpy as np

_DTYPES = {"F32": np.dtype("<f4"), "F64": np.dtype("<f8"), "F16": np.dtype("<f2")}


def serialize(tensors, metadata=None):
    """Returns the file image of `tensors` (name -> array, stored as float32)."""
    header = {}
    blobs = []
    offset = 0
    for name in sorted(tensors):
        if not name or name == "__metadata__":
            raise ValueError(f"invalid tensor name {name!r}")
        arr = np.ascontiguousarray(np.asarray(tensors[name], dtype="<f4"))
        data = arr.tobytes()
        header[name] = {"dtype": "F32", "shape": list(arr.shape),
                        "data_offsets": [offset, offset + len(data)]}
        blobs.append(data)
        offset += len(data)
    if metadata:
        for k, v in metadata.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise ValueError(f"metadata must map str to str, got {k!r}: {v!r}")
        header["__metadata__"] = dict(sorted(metadata.items()))
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    text += b" " * ((8 - len(text) % 8) % 8)
    return struct.pack("<Q", len(text)) + text + b"".join(blobs)


def write(path, tensors, metadata=None):
    """Writes atomically (temporary file in the same directory, then rename)."""
    image = serialize(tensors, metadata)
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=os.path.basename(path) + ".tmp-", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(image)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return hashlib.sha256(image).hexdigest()


def read(path):
    """Returns (tensors as float32 arrays, metadata dict, sha256 hex)."""
    with open(path, "rb") as f:
        image = f.read()
    if len(image) < 8:
        raise ValueError(f"{path}: shorter than 8 bytes")
    (n,) = struct.unpack("<Q", image[:8])
    if n > len(image) - 8:
        raise ValueError(f"{path}: header length {n} beyond the file")
    header = json.loads(image[8:8 + n].decode("utf-8"))
    metadata = header.pop("__metadata__", None) or {}
    base = 8 + n
    tensors = {}
    for name, entry in header.items():
        dtype = _DTYPES.get(entry["dtype"])
        if dtype is None:
            raise ValueError(f"{path}: tensor {name!r} has unsupported dtype {entry['dtype']}")
        begin, end = entry["data_offsets"]
        arr = np.frombuffer(image[base + begin:base + end], dtype=dtype)
        tensors[name] = arr.reshape(entry["shape"]).astype(np.float32)
    return tensors, metadata, hashlib.sha256(image).hexdigest()
