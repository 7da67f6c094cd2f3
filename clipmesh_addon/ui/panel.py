"""The CLIP-Mesh sidebar panel and its sub-panels: run (the prompt, reference images and
negatives), settings, model, objects (each with its own prompt, images and negatives)."""

from __future__ import annotations

import bpy

from .. import session
from .progress import progress_text


class _Sidebar:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "CLIP-Mesh"


def _draw_message(layout, text: str, icon: str) -> None:
    lines = text.splitlines()
    for i, line in enumerate(lines):
        layout.label(text=line, icon=icon if i == 0 else "BLANK1")


def _target_operator(layout, idname: str, owner: str, kind: str, icon: str, text: str = ""):
    """A button of ``operators/targets.py`` that edits ``owner``'s (an object's name, or empty
    for the scene's) list ``kind``; the operator, for further properties."""
    op = layout.operator(idname, text=text, icon=icon)
    op.owner, op.kind = owner, kind
    return op


def draw_guidance(layout, props, owner: str) -> None:
    """The negative prompts and the reference images of the scene's settings (``owner``
    empty) or of the object named ``owner`` (``properties._Guidance``): one line a negative
    prompt (its text, weight, and add or remove), one a reference image (the image with its
    open button, weight, the pull-or-push toggle, remove), and a button that adds an image."""
    column = layout.column(align=True)
    row = column.row(align=True)
    row.prop(props, "negative_prompt", text="", icon="CANCEL")
    row.prop(props, "negative_weight", text="")
    _target_operator(row, "clipmesh.target_add", owner, "NEGATIVE_PROMPT", "ADD")
    for index, item in enumerate(props.negative_prompts):
        row = column.row(align=True)
        row.prop(item, "text", text="", icon="CANCEL")
        row.prop(item, "weight", text="")
        op = _target_operator(row, "clipmesh.target_remove", owner, "NEGATIVE_PROMPT", "X")
        op.index = index
    column = layout.column(align=True)
    for index, item in enumerate(props.image_targets):
        split = column.split(factor=0.6, align=True)
        split.template_ID(item, "image", open="image.open")
        row = split.row(align=True)
        row.prop(item, "weight", text="")
        # Plus: pulled toward; minus: pushed away from.
        row.prop(item, "negative", text="", icon="REMOVE" if item.negative else "ADD")
        op = _target_operator(row, "clipmesh.target_remove", owner, "IMAGE", "X")
        op.index = index
    _target_operator(
        column, "clipmesh.target_add", owner, "IMAGE", "IMAGE_DATA", text="Add Reference Image"
    )


class CLIPMESH_PT_main(_Sidebar, bpy.types.Panel):
    bl_label = "CLIP-Mesh"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        settings = context.scene.clipmesh
        running = session.active_session()
        guidance = layout.column()
        guidance.enabled = running is None
        guidance.prop(settings, "prompt", text="")
        draw_guidance(guidance, settings, "")
        row = layout.row(align=True)
        row.scale_y = 1.4
        if running is None:
            row.operator("clipmesh.generate", icon="PLAY")
        else:
            row.operator("clipmesh.stop", icon="PAUSE")
            layout.progress(
                factor=running.status.fraction, type="BAR", text=progress_text(running.status)
            )
        last = session.last_session()
        if running is None and last is not None and last.status.message:
            icon = "ERROR" if last.status.state == "failed" else "INFO"
            _draw_message(layout.box(), last.status.message, icon)
        layout.operator("clipmesh.add_template", icon="MESH_ICOSPHERE")


class CLIPMESH_PT_settings(_Sidebar, bpy.types.Panel):
    bl_label = "Settings"
    bl_parent_id = "CLIPMESH_PT_main"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        layout.use_property_split = True
        settings = context.scene.clipmesh
        layout.enabled = session.active_session() is None
        layout.prop(settings, "preset")
        column = layout.column(align=True)
        for name in ("iterations", "batch", "render_res", "texture_res"):
            column.prop(settings, name)
        column = layout.column(align=True)
        column.prop(settings, "camera_distance", index=0, text="Camera Distance Min")
        column.prop(settings, "camera_distance", index=1, text="Max")
        column = layout.column(align=True)
        column.prop(settings, "camera_fov", index=0, text="Field of View Min")
        column.prop(settings, "camera_fov", index=1, text="Max")
        layout.prop(settings, "seed")
        layout.prop(settings, "device")
        layout.prop(settings, "update_every")
        layout.prop(settings, "alpha")


class CLIPMESH_PT_model(_Sidebar, bpy.types.Panel):
    bl_label = "Guidance"
    bl_parent_id = "CLIPMESH_PT_main"
    bl_options = {"DEFAULT_CLOSED"}  # noqa: RUF012

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        layout.use_property_split = True
        settings = context.scene.clipmesh
        layout.enabled = session.active_session() is None
        layout.prop(settings, "guidance")
        methods = settings.guidance.split("+")
        clip = layout.column()
        clip.enabled = "clip" in methods
        clip.prop(settings, "clip_model")
        clip.prop(settings, "clip_tag")
        clip.prop(settings, "use_prior")
        column = clip.column()
        column.enabled = settings.use_prior
        column.prop(settings, "prior_checkpoint")
        column.prop(settings, "prior_weight")
        diffusion = layout.column()
        diffusion.enabled = "sds" in methods
        diffusion.prop(settings, "diffusion_model")
        diffusion.prop(settings, "guidance_scale")


class CLIPMESH_PT_objects(_Sidebar, bpy.types.Panel):
    bl_label = "Objects"
    bl_parent_id = "CLIPMESH_PT_main"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        layout.enabled = session.active_session() is None
        meshes = [o for o in context.selected_objects if o.type == "MESH"]
        if not meshes:
            layout.label(text="Select the objects taking part", icon="INFO")
        for obj in meshes:
            props = obj.clipmesh
            box = layout.box()
            header = box.row()
            header.label(text=obj.name, icon="OBJECT_DATA")
            header.prop(props, "role", text="")
            if props.role == "OPTIMIZE":
                row = box.row(align=True)
                row.prop(props, "train_shape", toggle=True)
                row.prop(props, "train_texture", toggle=True)
                row.prop(props, "train_normal", toggle=True)
                box.prop(props, "level")
            box.prop(props, "prompt")
            draw_guidance(box, props, obj.name)
        layout.operator("clipmesh.restore_original", icon="LOOP_BACK")


classes = (CLIPMESH_PT_main, CLIPMESH_PT_settings, CLIPMESH_PT_model, CLIPMESH_PT_objects)
