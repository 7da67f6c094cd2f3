"""The install of the dependencies as a job that never blocks Blender, one at a time (no bpy).

:class:`InstallJob` runs the commands of ``dependencies.install_plan`` one after another, each a
:class:`~clipmesh.worker.child.ChildProcess` in a process group of its own (so that cancelling
also ends what pip started) whose output lines its reader thread hands on to a queue.
:meth:`InstallJob.poll`, called from the install operator's timer (or in a loop headless), moves
those lines into the log and starts the next command. :func:`start_install` keeps the running
job, so that :func:`is_installing` can tell the operators and the preferences, and
:func:`cancel_install` can end it when the add-on goes away.
"""

from __future__ import annotations

import collections
import logging
import queue
import subprocess
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TextIO

from ..clipmesh.worker.child import ChildProcess
from .dependencies import REQUIREMENTS

__all__ = [
    "CANCELLED",
    "FAILED",
    "FINISHED",
    "LOG_KEEP",
    "LOG_NAME",
    "RUNNING",
    "InstallJob",
    "cancel_install",
    "is_installing",
    "start_install",
]

log = logging.getLogger(__name__)

# Lines of output kept in the preferences (the whole log goes to a file).
LOG_KEEP = 20
LOG_NAME = "install.log"
# How long a killed pip gets to be reaped, and its output reader to see the end of the pipe.
_KILL_WAIT_S = 5.0
# A rough count of the distributions pip collects for REQUIREMENTS (their dependencies included),
# for the progress bar within the install command.
_EXPECTED_COLLECTS = 5 * len(REQUIREMENTS)

RUNNING, FINISHED, FAILED, CANCELLED = "RUNNING", "FINISHED", "FAILED", "CANCELLED"


