"""Cameras against a hand-written pinhole model, Blender's own camera, and the paper's sampling.

References: a numpy pinhole (basis from the definition: -Z towards the target, X = forward x up,
focal length 1 / tan(fov / 2)); Blender's ``Vector.to_track_quat('-Z', 'Y')`` (how Blender points
a camera: -Z at the target, Y towards world Z) and ``bpy_extras.object_utils.world_to_camera_view``
(Blender's projection, sensor fit 'AUTO', normalized image coordinates from the bottom-left);
the distributions' known moments (Beta(1, 5) mean 1/6, cosine-weighted E[cos theta] = 2/3) with
tolerances of a few standard errors.
"""

import math

import numpy as np
import pytest
import torch

from clipmesh.render.camera import (
    Cameras,
    apply_image_offsets,
    held_out_camera,
    image_offsets,
    light_directions,
    look_at,
    perspective,
    sample_cameras,
    transform,
)

F64 = torch.float64


def random_setup(seed, n=8):
    """Random eyes, targets, fovs (float64) with eye-target distances of 1-10."""
    rng = np.random.default_rng(seed)
    target = rng.normal(size=(n, 3)) * 2
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    eye = target + direction * rng.uniform(1, 10, size=(n, 1))
    fov = rng.uniform(20, 100, size=n)
    return eye, target, fov, rng


def project(points, eye, target, fov, near=0.1, far=100.0):
    """Our NDC [B,V,3] and w [B,V] of world points [B,V,3] (numpy in, numpy out)."""
    view = look_at(torch.from_numpy(eye), torch.from_numpy(target))
    proj = perspective(torch.from_numpy(fov), near=near, far=far)
    clip = transform(torch.from_numpy(points), proj @ view).numpy()
    return clip[..., :3] / clip[..., 3:], clip[..., 3]


def pinhole(points, eye, target, fov):
    """NDC x, y and depth by hand: camera basis from its definition, f = 1 / tan(fov / 2)."""
    out = []
    for p, e, t, a in zip(points, eye, target, fov, strict=True):
        forward = (t - e) / np.linalg.norm(t - e)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        rel = p - e
        depth = rel @ forward
        focal = 1 / math.tan(math.radians(a) / 2)
        out.append(np.stack([focal * rel @ right / depth, focal * rel @ up / depth, depth], -1))
    return np.stack(out)


def points_in_view(eye, target, fov, rng, v=50, extent=0.9):
    """World points [B,V,3] at NDC x, y within +-extent (1: the frustum), depth 0.5-20."""
    ndc = rng.uniform(-extent, extent, size=(len(eye), v, 2))
    depth = rng.uniform(0.5, 20, size=(len(eye), v))
    pts = []
    for i in range(len(eye)):
        forward = (target[i] - eye[i]) / np.linalg.norm(target[i] - eye[i])
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        half = math.tan(math.radians(fov[i]) / 2)
        x = ndc[i, :, 0:1] * half * depth[i, :, None]
        y = ndc[i, :, 1:2] * half * depth[i, :, None]
        pts.append(eye[i] + depth[i, :, None] * forward + x * right + y * up)
    return np.stack(pts), ndc, depth


# --- look_at / perspective / transform ---------------------------------------------------------


def test_optical_axis_maps_to_ndc_centre():
    eye, target, fov, _ = random_setup(0)
    along = np.linspace(0.2, 5.0, 7)[None, :, None]
    points = eye[:, None] + along * (target - eye)[:, None]  # in front of the camera
    ndc, w = project(points, eye, target, fov)
    np.testing.assert_allclose(ndc[..., :2], 0.0, atol=1e-12)
    assert (w > 0).all()


def test_near_and_far_planes_map_to_minus_and_plus_one():
    eye, target, fov, rng = random_setup(1)
    near, far = 0.3, 42.0
    forward = (target - eye) / np.linalg.norm(target - eye, axis=1, keepdims=True)
    # Points on the planes, also off the axis (the planes are perpendicular to the axis).
    lateral = rng.normal(size=(len(eye), 5, 3)) * 0.01
    lateral -= (lateral * forward[:, None]).sum(-1, keepdims=True) * forward[:, None]
    for depth, expected in ((near, -1.0), (far, 1.0)):
        points = eye[:, None] + depth * forward[:, None] + lateral * depth
        ndc, w = project(points, eye, target, fov, near, far)
        np.testing.assert_allclose(ndc[..., 2], expected, atol=1e-9)
        np.testing.assert_allclose(w, depth, rtol=1e-12)


