"""Results on Blender objects (clipmesh_addon.result_objects), under bpy.

References are Blender's data read the slow, obvious way (per-element Python access to
vertices, polygons, loops, UV loops, pixels), not the ``foreach_get`` / ``foreach_set`` paths
under test.
"""

import importlib

import numpy as np
import pytest

EXT_NAME = "clipmesh_extension_result_objects_test"
REGISTER = True

# An octahedron: 6 vertices, 8 triangles, 12 edges.
FACES = np.array(
    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]],
    dtype=np.int32,
)


@pytest.fixture(scope="module")
def ro(extension):
    return importlib.import_module(EXT_NAME + ".clipmesh_addon.result_objects")


@pytest.fixture
def scene(bpy, ro):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


def _topology(seed=0, n_uvs=10):
    """(vertices [6,3] float32, faces, uvs [n_uvs,2] float32, uv_faces [8,3] int32): corners
    share UV points at random, so per-corner UVs are not per-vertex UVs."""
    rng = np.random.default_rng(seed)
    vertices = rng.normal(size=(6, 3)).astype(np.float32)
    uvs = rng.random((n_uvs, 2), dtype=np.float32)
    uv_faces = rng.integers(0, n_uvs, size=(len(FACES), 3)).astype(np.int32)
    return vertices, FACES, uvs, uv_faces


def _user_object(bpy, name="Cube"):
    """A cube with a UV map and the user's own material on its mesh."""
    import bmesh

    mesh = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bm.loops.layers.uv.new("UVMap")
    bmesh.ops.create_cube(bm, size=2.0, calc_uvs=True)
    bm.to_mesh(mesh)
    bm.free()
    mesh.materials.append(bpy.data.materials.new("User Material"))
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _snapshot(mesh):
    """The mesh read element by element: positions, polygons, per-loop UVs, materials."""
    return {
        "co": [tuple(v.co) for v in mesh.vertices],
        "polygons": [tuple(p.vertices) for p in mesh.polygons],
        "uvs": {layer.name: [tuple(d.uv) for d in layer.data] for layer in mesh.uv_layers},
        "materials": [None if m is None else m.name for m in mesh.materials],
    }


def _pixels(image):
    """[h,w,4] pixels read one value at a time: row y = Blender's y (0 at the bottom)."""
    width, height = image.size
    flat = list(image.pixels)  # the slow, documented path
    return np.array(flat, dtype=np.float32).reshape(height, width, 4)


def _links(material):
    return {
        (link.from_node.name, link.from_socket.name, link.to_node.name, link.to_socket.name)
        for link in material.node_tree.links
    }


@pytest.mark.blender
def test_attach_builds_the_topology_and_saves_the_original(bpy, ro, scene):
    obj = _user_object(bpy)
    original = obj.data
    before = _snapshot(original)
    vertices, faces, uvs, uv_faces = _topology()

    mesh = ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices)

    assert obj.data == mesh and mesh != original
    assert mesh.name.startswith(obj.name)
    assert obj.clipmesh.original_mesh == original
    assert original.use_fake_user
    assert _snapshot(original) == before
    assert np.allclose([tuple(v.co) for v in mesh.vertices], vertices, atol=0)
    assert len(mesh.polygons) == len(faces)
    uv_layer = mesh.uv_layers[ro.UV_MAP_NAME]
    assert mesh.uv_layers.active == uv_layer
    for f, polygon in enumerate(mesh.polygons):
        assert polygon.loop_total == 3
        assert tuple(polygon.vertices) == tuple(faces[f])
        assert polygon.use_smooth
        for k, loop in enumerate(polygon.loop_indices):
            assert loop == 3 * f + k
            assert mesh.loops[loop].vertex_index == faces[f, k]
            assert tuple(uv_layer.data[loop].uv) == tuple(uvs[uv_faces[f, k]])
    edges = {
        tuple(sorted((int(a), int(b))))
        for tri in faces
        for a, b in zip(tri, np.roll(tri, -1), strict=True)
    }
    assert {tuple(sorted(e.vertices)) for e in mesh.edges} == edges
    assert len(mesh.edges) == 12
    # Blender itself finds nothing to fix (validate returns True when it changed something).
    assert not mesh.validate(verbose=False)


