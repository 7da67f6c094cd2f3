"""Add and remove the rows of reference images and further negative prompts, of the scene or
of one object (``properties._Guidance``), from the panel's buttons.

The panel lists every selected object, not only the active one, so the operators name their
owner: ``owner`` is an object's name, or empty for the scene's settings.
"""

from __future__ import annotations

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty

from ..clipmesh_addon.session import active_session

# Which list of the owner's settings a row belongs to.
KIND_ITEMS = [
    ("IMAGE", "Reference Image", "An image to pull toward (or, marked negative, away from)"),
    ("NEGATIVE_PROMPT", "Negative Prompt", "A further text to push away from"),
]
_COLLECTIONS = {"IMAGE": "image_targets", "NEGATIVE_PROMPT": "negative_prompts"}


def _owner_settings(context: bpy.types.Context, owner: str):
    """The scene's settings (``owner`` empty) or the named object's; None when it is gone."""
    if not owner:
        return context.scene.clipmesh
    obj = bpy.data.objects.get(owner)
    return None if obj is None else obj.clipmesh


def _where(owner: str) -> str:
    return f"object {owner!r}" if owner else "the scene"


class _TargetOperator:
    """What both operators share: the owner, the list, and the poll."""

    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012

    owner: StringProperty(
        name="Owner",
        description="The object whose list it is (empty: the scene's)",
        options={"SKIP_SAVE"},
    )
    kind: EnumProperty(name="List", items=KIND_ITEMS, default="IMAGE", options={"SKIP_SAVE"})

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        if context.scene is None:
            return False
        if active_session() is not None:
            # The run already took the lists; an edit now would show what it does not use.
            cls.poll_message_set("A generation is running; edit the lists once it ends")
            return False
        return True

    def _rows(self, context: bpy.types.Context):
        """The list to edit, or None (with an error reported) when its object is gone."""
        settings = _owner_settings(context, self.owner)
        if settings is None:
            self.report({"ERROR"}, f"No object named {self.owner!r}")
            return None
        return getattr(settings, _COLLECTIONS[self.kind])


class CLIPMESH_OT_target_add(_TargetOperator, bpy.types.Operator):
    """Add a row: a reference image to pick, or a further negative prompt"""

    bl_idname = "clipmesh.target_add"
    bl_label = "Add"

    def execute(self, context: bpy.types.Context) -> set[str]:
        rows = self._rows(context)
        if rows is None:
            return {"CANCELLED"}
        rows.add()
        return {"FINISHED"}


class CLIPMESH_OT_target_remove(_TargetOperator, bpy.types.Operator):
    """Remove this row"""

    bl_idname = "clipmesh.target_remove"
    bl_label = "Remove"

    index: IntProperty(name="Row", min=0, options={"SKIP_SAVE"})

    def execute(self, context: bpy.types.Context) -> set[str]:
        rows = self._rows(context)
        if rows is None:
            return {"CANCELLED"}
        if self.index >= len(rows):
            self.report(
                {"ERROR"}, f"No row {self.index} to remove: {_where(self.owner)} has {len(rows)}"
            )
            return {"CANCELLED"}
        rows.remove(self.index)
        return {"FINISHED"}


classes = (CLIPMESH_OT_target_add, CLIPMESH_OT_target_remove)
