"""A misbehaving worker for the session's fault tests: standard library only.

Run as ``python fake_worker.py CASE``; it reads nothing and writes, on stdout, the frames of
CASE (see ``CASES``), then exits; or it acts out one of ``ACTIONS`` (a worker that crashes,
one whose stdout a library scribbles on, one that runs until Blender closes its stdin, one
whose main thread blocks while its heartbeat thread beats on). Frames are built by hand here,
not with clipmesh.protocol, so that the malformed ones really are malformed.
"""

import json
import os
import signal
import stat
import struct
import sys
import threading
import time


def frame(header: dict, payload: bytes = b"") -> bytes:
    data = json.dumps({"v": 3, **header}).encode()
    return struct.pack("<I", len(data)) + data + payload


def array_entry(name: str, dtype: str, shape: list[int], nbytes: int) -> dict:
    return {"name": name, "dtype": dtype, "shape": shape, "nbytes": nbytes}


PROGRESS = frame(
    {
        "type": "progress", "iteration": 1, "iterations": 9, "loss": 0.5, "parts": {},
        "elapsed_s": 1.0, "eta_s": 8.0, "arrays": [],
    }
)  # fmt: skip
HEARTBEAT = frame({"type": "heartbeat", "phase": "optimizing", "count": 1, "arrays": []})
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

#: The log lines (stderr) of the ``ACTIONS`` that end badly: what a user is shown of them.
LOG_LINES = (
    "INFO clipmesh.worker.run: generating 'a red cube': 400 iterations, 1 of 1 objects optimized",
    "INFO fake_worker: the last line before the end",
)


def _log() -> None:
    sys.stderr.write("".join(f"{line}\n" for line in LOG_LINES))
    sys.stderr.flush()


def _out(data: bytes) -> None:
    sys.stdout.buffer.write(data)
    sys.stdout.buffer.flush()


def killed() -> None:
    """A worker that dies mid-run (the system's out-of-memory killer, a crash in a driver)."""
    _log()
    _out(PROGRESS)
    os.kill(os.getpid(), signal.SIGKILL)


def stray_output() -> None:
    """A library that writes to the frame stream: its text is read as a frame header."""
    _log()
    _out(PROGRESS + b"Segmentation fault (core dumped)\n")
    time.sleep(0.5)


def stuck() -> None:
    """A run whose main thread blocks after one report (a driver deadlock) while its heartbeat
    thread beats on, with the same progress mark every time, until Blender ends it."""

    def beat() -> None:
        while True:
            _out(HEARTBEAT)
            time.sleep(0.1)

    _out(PROGRESS)
    threading.Thread(target=beat, daemon=True).start()
    sys.stdin.buffer.read()


def waits() -> None:
    """A run in progress: one report, then nothing until Blender closes stdin (Stop, close)."""
    _out(PROGRESS)
    sys.stdin.buffer.read()


ACTIONS = {"killed": killed, "stray_output": stray_output, "stuck": stuck, "waits": waits}


def launcher(folder, worker_python: str, case: str) -> str:
    """An executable in ``folder`` (a pathlib.Path) that, run as the worker's Python, runs this
    script's ``case`` with ``worker_python``: what the tests set as the worker settings'
    Python."""
    script = folder / f"fake-python-{case}"
    script.write_text(f'#!/bin/sh\nexec "{worker_python}" "{os.path.abspath(__file__)}" {case}\n')
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    return str(script)


if __name__ == "__main__":
    case = sys.argv[-1]
    if case in ACTIONS:
        ACTIONS[case]()
        raise SystemExit(0)
    sys.stdout.buffer.write(CASES[case])
    sys.stdout.buffer.flush()
    time.sleep(0.5)
