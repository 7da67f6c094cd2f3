"""The client end of the worker protocol: start the worker, talk to it, make sure it ends.

Numpy and the standard library only (no torch, no bpy): Blender runs this side. Frames arrive on
the worker's stdout; a reader thread turns them into :class:`~clipmesh.protocol.Message`
objects on a queue, so the caller's thread (Blender's main thread) only ever takes what is
already there and never waits on the pipe. The worker's stderr is its log: :class:`ChildProcess`
keeps its last lines, which is what a user needs to see when the worker dies. Anything off in
the stream (a truncated or malformed frame) ends the reading with a :class:`WorkerFault` on the
queue instead of a traceback.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..protocol import WORKER_TO_BLENDER, Message, MessageReader, write_message
from .child import ChildProcess

__all__ = ["StreamEnd", "WorkerFault", "WorkerProcess"]

log = logging.getLogger(__name__)

# Seconds the worker gets to finish after its stdin closes, then after SIGTERM, before SIGKILL.
_EXIT_GRACE_S = 5.0
_TERMINATE_GRACE_S = 3.0
# How long close() waits for the frame reader to take the last frames off the pipe.
_FRAMES_JOIN_S = 1.0


@dataclass(frozen=True)
class WorkerFault:
    """The frame stream from the worker was broken; ``message`` says how."""

    message: str


@dataclass(frozen=True)
class StreamEnd:
    """The worker closed its stdout (it exited, or is about to)."""


def _log_worker_line(line: str) -> None:
    if line:
        log.debug("worker: %s", line)


class WorkerProcess:
    """One running worker.

    Args:
        argv: the command, e.g. ``[python, "-m", "clipmesh.worker"]``.
        env: its environment.
        log_lines: how many of its last stderr lines to keep.

    Raises:
        OSError: the worker could not be started (the message names the program).
    """

    def __init__(
        self, argv: Sequence[str], env: Mapping[str, str] | None = None, *, log_lines: int = 40
    ) -> None:
        self.argv = list(argv)
        self._queue: queue.Queue[Message | WorkerFault | StreamEnd] = queue.Queue()
        try:
            self._child = ChildProcess(
                self.argv, env=env, pipes=True, tail=log_lines, on_line=_log_worker_line
            )
        except OSError as error:
            raise OSError(f"cannot start the worker {self.argv[0]!r}: {error}") from None
        self._frames = threading.Thread(
            target=self._read_frames, name="clipmesh-frames", daemon=True
        )
        self._frames.start()

    @property
    def pid(self) -> int:
        return self._child.pid

    def _read_frames(self) -> None:
        reader = MessageReader(self._child.stdout, types=WORKER_TO_BLENDER)
        try:
            for message in reader:
                self._queue.put(message)
        except Exception as error:  # ProtocolError, or the pipe failing under us
            self._queue.put(WorkerFault(f"the worker sent a malformed frame: {error}"))
        else:
            self._queue.put(StreamEnd())

    def send(
        self,
        message_type: str,
        fields: Mapping[str, Any] | None = None,
        arrays: Mapping[str, np.ndarray] | None = None,
    ) -> bool:
        """Send one message; False if the worker no longer reads (it has exited)."""
        try:  # write_message holds the process's one frame-writing lock
            write_message(self._child.stdin, message_type, fields, arrays)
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
        """The worker's last non-empty stderr lines."""
        return [line for line in self._child.tail() if line.strip()][-lines:]

    @property
    def returncode(self) -> int | None:
        """The exit code, or None while it runs."""
        return self._child.returncode

    def wait(self, timeout: float) -> int | None:
        """Wait up to ``timeout`` seconds for the worker to exit; its exit code, or None."""
        return self._child.wait(timeout)

    def close(self, graceful: bool = True) -> int:
        """End the worker and wait for it: close its stdin (it stops at the end of the iteration
        it is in), then terminate, then kill; ``graceful`` False kills it at once (a worker
        that is hung, or whose output is no longer wanted: no waiting on Blender's main
        thread). Idempotent; returns the exit code."""
        graces = (_EXIT_GRACE_S, _TERMINATE_GRACE_S) if graceful else (0.0, 0.0)
        code = self._child.stop(exit_grace=graces[0], terminate_grace=graces[1])
        self._frames.join(_FRAMES_JOIN_S)
        self._child.close()
        return code
