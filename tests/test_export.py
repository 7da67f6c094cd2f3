"""Writing results (clipmesh.io.export) and checkpoints (clipmesh.optim.checkpoint).

The references are independent of the code under test: Blender's own OBJ importer reads the
exported files back, PIL reads the PNGs, expected 8-bit values are written out by hand, and a
resumed optimizer and generator must continue exactly like the ones that never stopped.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from clipmesh.io import export
from clipmesh.io.export import (
    sanitize_name,
    write_json,
    write_object,
    write_png,
    write_preview_grid,
)
from clipmesh.optim.checkpoint import (
    CHECKPOINT_NAME,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)

# An octahedron whose UVs are cut per face (24 UV corners), so vertex and UV indices differ.
OCTA_VERTICES = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64
) * np.array([0.5, 0.75, 1.25])
OCTA_FACES = np.array(
    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
)


def _octahedron_uvs() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(3)
    uvs = rng.uniform(0.05, 0.95, (24, 2))
    return uvs, np.arange(24).reshape(8, 3)


def _maps(height: int = 8, width: int = 6) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    albedo = rng.uniform(0, 1, (height, width, 4))
    albedo[..., 3] = rng.uniform(0.2, 1.0, (height, width))  # non-trivial straight alpha
    normal = rng.uniform(0, 1, (height, width, 3))
    return albedo, normal


def _reference_uint8(x: np.ndarray) -> np.ndarray:
    """The conversion the brief specifies, written independently: round(255 x), clamped."""
    return np.clip(np.round(np.asarray(x, dtype=np.float64) * 255), 0, 255).astype(np.uint8)


def _write_octahedron(
    folder: Path, name: str = "shape", with_normal: bool = True, alpha: str = "blend"
) -> dict:
    """The octahedron with ``_maps()``; its alpha kept blended (as it is, the MTL's
    ``map_d``) unless asked: the alpha modes have tests of their own."""
    uvs, uv_faces = _octahedron_uvs()
    albedo, normal = _maps()
    return write_object(
        folder,
        name,
        OCTA_VERTICES,
        OCTA_FACES,
        uvs,
        uv_faces,
        albedo,
        normal if with_normal else None,
        None,
        alpha=alpha,
    )


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


# ---------------------------------------------------------------------------------------------
# Images


def test_png_round_trip_values_and_orientation(tmp_path):
    # Hand-written expectations: values near k/255 round to k, out-of-range values clamp, and
    # row 0 of the array is the top row of the PNG.
    image = np.zeros((3, 2, 4))
    image[0, 0] = [1.0, 0.0, 0.0, 1.0]  # top-left red, opaque
    image[0, 1] = [0.0, 1.0, 0.0, 0.5 + 1e-9]  # top-right green, 127.5 + tiny -> 128
    image[1, 0] = [(10 + 0.4) / 255, (10 - 0.4) / 255, (200 + 0.49) / 255, 0.25]
    image[1, 1] = [-0.3, 1.7, np.inf, -np.inf]  # clamped
    image[2, 0] = [0.0, 0.0, 1.0, 1.0]  # bottom-left blue
    image[2, 1] = [1.0, 1.0, 1.0, 0.0]  # bottom-right white, fully transparent (kept: straight)
    expected = np.array(
        [
            [[255, 0, 0, 255], [0, 255, 0, 128]],
            [[10, 10, 200, 64], [0, 255, 255, 0]],
            [[0, 0, 255, 255], [255, 255, 255, 0]],
        ],
        dtype=np.uint8,
    )
    path = write_png(tmp_path / "a.png", image)
    with Image.open(path) as picture:
        assert picture.mode == "RGBA"
        assert picture.size == (2, 3)  # (width, height)
        np.testing.assert_array_equal(np.asarray(picture), expected)

    rgb = write_png(tmp_path / "b.png", image[..., :3])
    with Image.open(rgb) as picture:
        assert picture.mode == "RGB"
        np.testing.assert_array_equal(np.asarray(picture), expected[..., :3])


def test_png_accepts_tensors_and_refuses_nan(tmp_path):
    values = torch.rand(4, 5, 3, requires_grad=True)
    path = write_png(tmp_path / "t.png", values * 1.0)  # non-leaf with grad: detached inside
    with Image.open(path) as picture:
        np.testing.assert_array_equal(np.asarray(picture), _reference_uint8(values.detach()))
    bad = np.full((2, 2, 3), 0.5)
    bad[1, 1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_png(tmp_path / "nan.png", bad)
    with pytest.raises(ValueError, match="shape"):
        write_png(tmp_path / "bad.png", np.zeros((2, 2, 2)))


def test_preview_grid_layout(tmp_path):
    colours = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1]], dtype=float)
    images = np.broadcast_to(colours[:, None, None, :], (5, 2, 3, 3))  # 5 tiles of 2x3

    def tiles(path, rows, columns):
        with Image.open(path) as picture:
            assert picture.mode == "RGB"
            grid = np.asarray(picture)
        assert grid.shape == (rows * 2, columns * 3, 3)
        return grid.reshape(rows, 2, columns, 3, 3).transpose(0, 2, 1, 3, 4).reshape(-1, 2, 3, 3)

    got = tiles(write_preview_grid(tmp_path / "g.png", images), rows=2, columns=3)
    np.testing.assert_array_equal(got[:5], _reference_uint8(images))
    np.testing.assert_array_equal(got[5], 0)  # padding is black
    got = tiles(write_preview_grid(tmp_path / "h.png", images, columns=2), rows=3, columns=2)
    np.testing.assert_array_equal(got[:5], _reference_uint8(images))
    got = tiles(write_preview_grid(tmp_path / "i.png", images, columns=9), rows=1, columns=5)
    np.testing.assert_array_equal(got, _reference_uint8(images))


# ---------------------------------------------------------------------------------------------
# Objects, names, JSON


def test_write_object_files_and_statements(tmp_path):
    paths = _write_octahedron(tmp_path)
    assert set(paths) == {"obj", "mtl", "albedo", "normal"}
    assert {p.name for p in tmp_path.iterdir()} == {
        "shape.obj",
        "shape.mtl",
        "shape_albedo.png",
        "shape_normal.png",
    }
    obj_lines = paths["obj"].read_text().splitlines()
    assert "mtllib shape.mtl" in obj_lines
    assert "usemtl shape" in obj_lines
    assert sum(line.startswith("f ") for line in obj_lines) == 8
    mtl = paths["mtl"].read_text().splitlines()
    for statement in (
        "newmtl shape",
        "Kd 1 1 1",
        "map_Kd shape_albedo.png",
        "map_d shape_albedo.png",
        "map_Bump -bm 1 shape_normal.png",
    ):
        assert statement in mtl
    albedo, normal = _maps()
    with Image.open(paths["albedo"]) as picture:
        assert picture.mode == "RGBA"
        np.testing.assert_array_equal(np.asarray(picture), _reference_uint8(albedo))
    with Image.open(paths["normal"]) as picture:
        assert picture.mode == "RGB"
        np.testing.assert_array_equal(np.asarray(picture), _reference_uint8(normal))
    if os.name == "posix":  # results get open()'s permissions, not mkstemp's private 0600
        umask = os.umask(0)
        os.umask(umask)
        for key in ("obj", "mtl", "albedo", "normal"):
            assert paths[key].stat().st_mode & 0o777 == 0o666 & ~umask, key

    # Without a normal map: no file, no statement.
    paths = _write_octahedron(tmp_path / "plain", with_normal=False)
    assert "normal" not in paths
    assert not any("map_Bump" in line for line in paths["mtl"].read_text().splitlines())


def _mtl_and_alpha(paths: dict) -> tuple[list[str], np.ndarray]:
    with Image.open(paths["albedo"]) as picture:
        alpha = np.asarray(picture)[..., 3]
    return paths["mtl"].read_text().splitlines(), alpha


def test_an_opaque_albedo_gets_no_map_d(tmp_path):
    uvs, uv_faces = _octahedron_uvs()
    albedo, _ = _maps()
    albedo[..., 3] = 0.995  # above 0.99 everywhere
    paths = write_object(
        tmp_path, "shape", OCTA_VERTICES, OCTA_FACES, uvs, uv_faces, albedo, alpha="auto"
    )
    mtl, alpha = _mtl_and_alpha(paths)
    assert "d 1" in mtl and not any(line.startswith("map_d") for line in mtl)
    assert "# alpha: opaque (no map_d)" in mtl
    np.testing.assert_array_equal(alpha, _reference_uint8(albedo[..., 3]))


def test_a_mask_binarizes_the_pngs_alpha_at_the_cutoff(tmp_path):
    # MTL has no alpha test and readers blend map_d: a 0/1 alpha blends as the mask draws.
    paths = _write_octahedron(tmp_path, alpha="auto")
    mtl, alpha = _mtl_and_alpha(paths)
    assert "map_d shape_albedo.png" in mtl and "d 1" in mtl
    albedo, _ = _maps()
    np.testing.assert_array_equal(alpha, np.where(albedo[..., 3] >= 0.5, 255, 0))
    with Image.open(paths["albedo"]) as picture:  # the colour stays as it was
        np.testing.assert_array_equal(
            np.asarray(picture)[..., :3], _reference_uint8(albedo)[..., :3]
        )


def test_blend_keeps_the_alpha_as_it_is(tmp_path):
    mtl, alpha = _mtl_and_alpha(_write_octahedron(tmp_path))  # the default: blend
    assert "map_d shape_albedo.png" in mtl and "# alpha: blended (map_d)" in mtl
    np.testing.assert_array_equal(alpha, _reference_uint8(_maps()[0][..., 3]))


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("chair", "chair"),
        ("a red chair", "a_red_chair"),
        ("../../etc/passwd", "etc_passwd"),
        ("C:\\x\\y", "C_x_y"),
        ("café", "cafe"),
        (".hidden", "hidden"),
        ("-rf", "rf"),
        ("CON", "_CON"),
        ("nul.txt", "_nul.txt"),
        ("", "object"),
        ("日本", "object"),
        ("x" * 300, "x" * 100),
    ],
)
def test_sanitize_name(name, expected):
    assert sanitize_name(name) == expected


def test_write_object_sanitizes_names(tmp_path):
    paths = _write_octahedron(tmp_path, name="my chair / v2: é")
    for path in paths.values():
        assert path.parent == tmp_path  # the name cannot escape the folder
    assert paths["obj"].name == "my_chair_v2_e.obj"
    assert "newmtl my_chair_v2_e" in paths["mtl"].read_text().splitlines()


def test_write_object_checks_shapes(tmp_path):
    uvs, uv_faces = _octahedron_uvs()
    albedo, _ = _maps()
    with pytest.raises(ValueError, match="albedo"):
        write_object(tmp_path, "x", OCTA_VERTICES, OCTA_FACES, uvs, uv_faces, albedo[..., :3])
    with pytest.raises(ValueError, match="out of range"):
        write_object(tmp_path, "x", OCTA_VERTICES, OCTA_FACES + 1, uvs, uv_faces, albedo)
    assert list(tmp_path.iterdir()) == []  # checks come before any file is written


def test_write_json(tmp_path):
    data = {"zeta": 1, "alpha": {"b": [1, 2.5], "a": "text"}, "path": Path("out/x"), "n": None}
    data["np"] = np.float32(0.5)
    path = write_json(tmp_path / "config.json", data)
    text = path.read_text()
    assert text.endswith("}\n")
    assert text.index('"alpha"') < text.index('"n"') < text.index('"zeta"')  # sorted keys
    assert '\n  "alpha": {\n    "a": "text",' in text  # indent 2, nested keys sorted too
    assert json.loads(text) == {
        "alpha": {"a": "text", "b": [1, 2.5]},
        "n": None,
        "np": 0.5,
        "path": os.path.join("out", "x"),
        "zeta": 1,
    }
    with pytest.raises(ValueError):
        write_json(tmp_path / "nan.json", {"x": float("nan")})
    assert not (tmp_path / "nan.json").exists()
    assert _leftovers(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# Atomicity: a failure part way leaves the previous good file and no temporary file


def test_png_failure_midway_keeps_previous_file(tmp_path, monkeypatch):
    path = write_png(tmp_path / "a.png", np.full((4, 4, 4), 0.25))
    good = path.read_bytes()

    def broken_save(self, fp, format=None, **params):  # writes a partial file, then fails
        fp.write(b"\x89PNG\r\n\x1a\n partial")
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        write_png(path, np.full((4, 4, 4), 0.75))
    assert path.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]


def test_json_failure_at_rename_keeps_previous_file(tmp_path, monkeypatch):
    path = write_json(tmp_path / "c.json", {"a": 1})
    good = path.read_bytes()

    def broken_replace(src, dst):
        raise OSError("rename failed")

    monkeypatch.setattr(export.os, "replace", broken_replace)
    with pytest.raises(OSError, match="rename failed"):
        write_json(path, {"a": 2})
    assert path.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["c.json"]


def test_object_failure_midway_keeps_previous_obj_and_mtl(tmp_path, monkeypatch):
    paths = _write_octahedron(tmp_path)
    before = {key: path.read_bytes() for key, path in paths.items()}
    real_save = Image.Image.save
    calls = []

    def save_then_fail(self, fp, format=None, **params):
        calls.append(1)
        if len(calls) == 2:  # the normal map, after the albedo went through
            fp.write(b"partial")
            raise OSError("disk full")
        return real_save(self, fp, format=format, **params)

    monkeypatch.setattr(Image.Image, "save", save_then_fail)
    uvs, uv_faces = _octahedron_uvs()
    albedo, normal = _maps()
    with pytest.raises(OSError, match="disk full"):
        write_object(
            tmp_path, "shape", OCTA_VERTICES * 2, OCTA_FACES, uvs, uv_faces, albedo, 1 - normal
        )
    # The OBJ, MTL and normal map are the previous complete files; the albedo, written first,
    # is the new complete one. Nothing half-written, nothing temporary.
    for key in ("obj", "mtl", "normal"):
        assert paths[key].read_bytes() == before[key], key
    assert _leftovers(tmp_path) == []
    assert len(list(tmp_path.iterdir())) == 4


# ---------------------------------------------------------------------------------------------
# Blender's own OBJ importer as the reference reader


def _import_with_blender(obj_path: Path):
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.wm.obj_import(filepath=str(obj_path), forward_axis="Y", up_axis="Z")
    assert result == {"FINISHED"}
    objects = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    assert len(objects) == 1
    return bpy, objects[0]


def _pixels_top_down(image) -> np.ndarray:
    """Blender stores rows bottom-up as floats; return [H,W,4] with row 0 at the top, as uint8."""
    width, height = image.size
    values = np.empty(width * height * image.channels, dtype=np.float32)
    image.pixels.foreach_get(values)
    values = values.reshape(height, width, image.channels)[::-1]
    return np.round(values * 255).astype(np.uint8)


def _linked_from(tree, node, socket: str):
    """The (node, socket name) feeding input ``socket`` of ``node``, or None."""
    for link in tree.links:
        if link.to_node == node and link.to_socket.name == socket:
            return link.from_node, link.from_socket.name
    return None


@pytest.mark.blender
def test_blender_imports_geometry_uvs_and_material(tmp_path):
    paths = _write_octahedron(tmp_path)
    bpy, obj = _import_with_blender(paths["obj"])
    mesh = obj.data

    # Geometry: same counts, positions (no axis conversion with forward Y, up Z), triangles.
    assert len(mesh.vertices) == len(OCTA_VERTICES)
    assert len(mesh.polygons) == len(OCTA_FACES)
    positions = np.array([v.co[:] for v in mesh.vertices])
    np.testing.assert_allclose(positions, OCTA_VERTICES, atol=1e-6)
    np.testing.assert_array_equal([p.vertices[:] for p in mesh.polygons], OCTA_FACES)
    uvs, uv_faces = _octahedron_uvs()
    loop_uvs = np.array([d.uv[:] for d in mesh.uv_layers.active.data])
    np.testing.assert_allclose(loop_uvs, uvs[uv_faces].reshape(-1, 2), atol=1e-6)

    # Material: Principled BSDF with the albedo on Base Color and its alpha on Alpha.
    assert len(mesh.materials) == 1
    material = mesh.materials[0]
    assert material.name == "shape"
    tree = material.node_tree
    (bsdf,) = [n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"]
    albedo_ref, normal_ref = (np.asarray(Image.open(paths[k])) for k in ("albedo", "normal"))
    albedo, normal = _maps()
    np.testing.assert_array_equal(albedo_ref, _reference_uint8(albedo))

    base = _linked_from(tree, bsdf, "Base Color")
    assert base is not None and base[0].bl_idname == "ShaderNodeTexImage" and base[1] == "Color"
    image = base[0].image
    assert Path(bpy.path.abspath(image.filepath)).resolve() == paths["albedo"].resolve()
    np.testing.assert_array_equal(_pixels_top_down(image), albedo_ref)  # RGBA, straight alpha

    alpha = _linked_from(tree, bsdf, "Alpha")
    assert alpha is not None, "map_d should wire the texture's alpha to the BSDF"
    assert alpha[0].bl_idname == "ShaderNodeTexImage" and alpha[1] == "Alpha"
    assert alpha[0].image == image  # the same datablock: one image, its alpha channel

    # Normal map: Image Texture -> Normal Map (tangent space, strength 1) -> BSDF Normal.
    normal_link = _linked_from(tree, bsdf, "Normal")
    assert normal_link is not None, "map_Bump should wire a Normal Map node"
    normal_node = normal_link[0]
    assert normal_node.bl_idname == "ShaderNodeNormalMap"
    assert normal_node.space == "TANGENT"
    assert normal_node.inputs["Strength"].default_value == pytest.approx(1.0)
    source = _linked_from(tree, normal_node, "Color")
    assert source is not None and source[0].bl_idname == "ShaderNodeTexImage"
    normal_image = source[0].image
    assert Path(bpy.path.abspath(normal_image.filepath)).resolve() == paths["normal"].resolve()
    np.testing.assert_array_equal(_pixels_top_down(normal_image)[..., :3], normal_ref)
    np.testing.assert_array_equal(normal_ref, _reference_uint8(normal))
    # Found with bpy 5.0.1: the importer leaves the normal image in sRGB (no MTL statement sets
    # Non-Color), so it is not asserted here; see clipmesh/io/export.py.


@pytest.mark.blender
def test_blender_import_without_normal_map(tmp_path):
    paths = _write_octahedron(tmp_path, with_normal=False)
    _, obj = _import_with_blender(paths["obj"])
    tree = obj.data.materials[0].node_tree
    assert not [n for n in tree.nodes if n.bl_idname == "ShaderNodeNormalMap"]
    (bsdf,) = [n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"]
    assert _linked_from(tree, bsdf, "Alpha") is not None


@pytest.mark.blender
def test_blender_imports_an_opaque_material_without_alpha(tmp_path):
    uvs, uv_faces = _octahedron_uvs()
    albedo, _ = _maps()
    albedo[..., 3] = 1.0
    paths = write_object(tmp_path, "shape", OCTA_VERTICES, OCTA_FACES, uvs, uv_faces, albedo)
    _, obj = _import_with_blender(paths["obj"])
    tree = obj.data.materials[0].node_tree
    (bsdf,) = [n for n in tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled"]
    assert _linked_from(tree, bsdf, "Alpha") is None


# ---------------------------------------------------------------------------------------------
# Checkpoints


def _train(model, optimizer, steps, seed):
    data = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        x = torch.randn(4, 3, generator=data)
        optimizer.zero_grad()
        model(x).pow(2).mean().backward()
        optimizer.step()


def _assert_same(a, b, where="state"):
    assert type(a) is type(b), where
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            _assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_checkpoint_round_trip_resumes_exactly(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(model.parameters(), lr=0.01)
    _train(model, optimizer, steps=3, seed=1)
    generator = torch.Generator().manual_seed(1234)
    torch.rand(7, generator=generator)  # advance it, so the saved state is not the seed's
    state = {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "generator": generator.get_state(),
        "iteration": 3,
        "lambda_t": 29.9,
        "prompt": "a red chair",
        "nested": {"textures": [torch.rand(2, 2, 4, dtype=torch.float64), 2.5, None]},
        "half": torch.rand(3).half(),
        "size": torch.Size([2, 3]),
    }
    path = save_checkpoint(tmp_path / CHECKPOINT_NAME, state)
    assert _leftovers(tmp_path) == []
    loaded = load_checkpoint(path)
    _assert_same(state, loaded)

    # Resume: a fresh model, optimizer and generator continue exactly like the originals.
    resumed_model = torch.nn.Linear(3, 2)
    resumed_optimizer = torch.optim.Adam(resumed_model.parameters(), lr=0.5)
    resumed_model.load_state_dict(loaded["model"])
    resumed_optimizer.load_state_dict(loaded["optimizer"])
    resumed_generator = torch.Generator()
    resumed_generator.set_state(loaded["generator"])
    assert torch.equal(
        torch.rand(5, generator=resumed_generator), torch.rand(5, generator=generator)
    )
    _train(model, optimizer, steps=2, seed=2)
    _train(resumed_model, resumed_optimizer, steps=2, seed=2)
    for p, q in zip(model.parameters(), resumed_model.parameters(), strict=True):
        assert torch.equal(p, q)
    assert resumed_optimizer.param_groups[0]["lr"] == 0.01


def test_checkpoint_save_replaces_atomically(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / CHECKPOINT_NAME, {"iteration": 1, "x": torch.ones(3)})
    good = path.read_bytes()
    real_save = torch.save

    def save_then_fail(obj, f, *args, **kwargs):  # a partial write, then a crash
        real_save(obj, f, *args, **kwargs)
        f.truncate(10)
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", save_then_fail)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"iteration": 2, "x": torch.zeros(3)})
    assert path.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == [CHECKPOINT_NAME]
    assert load_checkpoint(path)["iteration"] == 1


def test_truncated_corrupt_or_missing_checkpoint_is_a_clear_error(tmp_path):
    path = save_checkpoint(tmp_path / "full.pt", {"x": torch.arange(1000.0), "iteration": 5})
    data = path.read_bytes()
    for cut in (0, 1, len(data) // 2, len(data) - 1):
        truncated = tmp_path / f"cut{cut}.pt"
        truncated.write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match=re.escape(str(truncated))) as caught:
            load_checkpoint(truncated)
        assert isinstance(caught.value, ValueError)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(os.urandom(4096))
    with pytest.raises(ValueError, match=re.escape(str(garbage))):
        load_checkpoint(garbage)
    with pytest.raises(ValueError, match=r"missing\.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    not_a_dict = tmp_path / "list.pt"
    torch.save([1, 2], not_a_dict)
    with pytest.raises(ValueError, match="not a checkpoint"):
        load_checkpoint(not_a_dict)


LOADED_CODE_RAN: list[str] = []


def _record_code_execution(tag: str) -> str:
    LOADED_CODE_RAN.append(tag)
    return tag


class Malicious:
    """Unpickling this calls a function: what weights_only=True loading must never do."""

    def __reduce__(self):
        return (_record_code_execution, ("ran",))


def test_checkpoint_with_arbitrary_objects_is_refused(tmp_path):
    # The file is written with torch.save directly: save_checkpoint refuses to write it at all.
    path = tmp_path / "evil.pt"
    torch.save({"iteration": 1, "payload": Malicious()}, path)
    LOADED_CODE_RAN.clear()
    with pytest.raises(CheckpointError, match=re.escape(str(path))):
        load_checkpoint(path)
    assert LOADED_CODE_RAN == [], "loading ran code from the file: weights_only is not in effect"

    with pytest.raises(TypeError, match="payload"):
        save_checkpoint(tmp_path / CHECKPOINT_NAME, {"payload": Malicious()})
    with pytest.raises(TypeError, match="numpy"):
        save_checkpoint(tmp_path / CHECKPOINT_NAME, {"lr": [np.float64(0.1)]})
    assert list(tmp_path.iterdir()) == [path]


def test_a_checkpoint_is_one_file_replaced_in_place(tmp_path):
    (tmp_path / f".{CHECKPOINT_NAME}.abc.tmp").write_bytes(b"partial")  # a killed save
    saved = save_checkpoint(tmp_path / CHECKPOINT_NAME, {"iteration": 10})
    assert saved == tmp_path / CHECKPOINT_NAME
    save_checkpoint(saved, {"iteration": 20})
    assert load_checkpoint(saved)["iteration"] == 20
    # Only the checkpoint and the killed save's leftover: no temporary file of ours stays.
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [CHECKPOINT_NAME, f".{CHECKPOINT_NAME}.abc.tmp"]
    )
