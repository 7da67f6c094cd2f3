"""The bpy operators of CLIP-Mesh (imports bpy, never torch).

Generate, stop, restore the original mesh, add and remove reference images and negatives,
install the engine's dependencies, and the like. The operators drive the worker session in
``clipmesh_addon``; the heavy work runs in the worker process.
"""

from ..clipmesh_addon.install_job import cancel_install
from ..clipmesh_addon.registration import register_classes, unregister_classes
from . import generate, targets
from .add_template import CLIPMESH_OT_add_template
from .check_worker import CLIPMESH_OT_check_worker
from .install_dependencies import CLIPMESH_OT_install_dependencies

# The bpy classes this package owns, registered in this order and unregistered in reverse.
classes = (
    CLIPMESH_OT_add_template,
    CLIPMESH_OT_check_worker,
    CLIPMESH_OT_install_dependencies,
    *generate.classes,
    *targets.classes,
)


def register():
    register_classes(classes)


def unregister():
    cancel_install()  # a pip left running would outlive the extension
    unregister_classes(classes)
