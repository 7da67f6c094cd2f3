"""The worker: the child process that runs the engine for Blender (``python -m clipmesh.worker``).

This package's ``__init__`` and ``messages`` import only numpy and the standard library, so the
Blender side can build and read the messages without torch; ``run`` (the process itself) imports
the engine.
"""
