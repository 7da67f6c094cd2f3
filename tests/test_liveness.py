"""The progress mark (clipmesh.liveness): how it moves, how a message names it, and that a
module imported under ``marking_imports`` is a step. Standard library only, no torch."""

from __future__ import annotations

import sys

from clipmesh import liveness
from clipmesh.liveness import DOWNLOADING, LOADING_ENGINE, OPTIMIZING, STARTING, Mark


def test_a_mark_without_a_count_is_the_next_step_of_its_phase():
    liveness.mark(STARTING, 0)
    liveness.mark(LOADING_ENGINE)
    assert liveness.current() == Mark(LOADING_ENGINE, 0)  # entering the phase
    liveness.mark(LOADING_ENGINE)
    liveness.mark(LOADING_ENGINE)
    assert liveness.current() == Mark(LOADING_ENGINE, 2)
    liveness.mark(OPTIMIZING, 7)
    assert liveness.current() == Mark(OPTIMIZING, 7)


def test_a_count_is_kept_within_what_a_heartbeat_may_carry():
    liveness.mark(DOWNLOADING, -5)
    assert liveness.current().count == 0
    liveness.mark(DOWNLOADING, 2**70)
    assert liveness.current().count == liveness.MAX_COUNT
    assert all(0 < len(phase) <= liveness.MAX_PHASE_CHARS for phase in liveness.PHASES)


def test_a_mark_reads_as_where_the_work_is():
    assert liveness.describe(Mark(OPTIMIZING, 12)) == "optimizing, at iteration 12"
    assert liveness.describe(Mark(DOWNLOADING, 3_250_000)) == "downloading, 3.2 MB so far"
    assert liveness.describe(Mark(LOADING_ENGINE, 40)) == "loading the engine"
    assert liveness.describe(None) == "starting"


def test_every_module_imported_under_marking_imports_is_a_step(tmp_path, monkeypatch):
    names = [f"clipmesh_liveness_probe_{i}" for i in range(4)]
    for name in names:
        (tmp_path / f"{name}.py").write_text("VALUE = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    finders = list(sys.meta_path)
    liveness.mark(STARTING, 0)
    try:
        with liveness.marking_imports(LOADING_ENGINE):
            assert liveness.current() == Mark(LOADING_ENGINE, 0)
            for name in names[:3]:
                __import__(name)
            assert liveness.current() == Mark(LOADING_ENGINE, 3)
        assert sys.meta_path == finders  # the finder is gone: later imports mark nothing
        __import__(names[3])
        assert liveness.current() == Mark(LOADING_ENGINE, 3)
    finally:
        for name in names:
            sys.modules.pop(name, None)
