"""The optimizer against the reference run (NasirKhalid24/CLIP-Mesh with its pinned
nvdiffmodeling; docs/FIDELITY.md): the Laplacian's scale, the unit-size frame, frozen and
texture-only objects keeping their own surface, framing, repositioning, grey views, two-sided
shading, the normal map's parameterization and reproducibility."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from small_runs import small_config, small_sphere

import clipmesh.optim.loop as loop_module
from clipmesh.geometry import grid, uv_sphere
from clipmesh.geometry.primitives import cube
from clipmesh.optim import Config
from clipmesh.optim.loop import generate, training_cameras
from clipmesh.optim.losses import UniformLaplacian
from clipmesh.optim.state import ObjectState, scene_mesh
from clipmesh.render import RenderMesh, held_out_camera, render
from clipmesh.render.shading import two_sided_normals
from clipmesh.render.tangents import vertex_normals
from clipmesh.scene import Scene, SceneObject, template_sphere


def fidelity_config(**changes) -> Config:
    """A small run (tests/small_runs.py) without checkpoints, at the default Laplacian weight."""
    at_default_laplacian = {"checkpoint_every": 0, "laplacian_start": Config().laplacian_start}
    return small_config(**{**at_default_laplacian, **changes})


# ----------------------------------------------------------------------------------------------
# The Laplacian
# ----------------------------------------------------------------------------------------------

#: An octahedron (vertices +-x, +-y, +-z), every vertex with a ring of four.
OCTAHEDRON_FACES = np.array(
    [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
)


def reference_laplacian(vertices: np.ndarray, faces: np.ndarray) -> float:
    """nvdiffmodeling's ``laplace_regularizer_const``, written out: rings from each face's
    outgoing half-edges, ``term_i = sum_j (x_j - x_i) / |ring_i|``, ``mean(term ** 2)``."""
    rings = [[] for _ in vertices]
    for tri in faces:
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            rings[a].append(b)
    term = np.array([(vertices[r] - vertices[i]).sum(0) / len(r) for i, r in enumerate(rings)])
    return float(np.mean(term**2))


def test_laplacian_is_the_references_mean_over_all_coordinates():
    vertices = np.vstack([np.eye(3), -np.eye(3)])[[0, 3, 1, 4, 2, 5]]  # +x -x +y -y +z -z
    vertices[4] = [0.0, 0.0, 2.0]  # the top pulled up
    # By hand: the top's ring mean is 0, offset (0, 0, -2): 4; the bottom's 0 -> 1; each
    # equator vertex's ring mean is (0, 0, 1/4): 1 + 1/16. Mean over 18 coordinates.
    by_hand = (4.0 + 1.0 + 4 * (1.0 + 1.0 / 16)) / 18
    assert by_hand == pytest.approx(37 / 72)
    assert reference_laplacian(vertices, OCTAHEDRON_FACES) == pytest.approx(by_hand, abs=1e-15)
    ours = UniformLaplacian(OCTAHEDRON_FACES, 6)(torch.tensor(vertices))
    assert float(ours) == pytest.approx(by_hand, abs=1e-12)


def test_laplacian_equals_the_reference_on_a_closed_sphere():
    sphere = uv_sphere(12, 8)
    vertices = sphere.vertices + 0.05 * np.random.default_rng(0).standard_normal(
        (len(sphere.vertices), 3)
    )
    ours = UniformLaplacian(sphere.faces, len(vertices))(torch.tensor(vertices))
    assert float(ours) == pytest.approx(reference_laplacian(vertices, sphere.faces), rel=1e-12)


# ----------------------------------------------------------------------------------------------
# The unit-size frame
# ----------------------------------------------------------------------------------------------


def test_a_mesh_scaled_by_a_hundredth_or_a_hundred_gives_the_same_result_to_scale(guidance):
    """Each moving object trains in the reference's [-1, 1] box: a 1 cm prop and a 10 m house
    take the same steps and the same smoothing, and come back at their own size and place."""
    offset = np.array([3.0, -2.0, 0.5])
    results = {}
    for scale in (0.01, 1.0, 100.0):
        sphere = small_sphere(scale)
        sphere.vertices = sphere.vertices * [1.0, 0.8, 1.2] + offset * scale
        config = fidelity_config(seed=3, deterministic=True)
        results[scale] = generate(Scene([sphere], "a red cube"), config, guidance=guidance)
    unit = results[1.0].objects[0]
    start = small_sphere().vertices * [1.0, 0.8, 1.2] + offset
    assert np.abs(unit.control_vertices - start).max() > 1e-3  # the shape did move
    for scale in (0.01, 100.0):
        out = results[scale].objects[0]
        np.testing.assert_allclose(out.control_vertices / scale, unit.control_vertices, atol=5e-5)
        np.testing.assert_allclose(out.vertices / scale, unit.vertices, atol=5e-5)
        np.testing.assert_allclose(results[scale].losses, results[1.0].losses, atol=1e-4)


def test_the_unit_frame_maps_back_exactly_without_training(guidance):
    sphere = small_sphere(37.0)
    sphere.vertices = sphere.vertices + np.array([100.0, 0.0, -5.0])
    config = fidelity_config(iterations=0)
    out = generate(Scene([sphere], "a cup"), config, guidance=guidance).objects[0]
    assert np.array_equal(out.control_vertices, sphere.vertices)


# ----------------------------------------------------------------------------------------------
# Objects whose vertices do not train keep their own surface
# ----------------------------------------------------------------------------------------------


def frozen(name: str, mesh, offset) -> SceneObject:
    transform = np.eye(4)
    transform[:3, 3] = offset
    return SceneObject(
        name,
        mesh.vertices,
        mesh.faces,
        mesh.uvs,
        mesh.uv_faces,
        albedo=np.random.default_rng(1).random((8, 8, 4)),
        transform=transform,
        trainable=frozenset(),
    )


@pytest.mark.parametrize("make", [lambda: cube(2.0, 2), lambda: grid(3, 3, size=2.0)])
def test_frozen_cube_and_plane_render_as_their_own_mesh_and_come_back_identical(guidance, make):
    mesh = make()
    obj = frozen("context", mesh, [0.3, -0.2, 0.1])
    config = fidelity_config()
    state = ObjectState.build(obj, config, torch.device("cpu"), np.random.default_rng(0))
    cameras = held_out_camera(radius=1.5, distance=3.0)
    light = cameras.eye
    background = torch.zeros(1, 48, 48, 3)
    ours = render(scene_mesh([state], config), cameras, 48, background, light_pos=light)
    world = torch.tensor(obj.world_vertices(), dtype=torch.float32)
    faces = torch.tensor(mesh.faces)
    own = RenderMesh(
        positions=world,
        normals=vertex_normals(world, faces),
        tris=faces,
        uvs=torch.tensor(mesh.uvs, dtype=torch.float32),
        uv_faces=torch.tensor(mesh.uv_faces),
        albedo=torch.tensor(obj.albedo, dtype=torch.float32),
        normal_map=torch.full((8, 8, 3), 0.5).index_fill_(-1, torch.tensor([2]), 1.0),
    )
    reference = render(own, cameras, 48, background, light_pos=light)
    assert ours.alpha.sum() > 100  # the object is in view
    assert torch.equal(ours.image, reference.image)

    scene = Scene([small_sphere(), obj], "a ball on a table")
    out = generate(scene, config, guidance=guidance).objects[1]
    assert np.array_equal(out.vertices, mesh.vertices)
    assert np.array_equal(out.control_vertices, mesh.vertices)
    assert np.array_equal(out.faces, mesh.faces)
    assert np.array_equal(out.albedo, obj.albedo)


def test_a_texture_only_object_keeps_its_own_vertices(guidance):
    mesh = cube(2.0, 2)
    obj = SceneObject(
        "box", mesh.vertices, mesh.faces, mesh.uvs, mesh.uv_faces, trainable={"texture"}
    )
    start = generate(Scene([obj], "a red cube"), fidelity_config(iterations=0),
                     guidance=guidance).objects[0]  # fmt: skip
    out = generate(Scene([obj], "a red cube"), fidelity_config(), guidance=guidance).objects[0]
    assert np.array_equal(out.vertices, mesh.vertices)
    assert np.array_equal(out.faces, mesh.faces)
    assert not np.array_equal(out.albedo, start.albedo)  # the texture did train


# ----------------------------------------------------------------------------------------------
# Views: framing, repositioning, grey views
# ----------------------------------------------------------------------------------------------


class RenderSpy:
    """Wraps the optimizer's ``render``: records each call's ``textured`` flags and the share
    of each view's pixels that show material 0 (the first object)."""

    def __init__(self, monkeypatch):
        self.textured, self.coverage = [], []
        original = loop_module.render

        def spy(mesh, cameras, res, background, **kwargs):
            out = original(mesh, cameras, res, background, **kwargs)
            self.textured.append(kwargs.get("textured"))
            frags = out.layers[0]
            first = mesh.material[frags.triangle] == 0
            per_view = torch.bincount(frags.view[first], minlength=len(cameras))
            self.coverage.append(per_view.float() / (res * res))
            return out

        monkeypatch.setattr(loop_module, "render", spy)


