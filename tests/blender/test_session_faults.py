"""A run from Blender's side when the worker misbehaves, hangs or dies (issue 15).

The references: the session's state and message (a failure is final and says its first cause),
the scene read back through plain bpy access (the partial result kept, Restore Original exact),
and the process table (no worker outlives its run). Fakes are small scripts that write frames
built by hand; the hang and kill tests stop or kill the real worker at seeded random moments.
"""

import importlib
import json
import os
import random
import re
import signal
import stat
import struct
import subprocess
import sys
import time

import fake_worker
import numpy as np
import pytest
from extension import ROOT
from processes import is_alive, wait_dead
from scenes import small_run_scene

EXT_NAME = "clipmesh_extension_session_faults_test"
REGISTER = True
pytestmark = pytest.mark.blender

# The watchdog's timeout in these tests: short, so that a hung worker is found quickly.
HANG_S = 3.0
# How long after the watchdog's timeout a run may take to end (the bound).
SLACK_S = 5.0


@pytest.fixture
def worker(worker):
    """The real worker, with the watchdog's short test timeout."""
    worker.hang_timeout_s = HANG_S
    return worker


@pytest.fixture
def scene(bpy, extension, tiny_model):
    yield small_run_scene(bpy, tiny_model, "a red cube", update_every=1)
    importlib.import_module(EXT_NAME + ".clipmesh_addon.session").shutdown()


def _sphere(bpy):
    bpy.ops.clipmesh.add_template()
    return bpy.context.view_layer.objects.active


def _mesh_state(mesh) -> dict:
    return {
        "name": mesh.name,
        "co": [tuple(v.co) for v in mesh.vertices],
        "faces": [tuple(p.vertices) for p in mesh.polygons],
    }


# --------------------------------------------------------------------------------------------
# Fakes: frames built by hand, then the fake waits (it never reads its stdin).


def _frame(header: dict, arrays: dict[str, np.ndarray] | None = None) -> bytes:
    entries, payload = [], b""
    for name, array in (arrays or {}).items():
        data = np.ascontiguousarray(array).tobytes()
        entries.append(
            {"name": name, "dtype": str(array.dtype), "shape": list(array.shape),
             "nbytes": len(data)}
        )  # fmt: skip
        payload += data
    data = json.dumps({"v": 3, **header, "arrays": entries}).encode()
    return struct.pack("<I", len(data)) + data + payload


def _progress(iteration, iterations=9) -> bytes:
    return _frame({"type": "progress", "iteration": iteration, "iterations": iterations,
                   "loss": 0.5, "parts": {}, "elapsed_s": 1.0, "eta_s": 1.0})  # fmt: skip


def _heartbeat(phase="optimizing", count=1) -> bytes:
    return _frame({"type": "heartbeat", "phase": phase, "count": count})


def _fake_python(tmp_path, worker_python, frames: bytes, then_sleep: float = 30.0) -> str:
    """An executable that, run as the worker's Python, writes ``frames`` and then sleeps."""
    data = tmp_path / "frames.bin"
    data.write_bytes(frames)
    script = tmp_path / "fake_worker_script.py"
    script.write_text(
        "import sys, time\n"
        f"sys.stdout.buffer.write(open({str(data)!r}, 'rb').read())\n"
        "sys.stdout.buffer.flush()\n"
        f"time.sleep({then_sleep})\n"
    )
    launcher = tmp_path / "fake-python"
    launcher.write_text(f'#!/bin/sh\nexec "{worker_python}" "{script}"\n')
    launcher.chmod(launcher.stat().st_mode | stat.S_IEXEC)
    return str(launcher)


def _pump_until_ended(session, limit_s: float) -> float:
    """Pump as the panel's timer does (never blocking) until the run ends; seconds taken."""
    start = time.monotonic()
    while session.pump():
        assert time.monotonic() - start < limit_s, session.status.message
        time.sleep(0.05)
    return time.monotonic() - start


