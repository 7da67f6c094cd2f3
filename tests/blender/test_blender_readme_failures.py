"""The README's failure table, the Blender side's rows: each failure provoked through the
extension's own code in the bpy module, its message matched against the table
(tests/readme_table.py).

The engine's rows are tests/test_readme_failures.py's. A run's faults come from
``fake_worker.py`` (a worker that is killed, one whose stdout a library writes to, one that
runs until it is stopped); the GPU rows give the install plan and the Check what nvidia-smi
and the probe would have said on such a machine. No torch here.
"""

import importlib
import time
from pathlib import Path

import pytest
from fake_worker import LOG_LINES, launcher
from readme_table import BLENDER, Triggers
from scenes import small_run_scene

EXT_NAME = "clipmesh_extension_readme_failures_test"
REGISTER = True
HERE = Path(__file__).resolve().parent

pytestmark = pytest.mark.blender

triggers = Triggers(BLENDER)


def addon_module(name: str):
    return importlib.import_module(f"{EXT_NAME}.clipmesh_addon.{name}")


@pytest.fixture
def session_module(extension):
    yield addon_module("session")
    addon_module("session").shutdown()


@pytest.fixture
def scene(bpy, extension):
    return small_run_scene(bpy, "ViT-B-32", "a red cube", iterations=400)


def fake_worker(tmp_path: Path, worker_python: str, case: str):
    """Worker settings whose "Python" runs ``fake_worker.py case``."""
    python = launcher(tmp_path, worker_python, case)
    return addon_module("worker_env").WorkerSettings(python, "", True, "")


def cube(bpy, name: str):
    bpy.ops.mesh.primitive_cube_add()
    obj = bpy.context.view_layer.objects.active
    obj.name = name
    return obj


def mesh_object(bpy, name: str, vertices, edges, faces):
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(vertices, edges, faces)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


@triggers("Cannot start: object 'Name': ... non-manifold ...")
def test_objects_that_cannot_take_part(
    bpy, scene, session_module, tmp_path, worker_python, monkeypatch
):
    """One object named "Name" at a time (the table's placeholder): three triangles on one
    edge, a mesh of edges only, a closed cube of scale 0 on one axis."""

    def fin():
        points = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1)]
        return mesh_object(bpy, "Name", points, [], [(0, 1, 2), (1, 0, 3), (0, 1, 4)])

    def wire():
        return mesh_object(bpy, "Name", [(0, 0, 0), (1, 0, 0), (1, 1, 0)], [(0, 1), (1, 2)], [])

    def flat():
        obj = cube(bpy, "Name")
        obj.scale = (1.0, 1.0, 0.0)
        return obj

    # Nothing starts: no worker process.
    started = []
    monkeypatch.setattr(session_module, "WorkerProcess", lambda *a, **k: started.append(a))
    settings = fake_worker(tmp_path, worker_python, "waits")
    produced = []
    for make in (fin, wire, flat):
        obj = make()
        assert obj.name == "Name"
        with pytest.raises(session_module.SessionError) as error:
            session_module.Session.start(bpy.context, [obj], settings)
        produced.append(str(error.value))
        bpy.data.objects.remove(obj)
    assert not started and session_module.active_session() is None
    return produced


@triggers("Cannot start: the scene: image 'Name' has no pixels: its file '...' is missing")
def test_a_reference_image_whose_file_is_gone(
    bpy, scene, session_module, tmp_path, worker_python, monkeypatch
):
    """A reference image named "Name" whose file was deleted after it was loaded (a .blend
    moved without its textures), on the scene and on an object."""
    path = tmp_path / "Name.png"
    source = bpy.data.images.new("source", 2, 2)
    source.filepath_raw, source.file_format = str(path), "PNG"
    source.save()
    image = bpy.data.images.load(str(path))
    image.name = "Name"
    path.unlink()  # loaded lazily: the pixels are read at the start
    obj = cube(bpy, "Name")
    started = []
    monkeypatch.setattr(session_module, "WorkerProcess", lambda *a, **k: started.append(a))
    settings = fake_worker(tmp_path, worker_python, "waits")
    produced = []
    for owner in (scene.clipmesh, obj.clipmesh):  # the scene's row, then the object's
        owner.image_targets.add().image = image
        with pytest.raises(session_module.SessionError) as error:
            session_module.Session.start(bpy.context, [obj], settings)
        produced.append(str(error.value))
        owner.image_targets.clear()
    assert not started and session_module.active_session() is None
    return produced


