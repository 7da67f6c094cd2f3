"""tools/bench_blender_apply.py: the cost of applying one worker update, at a tiny size."""

import json
import subprocess
import sys

import pytest
from extension import ROOT

SCRIPT = ROOT / "tools" / "bench_blender_apply.py"

# The script run as Blender's --python runs it: as __main__, its folder not on sys.path, its own
# arguments after "--".
AS_BLENDER_RUNS_IT = """
import runpy, sys
sys.argv = [sys.argv[1], "--", *sys.argv[2:]]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


@pytest.mark.blender
def test_prints_the_update_cost_as_json(bpy, tmp_path):
    result = subprocess.run(
        [sys.executable, "-c", AS_BLENDER_RUNS_IT, str(SCRIPT),
         "--vertices", "100", "--map-res", "8", "--repeats", "2"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["benchmark"] == "blender-apply"
    assert (report["vertices"], report["faces"], report["map_res"]) == (100, 162, 8)
    assert report["repeats"] == 2
    assert report["bpy_version"] == bpy.app.version_string
    for key in ("apply_ms", "vertices_ms", "albedo_ms", "normal_ms", "attach_ms", "pack_ms"):
        assert isinstance(report[key], float) and report[key] >= 0, key
    stats = report["apply_stats"]
    assert stats["min"] <= report["apply_ms"] == stats["median"] <= stats["max"]
