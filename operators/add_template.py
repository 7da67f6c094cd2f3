"""Add the reference's template: an icosphere of 642 vertices with a UV map, at the 3D cursor."""

from __future__ import annotations

import bpy
import numpy as np

TEMPLATE_NAME = "CLIP-Mesh Template"


def _template_mesh(name: str) -> bpy.types.Mesh:
    # Imported here, not at module level: clipmesh.geometry pulls in scipy (Loop subdivision),
    # which a bare Blender Python may lack; registering the extension must not depend on it.
    # It never imports torch (LimitSurface is loaded lazily and not used here).
    from ..clipmesh.geometry import icosphere

    sphere = icosphere()
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(sphere.vertices.tolist(), [], sphere.faces.tolist())
    # from_pydata lays the loops out face after face, corner after corner, so loop 3f + k is
    # corner k of triangle f: the UV of each loop is uvs[uv_faces] flattened in that order.
    uv_layer = mesh.uv_layers.new(name="UVMap")
    loop_uv = sphere.uvs[sphere.uv_faces.reshape(-1)].astype(np.float32)
    uv_layer.data.foreach_set("uv", loop_uv.reshape(-1))
    mesh.shade_smooth()
    mesh.validate()
    mesh.update()
    return mesh


class CLIPMESH_OT_add_template(bpy.types.Operator):
    """Add the CLIP-Mesh starting shape: an icosphere of 642 vertices with a UV map"""

    bl_idname = "clipmesh.add_template"
    bl_label = "Add Template Sphere"
    # Blender reads bl_options as a plain class attribute and wants a set; a ClassVar annotation
    # would land in __annotations__, which Blender scans for properties.
    bl_options = {"REGISTER", "UNDO"}  # noqa: RUF012

    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return context.mode == "OBJECT" and context.scene is not None

    def execute(self, context: bpy.types.Context) -> set[str]:
        mesh = _template_mesh(TEMPLATE_NAME)
        obj = bpy.data.objects.new(TEMPLATE_NAME, mesh)
        obj.location = context.scene.cursor.location
        # The active collection (what the Add menu uses), else the scene's own.
        collection = context.collection or context.scene.collection
        collection.objects.link(obj)
        for other in context.selected_objects:
            other.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"Added {obj.name!r} ({len(mesh.vertices)} vertices)")
        return {"FINISHED"}
