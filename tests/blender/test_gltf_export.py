"""The headless run's .glb (scripts/generate.py --glb, Blender's own exporter) is game-ready:
the Khronos validator finds no error and no warning in it, it carries MikkTSpace tangents, its
alpha mode is the one the albedo asks for (``clipmesh/io/alpha.py``), and Blender's own
importer reads back the same mesh, UVs, tangents and images.

Two small headless runs (the template sphere, 4 iterations of the tiny model, alpha near the
template's 0.85 everywhere: a mask), one with ``--alpha blend``; the opaque case and a cutoff
other than glTF's default are set up in-process on a result material and exported there.
"""

import importlib
import subprocess
import sys

import numpy as np
import pytest
from extension import ROOT
from glb import Y_UP_TO_Z_UP, read_glb
from gltf_validator import assert_valid

EXT_NAME = "clipmesh_extension_gltf_export_test"
REGISTER = True
pytestmark = pytest.mark.blender

#: Per face corner, MikkTSpace tangents of the two meshes agree within this (degrees).
TANGENT_DEGREES = 0.5


def _headless_run(folder, tiny_model, worker_python, *extra) -> tuple:
    """(the .blend, the .glb) of a headless run on the template sphere."""
    blend, glb = folder / "result.blend", folder / "result.glb"
    command = [
        sys.executable, str(ROOT / "scripts" / "generate.py"),
        "--prompt", "a red ball",
        "--iterations", "4", "--batch", "2", "--render-res", "32", "--texture-res", "16",
        "--device", "cpu", "--clip", tiny_model, "--python", worker_python, "--offline",
        "--out", str(blend), "--glb", str(glb), *extra,
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=folder)
    assert result.returncode == 0, result.stdout + result.stderr
    assert blend.is_file() and glb.is_file()
    return blend, glb


@pytest.fixture(scope="module")
def auto_run(tiny_model, worker_python, tmp_path_factory):
    return _headless_run(tmp_path_factory.mktemp("auto"), tiny_model, worker_python)


@pytest.fixture(scope="module")
def blend_run(tiny_model, worker_python, tmp_path_factory):
    folder = tmp_path_factory.mktemp("blend")
    return _headless_run(folder, tiny_model, worker_python, "--alpha", "blend")


def _result_object(bpy, blend):
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    (obj,) = [o for o in bpy.data.objects if o.type == "MESH"]
    return obj


def _nodes(material):
    """(the albedo image node, the Principled BSDF) of a result material."""
    nodes = material.node_tree.nodes
    return nodes["Albedo"], next(n for n in nodes if n.type == "BSDF_PRINCIPLED")


def _pixels(image) -> np.ndarray:
    pixels = np.empty(image.size[0] * image.size[1] * 4, np.float32)
    image.pixels.foreach_get(pixels)
    return pixels.reshape(image.size[1], image.size[0], 4)


def _corners(mesh) -> dict:
    """Per face corner (loop): vertex index, world position, UV, normal, MikkTSpace tangent
    and bitangent sign (``calc_tangents``, Blender's MikkTSpace), and the unique positions."""
    mesh.calc_tangents()
    count = len(mesh.loops)

    def loops(attribute: str, width: int) -> np.ndarray:
        values = np.empty(count * width, np.float32)
        mesh.loops.foreach_get(attribute, values)
        return values.reshape(count, width)

    vertex = np.empty(count, np.int32)
    mesh.loops.foreach_get("vertex_index", vertex)
    positions = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", positions)
    positions = positions.reshape(-1, 3)
    uvs = np.empty(count * 2, np.float32)
    mesh.uv_layers.active.data.foreach_get("uv", uvs)
    return {
        "vertex": vertex,
        "position": positions[vertex],
        "unique_positions": len(np.unique(positions.round(5), axis=0)),
        "uv": uvs.reshape(count, 2),
        "normal": loops("normal", 3),
        "tangent": loops("tangent", 3),
        "sign": loops("bitangent_sign", 1)[:, 0],
    }


