"""scripts/generate.py: a whole headless run with plain Python and the bpy module.

The script runs in a subprocess of this interpreter (the bpy module), with the tiny model and
the main environment's worker; its .blend is read back here and its .glb re-imported with
Blender's own glTF importer, the reference for what a game engine would load.
"""

import subprocess
import sys

import numpy as np
import pytest
from extension import ROOT

EXT_NAME = "clipmesh_extension_headless_test"
REGISTER = True
pytestmark = [pytest.mark.blender, pytest.mark.slow]


@pytest.fixture
def scene_file(bpy, tmp_path):
    """A .blend with a sphere to optimize and a cube for context."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=16, ring_count=8, location=(0, 0, 0.5))
    bpy.context.view_layer.objects.active.name = "Ball"
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0, 0, -1))
    bpy.context.view_layer.objects.active.name = "Stand"
    path = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def _generate(scene_file, tiny_model, worker_python, tmp_path, *extra):
    command = [
        sys.executable,
        str(ROOT / "scripts" / "generate.py"),
        "--scene", str(scene_file),
        "--prompt", "a red ball",
        "--iterations", "4", "--batch", "2", "--render-res", "32", "--texture-res", "16",
        "--preview-every", "2", "--device", "cpu",
        "--clip", tiny_model,
        "--python", worker_python,
        "--offline",
        *extra,
    ]  # fmt: skip
    return subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path)


def test_headless_run_writes_the_blend_and_a_glb_blender_reads_back(
    bpy, extension, scene_file, tiny_model, worker_python, tmp_path
):
    out, glb = tmp_path / "out" / "result.blend", tmp_path / "out" / "result.glb"
    preview = tmp_path / "out" / "result.png"
    result = _generate(
        scene_file, tiny_model, worker_python, tmp_path,
        "--objects", "Ball", "--frozen", "Stand", "--out", str(out), "--glb", str(glb),
        "--preview", str(preview),
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Finished after 4 iterations" in result.stdout
    assert out.is_file() and glb.is_file()

    image = bpy.data.images.load(str(preview))
    assert tuple(image.size) == (256, 256)
    rgb = np.empty(256 * 256 * 4, np.float32)
    image.pixels.foreach_get(rgb)
    rgb = rgb.reshape(256, 256, 4)[..., :3]
    background = rgb[-1, 0]  # the top-left corner: the grey world
    assert (np.abs(rgb - background).max(-1) > 0.05).mean() > 0.05  # the objects are in view

    bpy.ops.wm.open_mainfile(filepath=str(out))
    ball = bpy.data.objects["Ball"]
    assert ball.clipmesh.original_mesh is not None and ball.data != ball.clipmesh.original_mesh
    vertices = len(ball.data.vertices)
    images = {n.image.name for n in ball.data.materials[0].node_tree.nodes if n.type == "TEX_IMAGE"}
    assert len(images) == 2
    assert all(bpy.data.images[name].packed_file is not None for name in images)
    stand = bpy.data.objects["Stand"]
    assert stand.clipmesh.original_mesh is None and len(stand.data.vertices) == 8

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(glb), merge_vertices=True)
    imported = [o for o in bpy.data.objects if o.type == "MESH"]
    assert [o.name for o in imported] == ["Ball"]
    assert len(imported[0].data.vertices) == vertices
    material = imported[0].data.materials[0]
    nodes = material.node_tree.nodes
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    assert bsdf.inputs["Base Color"].is_linked
    normal_map = bsdf.inputs["Normal"].links[0].from_node
    assert normal_map.type == "NORMAL_MAP"
    textures = [n.image for n in nodes if n.type == "TEX_IMAGE"]
    assert len(textures) == 2 and all(t.size[0] == 16 for t in textures)
    pixels = np.empty(16 * 16 * 4, np.float32)
    textures[0].pixels.foreach_get(pixels)
    assert pixels.reshape(-1, 4)[:, :3].std() > 1e-3  # a real texture, not a blank


def test_headless_run_names_a_missing_object_and_exits_2(
    scene_file, tiny_model, worker_python, tmp_path
):
    result = _generate(
        scene_file, tiny_model, worker_python, tmp_path,
        "--objects", "Nope", "--out", str(tmp_path / "x.blend"),
    )  # fmt: skip
    assert result.returncode == 2
    assert "'Nope'" in result.stderr
    assert not (tmp_path / "x.blend").exists()


def test_headless_failure_exits_nonzero_with_the_reason(
    scene_file, tiny_model, worker_python, tmp_path
):
    result = _generate(
        scene_file, "local-dir:" + str(tmp_path / "no-such-model"), worker_python, tmp_path,
        "--objects", "Ball", "--out", str(tmp_path / "x.blend"),
    )  # fmt: skip
    assert result.returncode == 1, result.stdout + result.stderr
    assert "Generation failed" in result.stderr and "no-such-model" in result.stderr
