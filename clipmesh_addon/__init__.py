"""The Blender side of CLIP-Mesh (imports bpy, never torch).

Scene properties, the N-panel, the add-on preferences, the scene described for the engine
(``scene_arrays``, ``scene_objects``), and the worker session: the child process that runs the
engine (``clipmesh``), whose updates the Generate operator's modal event timer applies to the
scene (``session``, ``result_objects``).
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
