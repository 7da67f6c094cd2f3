"""Check the worker: does its Python import the engine's dependencies, and which devices it has."""

from __future__ import annotations

import logging
import subprocess
from dataclasses import dataclass
from typing import Any

import bpy

from ..clipmesh_addon.dependencies import parse_probe, probe_argv, summarize_probe
from ..clipmesh_addon.preferences import get_preferences
from ..clipmesh_addon.worker_env import WorkerSettings, extension_root, worker_env, worker_settings
from .install_dependencies import is_installing

log = logging.getLogger(__name__)

# Importing torch from a cold disk, and CUDA's first initialisation, take tens of seconds.
PROBE_TIMEOUT_S = 120.0
_TAIL_LINES = 5


@dataclass(frozen=True)
class CheckResult:
    """The outcome of one probe: ``ok``, one line for the user, and the probe's report (None
    when the interpreter did not produce one)."""

    ok: bool
    message: str
    report: dict[str, Any] | None


def check_worker(settings: WorkerSettings, timeout: float = PROBE_TIMEOUT_S) -> CheckResult:
    """Run the probe in the worker's Python with the worker's environment (no bpy)."""
    fix = "set the worker Python in the add-on preferences (empty: Blender's own)"
    try:
        result = subprocess.run(
            probe_argv(settings),
            env=worker_env(settings),
            # Not Blender's working directory, which may hold anything.
            cwd=extension_root(),
            capture_output=True,
            text=True,
            encoding="utf-8",
            errors="replace",
            timeout=timeout,
            check=False,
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
    ok, message = summarize_probe(report)
    return CheckResult(ok, message, report)


class CLIPMESH_OT_check_worker(bpy.types.Operator):
    """Check that the worker's Python has torch, open_clip and the rest, and list its devices"""

    bl_idname = "clipmesh.check_worker"
    bl_label = "Check Worker"
    # Blender reads bl_options as a plain class attribute and wants a set; a ClassVar annotation
    # would land in __annotations__, which Blender scans for properties.
    bl_options = {"REGISTER"}  # noqa: RUF012

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if is_installing():
            cls.poll_message_set("Wait for the install of the dependencies to finish")
            return False
        return True

    def execute(self, context: bpy.types.Context) -> set[str]:
        settings = worker_settings(context)
        window = getattr(context, "window", None)
        if window is not None:
            # It blocks for as long as torch takes to import; say so.
            window.cursor_set("WAIT")
        try:
            result = check_worker(settings)
        finally:
            if window is not None:
                window.cursor_set("DEFAULT")
        log.info("worker check (%s): %s", settings.python, result.message)
        prefs = get_preferences(context)
        if prefs is not None:
            prefs.check_state = "OK" if result.ok else "ERROR"
            prefs.check_summary = result.message
        if result.ok:
            self.report({"INFO"}, result.message)
            return {"FINISHED"}
        self.report({"ERROR"}, result.message)
        return {"CANCELLED"}
