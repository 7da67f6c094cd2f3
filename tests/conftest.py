"""The suite's process settings and scheduling, for both the engine and the Blender tests.

``make test`` runs the suite on two pytest-xdist workers, one per core of the 2-core machines
it is sized for. Each worker, and every Python a test starts (workers, CLIs, headless
scripts), runs torch on one thread: with both workers busy a second thread has no core of its
own, at the end-to-end run's sizes it gains nothing even alone (178 ms an iteration on one
thread, 182 ms on two), and beside another busy process spinning worker threads made small
tests some 30-50x slower. A test whose
results were measured on two threads (the end-to-end runs, the pinned results, bit-identical
runs) sets that count itself, so its results are what they were.

Scheduling: ``--dist loadscope`` makes each test module one unit of work on one worker, so
that its module-scoped fixtures are built once, and ``--no-loadscope-reorder`` hands the
modules out in collection order, which ``pytest_collection_modifyitems`` makes longest first,
by the CPU seconds their ``slow(seconds=...)`` marks estimate: the longest job starts at once
and the short ones fill in behind it. An estimate only orders the work; it checks nothing.
"""

import os
import sys
from pathlib import Path

import pytest

# Before anything imports torch (its thread pool reads these once). PASSIVE: OpenMP's idle
# threads sleep instead of spinning, so that a test that sets two threads shares the cores
# with the other worker (spinning, two such processes ran 8x slower).
os.environ["OMP_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"
os.environ["OMP_WAIT_POLICY"] = "PASSIVE"

# Test helpers (tests/meshes.py) are imported as plain modules.
sys.path.insert(0, str(Path(__file__).parent))

#: The CPU seconds a test marked ``slow`` without ``seconds=`` is taken to cost.
SLOW_SECONDS = 5.0


def _estimated_seconds(item: pytest.Item) -> float:
    marks = list(item.iter_markers("slow"))
    return max((float(m.kwargs.get("seconds", SLOW_SECONDS)) for m in marks), default=0.0)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Orders the modules longest first (a stable sort: each module keeps its own order)."""
    cost: dict[str, float] = {}
    for item in items:
        module = item.nodeid.split("::", 1)[0]
        cost[module] = cost.get(module, 0.0) + _estimated_seconds(item)
    items.sort(key=lambda item: -cost[item.nodeid.split("::", 1)[0]])


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Escapes what UTF-8 cannot carry in a report's captured output: the hostile-input
    tests log lone surrogates, and xdist sends every report to the controller as UTF-8."""
    report.sections = [
        (title, text.encode("utf-8", "backslashreplace").decode("utf-8"))
        for title, text in report.sections
    ]


@pytest.fixture(scope="module")
def guidance():
    """The tiny in-process CLIP of seed 0 (tests/tiny_clip.py), one per test module (its text
    cache fills within the module)."""
    from tiny_clip import make_tiny_guidance

    return make_tiny_guidance(seed=0)
