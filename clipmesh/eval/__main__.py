"""``python -m clipmesh.eval <run|score>``: the paper's CLIP R-precision evaluation.

Commands:
    run     generate shapes for a caption file, N per caption, resumable, ``--shard K/N``
    score   render the finished shapes from held-out views and print CLIP R-precision
"""

from __future__ import annotations

import argparse
import logging
import sys

from . import run, score

log = logging.getLogger("clipmesh")


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the command; the exit code."""
    parser = argparse.ArgumentParser(
        prog="python -m clipmesh.eval",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="only print errors")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in (run, score):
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