def test_front_view_has_x_right_and_z_up():
    # From the front (-Y, Blender's Numpad 1) world +X is to the right and +Z up in the image.
    eye = np.array([[0.0, -10.0, 0.0]])
    origin = np.zeros((1, 3))
    points = np.array([[[1.0, 0, 0], [0, 0, 1.0], [-1.0, 0, 0], [0, 0, -1.0]]])
    ndc, _ = project(points, eye, origin, np.array([60.0]))
    x, y = ndc[0, :, 0], ndc[0, :, 1]
    assert x[0] > 0 and abs(y[0]) < 1e-12
    assert y[1] > 0 and abs(x[1]) < 1e-12
    assert x[2] < 0 and y[3] < 0
    # And the camera's own axes (rows of the view matrix) map to right / up of the image.
    view = look_at(torch.from_numpy(eye), torch.from_numpy(origin))[0].numpy()
    right, up = view[0, :3], view[1, :3]
    ndc, _ = project(origin[None] + np.stack([right, up])[None], eye, origin, np.array([60.0]))
    assert ndc[0, 0, 0] > 0 and abs(ndc[0, 0, 1]) < 1e-12
    assert ndc[0, 1, 1] > 0 and abs(ndc[0, 1, 0]) < 1e-12


def test_projection_matches_hand_written_pinhole():
    eye, target, fov, rng = random_setup(2)
    points = rng.normal(size=(len(eye), 40, 3)) * 3
    ndc, w = project(points, eye, target, fov)
    ref = pinhole(points, eye, target, fov)
    np.testing.assert_allclose(ndc[..., :2], ref[..., :2], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(w, ref[..., 2], rtol=1e-12, atol=1e-12)


def test_view_matrix_is_a_rigid_motion_and_differentiable():
    eye, target, _, _ = random_setup(3)
    view = look_at(torch.from_numpy(eye), torch.from_numpy(target))
    rotation = view[:, :3, :3]
    eye3 = torch.eye(3, dtype=F64).expand_as(rotation)
    torch.testing.assert_close(rotation @ rotation.transpose(1, 2), eye3)
    torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(len(eye), dtype=F64))
    # The eye maps to the camera's origin.
    origin = transform(torch.from_numpy(eye)[:, None], view)[:, 0]
    torch.testing.assert_close(origin, torch.tensor([0.0, 0, 0, 1], dtype=F64).expand_as(origin))
    e = torch.from_numpy(eye[:2]).requires_grad_()
    t = torch.from_numpy(target[:2]).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: look_at(a, b), (e, t))
    fov = torch.tensor([40.0, 70.0], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: perspective(f, 1.5, 0.2, 30.0), (fov,))


def test_transform_shared_and_batched_points():
    rng = np.random.default_rng(4)
    m = torch.from_numpy(rng.normal(size=(3, 4, 4)))
    p = torch.from_numpy(rng.normal(size=(5, 3)))
    homogeneous = torch.cat([p, torch.ones(5, 1, dtype=F64)], 1)
    expected = torch.einsum("bij,vj->bvi", m, homogeneous)
    torch.testing.assert_close(transform(p, m), expected)
    torch.testing.assert_close(transform(p.expand(3, 5, 3), m), expected)


def test_perspective_shapes_and_aspect():
    assert perspective(60.0).shape == (1, 4, 4)
    assert perspective(torch.tensor([30.0, 60.0, 90.0])).shape == (3, 4, 4)
    proj = perspective(90.0, aspect=2.0, dtype=F64)[0]
    assert proj[1, 1] == pytest.approx(1.0) and proj[0, 0] == pytest.approx(0.5)