def test_cameras_frame_the_optimized_object_not_a_large_frozen_floor(guidance, monkeypatch):
    config = fidelity_config(iterations=6, batch=4, backgrounds=False)
    floor = frozen("floor", grid(2, 2, size=40.0), [0.0, 0.0, -1.1])
    coverage = {}
    for name, objects in (("alone", [small_sphere()]), ("floor", [small_sphere(), floor])):
        spy = RenderSpy(monkeypatch)
        generate(Scene(objects, "a ball on the floor"), config, guidance=guidance)
        coverage[name] = float(torch.cat(spy.coverage).mean())
    assert coverage["alone"] > 0.02
    assert coverage["floor"] == pytest.approx(coverage["alone"], rel=0.2), coverage


# Where the repositioning puts the object in the image, against a simulation of the reference:
# tests/test_reference_views.py.


def test_repositioning_moves_along_world_x_and_up_whatever_the_camera():
    generator = torch.Generator().manual_seed(1)
    shifted, _ = training_cameras(Config(), 500, generator, np.zeros(3), 1.0)
    generator = torch.Generator().manual_seed(1)
    plain, _ = training_cameras(Config(reposition=False), 500, generator, np.zeros(3), 1.0)
    move = plain.eye - shifted.eye  # the object's move, seen as the camera's opposite
    assert torch.all(move[:, 1] == 0)
    limit = Config().reposition_limit * Config().distance[0]
    assert move[:, [0, 2]].abs().max() <= limit and move[:, [0, 2]].abs().max() > 0.9 * limit


