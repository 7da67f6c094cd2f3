"""The progress mark of this process's work: the phase it is in and a counter that moves.

Long work calls :func:`mark` as it goes: a phase (:data:`PHASES`) and a counter, the
iteration while optimizing, the bytes so far while downloading, else a step that advances with
every call in the same phase. :func:`current` reads the latest mark from any thread. The
worker's heartbeat thread sends it with every beat, and Blender ends a run whose mark has not
moved for its timeout: a heartbeat alone says only that the process exists, the mark that its
work goes on (a main thread blocked in a driver or a stalled download stops moving it while the
heartbeat thread still beats).

Standard library only: the Blender side reads the phases and :func:`describe` too.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from types import ModuleType

__all__ = [
    "DOWNLOADING",
    "FINISHING",
    "LOADING_ENGINE",
    "LOADING_MODEL",
    "MAX_COUNT",
    "MAX_PHASE_CHARS",
    "OPTIMIZING",
    "PHASES",
    "PREPARING",
    "SAMPLING_PRIOR",
    "STARTING",
    "Mark",
    "current",
    "describe",
    "mark",
    "marking_imports",
]

#: The phases, in the order a run goes through them.
STARTING = "starting"  # the start message read, the scene being checked
LOADING_ENGINE = "loading the engine"  # importing torch, open_clip: a mark per module
LOADING_MODEL = "loading a model"  # finding, reading, building a CLIP model: a mark per step
DOWNLOADING = "downloading"  # model weights: the count is the bytes so far
SAMPLING_PRIOR = "sampling the prior"  # the diffusion prior's target: a mark per denoising step
PREPARING = "preparing"  # the objects' states, the targets' embeddings
OPTIMIZING = "optimizing"  # the count is the iteration
FINISHING = "finishing"  # the final state at full resolution
PHASES = (
    STARTING,
    LOADING_ENGINE,
    LOADING_MODEL,
    DOWNLOADING,
    SAMPLING_PRIOR,
    PREPARING,
    OPTIMIZING,
    FINISHING,
)

#: Bounds of a mark as it crosses the pipe: a phase's name, and the counter (bytes of a
#: download fit many times over).
MAX_PHASE_CHARS = 64
MAX_COUNT = 2**63 - 1


@dataclass(frozen=True)
class Mark:
    """Where the work is: a phase and its counter (see the module's docstring)."""

    phase: str
    count: int = 0


# One immutable object, replaced whole: a reader on another thread sees an old mark or the
# new one, never half of each.
_current = Mark(STARTING)


def mark(phase: str, count: int | None = None) -> None:
    """Record progress: ``phase`` at ``count``, or without a count the next step of ``phase``
    (0 on entering it). Cheap enough to call every iteration, from any thread."""
    global _current
    last = _current
    if count is None:
        count = last.count + 1 if last.phase == phase else 0
    _current = Mark(phase, min(max(int(count), 0), MAX_COUNT))


def current() -> Mark:
    """The latest mark."""
    return _current


def describe(where: Mark | None) -> str:
    """A mark for a message: "optimizing, at iteration 12", "downloading, 3.2 MB so far";
    a phase without a meaningful count by its name alone. None: "starting"."""
    if where is None:
        return STARTING
    if where.phase == OPTIMIZING:
        return f"{where.phase}, at iteration {where.count}"
    if where.phase == DOWNLOADING:
        return f"{where.phase}, {where.count / 1e6:.1f} MB so far"
    return where.phase


class _ImportMarks(importlib.abc.MetaPathFinder):
    """A finder that finds nothing and marks a step of its phase for each module looked up."""

    def __init__(self, phase: str) -> None:
        self.phase = phase

    def find_spec(
        self, fullname: str, path: Sequence[str] | None, target: ModuleType | None = None
    ) -> importlib.machinery.ModuleSpec | None:
        mark(self.phase)
        return None  # the finders after this one do the finding


@contextlib.contextmanager
def marking_imports(phase: str) -> Iterator[None]:
    """Mark a step of ``phase`` at every module imported while the block runs.

    Importing torch and open_clip takes seconds, spread over hundreds of modules that are no
    code of ours; this makes each of them a step, so that a slow import moves the mark and a
    hung one (a file system that stopped answering) does not.
    """
    finder = _ImportMarks(phase)
    sys.meta_path.insert(0, finder)
    mark(phase)
    try:
        yield
    finally:
        sys.meta_path.remove(finder)
