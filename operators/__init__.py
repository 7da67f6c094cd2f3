"""The bpy operators of CLIP-Mesh (imports bpy, never torch).

Generate, stop, restore the original mesh, install the engine's dependencies, and the like. The
operators drive the worker session in ``clipmesh_addon``; the heavy work runs in the worker
process.
"""

import bpy

# The bpy classes this package owns, registered in this order and unregistered in reverse.
classes = ()


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
