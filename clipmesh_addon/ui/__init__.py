"""The N-panel (3D View sidebar, tab "CLIP-Mesh") and the status-bar progress."""

from . import panel, status_bar

classes = panel.classes


def register() -> None:
    status_bar.register()


def unregister() -> None:
    status_bar.unregister()
