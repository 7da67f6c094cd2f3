"""How long applying one worker ``update`` takes on Blender's main thread; prints one JSON object.

    .venv/bin/python tools/bench_blender_apply.py [--vertices 40000] [--map-res 1024] [--repeats 20]
    blender --background --python tools/bench_blender_apply.py -- [same options]

Loads the repository as an extension package with the extension's own loader
(``scripts/extension_loader.py``), registers it, builds a result object the way a run does
(``clipmesh_addon.result_objects``: a new mesh with the rendered topology, the result material
and its two images) and times writing one update onto it: the vertex positions and both maps.
Any interpreter with the bpy module runs it (the .venv's bpy 5.0, the 4.2 environment's, or
Blender itself); it needs bpy and numpy only. A benchmark, not part of the extension: the
extension zip leaves tools/ out.

Only the main-thread cost is measured: the viewport's GPU upload of the changed mesh and
images happens at the next redraw, not here.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import statistics
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np

try:
    import bpy
except ModuleNotFoundError as missing:
    raise SystemExit(
        f"error: this benchmark needs the bpy module, which {sys.executable} lacks; run it with "
        "the project's environment (.venv/bin/python, bpy from the test extras), Blender's "
        "--python, or an interpreter with the bpy wheel matching your Blender"
    ) from missing

_SCRIPTS = str(Path(__file__).resolve().parents[1] / "scripts")
if _SCRIPTS not in sys.path:
    sys.path.insert(0, _SCRIPTS)

import extension_loader  # noqa: E402

# Any name but the engine's "clipmesh" (Blender itself uses "bl_ext.<repo>.clipmesh").
PACKAGE = "clipmesh_apply_benchmark"
# The per-update budget of the viewport preview (docs/METHOD.md, "Worker protocol": updates
# applied from a timer).
BUDGET_MS = 15.0


def grid_mesh(side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ``side`` x ``side`` vertex grid over the unit square, two triangles per cell.

    Returns:
        (vertices [side^2,3] float32 in the z = 0 plane, faces [2(side-1)^2,3] int32,
        uvs [side^2,2] float32 equal to the x, y positions); uv_faces are the faces.
    """
    t = np.linspace(0.0, 1.0, side, dtype=np.float32)
    x, y = np.meshgrid(t, t, indexing="xy")
    uvs = np.column_stack([x.ravel(), y.ravel()]).astype(np.float32)
    vertices = np.column_stack([uvs, np.zeros(side * side, np.float32)])
    i, j = np.meshgrid(np.arange(side - 1), np.arange(side - 1), indexing="xy")
    a = (j * side + i).ravel()
    b, c, d = a + 1, a + side + 1, a + side
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return vertices, faces.astype(np.int32), uvs


def _stats(samples: list[float]) -> dict:
    ms = sorted(s * 1e3 for s in samples)
    p90 = ms[min(len(ms) - 1, math.ceil(0.9 * len(ms)) - 1)]
    return {
        "median": round(statistics.median(ms), 3),
        "min": round(ms[0], 3),
        "p90": round(p90, 3),
        "max": round(ms[-1], 3),
    }


