"""The run's progress in the status bar, so it shows whatever panel is open."""

from __future__ import annotations

import bpy

from .. import session
from .progress import progress_text


def _draw(self, _context) -> None:
    running = session.active_session()
    if running is not None:
        self.layout.progress(
            factor=running.status.fraction,
            type="BAR",
            text="CLIP-Mesh: " + progress_text(running.status),
        )


def register() -> None:
    bpy.types.STATUSBAR_HT_header.append(_draw)


def unregister() -> None:
    bpy.types.STATUSBAR_HT_header.remove(_draw)
