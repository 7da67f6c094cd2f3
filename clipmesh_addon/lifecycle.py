"""Ending the worker with Blender: on unregister, on loading another file, and on quitting.

A worker must never outlive the Blender that started it. Unregistering and loading a file end
it through these hooks; quitting Blender runs ``atexit``; and if Blender dies without either,
the worker sees its stdin close and stops by itself.
"""

from __future__ import annotations

import atexit

import bpy

from . import session


@bpy.app.handlers.persistent
def _end_session_before_load(*_args) -> None:
    # The run's objects belong to the file being closed.
    session.shutdown()


def register() -> None:
    bpy.app.handlers.load_pre.append(_end_session_before_load)
    atexit.register(session.shutdown)


def unregister() -> None:
    session.shutdown()
    atexit.unregister(session.shutdown)
    if _end_session_before_load in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_end_session_before_load)