def test_no_grey_views_when_no_vertices_train(guidance, monkeypatch):
    config = fidelity_config(untextured_until=1.0, batch=4)
    spy = RenderSpy(monkeypatch)
    generate(Scene([small_sphere(trainable={"texture"})], "a cup"), config, guidance=guidance)
    assert spy.textured and all(t is None for t in spy.textured)
    spy = RenderSpy(monkeypatch)
    generate(Scene([small_sphere()], "a cup"), config, guidance=guidance)
    # Moving vertices: the reference's first half textured, the rest grey.
    assert all(t.tolist() == [True, True, False, False] for t in spy.textured)


# ----------------------------------------------------------------------------------------------
# Shading and the normal map
# ----------------------------------------------------------------------------------------------


def test_two_sided_shading_lights_a_back_face_as_its_front():
    geometric = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    shading = torch.tensor([[0.0, 0.6, 0.8], [0.0, 0.6, 0.8]])
    to_eye = torch.tensor([[0.0, 0.0, 5.0], [0.0, 0.0, -5.0]])  # the front, then the back
    out = two_sided_normals(shading, geometric, to_eye)
    assert torch.allclose(out[0], shading[0]) and torch.allclose(out[1], -shading[1])
    # A shading normal turned away from the camera bends to the geometric one.
    away = two_sided_normals(
        torch.tensor([[0.0, -1.0, 0.0]]), geometric[:1], torch.tensor([[0.0, 1.0, 0.01]])
    )
    assert torch.allclose(away, geometric[:1])


