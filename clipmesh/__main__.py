"""Command line of the engine: ``python -m clipmesh <command>``.

Commands:
    generate        optimize meshes and maps toward a prompt, write OBJ + MTL + PNG maps
    limit-surface   write the Loop limit surface of an OBJ mesh (what the optimizer renders)
"""

from __future__ import annotations

from .cli import generate, limit_surface
from .cli import main as _main


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the command; the exit code."""
    return _main("python -m clipmesh", __doc__, (limit_surface, generate), argv)


if __name__ == "__main__":
    raise SystemExit(main())
