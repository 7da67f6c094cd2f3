"""The bpy operators of CLIP-Mesh (imports bpy, never torch).

Generate, stop, restore the original mesh, install the engine's dependencies, and the like. The
operators drive the worker session in ``clipmesh_addon``; the heavy work runs in the worker
process.
"""

from ..clipmesh_addon.registration import register_classes, unregister_classes
from .add_template import CLIPMESH_OT_add_template

# The bpy classes this package owns, registered in this order and unregistered in reverse.
classes = (CLIPMESH_OT_add_template,)


def register():
    register_classes(classes)


def unregister():
    unregister_classes(classes)