def test_a_transparent_front_shows_the_back_layer_lit():
    """Seen through a half-transparent front, the inside of a sphere is shaded as the
    reference's two-sided shading does: lit like a front face, not black."""
    sphere = uv_sphere(24, 16)
    albedo = torch.ones(4, 4, 4)
    albedo[..., 3] = 0.3
    positions = torch.tensor(sphere.vertices, dtype=torch.float32)
    mesh = RenderMesh(
        positions,
        positions.clone(),
        torch.tensor(sphere.faces),
        torch.tensor(sphere.uvs, dtype=torch.float32),
        torch.tensor(sphere.uv_faces),
        albedo,
    )
    cameras = held_out_camera(distance=4.0, elevation_deg=0.0)
    black = torch.zeros(1, 32, 32, 3)
    image = render(mesh, cameras, 32, black, light_pos=cameras.eye, layers=2).image
    centre = image[0, 16, 16]
    # front: 0.3 * lit; behind it the back face lit too (two-sided) -> well above 0.3 * lit.
    front_only = render(mesh, cameras, 32, black, light_pos=cameras.eye, layers=1).image
    assert float(centre.mean()) > 1.5 * float(front_only[0, 16, 16].mean())


def test_the_normal_map_trains_in_minus_one_to_one_from_straight_up(guidance):
    """The reference's parameterization: tangent normals in [-1, 1], starting at (0, 0, 1),
    clamped to [-1, 1]: one Adam step moves a normal by about the learning rate."""
    sphere = small_sphere(trainable={"normal_map"})
    config = fidelity_config(iterations=1, lr=0.01, blur_kernel=1)
    state = ObjectState.build(sphere, config, torch.device("cpu"), np.random.default_rng(0))
    assert torch.equal(state.normal_map[0, 0], torch.tensor([0.0, 0.0, 1.0]))
    out = generate(Scene([sphere], "a cup"), config, guidance=guidance).objects[0]
    decoded = 2 * out.normal_map - 1
    step = np.abs(decoded - [0.0, 0.0, 1.0]).max(axis=-1)
    moved = step[step > 0]
    assert len(moved) and np.allclose(moved, 0.01, rtol=0.05)


# ----------------------------------------------------------------------------------------------
# Reproducibility
# ----------------------------------------------------------------------------------------------


def test_two_seeded_runs_are_bit_identical_by_default():
    """Same seed, device and thread count: the same result, bit for bit. Without the
    deterministic algorithms (``deterministic=False``, and today's main before it), two such
    30-iteration runs of the shipped model on 2 threads differ by tenths in a vertex."""
    from clipmesh.guidance import ClipGuidance, ModelSpec

    guidance = ClipGuidance([ModelSpec("offline-shapes", None)], device="cpu")
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    config = Config(
        iterations=30,
        batch=8,
        render_res=64,
        texture_res=64,
        lr=0.04,
        distance=(3.0, 6.0),
        fov_deg=(30.0, 60.0),
        device="cpu",
        checkpoint_every=0,
    )
    try:
        runs = []
        for _ in range(2):
            sphere = template_sphere()
            sphere.trainable = frozenset({"vertices", "texture"})
            runs.append(generate(Scene([sphere], "a red cube"), config, guidance=guidance))
    finally:
        torch.set_num_threads(threads)
    a, b = (r.objects[0] for r in runs)
    assert runs[0].losses == runs[1].losses
    assert np.array_equal(a.control_vertices, b.control_vertices)
    assert np.array_equal(a.albedo, b.albedo)
    assert not torch.are_deterministic_algorithms_enabled()  # restored after the run
