"""The prepared GPU check (tools/device_check.sh, clipmesh/device_check/): its dry run here, so the
script cannot rot between device loans, and the pieces that judge and report its figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from clipmesh.device_check import steps
from clipmesh.device_check.__main__ import goals, summary
from clipmesh.device_check.tree import TRAVEL_LIMIT, travelling_bytes

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path_factory.mktemp("device-check")
    env = {**os.environ, "PYTHON": sys.executable}
    env.pop("OUT", None)
    done = subprocess.run(
        ["bash", str(ROOT / "tools" / "device_check.sh"), "--dry-run", "--out", str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        check=False,
    )
    report_file = out / steps.REPORT_NAME
    assert report_file.exists(), done.stderr[-3000:]
    return done, json.loads(report_file.read_text())


@pytest.mark.slow(seconds=30)  # builds `dry_run`
def test_the_dry_run_passes_every_step_it_can_run_here(dry_run):
    done, report = dry_run
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    assert report["passed"] is True and report["plan"]["dry_run"] is True
    assert list(report["steps"]) == list(steps.STEPS)  # every step ran, in order
    status = {name: entry["status"] for name, entry in report["steps"].items()}
    assert set(status.values()) == {"ok"}, report["steps"]


def test_the_dry_run_reports_the_figures_the_device_run_will(dry_run):
    _, report = dry_run
    result = {name: entry.get("result") for name, entry in report["steps"].items()}
    assert result["environment"]["torch"] and result["environment"]["open_clip"][0].isdigit()
    assert result["equivalence"]["passed"] is True and result["equivalence"]["rows"]
    assert set(result["iteration"]) == {"paper", "draft"}
    for case in result["iteration"].values():
        assert case["iteration_ms"] > 0 and 0 < case["clip_share"] <= 1.5
    assert result["raster"]["draft"]["render_ms"] > 0
    assert {r["primitive"] for r in result["versus_nvdiffrast"]["primitives"]} >= {
        "rasterize", "interpolate", "antialias"
    }  # fmt: skip
    assert result["iteration"]["paper"]["prior"] == "random"  # the paper run, prior term on
    assert result["iteration"]["draft"]["prior"] is None
    bf16 = result["clip_precision"]["precisions"]["bfloat16"]
    assert 0.9 < bf16["gradient_cos_min"] <= 1.0 and 0.99 < bf16["embedding_cos_min"] <= 1.0
    assert result["subdivision"]["device"] == "cpu" and result["prior"]["full_s"] > 0
    # The CPU has deterministic kernels for everything an iteration uses.
    assert result["nondeterministic_ops"]["ops"] == {}
    # Sync points counted at the dispatcher; CUDA's own count needs CUDA.
    assert 0 < result["host_syncs"]["sync_points"]["per_call"] <= 24
    assert "cuda_debug_mode" not in result["host_syncs"]
    # The summary table names every step and every goal (unjudged in a dry run).
    for name in steps.STEPS:
        assert name in dry_run[0].stdout
    assert dry_run[0].stdout.count("goal:") == 3 and "NOT met" not in dry_run[0].stdout
    assert report["goals"] == dict.fromkeys(report["goals"])  # all None


def _report(paper_ms: float, paper_mb: float, ratios: list[float], dry_run: bool = False) -> dict:
    primitives = [{"primitive": f"p{i}", "ratio": r} for i, r in enumerate(ratios)]
    return {
        "plan": {"dry_run": dry_run},
        "steps": {
            "iteration": {
                "status": "ok",
                "seconds": 1.0,
                "result": {"paper": {"iteration_ms": paper_ms, "peak_mem_mb": paper_mb}},
            },
            "versus_nvdiffrast": {
                "status": "ok",
                "seconds": 1.0,
                "result": {"primitives": primitives},
            },
        },
    }


def test_goals_judge_the_paper_preset_and_the_rasterizer():
    assert list(goals(_report(38.0, 7000.0, [1.2, 1.9])).values()) == [True, True, True]
    assert list(goals(_report(41.0, 9000.0, [1.2, 2.1])).values()) == [False, False, False]
    assert list(goals(_report(38.0, 7000.0, [1.0], dry_run=True)).values()) == [None] * 3
    table = summary(_report(41.0, 9000.0, [2.5]))
    assert "p0 x2.5" in table and table.count("NOT met") == 3


def test_a_failing_step_is_recorded_and_the_others_still_run(tmp_path, monkeypatch):
    def broken(plan):
        raise ValueError("no kernel image is available for execution on the device")

    def fine(plan):
        return {"value": 1}

    monkeypatch.setattr(steps, "STEPS", {"broken": broken, "fine": fine})
    report = steps.run_all(steps.DRY_RUN, tmp_path)
    assert report["passed"] is False
    assert report["steps"]["broken"]["status"] == "failed"
    assert "no kernel image" in report["steps"]["broken"]["error"]
    assert report["steps"]["fine"] == {"status": "ok", "result": {"value": 1}, "seconds": 0.0}
    on_disk = json.loads((tmp_path / steps.REPORT_NAME).read_text())
    assert on_disk["steps"]["broken"]["status"] == "failed" and on_disk["passed"] is False


def test_a_result_that_did_not_pass_fails_its_step(tmp_path, monkeypatch):
    monkeypatch.setattr(steps, "STEPS", {"checks": lambda plan: {"passed": False, "rows": []}})
    assert steps.run_all(steps.DRY_RUN, tmp_path)["steps"]["checks"]["status"] == "failed"


def test_what_travels_counts_tracked_untracked_and_carried_files_not_ignored_ones(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / ".gitignore").write_text("/.whl/\n/out/\n")
    (tmp_path / "tracked.py").write_bytes(b"x" * 1000)
    git("add", ".")
    (tmp_path / "untracked.txt").write_bytes(b"y" * 300)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "big.bin").write_bytes(b"z" * 50_000)
    (tmp_path / ".whl").mkdir()
    (tmp_path / ".whl" / "a.whl").write_bytes(b"w" * 2000)
    sizes = travelling_bytes(tmp_path)
    assert sizes == {"tree": 1000 + 300 + len("/.whl/\n/out/\n"), ".whl": 2000}


def test_the_project_tree_leaves_room_for_the_device_wheels():
    # make device-wheels gathers about 16 MiB (libigl 13.9, open_clip 1.8, the rest < 1).
    sizes = travelling_bytes(ROOT)
    assert sizes["tree"] + 20 * 2**20 < TRAVEL_LIMIT, sizes


def test_engine_tests_run_where_bpy_is_missing():
    # The GPU machine has no bpy. The source tree's root is the extension's package, which
    # pytest imports before any test below it: it must import nothing of Blender's.
    code = (
        "import sys; sys.modules['bpy'] = None; import pytest; sys.exit(pytest.main(["
        "'-q', '-p', 'no:cacheprovider', "
        "'tests/test_sync_points.py::test_only_the_named_devices_tensors_count']))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    assert "1 passed" in done.stdout


def test_cuda_syncs_are_counted_between_the_first_and_the_last_report():
    def run(report):
        for _ in range(5):
            warnings.warn("called a synchronizing CUDA operation", UserWarning, stacklevel=1)
        for iteration in range(3):
            report(iteration)
            for _ in range(2):
                warnings.warn("called a synchronizing CUDA operation", UserWarning, stacklevel=1)
            warnings.warn("something else", UserWarning, stacklevel=1)
        report(3)
        warnings.warn("called a synchronizing CUDA operation", UserWarning, stacklevel=1)

    counted = steps.warnings_per_report(run, "synchroniz")
    assert counted["iterations"] == 3 and counted["per_iteration"] == 2.0
    assert counted["kinds"] == {"called a synchronizing CUDA operation": 6}
