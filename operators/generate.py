"""Generate, Stop and Restore Original: the operators of a run.

Generate is modal: it starts the session and pumps the worker's messages from a window timer,
passing every other event through, so the user keeps working while the shape streams in. When
the run ends the operator finishes, which pushes one undo step for the whole run.
"""

from __future__ import annotations

import bpy

from ..clipmesh_addon import result_objects
from ..clipmesh_addon.session import Session, SessionError, active_session

# Seconds between pumps: often enough for a smooth preview, rare enough to cost nothing.
PUMP_INTERVAL_S = 0.1


def _redraw(context: bpy.types.Context) -> None:
    for window in context.window_manager.windows:
        for area in window.screen.areas:
            if area.type in {"VIEW_3D", "STATUSBAR", "PROPERTIES"}:
                area.tag_redraw()


class CLIPMESH_OT_generate(bpy.types.Operator):
    """Generate the selected objects' shape and maps from the prompt (runs in the background)"""

    bl_idname = "clipmesh.generate"
    bl_label = "Generate"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012

    _timer = None

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if active_session() is not None:
            cls.poll_message_set("A generation is already running")
            return False
        if context.mode != "OBJECT" or not context.selected_objects:
            cls.poll_message_set("Select the objects to generate (Object Mode)")
            return False
        return True

    def invoke(self, context: bpy.types.Context, _event) -> set[str]:
        try:
            self.session = Session.start(context)
        except SessionError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        self._timer = context.window_manager.event_timer_add(PUMP_INTERVAL_S, window=context.window)
        context.window_manager.modal_handler_add(self)
        self.report({"INFO"}, "Generation started")
        return {"RUNNING_MODAL"}

    def execute(self, context: bpy.types.Context) -> set[str]:
        # Without a window (scripts, background mode) there is no event loop: run to the end.
        try:
            session = Session.start(context)
        except SessionError as error:
            self.report({"ERROR"}, str(error))
            return {"CANCELLED"}
        return self._finish(context, session.run_blocking())

    def modal(self, context: bpy.types.Context, event) -> set[str]:
        if event.type != "TIMER" or event.timer is not self._timer:
            return {"PASS_THROUGH"}
        running = self.session.pump()
        _redraw(context)
        if running:
            return {"PASS_THROUGH"}
        context.window_manager.event_timer_remove(self._timer)
        return self._finish(context, self.session.status)

    def _finish(self, context, status) -> set[str]:
        _redraw(context)
        if status.state == "failed":
            self.report({"ERROR"}, status.message)
            # The partial result stays in the scene; FINISHED keeps it on the undo stack.
        else:
            self.report({"INFO"}, status.message)
        return {"FINISHED"}


class CLIPMESH_OT_stop(bpy.types.Operator):
    """Stop the generation after the current iteration; the result so far stays"""

    bl_idname = "clipmesh.stop"
    bl_label = "Stop"

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return active_session() is not None

    def execute(self, context: bpy.types.Context) -> set[str]:
        active_session().stop()
        self.report({"INFO"}, "Stopping after the current iteration")
        return {"FINISHED"}


class CLIPMESH_OT_restore_original(bpy.types.Operator):
    """Give the selected objects back the mesh they had before generation"""

    bl_idname = "clipmesh.restore_original"
    bl_label = "Restore Original"
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if active_session() is not None:
            cls.poll_message_set("Stop the generation first")
            return False
        return any(o.clipmesh.original_mesh is not None for o in context.selected_objects)

    def execute(self, context: bpy.types.Context) -> set[str]:
        restored = [o.name for o in context.selected_objects if result_objects.restore_original(o)]
        self.report({"INFO"}, f"Restored {', '.join(restored) or 'nothing'}")
        return {"FINISHED"}


classes = (CLIPMESH_OT_generate, CLIPMESH_OT_stop, CLIPMESH_OT_restore_original)