@pytest.mark.parametrize(
    ("eye", "up", "right", "image_up"),
    [
        ((0, 0, 7.0), (0, 0, 1.0), (1, 0, 0), (0, 1, 0)),  # above: Blender's top view
        ((0, 0, -7.0), (0, 0, 1.0), (-1, 0, 0), (0, 1, 0)),  # below: bottom view
        ((0, 5.0, 0), (0, 1.0, 0), None, None),  # along a Y up: falls back to Z
    ],
)
def test_look_at_along_up_falls_back(eye, up, right, image_up):
    view = look_at(torch.tensor([eye], dtype=F64), torch.zeros(3, dtype=F64), up)[0]
    rotation = view[:3, :3]
    assert torch.isfinite(view).all()
    torch.testing.assert_close(rotation @ rotation.T, torch.eye(3, dtype=F64))
    forward = -rotation[2]
    torch.testing.assert_close(forward, -torch.tensor(eye, dtype=F64) / np.linalg.norm(eye))
    if right is not None:
        torch.testing.assert_close(rotation[0], torch.tensor(right, dtype=F64))
        torch.testing.assert_close(rotation[1], torch.tensor(image_up, dtype=F64))


# --- Blender's camera as the reference ----------------------------------------------------------


@pytest.fixture(scope="module")
def blender_scene():
    import bpy  # a test dependency (pyproject.toml): missing it is a failure, not a skip

    scene = bpy.data.scenes.new("clipmesh_camera_test")
    scene.render.resolution_x = scene.render.resolution_y = 64
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    data = bpy.data.cameras.new("clipmesh_camera_test")
    data.sensor_fit = "AUTO"
    camera = bpy.data.objects.new("clipmesh_camera_test", data)
    scene.collection.objects.link(camera)
    yield bpy, scene, camera
    bpy.data.objects.remove(camera)
    bpy.data.cameras.remove(data)
    bpy.data.scenes.remove(scene)


@pytest.mark.blender
def test_look_at_matches_blender_track_to(blender_scene):
    from mathutils import Vector

    eye, target, _, _ = random_setup(5, n=20)
    view = look_at(torch.from_numpy(eye), torch.from_numpy(target)).numpy()
    for i in range(len(eye)):
        # Blender's way of aiming a camera: local -Z along the direction, local Y to world Z.
        quat = Vector(target[i] - eye[i]).to_track_quat("-Z", "Y")
        camera_to_world = np.array(quat.to_matrix())
        np.testing.assert_allclose(view[i, :3, :3], camera_to_world.T, atol=1e-6)


@pytest.mark.blender
def test_projection_matches_blender_camera(blender_scene):
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Matrix, Vector

    _, scene, camera = blender_scene
    eye, target, fov, rng = random_setup(6, n=10)
    # In and around the view; Blender works in float32, so no points very close to the camera
    # (the float32 rounding of its matrix, magnified by 1 / depth).
    points = points_in_view(eye, target, fov, rng, 30, extent=1.5)[0]
    offsets = rng.uniform(-0.3, 0.3, size=(len(eye), 2))
    view = look_at(torch.from_numpy(eye), torch.from_numpy(target))
    clip = transform(torch.from_numpy(points), perspective(torch.from_numpy(fov)) @ view)
    shifted = apply_image_offsets(clip, torch.from_numpy(offsets)).numpy()
    clip = clip.numpy()
    for i in range(len(eye)):
        camera.matrix_world = Matrix(np.linalg.inv(view[i].numpy()).tolist())
        camera.data.angle = math.radians(fov[i])
        for image_shift, ours in (((0.0, 0.0), clip[i]), (offsets[i], shifted[i])):
            # Blender's shift is in units of the image width (ours: NDC, half the width), and
            # shifting the frame right moves the picture left.
            camera.data.shift_x, camera.data.shift_y = -image_shift[0] / 2, -image_shift[1] / 2
            theirs = np.array([world_to_camera_view(scene, camera, Vector(p)) for p in points[i]])
            # Blender: (0, 0) bottom-left, (1, 1) top-right, z = depth. Ours: NDC, w = depth.
            np.testing.assert_allclose(2 * theirs[:, :2] - 1, ours[:, :2] / ours[:, 3:], atol=1e-5)
            np.testing.assert_allclose(theirs[:, 2], ours[:, 3], rtol=1e-5, atol=1e-5)
        camera.data.shift_x = camera.data.shift_y = 0.0


# --- image offsets -------------------------------------------------------------------------------


