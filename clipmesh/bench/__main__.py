"""Command line of the benchmarks: ``python -m clipmesh.bench subdivision --json``."""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m clipmesh.bench", description=__doc__)
    sub = parser.add_subparsers(dest="name", required=True)
    subdivision = sub.add_parser("subdivision", help="Loop limit-surface build and apply times")
    subdivision.add_argument("--json", action="store_true", help="print one JSON object")
    subdivision.add_argument("--repeats", type=int, default=30)
    subdivision.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    subdivision.add_argument(
        "--large-segments", type=int, default=250, help="size of the large case (250: ~50k verts)"
    )
    args = parser.parse_args(argv)

    from . import subdivision as bench

    result = bench.run(args.repeats, args.threads, args.large_segments)
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        for row in result["results"]:
            sys.stdout.write(
                f"{row['case']:>10} level {row['level']}: {row['vertices']:>6} -> "
                f"{row['points']:>7} points, build {row['build_s']:.3f} s, "
                f"apply {row['apply_ms']:.3f} ms, +backward {row['apply_backward_ms']:.3f} ms\n"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