def test_a_failure_is_final_and_keeps_its_first_cause(
    bpy, scene, session_module, worker, worker_python, tmp_path
):
    """An update before any topology fails the run; the progress queued behind it must not
    bring it back to running, and the worker's later exit must not replace the message."""
    update = _frame(
        {"type": "update", "iteration": 1, "objects": [0]},
        {"0.vertices": np.zeros((4, 3), np.float32)},
    )
    worker.python = _fake_python(tmp_path, worker_python, update + _progress(2), then_sleep=0)
    sphere = _sphere(bpy)
    session = session_module.Session.start(bpy.context, [sphere], worker)
    _pump_until_ended(session, 30)
    assert session.status.state == "failed"
    assert "before its topology" in session.status.message
    for _ in range(5):  # nothing later changes it
        assert not session.pump()
    assert session.status.state == "failed" and "before its topology" in session.status.message
    assert session_module.active_session() is None


@pytest.mark.parametrize("bad", [None, "aaa", [1], 2**70])
def test_a_bad_iteration_in_progress_or_done_ends_the_run_with_a_message(
    bpy, scene, session_module, worker, worker_python, tmp_path, bad
):
    frames = _frame({"type": "progress", "iteration": bad, "iterations": 9, "loss": 0.5})
    worker.python = _fake_python(tmp_path, worker_python, frames)
    session = session_module.Session.start(bpy.context, [_sphere(bpy)], worker)
    _pump_until_ended(session, 30)
    assert session.status.state == "failed", session.status.message
    assert "iteration" in session.status.message
    # The run is over: another one may start.
    assert session_module.active_session() is None


def test_a_silent_worker_is_declared_hung_and_ended(
    bpy, scene, session_module, worker, worker_python, tmp_path
):
    """A worker that sent a progress and then nothing (a deadlock, a stuck driver, a frame cut
    off mid-way) is ended after the watchdog's timeout, not waited on for ever."""
    worker.python = _fake_python(tmp_path, worker_python, _progress(1), then_sleep=300)
    session = session_module.Session.start(bpy.context, [_sphere(bpy)], worker)
    pid = session.worker.pid
    taken = _pump_until_ended(session, HANG_S + SLACK_S)
    assert session.status.state == "failed"
    assert "stopped responding" in session.status.message
    assert taken >= HANG_S - 0.5
    assert wait_dead(pid)


def test_headless_blocking_runs_end_on_a_silent_worker_too(
    bpy, scene, session_module, worker, worker_python, tmp_path
):
    worker.python = _fake_python(tmp_path, worker_python, _progress(1), then_sleep=300)
    session = session_module.Session.start(bpy.context, [_sphere(bpy)], worker)
    start = time.monotonic()
    status = session.run_blocking()
    assert time.monotonic() - start < HANG_S + SLACK_S
    assert status.state == "failed" and "stopped responding" in status.message


# fake_worker.py's "stuck": its main thread blocks after its first report (a driver deadlock,
# a download that stalled) while its heartbeat thread beats on, always with the same mark.
STUCK_S = 1.0
STUCK_MESSAGE = re.compile(
    r"the worker made no progress for \d+ s \(stuck while optimizing, at iteration 1\) and "
    r"was ended; the result so far stays"
)


def _start_stuck(bpy, session_module, worker, worker_python, tmp_path):
    worker.python = fake_worker.launcher(tmp_path, worker_python, "stuck")
    worker.hang_timeout_s = STUCK_S
    return session_module.Session.start(bpy.context, [_sphere(bpy)], worker)


def test_a_worker_that_beats_but_makes_no_progress_is_ended_as_stuck(
    bpy, scene, session_module, worker, worker_python, tmp_path
):
    """Its heartbeat keeps coming, so it is not silent; its mark does not move: the panel's
    pumping ends the run within the timeout, saying where the worker was stuck."""
    session = _start_stuck(bpy, session_module, worker, worker_python, tmp_path)
    pid = session.worker.pid
    taken = _pump_until_ended(session, STUCK_S + SLACK_S)
    assert session.status.state == "failed", session.status.message
    assert STUCK_MESSAGE.search(session.status.message), session.status.message
    assert taken >= STUCK_S - 0.2
    assert wait_dead(pid)