class InstallJob:
    """Runs ``commands`` one after another; stops at the first that fails.

    Args:
        commands: argv lists.
        env: their environment.
        log_path: the whole output goes there (overwritten).
        keep: how many of the last lines :attr:`lines` keeps.
        weights: each command's share of the progress (default: equal).
        notes: lines for the head of the log, before the first command (each as ``# note``).

    States: ``"PENDING"`` before :meth:`start`, then ``RUNNING``, then ``FINISHED``, ``FAILED``
    (:attr:`returncode` says how) or ``CANCELLED``.
    """

    def __init__(
        self,
        commands: Sequence[Sequence[str]],
        env: Mapping[str, str] | None,
        log_path: Path,
        *,
        keep: int = LOG_KEEP,
        weights: Sequence[float] | None = None,
        notes: Sequence[str] = (),
    ) -> None:
        if not commands:
            raise ValueError("nothing to run")
        self.commands = [list(c) for c in commands]
        self.env = None if env is None else dict(env)
        self.log_path = Path(log_path)
        # The log's last lines across all commands, with the job's own notes ("$ ...", "# ...").
        self.lines: collections.deque[str] = collections.deque(maxlen=keep)
        self.notes = list(notes)
        self.state = "PENDING"
        self.step = -1
        self.returncode: int | None = None
        self.error = ""
        weights = [1.0] * len(self.commands) if weights is None else list(weights)
        total = sum(weights)
        self._weights = [w / total for w in weights]
        self._within = 0.0
        self._collects = 0
        self._child: ChildProcess | None = None
        # Lines from the child's reader thread, written to the log by poll() on the caller's.
        self._queue: queue.Queue[str] = queue.Queue()
        self._log: TextIO | None = None

    # -- the step function --------------------------------------------------------------------

    def start(self) -> None:
        """Open the log and start the first command.

        Raises:
            OSError: the log cannot be written.
        """
        if self.state != "PENDING":
            raise RuntimeError(f"the job was started already ({self.state})")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = self.log_path.open("w", encoding="utf-8")
        self.state = RUNNING
        for note in self.notes:
            self._note(f"# {note}")
        self._start_step(0)

    def poll(self) -> str:
        """Take the output that arrived, start the next command when one has ended; the state."""
        if self.state != RUNNING:
            return self.state
        child = self._child
        # Asked before draining: once the reader has ended, every line it read is queued.
        output_ended = child.output_ended
        self._drain()
        if not output_ended or child.returncode is None:
            return self.state
        child.close()
        self.returncode = child.returncode
        if child.returncode != 0:
            self.error = f"exit status {child.returncode} from step {self.step + 1}"
            self._note(f"# failed: {self.error}")
            self._end(FAILED)
        elif self.step + 1 < len(self.commands):
            self._start_step(self.step + 1)
        else:
            self._within = 1.0
            self._end(FINISHED)
        return self.state

    def cancel(self) -> None:
        """Kill the running command (and what it started) and end the job."""
        if self.state != RUNNING:
            return
        child = self._child
        if child is not None:
            child.kill()
            if child.wait(_KILL_WAIT_S) is None:
                log.warning("pip (pid %d) did not end after being killed", child.pid)
            child.wait_output(_KILL_WAIT_S)
            child.close()
        self._drain()
        self._note("# cancelled")
        self._end(CANCELLED)

    def run_blocking(self, interval: float = 0.1) -> str:
        """Start (if needed) and poll until the end; Ctrl+C cancels. For headless use."""
        if self.state == "PENDING":
            self.start()
        try:
            while self.poll() == RUNNING:
                time.sleep(interval)
        except KeyboardInterrupt:
            self.cancel()
            raise
        return self.state

    # -- what the UI shows --------------------------------------------------------------------

    @property
    def progress(self) -> float:
        """Done share, 0 to 1: finished commands by weight, plus an estimate within the running
        one from pip's phases (collecting, installing, done)."""
        if self.state == FINISHED:
            return 1.0
        done = sum(self._weights[: max(self.step, 0)])
        return min(1.0, done + self._weights[max(self.step, 0)] * self._within)

    def summary(self) -> str:
        """One line on where the job is, or how it ended."""
        if self.state == FINISHED:
            return f"Installed into {self.commands_target() or 'the target'}"
        if self.state == CANCELLED:
            return "Cancelled; the folder may be incomplete: run Install Dependencies again"
        if self.state == FAILED:
            tail = " | ".join(list(self.lines)[-3:])
            return f"Failed ({self.error}): {tail}"
        return f"Step {self.step + 1} of {len(self.commands)}"

    def commands_target(self) -> str:
        """The folder the commands install into (pip's ``--target``); empty: none named."""
        for command in self.commands:
            if "--target" in command:
                return command[command.index("--target") + 1]
        return ""

    # -- inside -------------------------------------------------------------------------------

    def _start_step(self, step: int) -> None:
        self.step = step
        self._within = 0.0
        self._collects = 0
        argv = self.commands[step]
        self._note("$ " + subprocess.list2cmdline(argv))
        try:
            self._child = ChildProcess(
                argv, env=self.env, tail=0, on_line=self._queue.put, own_group=True
            )
        except OSError as error:
            self._child = None
            self.error = f"cannot start {argv[0]}: {error}"
            self._note(f"# failed: {self.error}")
            self._end(FAILED)

    def _drain(self) -> None:
        while True:
            try:
                line = self._queue.get_nowait()
            except queue.Empty:
                return
            self._note(line)
            self._advance(line)

    def _advance(self, line: str) -> None:
        # pip's phases, in the order it prints them.
        text = line.lstrip()
        if text.startswith("Collecting"):
            self._collects += 1
            self._within = max(self._within, 0.7 * min(1.0, self._collects / _EXPECTED_COLLECTS))
        elif text.startswith("Installing collected packages"):
            self._within = max(self._within, 0.8)
        elif text.startswith("Successfully installed"):
            self._within = max(self._within, 0.95)

    def _note(self, line: str) -> None:
        self.lines.append(line)
        if self._log is not None:
            self._log.write(line + "\n")
            self._log.flush()

    def _end(self, state: str) -> None:
        self.state = state
        if self._log is not None:
            self._log.close()
            self._log = None


# -----------------------------------------------------------------------------------------------
# One install at a time: _ACTIVE is the job started last.

_ACTIVE: InstallJob | None = None


def start_install(job: InstallJob) -> None:
    """Start ``job`` as the one install that runs.

    Raises:
        RuntimeError: another install is running.
        OSError: the job's log cannot be written (the job did not start).
    """
    global _ACTIVE
    if is_installing():
        raise RuntimeError("an install is running already")
    job.start()
    _ACTIVE = job


def is_installing() -> bool:
    """Whether an install is running (the check and a second install wait for it)."""
    return _ACTIVE is not None and _ACTIVE.state == RUNNING


def cancel_install() -> None:
    """Kill a running install (for unregistering: pip must not outlive the add-on)."""
    global _ACTIVE
    if _ACTIVE is not None:
        _ACTIVE.cancel()
        _ACTIVE = None
