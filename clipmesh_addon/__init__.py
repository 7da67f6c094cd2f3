"""The Blender side of CLIP-Mesh (imports bpy, never torch).

Scene properties, the N-panel, the add-on preferences, conversion between the scene and numpy
arrays, and the worker session: the child process that runs the engine (``clipmesh``) and the
``bpy.app.timers`` callback that applies its updates to the scene.
"""

from . import lifecycle, preferences, properties, ui
from .registration import register_classes, unregister_classes

# The bpy classes this package owns, registered in this order and unregistered in reverse.
classes = (*properties.classes, *preferences.classes, *ui.classes)


def register():
    register_classes(classes)
    properties.attach()
    ui.register()
    lifecycle.register()


def unregister():
    lifecycle.unregister()  # first: the worker must not outlive the add-on
    ui.unregister()
    properties.detach()
    unregister_classes(classes)