def test_headless_blocking_runs_end_on_a_stuck_worker_too(
    bpy, scene, session_module, worker, worker_python, tmp_path
):
    session = _start_stuck(bpy, session_module, worker, worker_python, tmp_path)
    start = time.monotonic()

    def on_status(status):  # a run that is never ended fails here instead of hanging
        assert time.monotonic() - start < STUCK_S + SLACK_S, status.message

    status = session.run_blocking(on_status)
    assert time.monotonic() - start >= STUCK_S - 0.2
    assert status.state == "failed" and STUCK_MESSAGE.search(status.message), status.message


@pytest.mark.parametrize(
    ("beat", "expected"),
    [
        (_frame({"type": "heartbeat"}), "heartbeat message lacks 'phase'"),
        (_heartbeat(phase="two\nlines"), "'phase' must be a printable string"),
        (_heartbeat(count=-1), "'count' must be an integer in 0.."),
    ],
    ids=["no-fields", "phase", "count"],
)
def test_a_malformed_heartbeat_ends_the_run_with_a_message(
    bpy, scene, session_module, worker, worker_python, tmp_path, beat, expected
):
    worker.python = _fake_python(tmp_path, worker_python, _progress(1) + beat)
    session = session_module.Session.start(bpy.context, [_sphere(bpy)], worker)
    _pump_until_ended(session, 30)
    assert session.status.state == "failed"
    assert "the worker sent a malformed 'heartbeat' message" in session.status.message
    assert expected in session.status.message and "Traceback" not in session.status.message


# --------------------------------------------------------------------------------------------
# The real worker


