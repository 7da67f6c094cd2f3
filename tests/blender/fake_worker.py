"""A misbehaving worker for the session's fault tests: standard library only.

Run as ``python fake_worker.py CASE``; it reads nothing and writes, on stdout, the frames of
CASE (see ``CASES``), then exits. Frames are built by hand here, not with clipmesh.protocol, so
that the malformed ones really are malformed.
"""

import json
import struct
import sys
import time


def frame(header: dict, payload: bytes = b"") -> bytes:
    data = json.dumps({"v": 1, **header}).encode()
    return struct.pack("<I", len(data)) + data + payload


def array_entry(name: str, dtype: str, shape: list[int], nbytes: int) -> dict:
    return {"name": name, "dtype": dtype, "shape": shape, "nbytes": nbytes}


PROGRESS = frame({"type": "progress", "iteration": 1, "iterations": 9, "loss": 0.5, "arrays": []})
CASES = {
    # A header that claims 12 bytes of array data, then the stream ends after 4.
    "truncated": PROGRESS
    + frame(
        {
            "type": "update",
            "iteration": 1,
            "objects": [0],
            "arrays": [array_entry("0.vertices", "float32", [1, 3], 12)],
        },
        bytes(4),
    ),
    # A header length far over the limit.
    "oversized": PROGRESS + struct.pack("<I", 0xFFFFFFF0) + b"{}",
    # A dtype off the whitelist.
    "wrong_dtype": PROGRESS
    + frame(
        {
            "type": "update",
            "iteration": 1,
            "objects": [0],
            "arrays": [array_entry("0.vertices", "complex128", [1, 3], 48)],
        },
        bytes(48),
    ),
    "bad_json": PROGRESS + struct.pack("<I", 9) + b"{not json",
}


if __name__ == "__main__":
    sys.stdout.buffer.write(CASES[sys.argv[-1]])
    sys.stdout.buffer.flush()
    time.sleep(0.5)