@triggers(
    "NVIDIA driver 470.82.01 is older than the 525.60.13 that torch's CUDA 12.6 build needs: "
    "installing the CPU build",
    where="install",
)
def test_a_driver_too_old_for_every_cuda_build(extension, tmp_path):
    deps = addon_module("dependencies")
    nvidia = deps.NvidiaSmi("470.82.01", ("Tesla K80",))
    plan = deps.install_plan("python3", tmp_path / "site", "linux", "x86_64", gpu=nvidia)
    assert plan.torch.gpu_unused and plan.torch.index_url == deps.CPU_INDEX
    return [plan.torch.message]


@triggers("CUDA not usable: driver 550.54, this torch needs 580 or later", where="Check")
def test_a_torch_built_for_a_newer_cuda_than_the_driver(extension):
    deps = addon_module("dependencies")
    # The probe's report of a worker Python with torch's CUDA 13.0 build that finds no GPU.
    report = {
        "python": "3.11.9", "platform": "linux", "machine": "x86_64",
        "versions": {"torch": "2.14.1+cu130", "open_clip": "3.2.0", "numpy": "2.3.1"},
        "missing": {}, "devices": [{"id": "cpu"}], "cuda": False, "torch_cuda": "13.0",
        "errors": {},
    }  # fmt: skip
    nvidia = deps.NvidiaSmi("550.54", ("NVIDIA RTX A4000",))
    ok, message = deps.summarize_probe(report, nvidia)  # what Check shows
    assert ok  # the worker still runs, on the CPU
    assert deps.cuda_problem(report, nvidia) in message.splitlines()
    return [message]


@triggers("the worker exited unexpectedly")
def test_a_worker_that_dies_or_sends_garbage(bpy, scene, session_module, tmp_path, worker_python):
    produced = []
    for case in ("killed", "stray_output"):
        obj = cube(bpy, f"Cube {case}")
        settings = fake_worker(tmp_path, worker_python, case)
        status = session_module.Session.start(bpy.context, [obj], settings).run_blocking()
        assert status.state == "failed", status.message
        # "..., with its last log lines"
        assert "\n".join(LOG_LINES) in status.message
        produced.append(status.message)
    return produced


def _hung_run(bpy, session_module, tmp_path, worker_python, case: str) -> str:
    """The message of a run whose fake worker ``case`` hangs, ended by a 1 s watchdog; a run
    that is never ended fails after 10 s instead of hanging the suite."""
    obj = cube(bpy, "Cube")
    settings = fake_worker(tmp_path, worker_python, case)
    settings.hang_timeout_s = 1.0
    start = time.monotonic()

    def on_status(status):
        assert time.monotonic() - start < 10, status.message

    status = session_module.Session.start(bpy.context, [obj], settings).run_blocking(on_status)
    assert status.state == "failed", status.message
    return status.message


@triggers(
    "the worker stopped responding (nothing for ... s) and was ended; the result so far stays"
)
def test_a_worker_that_goes_silent(bpy, scene, session_module, tmp_path, worker_python):
    """One progress report, then nothing, not even a heartbeat: the watchdog ends it."""
    return [_hung_run(bpy, session_module, tmp_path, worker_python, "waits")]


@triggers(
    "the worker made no progress for ... s (stuck while ...) and was ended; the result so far stays"
)
def test_a_worker_that_beats_but_does_not_move(bpy, scene, session_module, tmp_path, worker_python):
    """Its heartbeat thread beats on, its main thread is blocked: the mark never moves."""
    return [_hung_run(bpy, session_module, tmp_path, worker_python, "stuck")]


@triggers("A generation is already running")
def test_a_second_generate_while_one_runs(bpy, scene, session_module, tmp_path, worker_python):
    obj = cube(bpy, "Cube")
    settings = fake_worker(tmp_path, worker_python, "waits")
    session = session_module.Session.start(bpy.context, [obj], settings)
    try:
        assert session_module.active_session() is session
        with pytest.raises(session_module.SessionError) as error:
            session_module.Session.start(bpy.context, [obj], settings)
    finally:
        session.close()
    return [str(error.value)]


def test_the_table_has_exactly_the_rows_triggered_here_and_in_the_engine():
    triggers.assert_covered()