def _degrees(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cosine = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


@pytest.mark.slow
def test_the_headless_glb_passes_the_khronos_validator_with_tangents(auto_run):
    _, glb = auto_run
    report = assert_valid(glb)
    assert report.counts == {"error": 0, "warning": 0, "info": 0, "hint": 0}, report.describe()
    (primitive,) = read_glb(glb).doc["meshes"][0]["primitives"]
    assert {"POSITION", "NORMAL", "TANGENT", "TEXCOORD_0"} <= primitive["attributes"].keys()


@pytest.mark.slow
def test_the_headless_alpha_mode_is_the_maps_in_blender_and_in_the_glb(bpy, auto_run):
    blend, glb = auto_run
    obj = _result_object(bpy, blend)
    material = obj.data.materials[0]
    albedo, bsdf = _nodes(material)
    # What the map asks for, written out here: opaque only where alpha is above 0.99
    # everywhere, else a mask at glTF's default cutoff.
    alpha = _pixels(albedo.image)[..., 3]
    expected = "OPAQUE" if alpha.min() > 0.99 else "MASK"
    (exported,) = read_glb(glb).doc["materials"]
    assert exported.get("alphaMode", "OPAQUE") == expected
    assert material.surface_render_method == "DITHERED"
    alpha_in = bsdf.inputs["Alpha"]
    if expected == "OPAQUE":
        assert not alpha_in.is_linked and alpha_in.default_value == 1.0
        return
    # The exporter omits alphaCutoff when it is glTF's default, 0.5.
    assert exported.get("alphaCutoff", 0.5) == pytest.approx(0.5)
    # Albedo Alpha -> (x < 0.5) -> 1 - x -> BSDF Alpha: 1 where alpha >= 0.5.
    clip = alpha_in.links[0].from_node
    assert (clip.type, clip.operation, clip.inputs[0].default_value) == ("MATH", "SUBTRACT", 1.0)
    below = clip.inputs[1].links[0].from_node
    assert (below.type, below.operation) == ("MATH", "LESS_THAN")
    assert below.inputs[1].default_value == pytest.approx(0.5)
    assert below.inputs[0].links[0].from_socket == albedo.outputs["Alpha"]
    assert exported["doubleSided"] is True  # the inside shows through what the mask cuts


@pytest.mark.slow
def test_the_headless_glb_reimports_as_the_same_mesh_uvs_tangents_and_images(bpy, auto_run):
    blend, glb = auto_run
    obj = _result_object(bpy, blend)
    assert obj.matrix_world.is_identity  # so object and world coordinates agree
    source = _corners(obj.data)
    vertices, faces = len(obj.data.vertices), len(obj.data.polygons)
    images = {i.name: _pixels(i) for i in bpy.data.images if i.size[0] > 0}
    # The TANGENT accessor, per face corner, back in Blender's Z-up axes.
    data = read_glb(glb)
    (primitive,) = data.doc["meshes"][0]["primitives"]
    index = data.accessor(primitive["indices"])
    tangent4 = data.accessor(primitive["attributes"]["TANGENT"])[index]

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(glb))
    (imported,) = [o for o in bpy.data.objects if o.type == "MESH"]
    assert imported.matrix_world.is_identity
    again = _corners(imported.data)

    # A glTF vertex is one (position, UV, normal, tangent) corner value, and the importer
    # makes one Blender vertex of each: the same corners and triangles, the same positions
    # (the exporter splits vertices, never moves them), and as many vertices as the source's
    # corners have distinct values (the exporter dedups them rounded to 4 digits, its
    # ROUNDING_DIGIT).
    assert len(imported.data.polygons) == faces
    assert len(again["vertex"]) == len(source["vertex"])
    assert again["unique_positions"] == source["unique_positions"] == vertices
    distinct = np.column_stack(
        [
            source["vertex"],
            source["uv"],
            source["normal"].round(4),
            source["tangent"].round(4),
            source["sign"],
        ]
    )
    assert len(imported.data.vertices) == len(np.unique(distinct, axis=0))
    # Corner by corner, in the same order: positions, UVs, tangents.
    np.testing.assert_allclose(again["position"], source["position"], atol=1e-5)
    np.testing.assert_allclose(again["uv"], source["uv"], atol=1e-6)
    assert _degrees(again["tangent"], source["tangent"]).max() <= TANGENT_DEGREES
    np.testing.assert_array_equal(again["sign"], source["sign"])
    assert _degrees(tangent4[:, :3] @ Y_UP_TO_Z_UP.T, source["tangent"]).max() <= TANGENT_DEGREES
    np.testing.assert_array_equal(tangent4[:, 3], source["sign"])

    # The images, pixel for pixel: the albedo is 8-bit (exact), the float normal map goes
    # through a 16-bit PNG.
    reimported = {i.name: _pixels(i) for i in bpy.data.images}
    assert sorted(reimported) == sorted(images) and len(images) == 2
    for name, pixels in images.items():
        tolerance = 0.0 if name.endswith("Albedo") else 1.0 / 65535
        np.testing.assert_allclose(reimported[name], pixels, atol=tolerance, err_msg=name)


