"""How long applying one worker ``update`` takes on Blender's main thread (bpy and numpy only).

:func:`measure` builds a result object the way a run does (``result_objects``: a new mesh with
the rendered topology, the result material and its two images) and times writing one update
onto it: the vertex positions and both maps. ``clipmesh.bench.blender_apply`` runs it in a
fresh interpreter (``python -m clipmesh.bench blender-apply --json``).

Only the main-thread cost is measured: the viewport's GPU upload of the changed mesh and
images happens at the next redraw, not here.
"""

from __future__ import annotations

import math
import statistics
import time

import bpy
import numpy as np

from . import result_objects as ro

__all__ = ["grid_mesh", "measure"]

# The per-update budget of the viewport preview (DESIGN: updates applied from a timer).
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


def measure(vertices: int = 40000, map_res: int = 1024, repeats: int = 20, seed: int = 0) -> dict:
    """Time applying one update (``set_vertices`` + two ``set_pixels``) in the current bpy.

    Needs the extension registered (``Object.clipmesh``). Builds a grid mesh of about
    ``vertices`` vertices (the nearest square) and ``map_res``^2 albedo and normal maps, applies
    ``repeats`` updates cycling through three precomputed states (after one warm-up), and
    removes everything it made. For comparison, in the same run: the same positions through
    ``vertices.foreach_set("co")``, and the albedo written into a float image.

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