def test_image_offsets_translate_ndc_only():
    eye, target, fov, rng = random_setup(7)
    points, ndc, _ = points_in_view(eye, target, fov, rng)
    gen = torch.Generator().manual_seed(3)
    offsets = image_offsets(len(eye), gen, 0.25, dtype=F64)
    assert offsets.shape == (len(eye), 2) and offsets.abs().max() <= 0.25
    assert offsets.abs().max() > 0.1  # actually random, not zeros
    matrix = perspective(torch.from_numpy(fov)) @ look_at(
        torch.from_numpy(eye), torch.from_numpy(target)
    )
    clip = transform(torch.from_numpy(points), matrix)
    moved = apply_image_offsets(clip, offsets)
    torch.testing.assert_close(moved[..., 2:], clip[..., 2:])  # depth and w untouched
    torch.testing.assert_close(
        moved[..., :2] / moved[..., 3:], torch.from_numpy(ndc) + offsets[:, None]
    )
    # The same as a translation in clip space (T @ proj @ view), applied to clip coordinates.
    translate = torch.eye(4, dtype=F64).repeat(len(offsets), 1, 1)
    translate[:, :2, 3] = offsets
    torch.testing.assert_close(transform(torch.from_numpy(points), translate @ matrix), moved)
    again = image_offsets(len(eye), torch.Generator().manual_seed(3), 0.25, dtype=F64)
    torch.testing.assert_close(again, offsets)


# --- the paper's random views -------------------------------------------------------------------

CENTRE = (0.5, -1.0, 2.0)
RADIUS = 0.7


def sample(n, seed, **kwargs):
    kwargs = {"centre": CENTRE, "radius": RADIUS, "dtype": F64, **kwargs}
    return sample_cameras(n, generator=torch.Generator().manual_seed(seed), **kwargs)


def test_sampling_is_reproducible_and_prefix_stable():
    a, b, c = sample(16, 11), sample(16, 11), sample(16, 12)
    for field in ("view", "proj", "eye", "fov_deg"):
        torch.testing.assert_close(getattr(a, field), getattr(b, field), rtol=0, atol=0)
        assert not torch.allclose(getattr(a, field), getattr(c, field))
    torch.testing.assert_close(sample(5, 11).eye, a.eye[:5], rtol=0, atol=0)
    assert sample_cameras(3, generator=torch.Generator().manual_seed(0)).view.dtype == torch.float32


def test_sampled_cameras_orbit_and_look_at_the_centre():
    cams = sample(2000, 13)
    centre = torch.tensor(CENTRE, dtype=F64)
    dist = torch.linalg.vector_norm(cams.eye - centre, dim=1)
    assert dist.min() >= 5 * RADIUS and dist.max() <= 12 * RADIUS
    assert dist.min() < 5.1 * RADIUS and dist.max() > 11.9 * RADIUS  # uses the whole range
    assert cams.fov_deg.min() >= 30 and cams.fov_deg.max() <= 90
    assert cams.fov_deg.min() < 31 and cams.fov_deg.max() > 89
    clip = transform(centre[None], cams.clip_matrix)[:, 0]
    torch.testing.assert_close(clip[:, :2] / clip[:, 3:], torch.zeros(len(cams), 2, dtype=F64))
    torch.testing.assert_close(clip[:, 3], dist)  # in front, at the sampled distance
    # The whole bounding sphere lies between the clip planes: its nearest and farthest points.
    axis = (cams.eye - centre) / dist[:, None]
    for sign in (1, -1):
        extreme = transform((centre + sign * RADIUS * axis)[:, None], cams.clip_matrix)[:, 0]
        assert (extreme[:, 2] / extreme[:, 3]).abs().max() < 1
    torch.testing.assert_close(cams.target, centre.expand(len(cams), 3))
    # The projection's focal length is the sampled fov's.
    focal = 1 / torch.tan(torch.deg2rad(cams.fov_deg) / 2)
    torch.testing.assert_close(cams.proj[:, 1, 1], focal)
    torch.testing.assert_close(cams.proj[:, 0, 0], focal)


