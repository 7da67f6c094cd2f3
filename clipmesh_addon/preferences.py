"""The add-on preferences: the worker's Python, the model cache, offline mode; Check and Install.

Registered under the extension's root package (``bl_ext.<repo>.clipmesh`` in Blender), as
Blender looks them up. Besides the settings they keep the outcome of the last check and install
(summary and last log lines) for :meth:`CLIPMESH_AddonPreferences.draw`, which also shows a
check or an install that is running (``worker_check``, ``install_job``).
"""

from __future__ import annotations

import textwrap

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty

from .install_job import is_installing
from .worker_check import running_check
from .worker_env import ADDON_PACKAGE, DEFAULT_HANG_TIMEOUT_S, worker_settings

CHECK_STATES = [
    ("NONE", "Not Checked", "The worker has not been checked yet"),
    ("OK", "Ready", "The worker's Python has everything the engine needs"),
    ("ERROR", "Not Ready", "The worker's Python lacks something (see the summary)"),
]
INSTALL_STATES = [
    ("NONE", "Not Run", "Nothing was installed from here yet"),
    ("RUNNING", "Running", "pip is running"),
    ("OK", "Installed", "The last install finished"),
    ("ERROR", "Failed", "The last install failed (see its log)"),
    ("CANCELLED", "Cancelled", "The last install was cancelled; its folder may be incomplete"),
]
# Characters per drawn line of a summary (labels do not wrap by themselves).
_WRAP = 90


def _label_lines(layout: bpy.types.UILayout, text: str, icon: str = "NONE") -> None:
    first = True
    for paragraph in text.splitlines() or [""]:
        for line in textwrap.wrap(paragraph, _WRAP) or [""]:
            layout.label(text=line, icon=icon if first else "BLANK1")
            first = False


class CLIPMESH_AddonPreferences(bpy.types.AddonPreferences):
    """Where the worker runs, and the state of its dependencies."""

    bl_idname = ADDON_PACKAGE

    worker_python: StringProperty(
        name="Worker Python",
        description=(
            "The Python interpreter that runs the engine (needs torch); empty: Blender's own, "
            "with the dependencies that Install Dependencies puts in the extension's folder"
        ),
        subtype="FILE_PATH",
        default="",
    )
    cache_dir: StringProperty(
        name="Model Cache",
        description="Where CLIP weights are downloaded to; empty: the standard Hugging Face cache",
        subtype="DIR_PATH",
        default="",
    )
    hang_timeout: IntProperty(
        name="Worker Timeout",
        description=(
            "Seconds without a sign of life or of progress after which a running worker counts "
            "as hung and is ended (the result so far stays)"
        ),
        default=int(DEFAULT_HANG_TIMEOUT_S),
        min=5,
        soft_max=600,
    )
    offline: BoolProperty(
        name="Offline",
        description="Never download: use only weights already in the cache",
        default=False,
    )

    # The outcome of the last Check and Install, written by those operators.
    check_state: EnumProperty(name="Check", items=CHECK_STATES, default="NONE")
    check_summary: StringProperty(name="Check Summary", default="")
    install_state: EnumProperty(name="Install", items=INSTALL_STATES, default="NONE")
    install_summary: StringProperty(name="Install Summary", default="")
    # The last lines of the install's output, newline-separated; the whole log is a file.
    install_log: StringProperty(name="Install Log", default="")
    install_log_path: StringProperty(name="Install Log File", default="", subtype="FILE_PATH")

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        col = layout.column()
        col.prop(self, "worker_python")
        col.prop(self, "cache_dir")
        col.prop(self, "offline")
        col.prop(self, "hang_timeout")
        settings = worker_settings(self)
        layout.label(text=f"Dependencies go to: {settings.site_packages}", icon="FILE_FOLDER")

        row = layout.row()
        row.operator("clipmesh.check_worker", icon="CHECKMARK")
        row.operator("clipmesh.install_dependencies", icon="IMPORT")

        check = running_check()
        if check is not None:
            box = layout.box()
            _label_lines(
                box, f"Checking {check.settings.python} ({check.elapsed:.0f} s)...", "SORTTIME"
            )
        elif self.check_state != "NONE":
            box = layout.box()
            icon = "CHECKMARK" if self.check_state == "OK" else "ERROR"
            _label_lines(box, self.check_summary, icon)

        state = self.install_state
        if state == "RUNNING" and not is_installing():
            # Saved preferences can carry RUNNING over from a Blender that quit mid-install.
            state = "CANCELLED"
        if state != "NONE":
            box = layout.box()
            icon = {"RUNNING": "SORTTIME", "OK": "CHECKMARK"}.get(state, "ERROR")
            _label_lines(box, self.install_summary or state.title(), icon)
            log = box.column(align=True)
            log.scale_y = 0.7
            for line in self.install_log.splitlines():
                log.label(text=line[:200])
            if self.install_log_path:
                box.label(text=f"Full log: {self.install_log_path}", icon="TEXT")


def get_preferences(context: bpy.types.Context | None = None) -> CLIPMESH_AddonPreferences | None:
    """The add-on preferences, or None when the extension is not enabled (e.g. loaded
    headless without registering, or registered without an add-on entry)."""
    context = bpy.context if context is None else context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return None if addon is None else addon.preferences


def redraw_preferences(context: bpy.types.Context) -> None:
    """Redraw the open Preferences editors (what the check and install operators store there
    changes while no event would redraw them)."""
    for window in context.window_manager.windows:
        for area in window.screen.areas:
            if area.type == "PREFERENCES":
                area.tag_redraw()


classes = (CLIPMESH_AddonPreferences,)
