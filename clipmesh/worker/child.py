"""A child process whose output a thread reads line by line, and that is sure to end (stdlib only).

Both places that run child processes use it: the client end of the worker protocol
(:mod:`clipmesh.worker.process`), where the worker's stderr is its log, and the Blender side's
dependency installer, where pip's merged output is the log. The reader thread keeps the child
from ever blocking on a full pipe, keeps the last lines (what a user needs to see when the child
fails) and may hand each line on as it arrives. Ending it goes from polite to certain: close its
stdin, terminate, kill; with ``own_group`` the signals reach what the child started too.
"""

from __future__ import annotations

import collections
import logging
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import BinaryIO

__all__ = ["ChildProcess"]

log = logging.getLogger(__name__)

# Bytes asked of the pipe per read: one read takes whatever has arrived, up to this.
_CHUNK = 1 << 16
# How long taskkill may take to end a process tree on Windows.
_TASKKILL_TIMEOUT_S = 5.0
# How long close() waits for the reader to see the end of the stream.
_READER_JOIN_S = 1.0


class ChildProcess:
    """One child process, started when this is made, with a thread reading its log stream.

    Args:
        argv: the command.
        env: its environment (None: this process's).
        cwd: its working directory (None: this process's).
        pipes: True: stdin and stdout are binary pipes for the caller (:attr:`stdin`,
            :attr:`stdout`), and the lines read are stderr's. False: stdin is empty, stderr
            joins stdout, and the lines read are both's.
        tail: how many of the last lines :meth:`tail` keeps.
        on_line: called in the reader thread with each line (decoded as UTF-8, without its
            line end) as it arrives, after it joined the tail.
        own_group: start the child in a process group of its own, so that :meth:`terminate`
            and :meth:`kill` also end what it started (pip's build backends, say).

    Raises:
        OSError: the program could not be started.
    """

    def __init__(
        self,
        argv: Sequence[str],
        *,
        env: Mapping[str, str] | None = None,
        cwd: str | os.PathLike | None = None,
        pipes: bool = False,
        tail: int = 40,
        on_line: Callable[[str], None] | None = None,
        own_group: bool = False,
    ) -> None:
        self.argv = list(argv)
        self.own_group = own_group
        self._on_line = on_line
        self._tail: collections.deque[str] = collections.deque(maxlen=tail)
        self._tail_lock = threading.Lock()
        group = {}
        if own_group:
            if sys.platform == "win32":
                group["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP
            else:
                group["start_new_session"] = True
        # Unbuffered binary pipes: the reader takes whatever has arrived at once, and a caller
        # that writes frames to stdin gets them to the child without a flush being forgotten.
        self._process = subprocess.Popen(
            self.argv,
            stdin=subprocess.PIPE if pipes else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE if pipes else subprocess.STDOUT,
            env=None if env is None else dict(env),
            cwd=cwd,
            bufsize=0,
            **group,
        )
        self._lines_stream: BinaryIO = self._process.stderr if pipes else self._process.stdout
        self._reader = threading.Thread(
            target=self._read_lines, name=f"child-{self._process.pid}-lines", daemon=True
        )
        self._reader.start()

    # -- what it is ---------------------------------------------------------------------------

    @property
    def pid(self) -> int:
        return self._process.pid

    @property
    def stdin(self) -> BinaryIO | None:
        """The child's stdin (a pipe with ``pipes``, else None)."""
        return self._process.stdin

    @property
    def stdout(self) -> BinaryIO | None:
        """The child's stdout for the caller to read (with ``pipes``; else None: the reader
        thread owns it)."""
        return self._process.stdout if self._lines_stream is not self._process.stdout else None

    @property
    def returncode(self) -> int | None:
        """The exit status, or None while it runs."""
        return self._process.poll()

    def wait(self, timeout: float | None = None) -> int | None:
        """Wait up to ``timeout`` seconds (None: for good) for the child to exit; its exit
        status, or None if it still runs."""
        try:
            return self._process.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def tail(self, lines: int | None = None) -> list[str]:
        """The last lines read (at most ``lines``; None: all that are kept), oldest first."""
        with self._tail_lock:
            kept = list(self._tail)
        return kept if lines is None else kept[len(kept) - min(lines, len(kept)) :]

    @property
    def output_ended(self) -> bool:
        """Whether the reader reached the end of the stream: every line the child wrote has
        been kept and handed on."""
        return not self._reader.is_alive()

    def wait_output(self, timeout: float | None = None) -> bool:
        """Wait up to ``timeout`` seconds for :attr:`output_ended`; whether it did."""
        self._reader.join(timeout)
        return self.output_ended

    # -- ending it ----------------------------------------------------------------------------

    def terminate(self) -> None:
        """Ask the child to end (SIGTERM; on Windows TerminateProcess), its group with
        ``own_group``."""
        if sys.platform != "win32" and self.own_group:
            self._signal_group(signal.SIGTERM)
        elif self._process.poll() is None:
            self._process.terminate()

    def kill(self) -> None:
        """Kill the child at once, with ``own_group`` what it started too (also after the
        child itself has exited: what it started may outlive it)."""
        if not self.own_group:
            if self._process.poll() is None:
                self._process.kill()
            return
        if sys.platform != "win32":
            self._signal_group(signal.SIGKILL)
            return
        # TerminateProcess (Popen.kill) would leave the child's own children running.
        try:
            subprocess.run(
                ["taskkill", "/F", "/T", "/PID", str(self._process.pid)],
                capture_output=True,
                timeout=_TASKKILL_TIMEOUT_S,
                check=False,
            )
        except (OSError, subprocess.SubprocessError) as error:
            log.warning("taskkill of pid %d failed: %s", self._process.pid, error)
        if self._process.poll() is None:
            self._process.kill()

    def stop(self, *, exit_grace: float, terminate_grace: float) -> int:
        """End the child and wait for it: close its stdin (a child that reads it takes the end
        of input as the signal to finish) and give it ``exit_grace`` seconds, then terminate
        and give it ``terminate_grace`` seconds, then kill. A child given no grace at all
        (both 0) is killed at once. Returns the exit status."""
        if self._process.poll() is None:
            self._close(self._process.stdin)
            if exit_grace <= 0 and terminate_grace <= 0:
                log.info("pid %d killed at once (given no time to finish)", self.pid)
                self.kill()
            elif self.wait(exit_grace) is None:
                log.info("pid %d still runs %.1f s after its stdin closed", self.pid, exit_grace)
                self.terminate()
                if self.wait(terminate_grace) is None:
                    log.warning(
                        "pid %d still runs %.1f s after SIGTERM; killing it",
                        self.pid,
                        terminate_grace,
                    )
                    self.kill()
        return self._process.wait()

    def close(self) -> None:
        """Release the pipes (after the child ended; idempotent).

        The stream the reader owns is closed only once the reader has seen its end: something
        the child started may still hold the pipe open, and the thread then ends with it.
        """
        self._reader.join(_READER_JOIN_S)
        self._close(self._process.stdin)
        if self._process.stdout is not self._lines_stream:
            self._close(self._process.stdout)
        if self.output_ended:
            self._close(self._lines_stream)

    # -- inside -------------------------------------------------------------------------------

    def _signal_group(self, signum: int) -> None:
        try:
            os.killpg(self._process.pid, signum)
        except ProcessLookupError:
            pass  # the whole group has ended already

    @staticmethod
    def _close(stream: BinaryIO | None) -> None:
        if stream is not None:
            try:
                stream.close()
            except OSError:
                pass

    def _read_lines(self) -> None:
        stream = self._lines_stream
        # One read returns what has arrived (a raw pipe's read, a buffered one's read1), so
        # lines are handed on as they are written, not when a buffer is full.
        read = getattr(stream, "read1", stream.read)
        pending = b""
        try:
            while chunk := read(_CHUNK):
                *lines, pending = (pending + chunk).split(b"\n")
                for raw in lines:
                    self._take(raw)
        except (OSError, ValueError):
            pass  # the stream was closed under us
        if pending:
            self._take(pending)

    def _take(self, raw: bytes) -> None:
        line = raw.decode("utf-8", "replace").rstrip("\r")
        with self._tail_lock:
            self._tail.append(line)
        if self._on_line is not None:
            try:
                self._on_line(line)
            except Exception:
                # The reader must go on draining the pipe, or the child blocks on a full one.
                log.exception("the line handler of pid %d failed", self._process.pid)
