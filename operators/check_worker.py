"""The Check Worker operator: does the worker's Python have what the engine needs, and which
devices does it see.

The check itself is ``clipmesh_addon.worker_check`` (no bpy). It can take up to
``PROBE_TIMEOUT_S`` (importing torch from a cold disk), so in the UI the operator runs it in a
thread and a timer looks for the outcome, leaving Blender usable meanwhile; headless (no window,
no timers) it blocks. Either way the outcome goes into the add-on preferences and a report.
"""

from __future__ import annotations

import logging

import bpy

from ..clipmesh_addon import worker_check
from ..clipmesh_addon.install_job import is_installing
from ..clipmesh_addon.preferences import get_preferences, redraw_preferences
from ..clipmesh_addon.worker_env import WorkerSettings, worker_settings

log = logging.getLogger(__name__)

_TIMER_S = 0.25


class CLIPMESH_OT_check_worker(bpy.types.Operator):
    """Check that the worker's Python has torch, open_clip and the rest, and list its devices"""

    bl_idname = "clipmesh.check_worker"
    bl_label = "Check Worker"
    # Blender reads bl_options as a plain class attribute and wants a set; a ClassVar annotation
    # would land in __annotations__, which Blender scans for properties.
    bl_options = {"REGISTER"}  # noqa: RUF012

    _timer = None
    _job = None  # the running worker_check.CheckJob (no annotation: Blender reads those as props)

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if is_installing():
            cls.poll_message_set("Wait for the install of the dependencies to finish")
            return False
        if worker_check.running_check() is not None:
            cls.poll_message_set("A check of the worker is running already")
            return False
        return True

    def _conclude(
        self, context: bpy.types.Context, settings: WorkerSettings, result: worker_check.CheckResult
    ) -> set[str]:
        """Keep the outcome in the preferences and report it."""
        log.info("worker check (%s): %s", settings.python, result.message)
        prefs = get_preferences(context)
        if prefs is not None:
            prefs.check_state = "OK" if result.ok else "ERROR"
            prefs.check_summary = result.message
        if result.ok:
            # The worker runs, but on the CPU although there is an NVIDIA GPU: say so louder.
            self.report({"WARNING"} if result.cuda_problem else {"INFO"}, result.message)
            return {"FINISHED"}
        self.report({"ERROR"}, result.message)
        return {"CANCELLED"}

    # -- headless: blocks until the probe is done -----------------------------------------------

    def execute(self, context: bpy.types.Context) -> set[str]:
        settings = worker_settings(get_preferences(context))
        return self._conclude(context, settings, worker_check.check_worker(settings))

    # -- in the UI: the probe runs in a thread, a timer looks for its outcome --------------------

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        settings = worker_settings(get_preferences(context))
        self._job = worker_check.start_check(settings)
        wm = context.window_manager
        # The progress cursor counts towards the probe's time-out: the check is alive.
        wm.progress_begin(0, 100)
        self._timer = wm.event_timer_add(_TIMER_S, window=context.window)
        wm.modal_handler_add(self)
        redraw_preferences(context)
        return {"RUNNING_MODAL"}

    def modal(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        job = self._job
        if not job.done:
            context.window_manager.progress_update(min(99, round(100 * job.elapsed / job.timeout)))
            # The preferences show the seconds the check has taken.
            redraw_preferences(context)
            return {"PASS_THROUGH"}
        self._end_feedback(context)
        result = self._conclude(context, job.settings, job.result)
        redraw_preferences(context)
        return result

    def cancel(self, context: bpy.types.Context) -> None:
        # Blender ends the modal (a file loaded, the window closed): the thread finishes alone.
        self._end_feedback(context)

    def _end_feedback(self, context: bpy.types.Context) -> None:
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
