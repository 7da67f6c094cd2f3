"""A run end to end from Blender's side: scene -> worker -> scene, and every way it can end.

The worker is the real one (``python -m clipmesh.worker`` in ``worker_python``) guided by a tiny
random CLIP saved to disk, at a few iterations and 32-pixel views; the fault tests replace it
with ``fake_worker.py``. The references are the scene as it was before the run, read back
through plain bpy access, and the counts of one Loop subdivision step (V + E vertices, 4F
faces) for the rendered mesh at level 1.
"""

import importlib
import os
import signal
import time
from pathlib import Path

import fake_worker
import numpy as np
import pytest
from scenes import small_run_scene, textured_floor

EXT_NAME = "clipmesh_extension_session_test"
REGISTER = True
HERE = Path(__file__).resolve().parent

pytestmark = pytest.mark.blender


@pytest.fixture
def scene(bpy, extension, tiny_model):
    """A fresh scene with the run's settings at test size."""
    yield small_run_scene(bpy, tiny_model, "a red cube", update_every=2)
    session = importlib.import_module(EXT_NAME + ".clipmesh_addon.session")
    session.shutdown()


def _sphere(bpy, level=1):
    bpy.ops.clipmesh.add_template()
    obj = bpy.context.view_layer.objects.active
    obj.location = (0.5, 0.0, 0.0)
    obj.scale = (1.5, 1.5, 1.5)
    obj.clipmesh.level = level
    return obj


def _textured_plane(bpy):
    return textured_floor(bpy, size=4.0, z=-1.2)


def _mesh_state(mesh) -> dict:
    """Everything of a mesh a run could change, read the plain way."""
    uv = mesh.uv_layers.active
    return {
        "name": mesh.name,
        "co": [tuple(v.co) for v in mesh.vertices],
        "faces": [tuple(p.vertices) for p in mesh.polygons],
        "uv": [tuple(d.uv) for d in uv.data] if uv else None,
        "materials": [m.name if m else None for m in mesh.materials],
    }


def _edges(mesh) -> int:
    return len({tuple(sorted(e)) for p in mesh.polygons for e in p.edge_keys})


def _pixels(image) -> np.ndarray:
    values = np.empty(len(image.pixels), dtype=np.float32)
    image.pixels.foreach_get(values)
    return values.reshape(image.size[1], image.size[0], image.channels)


def _restore(bpy, obj):
    """Restore Original as the panel's button does: on the selected objects."""
    for other in bpy.context.selected_objects:
        other.select_set(False)
    obj.select_set(True)
    return bpy.ops.clipmesh.restore_original()


def _run(session_module, bpy, objects, worker):
    session = session_module.Session.start(bpy.context, objects, worker)
    status = session.run_blocking()
    return session, status


def test_two_object_scene_end_to_end(bpy, scene, session_module, worker, monkeypatch):
    sphere, plane = _sphere(bpy), _textured_plane(bpy)
    original = sphere.data
    before_sphere, before_plane = _mesh_state(original), _mesh_state(plane.data)
    floor_pixels = _pixels(bpy.data.images["floor"]).copy()
    n_vertices, n_faces, n_edges = len(original.vertices), len(original.polygons), _edges(original)

    result_objects = importlib.import_module(EXT_NAME + ".clipmesh_addon.result_objects")
    seen = []
    set_vertices = result_objects.set_vertices
    monkeypatch.setattr(
        result_objects, "set_vertices", lambda m, v: (seen.append(v.copy()), set_vertices(m, v))
    )
    session, status = _run(session_module, bpy, [sphere, plane], worker)

    assert status.state == "finished", status.message
    assert status.iteration == 6
    assert session.worker.returncode == 0  # the worker has exited, cleanly
    mesh = sphere.data
    assert mesh is not original
    # Level 1: one Loop step of the control mesh.
    assert len(mesh.vertices) == n_vertices + n_edges
    assert len(mesh.polygons) == 4 * n_faces
    assert all(len(p.vertices) == 3 for p in mesh.polygons)
    assert mesh.uv_layers.active is not None
    # Object-local coordinates: the limit surface of the unit template, not its world copy.
    first, last = seen[0], seen[-1]
    radii = np.linalg.norm(first, axis=1)
    # Two steps from radius 0.99 (the world copy, scale 1.5 at x = 0.5, reaches 2).
    assert 0.9 < radii.min() and radii.max() < 1.1
    assert np.abs(last - first).max() > 1e-4  # the vertices moved
    final = np.array([v.co for v in mesh.vertices])
    np.testing.assert_allclose(final, last, atol=1e-6)

    material = mesh.materials[0]
    nodes = material.node_tree.nodes
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    albedo_node = bsdf.inputs["Base Color"].links[0].from_node
    assert albedo_node.type == "TEX_IMAGE"
    # The run's end drew the alpha as the final map asks (clipmesh/io/alpha.py): 6 iterations
    # keep the template's 0.85 transparent, so a mask, Albedo Alpha -> (x < 0.5) -> 1 - x.
    assert _pixels(albedo_node.image)[..., 3].min() < 0.99
    clip = bsdf.inputs["Alpha"].links[0].from_node
    assert (clip.type, clip.operation) == ("MATH", "SUBTRACT")
    assert clip.inputs[1].links[0].from_node.inputs[0].links[0].from_node == albedo_node
    normal_map = bsdf.inputs["Normal"].links[0].from_node
    assert normal_map.type == "NORMAL_MAP" and normal_map.space == "TANGENT"
    normal_node = normal_map.inputs["Color"].links[0].from_node
    assert normal_node.image.colorspace_settings.name == "Non-Color"
    for image in (albedo_node.image, normal_node.image):
        assert tuple(image.size) == (16, 16)
        assert _pixels(image)[..., :3].std() > 1e-4  # varying pixels, not a blank
        assert image.packed_file is not None  # saved with the .blend

    # The frozen plane is untouched.
    assert _mesh_state(plane.data) == before_plane
    np.testing.assert_array_equal(_pixels(bpy.data.images["floor"]), floor_pixels)

    # Restoring gives back the original datablock, exactly as it was.
    assert _restore(bpy, sphere) == {"FINISHED"}
    assert sphere.data == original
    assert _mesh_state(sphere.data) == before_sphere