@pytest.mark.blender
def test_attach_keeps_loose_vertices_past_the_last_face(bpy, ro, scene):
    """The mesh has the vertices it is given, not max(face index) + 1 (issue 15, finding 1)."""
    obj = _user_object(bpy)
    vertices, faces, uvs, uv_faces = _topology()
    loose = np.vstack([vertices, [[5.0, 0.0, 0.0], [0.0, 5.0, 0.0]]]).astype(np.float32)
    mesh = ro.attach_result_mesh(obj, faces, uvs, uv_faces, loose)
    assert len(mesh.vertices) == len(loose) == faces.max() + 3
    assert np.array_equal(np.array([tuple(v.co) for v in mesh.vertices], np.float32), loose)


@pytest.mark.blender
def test_restore_brings_back_the_very_same_mesh_and_removes_the_result(bpy, ro, scene):
    obj = _user_object(bpy)
    original = obj.data
    pointer = original.as_pointer()
    before = _snapshot(original)
    slots_before = [(s.link, s.material.name) for s in obj.material_slots]
    vertices, faces, uvs, uv_faces = _topology()
    mesh = ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices)
    material, albedo, normal = ro.create_result_material("Result", 8, 8)
    ro.assign_result_material(obj, material)
    assert obj.material_slots[0].material == material
    names = (mesh.name, material.name, albedo.name, normal.name)

    assert ro.restore_original(obj) is True

    assert obj.data == original and obj.data.as_pointer() == pointer
    assert _snapshot(obj.data) == before
    assert [(s.link, s.material.name) for s in obj.material_slots] == slots_before
    assert obj.clipmesh.original_mesh is None
    assert not original.use_fake_user
    assert names[0] not in bpy.data.meshes
    assert names[1] not in bpy.data.materials
    assert names[2] not in bpy.data.images and names[3] not in bpy.data.images
    assert "User Material" in bpy.data.materials

    # Again, and on an object that never ran: nothing to do, nothing changes.
    counts = (len(bpy.data.meshes), len(bpy.data.materials), len(bpy.data.images))
    assert ro.restore_original(obj) is False
    other = _user_object(bpy, "Other")
    counts = (len(bpy.data.meshes), len(bpy.data.materials), len(bpy.data.images))
    assert ro.restore_original(other) is False
    assert obj.data == original and other.data.name == "Other"
    assert (len(bpy.data.meshes), len(bpy.data.materials), len(bpy.data.images)) == counts


@pytest.mark.blender
def test_second_attach_keeps_the_first_original(bpy, ro, scene):
    obj = _user_object(bpy)
    original = obj.data
    before = _snapshot(original)
    vertices, faces, uvs, uv_faces = _topology()
    first = ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices)
    material, _, _ = ro.create_result_material("First", 4, 4)
    ro.assign_result_material(obj, material)
    first_names = (first.name, material.name)

    second = ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices + 1.0)

    assert obj.data == second
    assert obj.clipmesh.original_mesh == original
    assert first_names[0] not in bpy.data.meshes  # the previous result went
    assert first_names[1] not in bpy.data.materials
    assert ro.restore_original(obj)
    assert obj.data == original and _snapshot(original) == before


@pytest.mark.blender
def test_results_still_in_use_and_the_users_meshes_are_kept(bpy, ro, scene):
    obj = _user_object(bpy)
    vertices, faces, uvs, uv_faces = _topology()
    mesh = ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices)
    twin = bpy.data.objects.new("Twin", mesh)  # a linked duplicate of the result
    bpy.context.scene.collection.objects.link(twin)
    assert ro.restore_original(obj)
    assert twin.data == mesh and mesh.name in bpy.data.meshes

    # A fake user the user had set stays.
    obj.data.use_fake_user = True
    ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices)
    assert ro.restore_original(obj)
    assert obj.data.use_fake_user

    # The user swapped in a mesh of their own during the run: restoring must not delete it.
    ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices)
    own = bpy.data.meshes.new("Own")
    obj.data = own
    assert ro.restore_original(obj)
    assert "Own" in bpy.data.meshes


