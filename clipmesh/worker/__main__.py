"""``python -m clipmesh.worker``: the engine's child process for Blender (see ``run``)."""

from .run import main

if __name__ == "__main__":
    raise SystemExit(main())