def test_the_start_message_carries_the_camera_framing(bpy, extension, session_module):
    """The panel's camera ranges reach the worker as the Config's distance and fov_deg: in
    the start request and through the wire (the worker builds its Config from these)."""
    from io import BytesIO

    protocol = importlib.import_module(EXT_NAME + ".clipmesh.protocol")
    messages = importlib.import_module(EXT_NAME + ".clipmesh.worker.messages")
    config = importlib.import_module(EXT_NAME + ".clipmesh.optim.config")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    settings = bpy.context.scene.clipmesh
    settings.prompt, settings.preset = "a red cube", "offline"
    settings.camera_fov = (25.0, 50.0)
    sphere = _sphere(bpy, level=0)
    scene_objects = importlib.import_module(EXT_NAME + ".clipmesh_addon.scene_objects")
    request = scene_objects.start_request(bpy.context, [sphere])
    assert request.preset == "offline"
    assert request.config["distance"] == list(config.PRESETS["offline"]["distance"])
    assert request.config["fov_deg"] == [25.0, 50.0]
    frame = protocol.encode("start", *messages.encode_start(request))
    received = messages.decode_start(protocol.read_message(BytesIO(frame)))
    assert received.config["distance"] == request.config["distance"]
    assert received.config["fov_deg"] == [25.0, 50.0]
    built = config.preset(received.preset, **received.config)
    assert built.distance == tuple(config.PRESETS["offline"]["distance"])
    assert built.fov_deg == (25.0, 50.0)


def test_stop_mid_run_keeps_the_partial_result(bpy, scene, session_module, worker):
    scene.clipmesh.iterations, scene.clipmesh.update_every = 400, 1
    sphere = _sphere(bpy, level=0)
    original = sphere.data
    session = session_module.Session.start(bpy.context, [sphere], worker)
    deadline = time.monotonic() + 120
    while session.status.iteration < 2 and time.monotonic() < deadline:
        assert session.pump(timeout=1.0), session.status.message
    session.stop()
    status = session.run_blocking()
    assert status.state == "stopped", status.message
    assert 2 <= status.iteration < 400
    assert sphere.data is not original and len(sphere.data.vertices) == len(original.vertices)
    assert session.worker.returncode == 0
    assert sphere.data.materials[0] is not None


def test_killed_worker_is_reported_and_the_scene_stays_consistent(
    bpy, scene, session_module, worker
):
    scene.clipmesh.iterations, scene.clipmesh.update_every = 400, 1
    sphere, plane = _sphere(bpy, level=0), _textured_plane(bpy)
    original, before_plane = sphere.data, _mesh_state(plane.data)
    session = session_module.Session.start(bpy.context, [sphere, plane], worker)
    deadline = time.monotonic() + 120
    while session.status.iteration < 1 and time.monotonic() < deadline:
        assert session.pump(timeout=1.0), session.status.message
    os.kill(session.worker.pid, signal.SIGKILL)
    status = session.run_blocking()
    assert status.state == "failed"
    assert "exited" in status.message
    assert session_module.active_session() is None
    # The partial result is whole: the last update's vertices on the new topology.
    assert sphere.data is not original
    assert len(sphere.data.vertices) == len(original.vertices)
    assert _mesh_state(plane.data) == before_plane
    assert _restore(bpy, sphere) == {"FINISHED"}
    assert sphere.data == original