def test_elevation_follows_ninety_degrees_times_beta_1_5():
    n = 20000
    cams = sample(n, 17)
    rel = cams.eye - torch.tensor(CENTRE, dtype=F64)
    elevation = torch.rad2deg(torch.asin(rel[:, 2] / torch.linalg.vector_norm(rel, dim=1)))
    assert elevation.min() >= 0 and elevation.max() <= 90
    mean, std = 90 / 6, 90 * math.sqrt(5 / (36 * 7))  # Beta(1, 5): 1/6, sqrt(ab/(a+b)^2(a+b+1))
    assert abs(elevation.mean().item() - mean) < 4 * std / math.sqrt(n)
    # CDF 1 - (1 - x)^5 at 30 deg (x = 1/3): 86.8 % of views below 30 deg.
    p = 1 - (2 / 3) ** 5
    below = (elevation < 30).double().mean().item()
    assert abs(below - p) < 4 * math.sqrt(p * (1 - p) / n)


def test_azimuth_convention_and_uniformity():
    centre = torch.tensor(CENTRE, dtype=F64)
    front = sample(4, 0, azimuth=(0.0, 0.0), elevation_max_deg=0.0)
    rel = (front.eye - centre) / torch.linalg.vector_norm(front.eye - centre, dim=1, keepdim=True)
    torch.testing.assert_close(rel, torch.tensor([0.0, -1, 0], dtype=F64).expand(4, 3))
    side = sample(4, 0, azimuth=(90.0, 90.0), elevation_max_deg=0.0)  # counter-clockwise: +X
    rel = (side.eye - centre) / torch.linalg.vector_norm(side.eye - centre, dim=1, keepdim=True)
    torch.testing.assert_close(rel, torch.tensor([1.0, 0, 0], dtype=F64).expand(4, 3))
    n = 8000
    rel = sample(n, 19).eye - centre
    azimuth = torch.rad2deg(torch.atan2(rel[:, 0], -rel[:, 1])) % 360
    counts = torch.histc(azimuth, bins=4, min=0, max=360)
    assert (counts - n / 4).abs().max() < 4 * math.sqrt(n * 0.25 * 0.75)


def test_light_positions_are_cosine_distributed_around_the_camera():
    n = 20000
    cams = sample(n, 23)
    lights = light_directions(cams, torch.Generator().manual_seed(5))
    centre = torch.tensor(CENTRE, dtype=F64)
    to_eye, to_light = cams.eye - centre, lights - centre
    dist_eye = torch.linalg.vector_norm(to_eye, dim=1)
    dist_light = torch.linalg.vector_norm(to_light, dim=1)
    torch.testing.assert_close(dist_light, dist_eye)
    cos = (to_eye * to_light).sum(1) / (dist_eye * dist_light)
    assert cos.min() >= 0  # within 90 degrees of the camera direction
    # Cosine-weighted: E[cos] = 2/3, Var = 1/2 - 4/9 = 1/18 (uniform on the hemisphere: 1/2).
    assert abs(cos.mean().item() - 2 / 3) < 4 * math.sqrt(1 / 18 / n)
    # Seeded, and the centre may be given explicitly.
    again = light_directions(cams, torch.Generator().manual_seed(5), centre=centre)
    torch.testing.assert_close(again, lights, rtol=0, atol=0)
    bare = Cameras(cams.view, cams.proj, cams.eye, cams.fov_deg)
    with pytest.raises(ValueError, match="centre"):
        light_directions(bare, torch.Generator())


def test_held_out_camera_and_cameras_helpers():
    cam = held_out_camera(CENTRE, RADIUS)
    assert len(cam) == 1 and cam.view.dtype == torch.float32
    rel = cam.eye[0].double() - torch.tensor(CENTRE, dtype=F64)
    assert torch.linalg.vector_norm(rel).item() == pytest.approx(10 * RADIUS, rel=1e-6)
    assert math.degrees(math.asin(rel[2] / rel.norm())) == pytest.approx(45, abs=1e-4)
    assert rel[1] < 0 and abs(rel[0]) < 1e-5  # from the front
    assert cam.fov_deg.item() == pytest.approx(60.0)
    cams = sample(6, 29)
    part = cams[2:4]
    assert len(part) == 2 and len(cams[-1]) == 1
    torch.testing.assert_close(part.clip_matrix, cams.clip_matrix[2:4])
    moved = cams.to("cpu", torch.float32)
    assert moved.eye.dtype == torch.float32 and moved.target.dtype == torch.float32
