"""Scene -> arrays (clipmesh_addon.scene_arrays) and the Add Template operator, under bpy.

References are Blender's own data read the slow, obvious way (per-element Python access,
mathutils products, ``polygon.area``), not the ``foreach_get`` path under test.
"""

import importlib

import numpy as np
import pytest
from extension import LOAD_EXTENSION, ROOT, run_python

# Not test_addon's name, so that the two test modules never share (or delete) a module.
EXT_NAME = "clipmesh_extension_scene_arrays_test"


@pytest.fixture(scope="module")
def sa(extension):
    return importlib.import_module(EXT_NAME + ".clipmesh_addon.scene_arrays")


@pytest.fixture
def scene(bpy):
    """An empty scene for each test."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


def _cube(bpy, name="Cube", size=2.0):
    import bmesh

    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bm.loops.layers.uv.new("UVMap")  # create_cube's calc_uvs fills an existing layer only
    bmesh.ops.create_cube(bm, size=size, calc_uvs=True)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _triangle_areas(vertices, triangles):
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


@pytest.mark.blender
@pytest.mark.parametrize("modifier", ["SUBSURF", "BEVEL"])
def test_evaluated_mesh_in_world_space(bpy, sa, scene, modifier):
    obj = _cube(bpy)
    mod = obj.modifiers.new("m", modifier)
    if modifier == "SUBSURF":
        mod.levels = 1
    else:
        mod.width = 0.2
        mod.segments = 2
    obj.location = (1.0, -2.0, 0.5)
    obj.rotation_euler = (0.3, 0.2, 1.1)
    obj.scale = (1.5, 0.5, 2.0)
    dg = bpy.context.evaluated_depsgraph_get()
    arrays = sa.object_arrays(obj, dg)

    evaluated = obj.evaluated_get(dg)
    ref_co = [evaluated.matrix_world @ v.co for v in evaluated.data.vertices]
    assert len(evaluated.data.vertices) > 8  # the modifier really ran
    assert arrays.vertices.shape == (len(evaluated.data.vertices), 3)
    assert arrays.vertices.dtype == np.float64 and arrays.triangles.dtype == np.int64
    # Local space exactly as Blender stores it (float32 values), world space by the matrix.
    np.testing.assert_array_equal(arrays.vertices, [tuple(v.co) for v in evaluated.data.vertices])
    np.testing.assert_allclose(arrays.world_vertices(), np.array(ref_co), atol=1e-5)
    np.testing.assert_allclose(arrays.matrix_world, np.array(obj.matrix_world), atol=1e-6)
    assert arrays.name == obj.name
    # The active UV map survives the modifier, one UV per triangle corner.
    assert arrays.uvs is not None and arrays.uv_faces.shape == arrays.triangles.shape


@pytest.mark.blender
def test_triangles_cover_the_polygons_area(bpy, sa, scene):
    obj = _cube(bpy)
    bevel = obj.modifiers.new("bevel", "BEVEL")
    bevel.width, bevel.segments = 0.3, 3
    # Unit scale (rotation and translation only): polygon.area in local space is world area.
    obj.location = (3.0, 1.0, -1.0)
    obj.rotation_euler = (0.5, -0.4, 0.9)
    dg = bpy.context.evaluated_depsgraph_get()
    arrays = sa.object_arrays(obj, dg)
    evaluated = obj.evaluated_get(dg)
    ref_area = sum(p.area for p in evaluated.data.polygons)
    area = _triangle_areas(arrays.vertices, arrays.triangles)
    assert area.min() > 0
    assert area.sum() == pytest.approx(ref_area, rel=1e-5)


@pytest.mark.blender
def test_corner_uvs_match_the_uv_layer(bpy, sa, scene):
    obj = _cube(bpy)
    assert obj.data.uv_layers.keys() == ["UVMap"]
    other = obj.data.uv_layers.new(name="Other")  # a second map, not the active one
    obj.data.uv_layers.active_index = 0
    for loop in other.data:
        loop.uv = (0.25, 0.75)
    dg = bpy.context.evaluated_depsgraph_get()
    arrays = sa.object_arrays(obj, dg)
    mesh = obj.data  # no modifiers: the evaluated mesh has the same loops
    mesh.calc_loop_triangles()
    uv_data = mesh.uv_layers.active.data
    assert arrays.uv_faces.shape == arrays.triangles.shape
    pairs = set()
    for i, tri in enumerate(mesh.loop_triangles):
        assert tuple(arrays.triangles[i]) == tuple(tri.vertices)
        for k, loop in enumerate(tri.loops):
            np.testing.assert_allclose(arrays.uvs[arrays.uv_faces[i, k]], uv_data[loop].uv)
            pairs.add((mesh.loops[loop].vertex_index, tuple(uv_data[loop].uv)))
    # One UV point per distinct (vertex, uv): corners that agree are shared, seams stay seams.
    assert len(arrays.uvs) == len(pairs)
    assert len(arrays.uvs) > len(mesh.vertices)  # the cube's unwrap has seams


@pytest.mark.blender
def test_no_uv_map_gives_none(bpy, sa, scene):
    mesh = bpy.data.meshes.new("tri")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    obj = bpy.data.objects.new("tri", mesh)
    scene.collection.objects.link(obj)
    arrays = sa.object_arrays(obj, bpy.context.evaluated_depsgraph_get())
    assert arrays.uvs is None and arrays.uv_faces is None


@pytest.mark.blender
def test_concave_ngon_triangulates_without_flips(bpy, sa, scene):
    # An L-shape starting at a corner from which a triangle fan would flip a triangle.
    points = [(2, 0), (2, 1), (1, 1), (1, 2), (0, 2), (0, 0)]
    mesh = bpy.data.meshes.new("L")
    mesh.from_pydata([(x, y, 0.0) for x, y in points], [], [tuple(range(len(points)))])
    obj = bpy.data.objects.new("L", mesh)
    scene.collection.objects.link(obj)
    arrays = sa.object_arrays(obj, bpy.context.evaluated_depsgraph_get())
    v, t = arrays.vertices, arrays.triangles
    assert t.shape == (len(points) - 2, 3)
    signed = 0.5 * np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])[:, 2]
    assert signed.min() > 0  # all counter-clockwise like the polygon: no flipped triangle
    assert signed.sum() == pytest.approx(3.0)
    assert signed.sum() == pytest.approx(mesh.polygons[0].area)


@pytest.mark.blender
@pytest.mark.parametrize("kind", ["EMPTY", "CAMERA"])
def test_non_mesh_raises_with_the_name(bpy, sa, scene, kind):
    data = bpy.data.cameras.new("cam") if kind == "CAMERA" else None
    obj = bpy.data.objects.new(f"Not A Mesh {kind}", data)
    scene.collection.objects.link(obj)
    with pytest.raises(ValueError, match=f"Not A Mesh {kind}"):
        sa.object_arrays(obj, bpy.context.evaluated_depsgraph_get())


@pytest.mark.blender
def test_mesh_without_faces_raises_with_the_name(bpy, sa, scene):
    mesh = bpy.data.meshes.new("wire")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (1, 1, 0)], [(0, 1), (1, 2)], [])
    obj = bpy.data.objects.new("Only Edges", mesh)
    scene.collection.objects.link(obj)
    with pytest.raises(ValueError, match="Only Edges"):
        sa.object_arrays(obj, bpy.context.evaluated_depsgraph_get())


def _node_material(bpy, name):
    material = bpy.data.materials.new(name)
    # Blender 4.2 makes new materials without a node tree (5.0 always has one, and deprecates
    # use_nodes, so it is only set where it is needed).
    if material.node_tree is None:
        material.use_nodes = True
    return material


def _principled(material):
    return next(n for n in material.node_tree.nodes if n.type == "BSDF_PRINCIPLED")


@pytest.mark.blender
def test_base_color_image_is_top_row_first(bpy, sa, scene):
    width, height = 5, 4
    image = bpy.data.images.new("gradient", width, height, alpha=True, float_buffer=True)
    # Blender's rows go bottom-up: put the row index (0 = bottom) in red, the column in green.
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    pixels = np.stack([rows / 10, cols / 10, np.full(rows.shape, 0.5), np.ones(rows.shape)], -1)
    image.pixels.foreach_set(pixels.astype(np.float32).reshape(-1))
    obj = _cube(bpy)
    material = _node_material(bpy, "textured")
    obj.data.materials.append(material)
    tex = material.node_tree.nodes.new("ShaderNodeTexImage")
    tex.image = image
    material.node_tree.links.new(tex.outputs["Color"], _principled(material).inputs["Base Color"])

    color = sa.base_color(obj)
    assert isinstance(color, np.ndarray) and color.shape == (height, width, 4)
    np.testing.assert_allclose(color[0, :, 0], (height - 1) / 10, atol=1e-6)  # top row first
    np.testing.assert_allclose(color[-1, :, 0], 0.0, atol=1e-6)
    np.testing.assert_allclose(color[:, 3, 1], 0.3, atol=1e-6)
    np.testing.assert_allclose(color[..., 2:], np.broadcast_to([0.5, 1.0], (height, width, 2)))


@pytest.mark.blender
def test_base_color_plain_value_and_default(bpy, sa, scene):
    obj = _cube(bpy)
    assert sa.base_color(obj) == (0.8, 0.8, 0.8, 1.0)  # no material
    material = _node_material(bpy, "plain")
    _principled(material).inputs["Base Color"].default_value = (0.1, 0.2, 0.3, 1.0)
    obj.data.materials.append(material)
    color = sa.base_color(obj)
    assert isinstance(color, tuple)
    assert color == pytest.approx((0.1, 0.2, 0.3, 1.0))


@pytest.mark.blender
def test_add_template_operator(bpy, extension, scene):
    scene.cursor.location = (1.0, 2.0, 3.0)
    _cube(bpy, "Other").select_set(True)
    extension.register()
    try:
        assert bpy.ops.clipmesh.add_template.poll()
        assert bpy.ops.clipmesh.add_template() == {"FINISHED"}
        obj = bpy.context.view_layer.objects.active
        assert obj.name == "CLIP-Mesh Template"
        assert obj.name in scene.collection.objects
        assert tuple(obj.location) == pytest.approx((1.0, 2.0, 3.0))
        assert len(obj.data.vertices) == 642 and len(obj.data.polygons) == 1280
        assert obj.select_get() and not bpy.data.objects["Other"].select_get()
        assert obj.data.uv_layers.active is not None
        # The UVs went onto the loops in the right order: they equal the generator's corners.
        sa = importlib.import_module(EXT_NAME + ".clipmesh_addon.scene_arrays")
        arrays = sa.object_arrays(obj, bpy.context.evaluated_depsgraph_get())
        sphere = importlib.import_module(EXT_NAME + ".clipmesh.geometry").icosphere()
        np.testing.assert_allclose(
            arrays.uvs[arrays.uv_faces], sphere.uvs[sphere.uv_faces], atol=1e-6
        )
        np.testing.assert_allclose(arrays.vertices, sphere.vertices, atol=1e-6)
        assert bpy.ops.ed.undo_push(message="after template") == {"FINISHED"}
    finally:
        extension.unregister()


@pytest.mark.blender
def test_scene_arrays_and_operator_do_not_import_torch():
    code = LOAD_EXTENSION + (
        "import bpy, importlib, bmesh\n"
        "ext = load_extension(sys.argv[1], sys.argv[2])\n"
        "sa = importlib.import_module(sys.argv[2] + '.clipmesh_addon.scene_arrays')\n"
        "ext.register()\n"
        "try:\n"
        "    bpy.ops.clipmesh.add_template()\n"
        "    obj = bpy.context.view_layer.objects.active\n"
        "    sa.object_arrays(obj, bpy.context.evaluated_depsgraph_get())\n"
        "    sa.base_color(obj)\n"
        "finally:\n"
        "    ext.unregister()\n"
        "print('torch' in sys.modules)\n"
    )
    result = run_python(code, str(ROOT), EXT_NAME)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "False", result.stdout + result.stderr