def measure(
    ro: ModuleType, vertices: int = 40000, map_res: int = 1024, repeats: int = 20, seed: int = 0
) -> dict:
    """Time applying one update (``set_vertices`` + two ``set_pixels``) in the current bpy.

    ``ro`` is the registered extension's ``clipmesh_addon.result_objects``. Builds a grid mesh
    of about ``vertices`` vertices (the nearest square) and ``map_res``^2 albedo and normal maps,
    applies ``repeats`` updates cycling through three precomputed states (after one warm-up),
    and removes everything it made. For comparison, in the same run: the same positions
    through ``vertices.foreach_set("co")``, and the albedo written into a float image.

    Returns:
        A JSON-ready dict: ``apply_ms`` (median of the whole update), its ``apply_stats``
        (median, min, p90, max), the medians of the parts (``vertices_ms``, ``albedo_ms``,
        ``normal_ms``), the one-off ``attach_ms`` (topology), ``material_ms`` and ``pack_ms``,
        the comparisons, sizes and the bpy version.
    """
    if not hasattr(bpy.types.Object, "clipmesh"):
        raise RuntimeError("register the extension first: Object.clipmesh is missing")
    side = max(2, round(math.sqrt(vertices)))
    positions, faces, uvs = grid_mesh(side)
    rng = np.random.default_rng(seed)
    states = [
        (
            positions + rng.normal(0.0, 0.01, positions.shape).astype(np.float32),
            rng.random((map_res, map_res, 4), dtype=np.float32),
            rng.random((map_res, map_res, 4), dtype=np.float32),
        )
        for _ in range(3)
    ]

    user_mesh = bpy.data.meshes.new("CLIP-Mesh apply benchmark")
    obj = bpy.data.objects.new("CLIP-Mesh apply benchmark", user_mesh)
    bpy.context.scene.collection.objects.link(obj)
    float_image = None
    try:
        start = time.perf_counter()
        mesh = ro.attach_result_mesh(obj, faces, uvs, faces, positions)
        attach_s = time.perf_counter() - start
        start = time.perf_counter()
        material, albedo, normal = ro.create_result_material(obj.name, map_res, map_res)
        ro.assign_result_material(obj, material)
        material_s = time.perf_counter() - start

        parts = {"vertices": [], "albedo": [], "normal": [], "apply": []}
        for k in range(repeats + 1):
            verts, albedo_px, normal_px = states[k % len(states)]
            t0 = time.perf_counter()
            ro.set_vertices(mesh, verts)
            t1 = time.perf_counter()
            ro.set_pixels(albedo, albedo_px)
            t2 = time.perf_counter()
            ro.set_pixels(normal, normal_px)
            t3 = time.perf_counter()
            if k == 0:
                continue  # warm-up
            parts["vertices"].append(t1 - t0)
            parts["albedo"].append(t2 - t1)
            parts["normal"].append(t3 - t2)
            parts["apply"].append(t3 - t0)

        start = time.perf_counter()
        ro.pack_images(albedo, normal)
        pack_s = time.perf_counter() - start

        # The obvious alternatives, same data, same run.
        co_samples, float_samples = [], []
        float_image = bpy.data.images.new(
            "CLIP-Mesh apply benchmark float", map_res, map_res, alpha=True, float_buffer=True
        )
        for k in range(repeats + 1):
            verts, albedo_px, _ = states[k % len(states)]
            t0 = time.perf_counter()
            mesh.vertices.foreach_set("co", verts.reshape(-1))
            mesh.update()
            t1 = time.perf_counter()
            ro.set_pixels(float_image, albedo_px)
            t2 = time.perf_counter()
            if k:
                co_samples.append(t1 - t0)
                float_samples.append(t2 - t1)
    finally:
        ro.restore_original(obj)
        bpy.data.objects.remove(obj)
        bpy.data.meshes.remove(user_mesh)
        if float_image is not None:
            bpy.data.images.remove(float_image)

    apply = _stats(parts["apply"])
    vertices_ms = _stats(parts["vertices"])["median"]
    co_ms = _stats(co_samples)["median"]
    return {
        "benchmark": "blender-apply",
        "bpy_version": bpy.app.version_string,
        "vertices": side * side,
        "faces": len(faces),
        "map_res": map_res,
        "repeats": repeats,
        "apply_ms": apply["median"],
        "apply_stats": apply,
        "vertices_ms": vertices_ms,
        "albedo_ms": _stats(parts["albedo"])["median"],
        "normal_ms": _stats(parts["normal"])["median"],
        "budget_ms": BUDGET_MS,
        "within_budget": apply["median"] <= BUDGET_MS,
        "attach_ms": round(attach_s * 1e3, 3),
        "material_ms": round(material_s * 1e3, 3),
        "pack_ms": round(pack_s * 1e3, 3),
        "vertices_co_path_ms": co_ms,
        "position_attribute_speedup": round(co_ms / max(vertices_ms, 1e-6), 1),
        "albedo_float_image_ms": _stats(float_samples)["median"],
    }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="bench_blender_apply.py", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--vertices", type=int, default=40000)
    parser.add_argument("--map-res", type=int, default=1024, help="albedo and normal map size")
    parser.add_argument("--repeats", type=int, default=20)
    # Blender passes a script's own arguments after "--"; plain Python passes them directly.
    args = parser.parse_args(argv[argv.index("--") + 1 :] if "--" in argv else argv[1:])
    extension = extension_loader.load_extension(extension_loader.ROOT, PACKAGE)
    extension.register()
    try:
        result_objects = importlib.import_module(PACKAGE + ".clipmesh_addon.result_objects")
        result = measure(result_objects, args.vertices, args.map_res, args.repeats)
    finally:
        # The bpy 4.2 module crashes at exit when an extension is left registered.
        extension.unregister()
    # bpy may print to stdout itself: the result is the last line.
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