@pytest.mark.blender
def test_object_linked_material_slots_come_back(bpy, ro, scene):
    obj = _user_object(bpy)
    mesh_material = obj.data.materials[0]
    second = bpy.data.materials.new("Second")
    obj.data.materials.append(second)
    object_material = bpy.data.materials.new("On Object")
    obj.material_slots[0].link = "OBJECT"
    obj.material_slots[0].material = object_material
    before = [(s.link, s.material.name) for s in obj.material_slots]
    assert before == [("OBJECT", "On Object"), ("DATA", "Second")]

    vertices, faces, uvs, uv_faces = _topology()
    ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices)
    material, _, _ = ro.create_result_material("Result", 4, 4)
    ro.assign_result_material(obj, material)
    assert obj.material_slots[0].material == material  # the result shows, not the object's
    ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices)  # a second run
    ro.assign_result_material(obj, ro.create_result_material("Again", 4, 4)[0])

    assert ro.restore_original(obj)
    assert [(s.link, s.material.name) for s in obj.material_slots] == before
    assert list(obj.data.materials) == [mesh_material, second]


@pytest.mark.blender
def test_modifiers_are_not_applied_twice_and_come_back_on_restore(bpy, ro, scene):
    # The rendered mesh is the evaluated one: the object's modifiers must not run on it again.
    obj = _user_object(bpy)
    subsurf = obj.modifiers.new("Subdivision", "SUBSURF")
    hidden = obj.modifiers.new("Hidden in viewport", "TRIANGULATE")
    hidden.show_viewport = False
    vertices, faces, uvs, uv_faces = _topology()
    ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices)
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
    assert len(evaluated.vertices) == len(vertices) and len(evaluated.polygons) == len(faces)
    assert not subsurf.show_viewport and not subsurf.show_render
    assert ro.restore_original(obj)
    assert subsurf.show_viewport and subsurf.show_render
    assert not hidden.show_viewport and hidden.show_render  # each as the user had it


@pytest.mark.blender
def test_result_material_wiring(bpy, ro, scene):
    obj = _user_object(bpy)
    _, faces, uvs, uv_faces = _topology()
    mesh = ro.attach_result_mesh(obj, faces, uvs, uv_faces, np.zeros((faces.max() + 1, 3)))
    material, albedo, normal = ro.create_result_material("Result", (16, 8), 32)
    ro.assign_result_material(obj, material)

    assert list(mesh.materials) == [material]
    assert material.surface_render_method == "DITHERED"
    nodes = material.node_tree.nodes
    assert sorted(n.type for n in nodes) == sorted(
        ["OUTPUT_MATERIAL", "BSDF_PRINCIPLED", "TEX_IMAGE", "TEX_IMAGE", "NORMAL_MAP"]
    )
    (output,) = [n for n in nodes if n.type == "OUTPUT_MATERIAL"]
    (bsdf,) = [n for n in nodes if n.type == "BSDF_PRINCIPLED"]
    (normal_map,) = [n for n in nodes if n.type == "NORMAL_MAP"]
    (albedo_node,) = [n for n in nodes if n.type == "TEX_IMAGE" and n.image == albedo]
    (normal_node,) = [n for n in nodes if n.type == "TEX_IMAGE" and n.image == normal]
    assert _links(material) == {
        (albedo_node.name, "Color", bsdf.name, "Base Color"),
        (albedo_node.name, "Alpha", bsdf.name, "Alpha"),
        (normal_node.name, "Color", normal_map.name, "Color"),
        (normal_map.name, "Normal", bsdf.name, "Normal"),
        (bsdf.name, "BSDF", output.name, "Surface"),
    }
    assert normal_map.space == "TANGENT"
    assert normal_map.uv_map == mesh.uv_layers.active.name
    assert bsdf.inputs["Roughness"].default_value == 1.0

    assert tuple(albedo.size) == (16, 8) and tuple(normal.size) == (32, 32)
    assert albedo.colorspace_settings.name == "sRGB" and not albedo.is_float
    assert albedo.alpha_mode == "STRAIGHT"
    assert normal.colorspace_settings.name == "Non-Color" and normal.is_float
    # Flat until the first map arrives: (0, 0, 1) stored as (n + 1) / 2.
    assert np.allclose(_pixels(normal)[..., :3], (0.5, 0.5, 1.0))


