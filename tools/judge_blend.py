"""Name what a .blend's optimized objects look like, as the end-to-end judge does.

    .venv/bin/python tools/judge_blend.py out/demo/demo.blend [--top 3]

Opens the file with the ``bpy`` module, reads each object whose CLIP-Mesh role is Optimize
(its evaluated mesh in world space, its UVs and its material's base-colour image) through the
extension's own ``scene_arrays``, and ranks the 54 captions of the offline vocabulary with
``offline-shapes-eval`` on renders from the held-out pose (``clipmesh.eval.judges``: 45 deg
elevation, 8 azimuths, 3 radii). ``make demo-check`` runs it on the demo's output. A tool, not
part of the extension: it needs bpy and torch in one interpreter (the project's .venv).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import bpy
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

import extension_loader  # noqa: E402

from clipmesh.eval.judges import CaptionJudge  # noqa: E402
from clipmesh.geometry import vertex_normals  # noqa: E402
from clipmesh.optim.loop import ObjectResult  # noqa: E402
from clipmesh.scene import Scene, SceneObject  # noqa: E402


def load_extension():
    """The repository's extension package, registered (its property groups are needed)."""
    module = extension_loader.load_extension(ROOT, "clipmesh_judge")
    module.register()
    return module


def optimized_objects(extension) -> list[tuple[SceneObject, ObjectResult]]:
    """(scene object, result) in world space for every object whose role is Optimize."""
    scene_arrays = extension.clipmesh_addon.scene_arrays
    depsgraph = bpy.context.evaluated_depsgraph_get()
    out = []
    for obj in bpy.context.scene.objects:
        if obj.type != "MESH" or obj.clipmesh.role != "OPTIMIZE":
            continue
        arrays = scene_arrays.object_arrays(obj, depsgraph)
        albedo = scene_arrays.base_color(obj)
        if not isinstance(albedo, np.ndarray) or arrays.uvs is None:
            raise SystemExit(f"{obj.name!r} has no base-colour image with UVs to judge")
        flat = np.broadcast_to(np.array([0.5, 0.5, 1.0]), (*albedo.shape[:2], 3))
        world = arrays.world_vertices()
        scene_object = SceneObject(obj.name, world, arrays.triangles, arrays.uvs, arrays.uv_faces)
        normals = vertex_normals(world, arrays.triangles)
        result = ObjectResult(
            obj.name,
            world,
            normals,
            arrays.triangles,
            arrays.uvs,
            arrays.uv_faces,
            world,
            np.asarray(albedo, dtype=np.float64),
            flat,
        )
        out.append((scene_object, result))
    return out


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="judge_blend.py", description=__doc__.split("\n")[0])
    parser.add_argument("blend", type=Path)
    parser.add_argument("--top", type=int, default=3, help="captions to list per object")
    args = parser.parse_args(argv)
    bpy.ops.wm.open_mainfile(filepath=str(args.blend.resolve()))
    extension = load_extension()
    try:
        pairs = optimized_objects(extension)
        if not pairs:
            print(f"error: no optimized object in {args.blend}", file=sys.stderr)
            return 2
        judge = CaptionJudge()
        for scene_object, result in pairs:
            scores = judge.scores(Scene([scene_object], "judged"), result)
            best = np.argsort(-scores)[: args.top]
            ranked = ", ".join(f"{judge.captions[i]} ({scores[i]:.3f})" for i in best)
            print(f"{scene_object.name}: {ranked}")
    finally:
        extension.unregister()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
