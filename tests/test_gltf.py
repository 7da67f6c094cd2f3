"""Our .glb writer (clipmesh/io/gltf.py, through clipmesh.io.export.write_object): valid for
the Khronos validator in every alpha mode, glTF's axes and UV convention, vertices split per
tangent group, and what Blender's own importer reads back (positions, UVs, its own MikkTSpace
tangents, the images)."""

import io

import numpy as np
import pytest
from glb import Y_UP_TO_Z_UP, read_glb
from gltf_validator import assert_valid
from PIL import Image

from clipmesh.geometry import uv_sphere
from clipmesh.io.alpha import AlphaMode
from clipmesh.io.export import write_object
from clipmesh.io.gltf import GltfMesh, glb_bytes, split_vertices

#: Per face corner, our tangents and Blender's agree within this (degrees).
TANGENT_DEGREES = 0.5

# An octahedron whose UVs are random per face corner, every other face mirrored (both
# bitangent signs); no two corners share a UV point.
OCTA_VERTICES = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64
) * np.array([0.5, 0.75, 1.25])
OCTA_FACES = np.array(
    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
)


def _mesh(name: str):
    """(vertices, faces, uvs, uv_faces) of a test mesh: "sphere" (a UV sphere with its seam
    and poles) or "octahedron"."""
    if name == "sphere":
        sphere = uv_sphere(12, 8)
        return sphere.vertices, sphere.faces, sphere.uvs, sphere.uv_faces
    uvs = np.random.default_rng(3).uniform(0.05, 0.95, (8, 3, 2))
    # Mirror every other face's UV triangle (u -> 1 - u): its bitangent sign flips.
    uvs[1::2, :, 0] = 1.0 - uvs[1::2, :, 0]
    return OCTA_VERTICES, OCTA_FACES, uvs.reshape(24, 2), np.arange(24).reshape(8, 3)


def _maps(alpha: float | None) -> tuple[np.ndarray, np.ndarray]:
    """An 8x8 albedo (alpha ``alpha`` everywhere, or random in [0.2, 1] for None) and normal
    map."""
    rng = np.random.default_rng(7)
    albedo = rng.uniform(0, 1, (8, 8, 4))
    albedo[..., 3] = rng.uniform(0.2, 1.0, (8, 8)) if alpha is None else alpha
    return albedo, rng.uniform(0, 1, (8, 8, 3))


def _write(folder, mesh="sphere", alpha=None, option="auto"):
    vertices, faces, uvs, uv_faces = _mesh(mesh)
    albedo, normal = _maps(alpha)
    return write_object(
        folder,
        mesh,
        vertices,
        faces,
        uvs,
        uv_faces,
        albedo,
        normal,
        alpha=option,
        glb=True,
    )


@pytest.mark.parametrize(
    ("alpha", "option", "mode", "double_sided"),
    [(1.0, "auto", "OPAQUE", False), (None, "auto", "MASK", True), (None, "blend", "BLEND", True)],
)
def test_the_glb_is_valid_in_every_alpha_mode(tmp_path, alpha, option, mode, double_sided):
    paths = _write(tmp_path, alpha=alpha, option=option)
    report = assert_valid(paths["glb"])
    assert report.counts == {"error": 0, "warning": 0, "info": 0, "hint": 0}, report.describe()
    doc = read_glb(paths["glb"]).doc
    (material,) = doc["materials"]
    assert material["alphaMode"] == mode
    assert material.get("alphaCutoff") == (0.5 if mode == "MASK" else None)
    assert material["doubleSided"] is double_sided  # the sphere is closed
    (primitive,) = doc["meshes"][0]["primitives"]
    assert set(primitive["attributes"]) == {"POSITION", "NORMAL", "TANGENT", "TEXCOORD_0"}


def test_the_maps_are_the_written_pngs(tmp_path):
    paths = _write(tmp_path)
    data = read_glb(paths["glb"])
    (material,) = data.doc["materials"]
    albedo = data.texture_image(material["pbrMetallicRoughness"]["baseColorTexture"])
    assert albedo == paths["albedo"].read_bytes()
    assert data.texture_image(material["normalTexture"]) == paths["normal"].read_bytes()
    with Image.open(io.BytesIO(albedo)) as picture:
        assert picture.mode == "RGBA"


