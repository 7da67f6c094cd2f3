"""Registering a package's bpy classes: in order, and in reverse order on the way out."""

from collections.abc import Iterable

import bpy


def register_classes(classes: Iterable[type]) -> None:
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister_classes(classes: Iterable[type]) -> None:
    for cls in reversed(tuple(classes)):
        bpy.utils.unregister_class(cls)
