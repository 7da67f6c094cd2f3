"""The worker: the child process that runs the engine for Blender (``python -m clipmesh.worker``).

Torch-free, numpy and the standard library only, for the Blender side: this package's
``__init__``, ``messages`` (building and reading the messages), ``process`` (the client end:
starting the worker and talking to it) and ``child`` (a child process with its log tail, also
used by the add-on's dependency installer). ``run`` (the process itself) imports the engine.
"""
