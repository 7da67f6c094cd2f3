"""The Blender side of CLIP-Mesh (imports bpy, never torch).

Scene properties, the N-panel, the add-on preferences, conversion between the scene and numpy
arrays, and the worker session: the child process that runs the engine (``clipmesh``) and the
``bpy.app.timers`` callback that applies its updates to the scene.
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