def test_axes_uvs_and_tangent_signs_follow_gltf(tmp_path):
    # One triangle, written out by hand: Z up -> Y up is (x, y, z) -> (x, z, -y), v -> 1 - v,
    # the tangent rotates with the positions and keeps its sign.
    png = (tmp_path / "a.png").as_posix()
    Image.new("RGBA", (2, 2)).save(png)
    mesh = GltfMesh(
        name="tri",
        positions=np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.0, 1.0, 0.0]]),
        normals=np.array([[0.0, 0.0, 1.0]] * 3),
        tangents=np.array([[0.0, 1.0, 0.0, -1.0]] * 3),
        uvs=np.array([[0.0, 0.0], [1.0, 0.25], [0.0, 1.0]]),
        indices=np.array([[0, 1, 2]]),
        albedo_png=open(png, "rb").read(),
        normal_png=None,
        alpha=AlphaMode("OPAQUE"),
        double_sided=True,
    )
    path = tmp_path / "tri.glb"
    path.write_bytes(glb_bytes([mesh]))
    assert_valid(path)
    data = read_glb(path)
    (primitive,) = data.doc["meshes"][0]["primitives"]
    attributes = primitive["attributes"]
    positions = data.accessor(attributes["POSITION"])
    np.testing.assert_array_equal(positions[1], [1.0, 3.0, -2.0])
    assert data.doc["accessors"][attributes["POSITION"]]["max"] == [1.0, 3.0, 0.0]
    np.testing.assert_array_equal(data.accessor(attributes["NORMAL"])[0], [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(data.accessor(attributes["TANGENT"])[0], [0.0, 0.0, -1.0, -1.0])
    np.testing.assert_array_equal(data.accessor(attributes["TEXCOORD_0"])[1], [1.0, 0.75])
    assert data.doc["accessors"][primitive["indices"]]["componentType"] == 5123  # uint16
    assert data.accessor(primitive["indices"]).tolist() == [0, 1, 2]
    assert "normalTexture" not in data.doc["materials"][0]


def test_split_vertices_follows_the_groups_and_repairs_zero_vectors():
    positions = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    normals = np.array([[0.0, 0, 2], [0, 0, 1], [0, 0, 0]])
    uvs = np.array([[0.0, 0], [1, 0], [0, 1], [0.5, 0.5]])
    # Four groups: vertex 0 twice (two UV points, one mirrored), vertices 1 and 2.
    tangent = np.array([[3.0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0]])
    sign = np.array([[1.0], [-1.0], [1.0], [1.0]])
    index, vertex, uv = np.array([[0, 2, 3], [1, 3, 2]]), np.array([0, 0, 1, 2]), [0, 3, 1, 2]
    out_p, out_n, out_t, out_uv, out_i = split_vertices(
        positions, normals, uvs, tangent, sign, index, vertex, uv
    )
    np.testing.assert_array_equal(out_p, positions[vertex])
    np.testing.assert_array_equal(out_uv, uvs[uv])
    np.testing.assert_array_equal(out_i, index)
    np.testing.assert_allclose(np.linalg.norm(out_n, axis=1), 1.0)
    np.testing.assert_array_equal(out_n[3], [0.0, 0.0, 1.0])  # a zero normal becomes +Z
    np.testing.assert_allclose(np.linalg.norm(out_t[:, :3], axis=1), 1.0, rtol=1e-6)
    assert abs(out_t[2, :3] @ out_n[2]) < 1e-6  # a zero tangent: any one in the normal's plane
    np.testing.assert_array_equal(out_t[:, 3], [1.0, -1.0, 1.0, 1.0])


@pytest.mark.blender
@pytest.mark.parametrize("mesh", ["sphere", "octahedron"])
def test_blender_reads_back_our_positions_uvs_tangents_and_images(tmp_path, mesh):
    import bpy

    paths = _write(tmp_path, mesh=mesh)
    vertices, faces, uvs, uv_faces = _mesh(mesh)
    data = read_glb(paths["glb"])
    (primitive,) = data.doc["meshes"][0]["primitives"]
    tangent4 = data.accessor(primitive["attributes"]["TANGENT"])[
        data.accessor(primitive["indices"])
    ]

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(paths["glb"]))
    (obj,) = [o for o in bpy.data.objects if o.type == "MESH"]
    imported = obj.data
    imported.calc_tangents()
    count = len(imported.loops)
    assert count == faces.size and len(imported.polygons) == len(faces)
    corner = np.empty(count, np.int32)
    imported.loops.foreach_get("vertex_index", corner)
    positions = np.array([v.co[:] for v in imported.vertices])[corner]
    np.testing.assert_allclose(positions, vertices[faces].reshape(-1, 3), atol=1e-6)
    loop_uvs = np.empty(count * 2, np.float32)
    imported.uv_layers.active.data.foreach_get("uv", loop_uvs)
    np.testing.assert_allclose(loop_uvs.reshape(-1, 2), uvs[uv_faces].reshape(-1, 2), atol=1e-6)
    # Blender's own MikkTSpace on the mesh as it imported it (glTF's normals as its custom
    # normals) finds the tangents we wrote.
    tangents, signs = np.empty(count * 3, np.float32), np.empty(count, np.float32)
    imported.loops.foreach_get("tangent", tangents)
    imported.loops.foreach_get("bitangent_sign", signs)
    ours = tangent4[:, :3] @ Y_UP_TO_Z_UP.T
    cosine = (ours * tangents.reshape(-1, 3)).sum(1) / np.linalg.norm(ours, axis=1)
    assert np.degrees(np.arccos(np.clip(cosine, -1, 1))).max() <= TANGENT_DEGREES
    np.testing.assert_array_equal(signs, tangent4[:, 3])
    if mesh == "octahedron":
        assert set(signs.tolist()) == {-1.0, 1.0}  # both handednesses were exercised

    for key in ("albedo", "normal"):
        image = bpy.data.images[f"{mesh}_{key}"]  # the glTF's image names
        pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
        image.pixels.foreach_get(pixels)
        pixels = pixels.reshape(image.size[1], image.size[0], 4)[::-1]  # row 0 at the top
        with Image.open(paths[key]) as picture:
            expected = np.asarray(picture.convert("RGBA"), dtype=np.float64) / 255
        np.testing.assert_allclose(pixels, expected, atol=1e-6, err_msg=key)


def test_a_missing_validator_or_node_fails_saying_what_to_do(tmp_path, monkeypatch):
    import gltf_validator

    monkeypatch.setattr(gltf_validator, "PACKAGE", tmp_path / "none" / "package.json")
    with pytest.raises(pytest.fail.Exception, match=r"not installed .* run `make setup`"):
        gltf_validator.validate(tmp_path / "x.glb")
    monkeypatch.setattr(gltf_validator.shutil, "which", lambda _name: None)
    with pytest.raises(pytest.fail.Exception, match=r"needs Node\.js"):
        gltf_validator.validate(tmp_path / "x.glb")
