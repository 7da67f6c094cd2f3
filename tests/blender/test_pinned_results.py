"""The results of one fixed scene, pinned bit for bit: what a refactor of the path from the
scene to the optimizer must leave exactly as it was.

The scene holds every kind of object the path treats differently: an optimized sphere (all
parts, its own prompt, level 1, moved and scaled), a texture-only cube (scaled unevenly:
its vertices take the local -> world path without being trained), a frozen plane with an
image texture and a frozen cone with a plain material colour (the two fallbacks of a frozen
object's colour). The run is the real worker on the tiny random CLIP, deterministic (the
Config default), 2 torch threads.

Locations are dyadic numbers and scales powers of two, with no rotation, so that every
transform is exact in binary. Before issue 14 Blender sent world-space vertices and the
worker solved them back to local space, which rounds vertices by up to one float32 ulp
under most other transforms; that solve was the one change of results the refactor made, and
on this scene it is exact, so the digests made before the refactor held through it. Issue 16
changed the results on purpose (Blender's normals and MikkTSpace tangents in the renderer, the
exported maps filled) and pinned them again, on an AVX2 machine: the AVX512 digests of before
could not be remade there and were dropped. The paper's views changed them once more, on
purpose: the run takes the draft preset, which shares the paper preset's views, and those
became the reference implementation's (its integer focal length's lens, its backgrounds); the
digests were made again from that code, on the same AVX2 machine kind.

The pins are SHA-256 digests of the arrays Blender holds after the run (result vertices, the
albedo and normal pixels), keyed by what makes float results differ between machines: the
torch version and the CPU kernels it dispatches to. Where the key is not in the table the
digests cannot be compared, and the test says so and skips; regenerate a key with
``CLIPMESH_PIN_WRITE=1`` only for a change that means to alter results.
"""

import hashlib
import importlib
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scenes import color_material, small_run_scene, textured_floor

EXT_NAME = "clipmesh_extension_pinned_test"
REGISTER = True
PINS = Path(__file__).resolve().parents[1] / "data" / "pinned_results.json"

pytestmark = pytest.mark.blender


def _machine_key(worker_python: str) -> str:
    code = "import torch; print(torch.__version__, torch.backends.cpu.get_cpu_capability())"
    out = subprocess.run(
        [worker_python, "-c", code], capture_output=True, text=True, timeout=300, check=True
    )
    return " ".join(out.stdout.split())


def _digest(array: np.ndarray) -> str:
    array = np.ascontiguousarray(array, dtype=np.float32)
    return hashlib.sha256(array.tobytes()).hexdigest()


def _pixels(image) -> np.ndarray:
    values = np.empty(len(image.pixels), dtype=np.float32)
    image.pixels.foreach_get(values)
    return values


def _positions(mesh) -> np.ndarray:
    values = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", values)
    return values


def _build_scene(bpy, tiny_model):
    small_run_scene(bpy, tiny_model, "a red cube on a floor", update_every=3, seed=7)

    bpy.ops.clipmesh.add_template()
    sphere = bpy.context.view_layer.objects.active
    sphere.name = "Sphere"
    sphere.location, sphere.scale = (0.5, 0.25, 0.125), (2.0, 2.0, 2.0)
    sphere.clipmesh.level, sphere.clipmesh.prompt = 1, "a red ball"

    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(-1.5, 0.25, 0.0))
    cube = bpy.context.view_layer.objects.active
    cube.name = "Cube"
    cube.scale = (0.5, 2.0, 1.0)
    cube.clipmesh.train_shape = cube.clipmesh.train_normal = False

    plane = textured_floor(bpy, size=5.0, z=-1.25)

    bpy.ops.mesh.primitive_cone_add(vertices=12, location=(1.75, -1.0, -0.5))
    cone = bpy.context.view_layer.objects.active
    cone.name = "Cone"
    cone.data.materials.append(color_material(bpy, "paint", (0.05, 0.4, 0.8, 1.0)))
    cone.clipmesh.role = "FROZEN"
    return [sphere, cube, plane, cone]


def _results(bpy, objects) -> dict:
    digests = {}
    for obj in objects:
        if obj.clipmesh.role == "FROZEN":
            continue
        digests[f"{obj.name}.vertices"] = _digest(_positions(obj.data))
        for node in obj.data.materials[0].node_tree.nodes:
            if node.type == "TEX_IMAGE":
                digests[f"{obj.name}.{node.name.lower()}"] = _digest(_pixels(node.image))
    return digests


def test_a_mixed_scene_gives_the_pinned_results(bpy, extension, tiny_model, worker_python):
    session = importlib.import_module(EXT_NAME + ".clipmesh_addon.session")
    worker_env = importlib.import_module(EXT_NAME + ".clipmesh_addon.worker_env")
    objects = _build_scene(bpy, tiny_model)
    worker = worker_env.WorkerSettings(
        python=worker_python, cache_dir="", offline=True, site_packages=""
    )
    threads = {"OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2"}
    saved = {k: os.environ.get(k) for k in threads}
    os.environ.update(threads)
    try:
        run = session.Session.start(bpy.context, objects, worker)
        status = run.run_blocking()
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        session.shutdown()
    assert status.state == "finished", status.message
    digests = _results(bpy, objects)
    assert sorted(digests) == [
        "Cube.albedo",
        "Cube.normal",
        "Cube.vertices",
        "Sphere.albedo",
        "Sphere.normal",
        "Sphere.vertices",
    ]

    key = _machine_key(worker_python)
    pins = json.loads(PINS.read_text()) if PINS.exists() else {}
    if os.environ.get("CLIPMESH_PIN_WRITE") == "1":
        pins[key] = digests
        PINS.write_text(json.dumps(pins, indent=2, sort_keys=True) + "\n")
    if key not in pins:
        pytest.skip(f"no pinned results for {key!r} (pinned: {sorted(pins)})")
    assert digests == pins[key]
