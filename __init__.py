"""CLIP-Mesh for Blender: the extension's entry point.

Blender calls ``register()`` when the extension is enabled and ``unregister()`` when it is
disabled. Both only delegate: the Blender side lives in ``clipmesh_addon`` (properties, panel,
preferences, the worker session) and ``operators`` (the bpy operators). The metadata is in
``blender_manifest.toml``; there is no ``bl_info``.
"""

from . import clipmesh_addon, operators


def register():
    clipmesh_addon.register()
    operators.register()


def unregister():
    operators.unregister()
    clipmesh_addon.unregister()