def test_loose_vertices_at_the_end_of_the_vertex_list_come_back(bpy, scene, session_module, worker):
    """The result mesh has exactly the vertices the worker sends, loose ones included."""
    mesh = bpy.data.meshes.new("loose")
    corners = [(x, y, z) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    mesh.from_pydata([*corners, (3, 0, 0), (0, 3, 0)], [], faces)
    obj = bpy.data.objects.new("loose", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.clipmesh.train_normal = False
    original = obj.data
    session = session_module.Session.start(bpy.context, [obj], worker)
    status = session.run_blocking()
    assert status.state == "finished", status.message
    assert obj.data is not original
    assert len(obj.data.vertices) == 10  # level 0: the control mesh, loose vertices and all
    co = np.array([v.co for v in obj.data.vertices])
    assert np.isfinite(co).all() and np.abs(co[:8]).max() > 0.1  # not the all-zero placeholder


def _start_long_run(bpy, session_module, worker):
    bpy.context.scene.clipmesh.iterations = 400
    sphere = _sphere(bpy)
    original = sphere.data
    before = _mesh_state(original)
    session = session_module.Session.start(bpy.context, [sphere], worker)
    return session, sphere, original, before


def _wait_for_iteration(session, iteration: int, limit_s: float = 120) -> None:
    deadline = time.monotonic() + limit_s
    while session.status.iteration < iteration:
        assert session.pump(timeout=0.2), session.status.message
        assert time.monotonic() < deadline


def test_stop_ends_a_run_whose_worker_hangs_within_the_stop_grace(
    bpy, scene, session_module, worker
):
    worker.hang_timeout_s = 600  # only the Stop may end it
    session, sphere, original, _ = _start_long_run(bpy, session_module, worker)
    session.stop_grace_s = 2.0  # STOP_GRACE_S (10 s) in use; the same code either way
    _wait_for_iteration(session, 1)
    pid = session.worker.pid
    os.kill(pid, signal.SIGSTOP)
    session.stop()
    taken = _pump_until_ended(session, session.stop_grace_s + SLACK_S)
    assert session.status.state == "stopped", session.status.message
    assert "did not finish its iteration within 2 s" in session.status.message
    assert taken <= session.stop_grace_s + SLACK_S
    assert wait_dead(pid)
    assert sphere.data is not original  # the partial result stays


def _random_moments(count: int, seed: int) -> list[tuple[int, float, int]]:
    """(signal, delay after the first update in s, iteration to wait for) per run, seeded."""
    rng = random.Random(seed)
    kinds = [signal.SIGKILL, signal.SIGSTOP] * (count // 2)
    return [(kind, rng.uniform(0.0, 1.5), rng.randint(1, 3)) for kind in kinds]


@pytest.mark.slow
@pytest.mark.processes
@pytest.mark.parametrize(("kind", "delay", "iteration"), _random_moments(6, seed=15))
def test_a_killed_or_stopped_worker_ends_the_panel_run_and_keeps_the_scene(
    bpy, scene, session_module, worker, kind, delay, iteration
):
    session, sphere, original, before = _start_long_run(bpy, session_module, worker)
    _wait_for_iteration(session, iteration)
    time.sleep(delay)
    pid = session.worker.pid
    os.kill(pid, kind)
    start = time.monotonic()
    _pump_until_ended(session, HANG_S + SLACK_S)
    assert time.monotonic() - start <= HANG_S + SLACK_S
    assert session.status.state == "failed"
    expected = "exited unexpectedly" if kind == signal.SIGKILL else "stopped responding"
    assert expected in session.status.message, session.status.message
    assert wait_dead(pid)  # no orphan: a stopped worker is killed, a killed one reaped
    result = sphere.data
    assert result is not original and len(result.vertices) > 0  # the partial result stays
    assert np.isfinite(np.array([v.co for v in result.vertices])).all()
    for other in bpy.context.selected_objects:
        other.select_set(False)
    sphere.select_set(True)
    assert bpy.ops.clipmesh.restore_original() == {"FINISHED"}
    assert sphere.data == original and _mesh_state(sphere.data) == before


def _children(pid: int) -> list[int]:
    found = []
    for task in os.listdir(f"/proc/{pid}/task"):
        path = f"/proc/{pid}/task/{task}/children"
        if os.path.exists(path):
            found += [int(c) for c in open(path).read().split()]
    return found


@pytest.mark.slow
@pytest.mark.processes
@pytest.mark.parametrize(("kind", "delay", "iteration"), _random_moments(4, seed=16))
def test_a_killed_or_stopped_worker_ends_the_headless_run_and_saves_the_result(
    bpy, extension, tiny_model, worker_python, tmp_path, kind, delay, iteration
):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene_file, out = tmp_path / "scene.blend", tmp_path / "out.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene_file))
    command = [
        sys.executable, str(ROOT / "scripts" / "generate.py"),
        "--scene", str(scene_file), "--prompt", "a red ball", "--out", str(out),
        "--iterations", "400", "--batch", "2", "--render-res", "32", "--texture-res", "16",
        "--update-every", "1", "--device", "cpu", "--clip", tiny_model,
        "--python", worker_python, "--offline", "--worker-timeout", str(HANG_S),
    ]  # fmt: skip
    script = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = 0
        for line in script.stdout:  # "iteration N/400 ..." once per update
            seen += line.startswith("iteration")
            if seen >= iteration:
                break
        time.sleep(delay)
        (pid,) = [c for c in _children(script.pid) if is_alive(c)]
        os.kill(pid, kind)
        start = time.monotonic()
        code = script.wait(HANG_S + SLACK_S)
        assert time.monotonic() - start <= HANG_S + SLACK_S
        stderr = script.stderr.read()
    finally:
        if script.poll() is None:
            script.kill()
            script.wait()
    assert code == 1, stderr
    expected = "exited unexpectedly" if kind == signal.SIGKILL else "stopped responding"
    assert expected in stderr
    assert wait_dead(pid)
    assert out.exists()  # the partial result is saved
