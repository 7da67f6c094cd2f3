"""Command line of the engine: ``python -m clipmesh <command>``.

Commands:
    generate        optimize meshes and maps toward a prompt, write OBJ + MTL + PNG maps
    limit-surface   write the Loop limit surface of an OBJ mesh (what the optimizer renders)
"""

from __future__ import annotations

import argparse
import logging
import sys

from .cli import generate, limit_surface

log = logging.getLogger("clipmesh")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m clipmesh",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="only print errors")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in (limit_surface, generate):
        command.add_parser(sub)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.ERROR if args.quiet else logging.INFO, format="%(message)s", stream=sys.stderr
    )
    try:
        return args.run(args)
    except (OSError, ValueError) as error:
        log.error("error: %s", error)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
