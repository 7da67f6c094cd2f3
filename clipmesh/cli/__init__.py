"""The engine's commands (``python -m clipmesh <command>``, ``python -m clipmesh.eval
<command>``): each command module adds its subparser with ``add_parser(subparsers)`` and runs
through ``args.run(args) -> exit code``; :func:`main` is the shared front."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from types import ModuleType

log = logging.getLogger("clipmesh")


def main(prog: str, description: str, commands: Sequence[ModuleType], argv=None) -> int:
    """Parse ``argv`` for ``commands`` and run the chosen one; its exit code (2: bad input)."""
    parser = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="only print errors")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in commands:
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
