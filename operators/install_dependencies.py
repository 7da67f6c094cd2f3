"""The Install Dependencies operator: pip installs the engine's dependencies for the worker's
Python, without blocking Blender.

The job itself (running pip, its log, cancelling, one install at a time) is
``clipmesh_addon.install_job``, which imports no bpy; this operator plans the install for the
worker's settings, starts the job, and follows it: from a timer in the UI (progress, Esc
cancels), in a blocking loop headless. It keeps the outcome in the add-on preferences.
"""

from __future__ import annotations

import logging

import bpy

from ..clipmesh_addon.dependencies import UnsupportedPlatform, install_env, install_plan
from ..clipmesh_addon.install_job import (
    CANCELLED,
    FAILED,
    FINISHED,
    LOG_NAME,
    RUNNING,
    InstallJob,
    is_installing,
    start_install,
)
from ..clipmesh_addon.preferences import get_preferences, redraw_preferences
from ..clipmesh_addon.worker_check import running_check
from ..clipmesh_addon.worker_env import user_dir, worker_settings

log = logging.getLogger(__name__)

_TIMER_S = 0.25


class CLIPMESH_OT_install_dependencies(bpy.types.Operator):
    """Install torch, open_clip and the engine's other dependencies for the worker's Python,
    into the extension's user folder (downloads about 1 to 3 GB; Esc cancels)"""

    bl_idname = "clipmesh.install_dependencies"
    bl_label = "Install Dependencies"
    # Blender reads bl_options as a plain class attribute and wants a set; a ClassVar annotation
    # would land in __annotations__, which Blender scans for properties.
    bl_options = {"REGISTER"}  # noqa: RUF012

    _timer = None

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if is_installing():
            cls.poll_message_set("An install is running already (Esc cancels it)")
            return False
        if running_check() is not None:
            # The probe imports from the folder pip would be rewriting.
            cls.poll_message_set("Wait for the check of the worker to finish")
            return False
        return True

    # -- shared by the modal (UI) and the blocking (headless) paths -----------------------------

    def _begin(self, context: bpy.types.Context) -> InstallJob | None:
        settings = worker_settings(get_preferences(context))
        base = user_dir()
        try:
            # Asks nvidia-smi which CUDA build of torch the driver runs (see install_plan).
            plan = install_plan(settings.python, settings.site_packages)
        except UnsupportedPlatform as error:
            self._store(context, "ERROR", str(error), [], "")
            self.report({"ERROR"}, str(error))
            return None
        commands = plan.commands
        weights = [1.0 if "install" in c else 0.02 for c in commands]
        job = InstallJob(
            commands, install_env(), base / LOG_NAME, weights=weights, notes=[plan.torch.message]
        )
        try:
            start_install(job)
        except OSError as error:
            message = f"Cannot write the install log in {base}: {error}"
            self._store(context, "ERROR", message, [], "")
            self.report({"ERROR"}, message)
            return None
        log.info("installing the dependencies into %s", settings.site_packages)
        self._job = job
        self._torch = plan.torch
        self._store(context, "RUNNING", job.summary(), job.lines, str(job.log_path))
        return job

    def _store(self, context, state: str, summary: str, lines, log_path: str | None) -> None:
        prefs = get_preferences(context)
        if prefs is None:
            return
        prefs.install_state = state
        prefs.install_summary = summary
        prefs.install_log = "\n".join(lines)
        if log_path is not None:
            prefs.install_log_path = log_path

    def _finish(self, context: bpy.types.Context) -> set[str]:
        job = self._job
        state = {FINISHED: "OK", FAILED: "ERROR", CANCELLED: "CANCELLED"}[job.state]
        summary = job.summary()
        # A GPU the driver keeps from torch: say which driver is needed where the user looks.
        gpu_unused = job.state == FINISHED and self._torch.gpu_unused
        if gpu_unused:
            summary += "\n" + self._torch.message
        self._store(context, state, summary, job.lines, None)
        if job.state == FINISHED:
            self.report(
                {"WARNING"} if gpu_unused else {"INFO"}, summary + "; press Check Worker to verify"
            )
            return {"FINISHED"}
        if job.state == CANCELLED:
            self.report({"WARNING"}, summary)
            return {"CANCELLED"}
        hint = ""
        if any("No module named pip" in line for line in job.lines):
            hint = " This Python has no pip: run it with -m ensurepip, or name another one."
        self.report(
            {"ERROR"},
            f"Installing the dependencies failed: {summary}.{hint} Full log: {job.log_path}",
        )
        return {"CANCELLED"}

    # -- headless: blocks until pip is done -----------------------------------------------------

    def execute(self, context: bpy.types.Context) -> set[str]:
        job = self._begin(context)
        if job is None:
            return {"CANCELLED"}
        try:
            job.run_blocking()
        except BaseException:
            # Ctrl+C in a headless run: run_blocking killed pip; free the slot for the next one.
            job.cancel()
            raise
        return self._finish(context)

    # -- in the UI: a timer polls the job --------------------------------------------------------

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        job = self._begin(context)
        if job is None:
            return {"CANCELLED"}
        wm = context.window_manager
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(_TIMER_S, window=context.window)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        job = self._job
        if event.type == "ESC" and event.value == "PRESS":
            job.cancel()
        elif event.type != "TIMER":
            return {"PASS_THROUGH"}
        state = job.poll()
        context.window_manager.progress_update(round(100 * job.progress))
        if state == RUNNING:
            self._store(context, "RUNNING", job.summary(), job.lines, None)
            redraw_preferences(context)
            return {"PASS_THROUGH"}
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        result = self._finish(context)
        redraw_preferences(context)
        return result