@pytest.mark.blender
def test_set_vertices_round_trip_and_wrong_sizes(bpy, ro, scene):
    obj = _user_object(bpy)
    vertices, faces, uvs, uv_faces = _topology()
    mesh = ro.attach_result_mesh(obj, faces, uvs, uv_faces, np.zeros_like(vertices))
    ro.set_vertices(mesh, vertices)
    assert np.array_equal(np.array([tuple(v.co) for v in mesh.vertices], np.float32), vertices)
    ro.set_vertices(mesh, (vertices * 2).astype(np.float64))  # converted, not refused
    assert np.allclose([tuple(v.co) for v in mesh.vertices], vertices * 2)

    with pytest.raises(ValueError, match="6 vertices"):
        ro.set_vertices(mesh, vertices[:5])
    with pytest.raises(ValueError, match="6 vertices"):
        ro.set_vertices(mesh, vertices[:, :2])
    with pytest.raises(ValueError, match="vertex indices"):
        ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices[:5])
    with pytest.raises(ValueError, match="UV indices"):
        ro.attach_result_mesh(obj, faces, uvs[:3], uv_faces, vertices)
    with pytest.raises(ValueError, match="same vertex twice"):
        ro.attach_result_mesh(obj, np.array([[0, 1, 1]]), uvs, uv_faces[:1], vertices)


@pytest.mark.blender
def test_set_pixels_round_trip_rows_as_given(bpy, ro, scene):
    _, albedo, normal = ro.create_result_material("Result", 4, 4)
    rng = np.random.default_rng(1)
    # Multiples of 1/255 survive the 8-bit albedo exactly.
    albedo_px = (rng.integers(0, 256, size=(3, 5, 4)) / 255).astype(np.float32)
    normal_px = rng.random((6, 2, 4), dtype=np.float32)

    ro.set_pixels(albedo, albedo_px)
    ro.set_pixels(normal, normal_px)

    assert tuple(albedo.size) == (5, 3) and tuple(normal.size) == (2, 6)  # rescaled
    assert np.allclose(_pixels(albedo), albedo_px, atol=1e-6)
    assert np.array_equal(_pixels(normal), normal_px)
    # Row 0 of the array is Blender's first pixel row (the bottom one).
    assert np.allclose(albedo.pixels[0:4], albedo_px[0, 0], atol=1e-6)
    assert np.allclose(albedo.pixels[4 * 5 : 4 * 6], albedo_px[1, 0], atol=1e-6)

    for bad in (albedo_px[..., :3], albedo_px.reshape(-1), albedo_px[:0]):
        with pytest.raises(ValueError, match=r"\[h,w,4\]"):
            ro.set_pixels(albedo, bad)


@pytest.mark.blender
def test_packed_result_survives_save_and_reload(bpy, ro, scene, tmp_path):
    obj = _user_object(bpy)
    before = _snapshot(obj.data)
    vertices, faces, uvs, uv_faces = _topology()
    ro.attach_result_mesh(obj, faces, uvs, uv_faces, vertices)
    material, albedo, normal = ro.create_result_material("Result", 8, 8)
    ro.assign_result_material(obj, material)
    rng = np.random.default_rng(2)
    for _ in range(2):  # packing again stores the newer pixels (a preview, then the result)
        albedo_px = (rng.integers(0, 256, size=(8, 8, 4)) / 255).astype(np.float32)
        normal_px = rng.random((8, 8, 4), dtype=np.float32)
        ro.set_pixels(albedo, albedo_px)
        ro.set_pixels(normal, normal_px)
        ro.pack_images(albedo, normal)
    assert albedo.packed_file is not None and normal.packed_file is not None
    names = (obj.name, albedo.name, normal.name)

    path = tmp_path / "result.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert names[1] not in bpy.data.images
    bpy.ops.wm.open_mainfile(filepath=str(path))

    obj = bpy.data.objects[names[0]]
    albedo, normal = bpy.data.images[names[1]], bpy.data.images[names[2]]
    assert albedo.packed_file is not None and normal.packed_file is not None
    assert np.allclose(_pixels(albedo), albedo_px, atol=1e-6)
    assert np.array_equal(_pixels(normal), normal_px)
    assert normal.colorspace_settings.name == "Non-Color"
    assert obj.data.materials[0].node_tree.nodes["Albedo"].image == albedo
    assert np.allclose([tuple(v.co) for v in obj.data.vertices], vertices)
    # The original survived the file on its fake user, and still restores.
    assert obj.clipmesh.original_mesh is not None
    assert ro.restore_original(obj)
    assert _snapshot(obj.data) == before
