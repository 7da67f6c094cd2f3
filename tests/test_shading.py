"""Shading (clipmesh/render/shading.py) against independent references.

References are written here from scratch: numpy formulas for Lambert and over-compositing,
hand-built meshes whose tangents are known in closed form, Rodrigues rotations for normal
mapping, and finite differences (gradcheck) for every hand-written backward.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from clipmesh.geometry.primitives import grid, uv_sphere
from clipmesh.render.shading import (
    composite_layers,
    diffuse,
    perturb_normals,
    tangent_corner_index,
    vertex_tangents,
)

F64 = torch.float64


def t64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=F64)


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def frames_of(mesh, positions=None):
    pos = t64(mesh.vertices if positions is None else positions)
    return vertex_tangents(
        pos, torch.from_numpy(mesh.faces), t64(mesh.uvs), torch.from_numpy(mesh.uv_faces)
    )


def corner_tangents(frames) -> np.ndarray:
    """[F,3,3] tangent of every face corner."""
    return frames.tangent[..., frames.index, :].numpy()


def bitangents(normal: np.ndarray, tangent: np.ndarray, sign: np.ndarray) -> np.ndarray:
    return sign * np.cross(normal, tangent)


# ----------------------------------------------------------------------------------------------
# vertex_tangents
# ----------------------------------------------------------------------------------------------


def test_flat_grid_tangent_is_x_and_bitangent_is_y_at_every_corner():
    mesh = grid(5, 4, size=2.0)  # XY plane, UV = normalised XY, normals +Z
    frames = frames_of(mesh)
    # Every UV point belongs to one vertex here: tangents are per UV point.
    assert torch.equal(frames.index, torch.from_numpy(mesh.uv_faces))
    assert frames.tangent.shape == (len(mesh.uvs), 3)
    corners = corner_tangents(frames)
    np.testing.assert_allclose(corners, np.broadcast_to([1.0, 0.0, 0.0], corners.shape), atol=1e-12)
    sign = frames.sign[frames.index].numpy()
    assert np.all(sign == 1.0)
    b = bitangents(np.array([0.0, 0.0, 1.0]), corners, sign)
    np.testing.assert_allclose(b, np.broadcast_to([0.0, 1.0, 0.0], b.shape), atol=1e-12)


@pytest.mark.parametrize("angle", [0.3, 2.0, -1.1])
def test_rotated_uv_chart_gives_closed_form_tangent(angle):
    # UV = R(a) XY (u = cos a x - sin a y, v = sin a x + cos a y), so XY = R(a)^T UV and
    # dP/du = R(a)^T e_u = (cos a, -sin a, 0). A rotation keeps the frame right-handed.
    mesh = grid(3, 3)
    c, s = math.cos(angle), math.sin(angle)
    xy = mesh.vertices[:, :2]
    uvs = np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], axis=1)
    mesh = type(mesh)(mesh.vertices, mesh.faces, uvs, mesh.uv_faces)
    frames = frames_of(mesh)
    corners = corner_tangents(frames)
    np.testing.assert_allclose(corners, np.broadcast_to([c, -s, 0.0], corners.shape), atol=1e-12)
    assert torch.all(frames.sign == 1.0)


def test_mirrored_uv_chart_flips_the_sign_so_the_bitangent_still_follows_v():
    mesh = grid(3, 2)
    uvs = np.stack([-mesh.vertices[:, 0], mesh.vertices[:, 1]], axis=1)  # u = -x, v = y
    mesh = type(mesh)(mesh.vertices, mesh.faces, uvs, mesh.uv_faces)
    frames = frames_of(mesh)
    corners = corner_tangents(frames)
    sign = frames.sign[frames.index].numpy()
    np.testing.assert_allclose(
        corners, np.broadcast_to([-1.0, 0.0, 0.0], corners.shape), atol=1e-12
    )
    assert np.all(sign == -1.0)
    b = bitangents(np.array([0.0, 0.0, 1.0]), corners, sign)
    np.testing.assert_allclose(b, np.broadcast_to([0.0, 1.0, 0.0], b.shape), atol=1e-12)


def test_uv_seam_keeps_separate_tangents_on_either_side():
    # Two unit squares in the XY plane sharing the edge x = 1 (vertices 1 and 4). The left
    # square's UVs are its XY (tangent +X); the right square's chart is rotated by 90 degrees
    # (u = y, v = 1 - (x - 1); tangent +Y). The shared vertices therefore have two UV points
    # each, and their corners must keep +X on the left and +Y on the right: merging across
    # the seam would give (X + Y) / sqrt 2 there.
    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0]], dtype=np.float64
    )
    faces = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]])
    uvs = np.array(
        [
            [0, 0], [1, 0], [0, 1], [1, 1],  # left: vertices 0, 1, 3, 4
            [0, 1], [0, 0], [1, 1], [1, 0],  # right: vertices 1, 2, 4, 5 (u = y, v = 2 - x)
        ],
        dtype=np.float64,
    )  # fmt: skip
    uv_faces = np.array([[0, 1, 3], [0, 3, 2], [4, 5, 7], [4, 7, 6]])
    frames = vertex_tangents(
        t64(vertices), torch.from_numpy(faces), t64(uvs), torch.from_numpy(uv_faces)
    )
    corners = corner_tangents(frames)
    np.testing.assert_allclose(corners[:2], np.broadcast_to([1.0, 0.0, 0.0], (2, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(corners[2:], np.broadcast_to([0.0, 1.0, 0.0], (2, 3, 3)), atol=1e-12)
    # Both charts are counter-clockwise like the faces: right-handed frames.
    assert torch.all(frames.sign == 1.0)
    # Corners that share a vertex and a UV point share a key.
    assert frames.index[0, 0] == frames.index[1, 0]  # vertex 0, UV 0
    assert frames.index[0, 1] != frames.index[2, 0]  # vertex 1: UV 1 (left) vs UV 4 (right)


def test_shared_corner_tangent_is_the_area_weighted_mean():
    # Two flat faces sharing the edge (v0, v2) and its UV points, but with different linear UV
    # maps: face A (area 2) has u = x / 2, so dP/du = +X; face B (area 1) maps v3 = (-1, 0)
    # to UV (-1, 1), which gives dP/du along (1, 2) / sqrt 5. The shared corners get the
    # area-weighted mean of the two unit directions.
    vertices = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [-1, 0, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = np.array([[0, 0], [1, 0], [0, 1], [-1, 1]], dtype=np.float64)
    frames = vertex_tangents(
        t64(vertices), torch.from_numpy(faces), t64(uvs), torch.from_numpy(faces)
    )
    t_a = np.array([1.0, 0.0, 0.0])
    t_b = np.array([1.0, 2.0, 0.0]) / np.sqrt(5.0)
    shared = unit(2.0 * t_a + 1.0 * t_b)
    expected = np.stack([shared, t_a, shared, t_b])  # keys = UV points 0..3
    np.testing.assert_allclose(frames.tangent.numpy(), expected, atol=1e-12)
    assert torch.all(frames.sign == 1.0)


def test_uv_sphere_tangents_follow_longitude_on_both_sides_of_the_seam():
    segments, rings = 24, 12
    mesh = uv_sphere(segments, rings)
    frames = frames_of(mesh)
    index, key_vertex, key_uv = tangent_corner_index(
        torch.from_numpy(mesh.faces), torch.from_numpy(mesh.uv_faces), len(mesh.vertices)
    )
    assert torch.equal(frames.index, index)
    # Each UV point belongs to one vertex: one key per UV point, in UV order.
    assert torch.equal(key_uv, torch.arange(len(mesh.uvs)))
    # Seam vertices (phi = 0, on the +X half-plane, not the poles) have two keys: u = 0, 1.
    seam = np.flatnonzero((np.abs(mesh.vertices[:, 1]) < 1e-12) & (mesh.vertices[:, 0] > 1e-9))
    assert len(seam) == rings - 1
    for v in seam:
        keys = torch.nonzero(key_vertex == int(v)).flatten()
        assert sorted(mesh.uvs[key_uv[keys].numpy(), 0].tolist()) == [0.0, 1.0]
    # Equirectangular u = phi / 2 pi: every face of the column between phi_s and phi_s+1
    # has dP/du along that column's horizontal chords, the longitude direction at the
    # column's middle phi_s + delta / 2. A seam corner sees only one column: the u = 0 side
    # exactly the east column's chord (phi = +delta / 2), the u = 1 side the west column's
    # (phi = -delta / 2). Merging the two would give +Y, 7.5 degrees off either.
    delta = 2 * np.pi / segments

    def longitude(phi):
        return np.array([-np.sin(phi), np.cos(phi), 0.0])

    tangent = frames.tangent.numpy()
    key_vertex, key_uv = key_vertex.numpy(), key_uv.numpy()
    seam_keys = np.flatnonzero(np.isin(key_vertex, seam))
    for k in seam_keys:
        side = delta / 2 if mesh.uvs[key_uv[k], 0] == 0.0 else -delta / 2
        np.testing.assert_allclose(tangent[k], longitude(side), atol=1e-12)
    # Interior ring corners average the two columns around them: close to the longitude
    # direction at their own phi (up to the unequal areas above and below the vertex).
    ring = np.abs(mesh.vertices[key_vertex, 2]) < 0.999
    ring_keys = np.flatnonzero(ring & ~np.isin(key_vertex, seam))
    p = mesh.vertices[key_vertex[ring_keys]]
    phi = np.arctan2(p[:, 1], p[:, 0])
    expected = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], axis=1)
    cos_angle = np.sum(tangent[ring_keys] * expected, axis=1)
    assert cos_angle.min() > math.cos(delta / 4)
    # Right-handed everywhere: u grows eastward, v northward, normals point outward.
    assert torch.all(frames.sign == 1.0)
    assert np.isfinite(tangent).all()


def test_tangents_rotate_with_the_mesh_and_batch():
    mesh = uv_sphere(12, 8)
    rng = np.random.default_rng(3)
    positions = mesh.vertices + 0.05 * rng.standard_normal(mesh.vertices.shape)
    rot = random_rotation(7)
    base = frames_of(mesh, positions)
    batched = frames_of(mesh, np.stack([positions, positions @ rot.T + [0.3, -2.0, 1.0]]))
    assert batched.tangent.shape == (2, *base.tangent.shape)
    np.testing.assert_allclose(batched.tangent[0].numpy(), base.tangent.numpy(), atol=1e-12)
    np.testing.assert_allclose(batched.tangent[1].numpy(), base.tangent.numpy() @ rot.T, atol=1e-10)
    assert torch.equal(batched.sign[1], base.sign)


def test_degenerate_uv_triangles_give_finite_tangents_and_gradients():
    mesh = grid(3, 3)
    uvs = np.vstack([mesh.uvs, [[0.5, 0.5]], [[0.2, 0.2], [0.4, 0.4], [0.6, 0.6]]])
    uv_faces = mesh.uv_faces.copy()
    n = len(mesh.uvs)
    uv_faces[0] = [n, n, n]  # all three corners on one UV point: zero UV area
    uv_faces[5] = [n + 1, n + 2, n + 3]  # collinear UVs: zero UV area
    positions = t64(mesh.vertices).requires_grad_()
    frames = vertex_tangents(
        positions, torch.from_numpy(mesh.faces), t64(uvs), torch.from_numpy(uv_faces)
    )
    assert torch.isfinite(frames.tangent).all() and torch.isfinite(frames.sign).all()
    # Keys that only degenerate faces touch still get a unit tangent off the normal (+Z).
    lonely = frames.index[[0, 5]].flatten()
    t = frames.tangent[lonely]
    np.testing.assert_allclose(t.norm(dim=-1).detach().numpy(), 1.0, atol=1e-12)
    assert torch.all(t[:, 2].abs() < 0.5)
    # Keys shared with good faces still follow +X.
    good = frames.index[1:5].flatten()
    np.testing.assert_allclose(frames.tangent[good].detach().numpy()[:, 0], 1.0, atol=1e-12)
    (frames.tangent * torch.randn_like(frames.tangent)).sum().backward()
    assert torch.isfinite(positions.grad).all()


def test_degenerate_position_triangle_gives_finite_values():
    mesh = grid(2, 2)
    vertices = mesh.vertices.copy()
    vertices[4] = vertices[0]  # collapse an edge: zero-area faces
    positions = t64(vertices).requires_grad_()
    frames = vertex_tangents(
        positions, torch.from_numpy(mesh.faces), t64(mesh.uvs), torch.from_numpy(mesh.uv_faces)
    )
    frames.tangent.sum().backward()
    assert torch.isfinite(frames.tangent).all() and torch.isfinite(positions.grad).all()


def test_tangents_are_differentiable_in_positions():
    mesh = grid(2, 2)
    rng = np.random.default_rng(0)
    vertices = mesh.vertices + 0.1 * rng.standard_normal(mesh.vertices.shape)
    faces, uvs, uv_faces = (
        torch.from_numpy(mesh.faces),
        t64(mesh.uvs),
        torch.from_numpy(mesh.uv_faces),
    )
    torch.autograd.gradcheck(
        lambda p: vertex_tangents(p, faces, uvs, uv_faces).tangent,
        (t64(vertices).requires_grad_(),),
    )


# ----------------------------------------------------------------------------------------------
# perturb_normals
# ----------------------------------------------------------------------------------------------


def random_frames(n: int, seed: int):
    rng = np.random.default_rng(seed)
    normal = rng.standard_normal((n, 3)) * rng.uniform(0.5, 2.0, (n, 1))  # not unit length
    tangent = rng.standard_normal((n, 3))  # not orthogonal to the normal
    sign = np.where(rng.uniform(size=(n, 1)) < 0.5, -1.0, 1.0)
    return normal, tangent, sign


def gram_schmidt(normal: np.ndarray, tangent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = unit(normal)
    return n, unit(tangent - n * np.sum(n * tangent, axis=-1, keepdims=True))


def rodrigues(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate v about the unit axis by angle (radians), row-wise."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return v * c + np.cross(axis, v) * s + axis * np.sum(axis * v, axis=-1, keepdims=True) * (1 - c)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_flat_normal_map_is_the_identity(dtype):
    normal, tangent, sign = random_frames(1000, 0)
    flat = np.tile([0.5, 0.5, 1.0], (len(normal), 1))
    args = [torch.as_tensor(x, dtype=dtype) for x in (normal, tangent, sign, flat)]
    out = perturb_normals(*args)
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    np.testing.assert_allclose(out.numpy(), unit(normal), atol=tol)
    out_no_sign = perturb_normals(args[0], args[1], None, args[3])
    np.testing.assert_allclose(out_no_sign.numpy(), unit(normal), atol=tol)


def test_tilt_toward_u_rotates_the_normal_toward_the_tangent():
    normal, tangent, sign = random_frames(500, 1)
    rng = np.random.default_rng(2)
    x = rng.uniform(-0.9, 0.9, (500, 1))  # n_ts = (x, 0, z): tilt toward +-T
    z = rng.uniform(0.1, 1.0, (500, 1))
    rgb = np.concatenate([(x + 1) / 2, np.full_like(x, 0.5), (z + 1) / 2], axis=1)
    out = perturb_normals(t64(normal), t64(tangent), t64(sign), t64(rgb)).numpy()
    n, t = gram_schmidt(normal, tangent)
    angle = np.arctan2(x[:, 0], z[:, 0])  # atan of the ratio
    expected = rodrigues(n, unit(np.cross(n, t)), angle)  # about N x T: N turns toward T
    np.testing.assert_allclose(out, expected, atol=1e-12)
    np.testing.assert_allclose(np.sum(out * n, axis=1), np.cos(angle), atol=1e-12)


def test_tilt_toward_v_follows_the_handedness_sign():
    normal, tangent, sign = random_frames(500, 4)
    rng = np.random.default_rng(5)
    y = rng.uniform(-0.9, 0.9, (500, 1))
    z = rng.uniform(0.1, 1.0, (500, 1))
    rgb = np.concatenate([np.full_like(y, 0.5), (y + 1) / 2, (z + 1) / 2], axis=1)
    out = perturb_normals(t64(normal), t64(tangent), t64(sign), t64(rgb)).numpy()
    n, t = gram_schmidt(normal, tangent)
    b = sign * np.cross(n, t)
    expected = rodrigues(n, unit(np.cross(n, b)), np.arctan2(y[:, 0], z[:, 0]))
    np.testing.assert_allclose(out, expected, atol=1e-12)


def test_perturb_normals_matches_numpy_on_image_shapes_and_broadcasts():
    rng = np.random.default_rng(6)
    normal = rng.standard_normal((2, 4, 5, 3))
    tangent = rng.standard_normal((2, 4, 5, 3))
    rgb = rng.uniform(size=(2, 4, 5, 3))
    sign = np.array([-1.0])  # broadcast to every pixel
    out = perturb_normals(t64(normal), t64(tangent), t64(sign), t64(rgb)).numpy()
    n, t = gram_schmidt(normal, tangent)
    m = 2 * rgb - 1
    m[..., 2:] = np.maximum(m[..., 2:], 0.0)  # the reference's shading clamps z at 0
    expected = unit(m[..., :1] * t + m[..., 1:2] * sign * np.cross(n, t) + m[..., 2:] * n)
    np.testing.assert_allclose(out, expected, atol=1e-12)


def test_normals_pointing_into_the_surface_are_clamped_to_the_tangent_plane():
    """nvdiffmodeling's ``_perturb_normal`` clamps the tangent-space z at 0: a map value
    below 0.5 in z shades as z = 0 and passes no gradient to z."""
    normal, tangent, sign = random_frames(50, 11)
    rng = np.random.default_rng(12)
    xy = rng.uniform(0.0, 1.0, (50, 2))
    inward = t64(np.concatenate([xy, rng.uniform(0.0, 0.45, (50, 1))], axis=1)).requires_grad_()
    in_plane = t64(np.concatenate([xy, np.full((50, 1), 0.5)], axis=1))
    args = (t64(normal), t64(tangent), t64(sign))
    out = perturb_normals(*args, inward)
    np.testing.assert_allclose(out.detach().numpy(), perturb_normals(*args, in_plane).numpy())
    out.sum().backward()
    assert torch.all(inward.grad[:, 2] == 0) and torch.any(inward.grad[:, :2] != 0)


def test_perturb_normals_gradients_match_finite_differences():
    normal, tangent, sign = random_frames(6, 8)
    rgb = np.random.default_rng(9).uniform(size=(6, 3))
    args = [t64(x).requires_grad_() for x in (normal, tangent, sign, rgb)]
    torch.autograd.gradcheck(perturb_normals, args)
    torch.autograd.gradcheck(
        lambda n, t, c: perturb_normals(n, t, None, c), [args[0], args[1], args[3]]
    )
    # Broadcast inputs: one tangent and one map colour for all pixels.
    t1 = t64(tangent[:1]).requires_grad_()
    c1 = t64(rgb[:1]).requires_grad_()
    torch.autograd.gradcheck(lambda n, t, c: perturb_normals(n, t, None, c), [args[0], t1, c1])


def test_perturb_normals_parallel_tangent_is_finite():
    normal = t64([[0.0, 0.0, 2.0], [0.0, 0.0, 0.0]]).requires_grad_()
    tangent = t64([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]).requires_grad_()
    rgb = t64([[0.9, 0.2, 0.8], [0.9, 0.2, 0.8]])
    out = perturb_normals(normal, tangent, None, rgb)
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(normal.grad).all()
    assert torch.isfinite(tangent.grad).all()


# ----------------------------------------------------------------------------------------------
# diffuse
# ----------------------------------------------------------------------------------------------


def lambert_numpy(albedo, normal, position, light, power, ambient, falloff=False):
    to_light = light - position
    dist = np.linalg.norm(to_light, axis=-1, keepdims=True)
    cos = np.maximum(np.sum(normal * to_light, axis=-1, keepdims=True) / dist, 0.0)
    if falloff:
        cos = cos / dist**2
    return albedo * (ambient + power / np.pi * cos)


@pytest.mark.parametrize("falloff", [False, True])
def test_diffuse_matches_numpy_lambert(falloff):
    rng = np.random.default_rng(10)
    shape = (3, 6, 7)
    albedo = rng.uniform(size=(*shape, 3))
    normal = unit(rng.standard_normal((*shape, 3)))
    position = rng.uniform(-1, 1, (*shape, 3))
    light = rng.uniform(-10, 10, (3, 1, 1, 3))  # one light per view, broadcast over pixels
    power = rng.uniform(1, 8, (3, 1, 1, 1))
    expected = lambert_numpy(albedo, normal, position, light, power, 0.1, falloff)
    out = diffuse(
        t64(albedo), t64(normal), t64(position), t64(light), light_power=t64(power),
        ambient=0.1, falloff=falloff,
    )  # fmt: skip
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-12, atol=1e-14)
    out32 = diffuse(
        *(torch.tensor(x, dtype=torch.float32) for x in (albedo, normal, position, light)),
        light_power=5.0,
        falloff=falloff,
    )
    np.testing.assert_allclose(
        out32.numpy(), lambert_numpy(albedo, normal, position, light, 5.0, 0.1, falloff), atol=1e-5
    )


def test_back_facing_light_gives_ambient_only():
    rng = np.random.default_rng(11)
    normal = unit(rng.standard_normal((200, 3)))
    position = rng.uniform(-1, 1, (200, 3))
    # Put the light behind every surface point: position - (random distance) * normal.
    light = position - rng.uniform(0.5, 10.0, (200, 1)) * unit(
        normal + 0.3 * rng.uniform(-1, 1, (200, 3))
    )
    assert np.all(np.sum(normal * (light - position), axis=1) < 0)
    albedo = rng.uniform(size=(200, 3))
    ambient = t64([0.05, 0.1, 0.2])  # a coloured ambient
    out = diffuse(t64(albedo), t64(normal), t64(position), t64(light), ambient=ambient)
    np.testing.assert_array_equal(out.numpy(), albedo * ambient.numpy())


def test_default_light_keeps_a_grey_object_in_range():
    # Documented choice: no falloff, power 5 -> a 0.5 albedo peaks at 0.5 (0.1 + 5 / pi).
    for distance in (5.0, 12.0):
        out = diffuse(
            t64([[0.5, 0.5, 0.5]]), t64([[0.0, 0.0, 1.0]]), t64([[0.0, 0.0, 1.0]]),
            t64([[0.0, 0.0, 1.0 + distance]]),
        )  # fmt: skip
        np.testing.assert_allclose(out.numpy(), 0.5 * (0.1 + 5.0 / np.pi), rtol=1e-12)


@pytest.mark.parametrize("falloff", [False, True])
def test_diffuse_gradients_match_finite_differences(falloff):
    rng = np.random.default_rng(12)
    albedo = t64(rng.uniform(size=(2, 5, 3))).requires_grad_()
    normal = t64(unit(rng.standard_normal((2, 5, 3)))).requires_grad_()
    position = t64(rng.uniform(-1, 1, (2, 5, 3))).requires_grad_()
    light = t64(rng.uniform(-4, 4, (2, 1, 3))).requires_grad_()
    power = t64([[[5.0]], [[3.0]]]).requires_grad_()
    ambient = t64([0.1, 0.2, 0.05]).requires_grad_()
    torch.autograd.gradcheck(
        lambda *a: diffuse(*a[:4], light_power=a[4], ambient=a[5], falloff=falloff),
        (albedo, normal, position, light, power, ambient),
    )


# ----------------------------------------------------------------------------------------------
# composite_layers
# ----------------------------------------------------------------------------------------------


def over_numpy(rgb, alpha, background):
    """Front-to-back 'over', accumulating transmittance (independent of the nested form)."""
    out = np.zeros(np.broadcast_shapes(rgb[0].shape, np.shape(background)))
    transmittance = np.ones(alpha[0].shape)
    for c, a in zip(rgb, alpha, strict=True):
        out = out + transmittance * a * c
        transmittance = transmittance * (1 - a)
    return out + transmittance * background


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_composite_matches_over_operations(layers):
    rng = np.random.default_rng(13 + layers)
    rgb = rng.uniform(size=(layers, 2, 4, 4, 3))
    alpha = rng.uniform(size=(layers, 2, 4, 4, 1))
    alpha[:, :, 0, 0] = 0.0  # pixels no layer covers: the background shows
    background = rng.uniform(size=(2, 1, 1, 3))
    out = composite_layers(t64(rgb), t64(alpha), t64(background)).numpy()
    np.testing.assert_allclose(out, over_numpy(rgb, alpha, background), atol=1e-14)
    np.testing.assert_array_equal(out[:, 0, 0], np.broadcast_to(background[:, 0, 0], (2, 3)))
    if layers == 2:  # the nested form written out
        nested = alpha[0] * rgb[0] + (1 - alpha[0]) * (
            alpha[1] * rgb[1] + (1 - alpha[1]) * background
        )
        np.testing.assert_allclose(out, nested, atol=1e-14)
    # A sequence of layers gives the same as the stacked tensor.
    seq = composite_layers(list(t64(rgb)), list(t64(alpha)), t64(background)).numpy()
    np.testing.assert_array_equal(seq, out)


def test_opaque_front_layer_hides_everything_behind():
    rng = np.random.default_rng(20)
    rgb = t64(rng.uniform(size=(2, 50, 3)))
    alpha = t64(np.stack([np.ones((50, 1)), rng.uniform(size=(50, 1))]))
    out = composite_layers(rgb, alpha, t64(rng.uniform(size=(50, 3))))
    np.testing.assert_array_equal(out.numpy(), rgb[0].numpy())


def test_composite_gradients_match_finite_differences():
    rng = np.random.default_rng(21)
    rgb = t64(rng.uniform(size=(2, 3, 4, 3))).requires_grad_()
    alpha = t64(rng.uniform(0.05, 0.95, size=(2, 3, 4, 1))).requires_grad_()
    background = t64(rng.uniform(size=(3, 1, 3))).requires_grad_()
    torch.autograd.gradcheck(composite_layers, (rgb, alpha, background))