@pytest.mark.parametrize(
    ("case", "reason"),
    [
        ("truncated", "truncated"),
        ("oversized", "over the limit"),
        ("wrong_dtype", "complex128"),
        ("bad_json", "JSON"),
    ],
)
def test_malformed_frames_are_refused_with_a_clear_error(
    bpy, scene, session_module, worker, worker_python, tmp_path, case, reason
):
    sphere = _sphere(bpy, level=0)
    original = sphere.data
    worker.python = fake_worker.launcher(tmp_path, worker_python, case)
    session, status = _run(session_module, bpy, [sphere], worker)
    assert status.state == "failed"
    assert "malformed frame" in status.message and reason in status.message, status.message
    assert sphere.data == original  # nothing arrived before the fault: nothing changed
    assert session.worker.returncode is not None


def test_objects_that_cannot_take_part_are_named_and_nothing_starts(
    bpy, scene, session_module, worker, monkeypatch
):
    import bmesh

    sphere = _sphere(bpy, level=0)
    # Three triangles on one edge: not manifold.
    mesh = bpy.data.meshes.new("fin")
    bm = bmesh.new()
    a, b = bm.verts.new((0, 0, 0)), bm.verts.new((1, 0, 0))
    for p in ((0, 1, 0), (0, -1, 0), (0, 0, 1)):
        bm.faces.new((a, b, bm.verts.new(p)))
    bm.to_mesh(mesh)
    bm.free()
    fin = bpy.data.objects.new("Fin", mesh)
    empty_mesh = bpy.data.objects.new("Loose Points", bpy.data.meshes.new("points"))
    empty_mesh.data.vertices.add(3)
    for obj in (fin, empty_mesh):
        scene.collection.objects.link(obj)

    started = []
    monkeypatch.setattr(session_module, "WorkerProcess", lambda *a, **k: started.append(a))
    with pytest.raises(session_module.SessionError) as error:
        session_module.Session.start(bpy.context, [sphere, fin, empty_mesh], worker)
    message = str(error.value)
    assert "'Fin'" in message and "manifold" in message
    assert "'Loose Points'" in message and "no faces" in message
    assert "'CLIP-Mesh Template'" not in message
    assert not started and session_module.active_session() is None


def test_a_second_generate_while_one_runs_is_refused(bpy, scene, session_module, worker):
    scene.clipmesh.iterations = 400
    sphere = _sphere(bpy, level=0)
    session = session_module.Session.start(bpy.context, [sphere], worker)
    try:
        with pytest.raises(session_module.SessionError, match="already running"):
            session_module.Session.start(bpy.context, [sphere], worker)
        assert not bpy.ops.clipmesh.generate.poll()
    finally:
        session.close()
    assert session.worker.returncode is not None


def test_loading_a_file_ends_the_worker(bpy, scene, session_module, worker, tmp_path):
    scene.clipmesh.iterations = 400
    sphere = _sphere(bpy, level=0)
    session = session_module.Session.start(bpy.context, [sphere], worker)
    path = tmp_path / "other.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert session.worker.returncode is not None
    assert session_module.active_session() is None


def test_unregister_ends_the_worker(bpy, scene, extension, session_module, worker):
    scene.clipmesh.iterations = 400
    sphere = _sphere(bpy, level=0)
    session = session_module.Session.start(bpy.context, [sphere], worker)
    extension.unregister()
    try:
        assert session.worker.returncode is not None
    finally:
        extension.register()


def test_a_worker_python_without_torch_says_how_to_fix_it(
    bpy, scene, session_module, worker, tmp_path, monkeypatch
):
    # A `torch` that cannot be imported, ahead of the real one on the worker's path: the worker
    # Python of a user who has not installed the dependencies yet.
    fake = tmp_path / "no-torch" / "torch"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(
        "raise ModuleNotFoundError(\"No module named 'torch'\", name='torch')\n"
    )
    monkeypatch.setenv("PYTHONPATH", str(fake.parent))
    sphere = _sphere(bpy, level=0)
    original = sphere.data
    _, status = _run(session_module, bpy, [sphere], worker)
    assert status.state == "failed"
    assert "'torch'" in status.message and "Install Dependencies" in status.message
    assert "Traceback" not in status.message and "Last worker log lines" not in status.message
    assert sphere.data == original
