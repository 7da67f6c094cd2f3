"""Where the suite's time goes: pytest's ``--durations=0`` lines, summed by module.

    .venv/bin/python -m pytest -n 2 --dist loadscope --no-loadscope-reorder --durations=0 >log
    .venv/bin/python tools/suite_durations.py log --top 20

Prints, as JSON, the seconds of every phase line (setup is where module fixtures are built:
the first test of a module that uses one carries its cost), their sum, the sum per module,
and the ``--top`` slowest phases. Under xdist the sum is the workers' time added up, so it
exceeds the wall time by up to the number of workers.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter
from pathlib import Path

#: One line of pytest's durations report: "12.34s call     tests/test_x.py::test_y[case]".
LINE = re.compile(
    r"^\s*(?P<seconds>\d+(?:\.\d+)?)s (?P<phase>setup|call|teardown) +(?P<node>\S.*?)\s*$"
)


def durations(text: str) -> list[tuple[float, str, str]]:
    """(seconds, phase, node id) of every durations line in a pytest log."""
    return [
        (float(m["seconds"]), m["phase"], m["node"])
        for m in map(LINE.match, text.splitlines())
        if m is not None
    ]


def summary(rows: list[tuple[float, str, str]], top: int) -> dict:
    """The total, the seconds per module (slowest first) and the ``top`` slowest phases."""
    modules: Counter[str] = Counter()
    for seconds, _, node in rows:
        modules[node.split("::", 1)[0]] += seconds
    slowest = sorted(rows, key=lambda row: -row[0])[:top]
    return {
        "total_s": round(sum(row[0] for row in rows), 1),
        "phases": len(rows),
        "modules": {name: round(s, 1) for name, s in modules.most_common()},
        "slowest": [{"s": s, "phase": phase, "node": node} for s, phase, node in slowest],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("log", type=Path, help="a pytest log run with --durations=0")
    parser.add_argument("--top", type=int, default=20, help="how many slowest phases to list")
    args = parser.parse_args(argv)
    rows = durations(args.log.read_text(errors="replace"))
    if not rows:
        print(
            f"error: no durations lines in {args.log} (run pytest with --durations=0)",
            file=sys.stderr,
        )
        return 2
    print(json.dumps(summary(rows, args.top), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
