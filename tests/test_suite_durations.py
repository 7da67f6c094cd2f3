"""tools/suite_durations.py: pytest's durations report read back and summed by module."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location(
    "suite_durations", ROOT / "tools" / "suite_durations.py"
)
suite_durations = importlib.util.module_from_spec(spec)
spec.loader.exec_module(suite_durations)

# What pytest 9 prints under "slowest durations", with the lines around it.
LOG = """\
============================= slowest durations ==============================
719.80s setup    tests/test_end_to_end.py::test_the_evaluating_model_ranks_the_prompt_first
52.10s call     tests/test_guided_runs.py::test_an_image_alone[a b]
7.00s call     tests/test_end_to_end.py::test_shapes_are_closest_to_their_own_primitive
0.01s teardown tests/blender/test_session.py::test_two_object_scene_end_to_end
(408 durations < 0.005s hidden.  Use -vv to show these durations.)
tests/test_x.py::test_y 1.5s call   is not a durations line
================= 4 passed in 780.00s (0:13:00) =================
"""


def test_every_durations_line_and_nothing_else_is_read():
    rows = suite_durations.durations(LOG)
    assert [(phase, node.split("::")[0]) for _, phase, node in rows] == [
        ("setup", "tests/test_end_to_end.py"),
        ("call", "tests/test_guided_runs.py"),
        ("call", "tests/test_end_to_end.py"),
        ("teardown", "tests/blender/test_session.py"),
    ]
    assert rows[1][2] == "tests/test_guided_runs.py::test_an_image_alone[a b]"  # spaces kept


def test_modules_sum_their_phases_slowest_first(tmp_path, capsys):
    log = tmp_path / "suite.log"
    log.write_text(LOG)
    assert suite_durations.main([str(log), "--top", "2"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["total_s"] == 778.9 and summary["phases"] == 4
    assert list(summary["modules"].items()) == [
        ("tests/test_end_to_end.py", 726.8),
        ("tests/test_guided_runs.py", 52.1),
        ("tests/blender/test_session.py", 0.0),
    ]
    assert [row["s"] for row in summary["slowest"]] == [719.8, 52.1]


def test_a_log_without_durations_is_an_error(tmp_path, capsys):
    log = tmp_path / "suite.log"
    log.write_text("===== 3 passed in 1.00s =====\n")
    assert suite_durations.main([str(log)]) == 2
    assert "--durations=0" in capsys.readouterr().err
