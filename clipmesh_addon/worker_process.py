"""The worker as a child process: start it, talk to it, and make sure it ends (no bpy here).

Frames arrive on the worker's stdout; a reader thread turns them into :class:`Message` objects
on a queue, so Blender's main thread only ever takes what is already there and never waits on
the pipe. A second thread keeps the last lines of the worker's stderr (its log), which is what
a user needs to see when the worker dies. Anything off in the stream (a truncated or malformed
frame) ends the reading with a :class:`WorkerFault` on the queue instead of a traceback.
"""

from __future__ import annotations

import collections
import logging
import queue
import subprocess
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..clipmesh.protocol import WORKER_TO_BLENDER, Message, MessageReader, write_message

__all__ = ["StreamEnd", "WorkerFault", "WorkerProcess"]

log = logging.getLogger(__name__)

# Seconds the worker gets to finish after its stdin closes, then after SIGTERM, before SIGKILL.
_EXIT_GRACE_S = 5.0
_TERMINATE_GRACE_S = 3.0


@dataclass(frozen=True)
class WorkerFault:
    """The frame stream from the worker was broken; ``message`` says how."""

    message: str


@dataclass(frozen=True)
class StreamEnd:
    """The worker closed its stdout (it exited, or is about to)."""


class WorkerProcess:
    """One running worker.

    Args:
        argv: the command, e.g. ``[python, "-m", "clipmesh.worker"]``.
        env: its environment.
        log_lines: how many of its last stderr lines to keep.
    """

    def __init__(
        self, argv: Sequence[str], env: Mapping[str, str] | None = None, *, log_lines: int = 40
    ) -> None:
        self.argv = list(argv)
        self._queue: queue.Queue[Message | WorkerFault | StreamEnd] = queue.Queue()
        self._log: collections.deque[str] = collections.deque(maxlen=log_lines)
        self._send_lock = threading.Lock()
        try:
            self._process = subprocess.Popen(
                self.argv,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                env=None if env is None else dict(env),
                bufsize=0,
            )
        except OSError as error:
            raise OSError(f"cannot start the worker {self.argv[0]!r}: {error}") from None
        self._threads = [
            threading.Thread(target=self._read_frames, name="clipmesh-frames", daemon=True),
            threading.Thread(target=self._read_log, name="clipmesh-log", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    @property
    def pid(self) -> int:
        return self._process.pid

    def _read_frames(self) -> None:
        reader = MessageReader(self._process.stdout, types=WORKER_TO_BLENDER)
        try:
            for message in reader:
                self._queue.put(message)
        except Exception as error:  # ProtocolError, or the pipe failing under us
            self._queue.put(WorkerFault(f"the worker sent a malformed frame: {error}"))
        else:
            self._queue.put(StreamEnd())

    def _read_log(self) -> None:
        for raw in self._process.stderr:
            line = raw.decode("utf-8", "replace").rstrip()
            if line:
                self._log.append(line)
                log.debug("worker: %s", line)

    def send(
        self,
        message_type: str,
        fields: Mapping[str, Any] | None = None,
        arrays: Mapping[str, np.ndarray] | None = None,
    ) -> bool:
        """Send one message; False if the worker no longer reads (it has exited)."""
        try:
            with self._send_lock:
                write_message(self._process.stdin, message_type, fields, arrays)
        except (BrokenPipeError, OSError, ValueError):  # ValueError: the pipe is closed
            return False
        return True

    def messages(self, timeout: float = 0.0) -> list[Message | WorkerFault | StreamEnd]:
        """Everything that arrived since the last call, oldest first.

        ``timeout`` 0 (Blender's timer) never blocks; headless runs, where no timer fires, pass
        a few seconds to wait for the first item.
        """
        items = []
        try:
            items.append(
                self._queue.get(timeout=timeout) if timeout > 0 else self._queue.get_nowait()
            )
            while True:
                items.append(self._queue.get_nowait())
        except queue.Empty:
            return items

    def log_tail(self, lines: int = 10) -> list[str]:
        """The worker's last stderr lines."""
        return list(self._log)[-lines:]

    @property
    def returncode(self) -> int | None:
        """The exit code, or None while it runs."""
        return self._process.poll()

    def close(self) -> int:
        """End the worker and wait for it: close its stdin (it stops at the end of the iteration
        it is in), then terminate, then kill. Idempotent; returns the exit code."""
        process = self._process
        if process.poll() is None:
            try:
                process.stdin.close()
            except OSError:
                pass
            try:
                process.wait(_EXIT_GRACE_S)
            except subprocess.TimeoutExpired:
                process.terminate()
                try:
                    process.wait(_TERMINATE_GRACE_S)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
        for thread in self._threads:
            thread.join(1.0)
        for stream in (process.stdin, process.stdout, process.stderr):
            try:
                stream.close()
            except OSError:
                pass
        return process.returncode