@pytest.mark.slow
def test_the_blend_option_keeps_blended_alpha(bpy, blend_run):
    blend, glb = blend_run
    assert_valid(glb)
    (exported,) = read_glb(glb).doc["materials"]
    assert exported["alphaMode"] == "BLEND" and "alphaCutoff" not in exported
    material = _result_object(bpy, blend).data.materials[0]
    albedo, bsdf = _nodes(material)
    assert bsdf.inputs["Alpha"].links[0].from_socket == albedo.outputs["Alpha"]
    assert material.surface_render_method == "BLENDED"


# In-process: a result material on a closed mesh, set up for the alpha its pixels ask for,
# exported with Blender's exporter.


@pytest.fixture
def result_sphere(bpy, extension):
    """(the object, its result material, its albedo image): the template sphere given a result
    mesh and material, as a run's topology step does."""
    results = importlib.import_module(EXT_NAME + ".clipmesh_addon.result_objects")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.clipmesh.add_template()
    obj = bpy.context.view_layer.objects.active
    mesh = obj.data
    faces = np.array([p.vertices[:] for p in mesh.polygons])
    uvs = np.array([d.uv[:] for d in mesh.uv_layers.active.data])
    vertices = np.array([v.co[:] for v in mesh.vertices])
    results.attach_result_mesh(obj, faces, uvs, np.arange(uvs.shape[0]).reshape(-1, 3), vertices)
    material, albedo, _ = results.create_result_material("Result", 8, 8)
    results.assign_result_material(obj, material)
    return obj, material, albedo


def _export(bpy, obj, path):
    bpy.ops.object.select_all(action="DESELECT")
    obj.select_set(True)
    bpy.ops.export_scene.gltf(
        filepath=str(path), export_format="GLB", use_selection=True, export_tangents=True
    )
    assert_valid(path)
    (material,) = read_glb(path).doc["materials"]
    return material


def test_an_opaque_map_exports_opaque_and_single_sided(bpy, extension, result_sphere, tmp_path):
    results = importlib.import_module(EXT_NAME + ".clipmesh_addon.result_objects")
    obj, material, albedo = result_sphere
    pixels = np.random.default_rng(0).uniform(0.2, 0.8, (8, 8, 4))
    pixels[..., 3] = 1.0
    results.set_pixels(albedo, pixels)
    mode = results.apply_alpha_mode(material, albedo, obj.data)
    assert mode.mode == "OPAQUE"
    _, bsdf = _nodes(material)
    assert not bsdf.inputs["Alpha"].is_linked
    assert material.use_backface_culling  # opaque and closed: its back faces never show
    exported = _export(bpy, obj, tmp_path / "opaque.glb")
    assert exported.get("alphaMode", "OPAQUE") == "OPAQUE"
    assert not exported.get("doubleSided", False)


def test_a_mask_cutoff_other_than_the_default_is_exported(bpy, extension, result_sphere, tmp_path):
    results = importlib.import_module(EXT_NAME + ".clipmesh_addon.result_objects")
    alpha = importlib.import_module(EXT_NAME + ".clipmesh.io.alpha")
    obj, material, albedo = result_sphere
    pixels = np.full((8, 8, 4), 0.5)
    pixels[:4, :, 3] = 0.1  # a hole
    results.set_pixels(albedo, pixels)
    results.set_alpha_mode(material, alpha.AlphaMode("MASK", 0.25))
    # Applying again replaces the setup rather than stacking another.
    results.set_alpha_mode(material, alpha.AlphaMode("MASK", 0.3))
    assert sum(n.type == "MATH" for n in material.node_tree.nodes) == 2
    exported = _export(bpy, obj, tmp_path / "mask.glb")
    assert exported["alphaMode"] == "MASK"
    assert exported["alphaCutoff"] == pytest.approx(0.3)
    assert exported["doubleSided"] is True
