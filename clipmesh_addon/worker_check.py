"""Check the worker: does its Python import the engine's dependencies, and which devices it has.

No bpy. :func:`check_worker` runs the probe (``dependencies.PROBE_SCRIPT``) in the worker's
Python and blocks for as long as that takes (importing torch from a cold disk takes tens of
seconds); :func:`start_check` runs it in a thread instead, for the UI, one check at a time.
Where torch sees no CUDA device, ``nvidia-smi`` is asked here, in Blender's process (the worker
runs on the same machine, so with the same driver), and the summary says whether the driver is
too old for this torch's CUDA build, or the build is the CPU one.
"""

from __future__ import annotations

import logging
import subprocess
import threading
import time
from dataclasses import dataclass
from typing import Any

from .dependencies import (
    cuda_problem,
    parse_probe,
    probe_argv,
    read_nvidia_smi,
    run_captured,
    summarize_probe,
)
from .worker_env import WorkerSettings, extension_root, worker_env

__all__ = [
    "PROBE_TIMEOUT_S",
    "CheckJob",
    "CheckResult",
    "check_worker",
    "running_check",
    "start_check",
]

log = logging.getLogger(__name__)

# Importing torch from a cold disk, and CUDA's first initialisation, take tens of seconds.
PROBE_TIMEOUT_S = 120.0
_TAIL_LINES = 5


@dataclass(frozen=True)
class CheckResult:
    """The outcome of one probe: ``ok``, what to tell the user, the probe's report (None when
    the interpreter did not produce one), and why torch does not use the NVIDIA GPU there is
    (``cuda_problem``; empty: nothing to say; the worker runs on the CPU then)."""

    ok: bool
    message: str
    report: dict[str, Any] | None
    cuda_problem: str = ""


def check_worker(settings: WorkerSettings, timeout: float = PROBE_TIMEOUT_S) -> CheckResult:
    """Run the probe in the worker's Python with the worker's environment; where its torch has
    no CUDA device, ask ``nvidia-smi`` (on ``PATH``) about the GPU and driver. Blocks."""
    fix = "set the worker Python in the add-on preferences (empty: Blender's own)"
    try:
        result = run_captured(
            probe_argv(settings),
            timeout,
            env=worker_env(settings),
            # Not Blender's working directory, which may hold anything.
            cwd=extension_root(),
        )
    except FileNotFoundError:
        return CheckResult(False, f"Worker Python not found: {settings.python}; {fix}", None)
    except PermissionError:
        return CheckResult(False, f"Worker Python not executable: {settings.python}; {fix}", None)
    except OSError as error:
        return CheckResult(False, f"Cannot start {settings.python}: {error}; {fix}", None)
    except subprocess.TimeoutExpired:
        return CheckResult(
            False, f"The worker's Python did not answer within {timeout:.0f} s", None
        )
    try:
        report = parse_probe(result.stdout)
    except ValueError as error:
        tail = " | ".join((result.stderr or result.stdout).strip().splitlines()[-_TAIL_LINES:])
        return CheckResult(
            False, f"{settings.python} (exit {result.returncode}): {error}: {tail}; {fix}", None
        )
    nvidia = None
    if (
        not report.get("cuda")
        and report.get("platform") != "darwin"
        and "torch" in report.get("versions", {})
    ):
        nvidia = read_nvidia_smi()
    ok, message = summarize_probe(report, nvidia)
    return CheckResult(ok, message, report, cuda_problem(report, nvidia))


class CheckJob:
    """:func:`check_worker` of ``settings`` in a thread of its own (started here); its
    :attr:`result` is None until the check ends.

    The thread is a daemon: a check still running when Blender quits does not keep it open
    (the probe itself ends within ``timeout``).
    """

    def __init__(self, settings: WorkerSettings, timeout: float = PROBE_TIMEOUT_S) -> None:
        self.settings = settings
        self.timeout = timeout
        self.started = time.monotonic()
        self.result: CheckResult | None = None
        self._thread = threading.Thread(target=self._run, name="clipmesh-check", daemon=True)
        self._thread.start()

    @property
    def done(self) -> bool:
        """Whether the check has ended (:attr:`result` is set)."""
        return not self._thread.is_alive()

    @property
    def elapsed(self) -> float:
        """Seconds since the check started."""
        return time.monotonic() - self.started

    def wait(self, timeout: float | None = None) -> CheckResult | None:
        """Wait up to ``timeout`` seconds (None: until the end); the result, or None."""
        self._thread.join(timeout)
        return self.result

    def _run(self) -> None:
        try:
            self.result = check_worker(self.settings, self.timeout)
        except Exception as error:
            # A bug here must still end the check, or the UI would wait for it for good.
            log.exception("the worker check failed")
            self.result = CheckResult(False, f"The check failed: {error}", None)


# One check at a time: _ACTIVE is the one started last.
_ACTIVE: CheckJob | None = None


def start_check(settings: WorkerSettings, timeout: float = PROBE_TIMEOUT_S) -> CheckJob:
    """Start a check of ``settings`` in a thread, as the one check that runs.

    Raises:
        RuntimeError: another check is running.
    """
    global _ACTIVE
    if running_check() is not None:
        raise RuntimeError("a check of the worker is running already")
    _ACTIVE = CheckJob(settings, timeout)
    return _ACTIVE


def running_check() -> CheckJob | None:
    """The check that is running, or None."""
    return _ACTIVE if _ACTIVE is not None and not _ACTIVE.done else None
