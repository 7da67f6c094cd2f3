"""MikkTSpace tangent frames and Blender's vertex normals (clipmesh/render/tangents.py).

Closed forms on hand-built meshes here; Blender's own ``Mesh.calc_tangents()`` and vertex
normals, the oracle the issue names, in test_tangents_vs_blender.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from clipmesh.geometry.primitives import grid, uv_sphere
from clipmesh.render.tangents import mikktspace, tangent_groups, vertex_normals

F64 = torch.float64


def t64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=F64)


def unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def frames_of(vertices, faces, uvs, uv_faces):
    positions = t64(vertices)
    faces = torch.as_tensor(np.asarray(faces))
    normals = vertex_normals(positions, faces)
    return mikktspace(positions, normals, faces, t64(uvs), torch.as_tensor(np.asarray(uv_faces)))


def mesh_frames(mesh, positions=None):
    return frames_of(mesh.vertices if positions is None else positions, mesh.faces, mesh.uvs,
                     mesh.uv_faces)  # fmt: skip


def corner_tangents(frames) -> np.ndarray:
    """[F,3,3] tangent of every face corner."""
    return frames.tangent[..., frames.index, :].numpy()


def random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


# ----------------------------------------------------------------------------------------------
# vertex_normals
# ----------------------------------------------------------------------------------------------


def test_vertex_normals_weight_faces_by_their_corner_angle():
    # A vertex at the origin with two faces: one in the XY plane with a 90 degree corner
    # there, one in the XZ plane... tilted, with a 45 degree corner. Blender's smooth normal
    # is the angle-weighted mean of the unit face normals (an area weighting would differ).
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1]], dtype=float)
    faces = np.array([[0, 1, 2], [0, 4, 3]])
    normals = vertex_normals(t64(vertices), torch.tensor(faces)).numpy()
    n_a = np.array([0.0, 0.0, 1.0])
    n_b = unit(np.cross(vertices[4], vertices[3]))
    np.testing.assert_allclose(normals[0], unit(0.5 * math.pi * n_a + 0.25 * math.pi * n_b),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(normals[1], n_a, atol=1e-12)


def test_vertex_normals_of_a_sphere_point_outward_and_rotate_with_it():
    mesh = uv_sphere(16, 10)
    normals = vertex_normals(t64(mesh.vertices), torch.tensor(mesh.faces)).numpy()
    assert np.all(np.sum(normals * mesh.vertices, axis=1) > 0.99)
    rot = random_rotation(2)
    batched = vertex_normals(t64(np.stack([mesh.vertices, mesh.vertices @ rot.T])),
                             torch.tensor(mesh.faces)).numpy()  # fmt: skip
    np.testing.assert_allclose(batched[1], normals @ rot.T, atol=1e-12)
    np.testing.assert_allclose(batched[0], normals, atol=1e-14)


def test_vertex_normals_are_differentiable():
    mesh = grid(2, 2)
    vertices = mesh.vertices + 0.1 * np.random.default_rng(0).standard_normal(mesh.vertices.shape)
    faces = torch.tensor(mesh.faces)
    torch.autograd.gradcheck(lambda p: vertex_normals(p, faces), (t64(vertices).requires_grad_(),))


# ----------------------------------------------------------------------------------------------
# mikktspace
# ----------------------------------------------------------------------------------------------


def test_flat_grid_tangent_is_x_and_bitangent_is_y_at_every_corner():
    mesh = grid(5, 4, size=2.0)  # XY plane, UV = normalised XY, normals +Z
    frames = mesh_frames(mesh)
    # One UV point per vertex: one group per UV point.
    assert len(frames.vertex) == len(mesh.uvs)
    corners = corner_tangents(frames)
    np.testing.assert_allclose(corners, np.broadcast_to([1.0, 0.0, 0.0], corners.shape), atol=1e-12)
    sign = frames.sign[frames.index].numpy()
    assert np.all(sign == 1.0)
    b = sign * np.cross([0.0, 0.0, 1.0], corners)
    np.testing.assert_allclose(b, np.broadcast_to([0.0, 1.0, 0.0], b.shape), atol=1e-12)
    # Each group knows its vertex and UV point.
    np.testing.assert_array_equal(frames.vertex[frames.index].numpy(), mesh.faces)
    np.testing.assert_array_equal(frames.uv[frames.index].numpy(), mesh.uv_faces)


@pytest.mark.parametrize("angle", [0.3, 2.0, -1.1])
def test_rotated_uv_chart_gives_closed_form_tangent(angle):
    # UV = R(a) XY, so dP/du = R(a)^T e_u = (cos a, -sin a, 0); a rotation keeps handedness.
    mesh = grid(3, 3)
    c, s = math.cos(angle), math.sin(angle)
    xy = mesh.vertices[:, :2]
    uvs = np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], axis=1)
    frames = frames_of(mesh.vertices, mesh.faces, uvs, mesh.uv_faces)
    corners = corner_tangents(frames)
    np.testing.assert_allclose(corners, np.broadcast_to([c, -s, 0.0], corners.shape), atol=1e-12)
    assert torch.all(frames.sign == 1.0)


def test_mirrored_uv_chart_flips_the_sign_so_the_bitangent_still_follows_v():
    mesh = grid(3, 2)
    uvs = np.stack([-mesh.vertices[:, 0], mesh.vertices[:, 1]], axis=1)  # u = -x, v = y
    frames = frames_of(mesh.vertices, mesh.faces, uvs, mesh.uv_faces)
    corners = corner_tangents(frames)
    sign = frames.sign[frames.index].numpy()
    np.testing.assert_allclose(corners, np.broadcast_to([-1.0, 0.0, 0.0], corners.shape),
                               atol=1e-12)  # fmt: skip
    assert np.all(sign == -1.0)
    b = sign * np.cross([0.0, 0.0, 1.0], corners)
    np.testing.assert_allclose(b, np.broadcast_to([0.0, 1.0, 0.0], b.shape), atol=1e-12)


def test_mirror_line_with_shared_uvs_gets_one_frame_per_side():
    """A grid mirrored at x = 0 (u = |x|): the mirror line's corners share vertex and UV
    value on both sides, but MikkTSpace never groups faces of opposite UV orientation, so each
    side keeps its own tangent (+X with sign +1, -X with sign -1) and its bitangent +Y."""
    mesh = grid(4, 2, size=2.0)  # x in [-1, 1]
    x = mesh.vertices[:, 0]
    # One UV point per vertex: the mirror line's UVs are literally shared.
    uvs = np.stack([np.abs(x), mesh.vertices[:, 1]], axis=1)
    frames = frames_of(mesh.vertices, mesh.faces, uvs, mesh.uv_faces)
    centre = mesh.vertices[mesh.faces].mean(axis=1)[:, 0]
    corners = corner_tangents(frames)
    sign = frames.sign[frames.index].numpy()[..., 0]
    right, left = centre > 0, centre < 0
    np.testing.assert_allclose(corners[right], np.broadcast_to([1, 0, 0], corners[right].shape),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(corners[left], np.broadcast_to([-1, 0, 0], corners[left].shape),
                               atol=1e-12)  # fmt: skip
    assert np.all(sign[right] == 1) and np.all(sign[left] == -1)
    on_line = np.abs(x[mesh.faces]) < 1e-12
    assert on_line.any()
    line_groups_right = set(frames.index.numpy()[right][on_line[right]].tolist())
    line_groups_left = set(frames.index.numpy()[left][on_line[left]].tolist())
    assert line_groups_right and line_groups_left and not line_groups_right & line_groups_left


def test_uv_seam_keeps_separate_tangents_on_either_side():
    # Two unit squares sharing the edge x = 1; the right square's chart is rotated by 90
    # degrees (u = y): its tangent is +Y, the left's +X. Merging across the seam would give
    # (X + Y) / sqrt 2 there.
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
    frames = frames_of(vertices, faces, uvs, uv_faces)
    corners = corner_tangents(frames)
    np.testing.assert_allclose(corners[:2], np.broadcast_to([1.0, 0.0, 0.0], (2, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(corners[2:], np.broadcast_to([0.0, 1.0, 0.0], (2, 3, 3)), atol=1e-12)
    assert torch.all(frames.sign == 1.0)
    assert frames.index[0, 0] == frames.index[1, 0]  # vertex 0, UV 0: one group
    assert frames.index[0, 1] != frames.index[2, 0]  # vertex 1, two UV points: two groups


def test_corners_with_equal_uv_values_weld_like_mikktspace():
    """MikkTSpace welds corners by value: two UV points holding the same coordinates at one
    vertex are one vertex of the tangent space."""
    mesh = grid(3, 3)
    uvs = np.vstack([mesh.uvs, mesh.uvs])
    uv_faces = mesh.uv_faces.copy()
    uv_faces[::2] += len(mesh.uvs)  # every other face points at the duplicate UV points
    groups = tangent_groups(torch.tensor(mesh.faces), t64(uvs), torch.tensor(uv_faces))
    reference = tangent_groups(torch.tensor(mesh.faces), t64(mesh.uvs), torch.tensor(mesh.uv_faces))
    assert len(groups.vertex) == len(reference.vertex) == len(mesh.uvs)


def test_shared_corner_tangent_is_the_angle_weighted_mean():
    # Two flat faces sharing the edge (v0, v2) and its UV points, with different linear UV
    # maps: face A has dP/du = +X, face B dP/du along (1, 2) / sqrt 5. MikkTSpace weights
    # each face by its corner angle: at v0 both corners are right angles; at v2 face A's is
    # 45 degrees and face B's atan(1/2).
    vertices = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [-1, 0, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = np.array([[0, 0], [1, 0], [0, 1], [-1, 1]], dtype=np.float64)
    frames = frames_of(vertices, faces, uvs, faces)
    t_a = np.array([1.0, 0.0, 0.0])
    t_b = np.array([1.0, 2.0, 0.0]) / np.sqrt(5.0)
    at_v0 = unit(0.5 * math.pi * t_a + 0.5 * math.pi * t_b)
    at_v2 = unit(0.25 * math.pi * t_a + math.atan(0.5) * t_b)
    tangent = corner_tangents(frames)
    np.testing.assert_allclose(tangent[0, 0], at_v0, atol=1e-12)
    np.testing.assert_allclose(tangent[1, 0], at_v0, atol=1e-12)
    np.testing.assert_allclose(tangent[0, 2], at_v2, atol=1e-12)
    np.testing.assert_allclose(tangent[0, 1], t_a, atol=1e-12)
    np.testing.assert_allclose(tangent[1, 2], t_b, atol=1e-12)


def test_tangents_are_orthogonal_to_their_normal_and_split_at_the_sphere_seam():
    mesh = uv_sphere(24, 12)
    positions = t64(mesh.vertices)
    faces = torch.tensor(mesh.faces)
    normals = vertex_normals(positions, faces)
    frames = mikktspace(positions, normals, faces, t64(mesh.uvs), torch.tensor(mesh.uv_faces))
    n = normals[frames.vertex].numpy()
    t = frames.tangent.numpy()
    np.testing.assert_allclose(np.sum(n * t, axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-12)
    # Seam vertices (phi = 0, not the poles) have two groups, u = 0 and u = 1, each seeing
    # one column of faces. The mirror y -> -y swaps the columns and reverses u, so the two
    # tangents are each other's image under (x, y, z) -> (-x, y, -z): distinct off the
    # equator (a merged frame would be one).
    seam = np.flatnonzero((np.abs(mesh.vertices[:, 1]) < 1e-12) & (mesh.vertices[:, 0] > 1e-9))
    vertex, uv = frames.vertex.numpy(), frames.uv.numpy()
    apart = []
    for v in seam:
        pair = np.flatnonzero(vertex == v)
        pair = pair[np.argsort(mesh.uvs[uv[pair], 0])]
        assert mesh.uvs[uv[pair], 0].tolist() == [0.0, 1.0]
        np.testing.assert_allclose(t[pair[1]], t[pair[0]] * [-1, 1, -1], atol=1e-12)
        apart.append(math.degrees(math.acos(min(1.0, np.dot(t[pair[0]], t[pair[1]])))))
    assert max(apart) > 5.0
    assert torch.all(frames.sign == 1.0)  # u eastward, v northward, normals outward


def test_tangents_rotate_with_the_mesh_and_batch():
    mesh = uv_sphere(12, 8)
    rng = np.random.default_rng(3)
    positions = mesh.vertices + 0.05 * rng.standard_normal(mesh.vertices.shape)
    rot = random_rotation(7)
    base = mesh_frames(mesh, positions)
    batched = mesh_frames(mesh, np.stack([positions, positions @ rot.T + [0.3, -2.0, 1.0]]))
    assert batched.tangent.shape == (2, *base.tangent.shape)
    np.testing.assert_allclose(batched.tangent[0].numpy(), base.tangent.numpy(), atol=1e-12)
    np.testing.assert_allclose(batched.tangent[1].numpy(), base.tangent.numpy() @ rot.T, atol=1e-10)
    assert batched.tangent4.shape == (2, len(base.vertex), 4)


def test_degenerate_uv_and_position_triangles_give_finite_tangents_and_gradients():
    mesh = grid(3, 3)
    uvs = np.vstack([mesh.uvs, [[0.5, 0.5]], [[0.2, 0.2], [0.4, 0.4], [0.6, 0.6]]])
    uv_faces = mesh.uv_faces.copy()
    n = len(mesh.uvs)
    uv_faces[0] = [n, n, n]  # zero UV area
    uv_faces[5] = [n + 1, n + 2, n + 3]  # collinear UVs: zero UV area
    vertices = mesh.vertices.copy()
    vertices[9] = vertices[10]  # a collapsed edge: zero-area faces
    positions = t64(vertices).requires_grad_()
    faces = torch.tensor(mesh.faces)
    normals = vertex_normals(positions, faces)
    frames = mikktspace(positions, normals, faces, t64(uvs), torch.tensor(uv_faces))
    assert torch.isfinite(frames.tangent).all()
    # Groups only faces without a UV area touch get the reference's default frame.
    lonely = frames.index[0]
    assert torch.all(frames.tangent[lonely] == torch.tensor([1.0, 0.0, 0.0], dtype=F64))
    assert torch.all(frames.sign[lonely] == -1)
    good = frames.index[1:5].flatten()
    np.testing.assert_allclose(frames.tangent[good].detach().numpy()[:, 0], 1.0, atol=1e-12)
    (frames.tangent * torch.randn_like(frames.tangent)).sum().backward()
    assert torch.isfinite(positions.grad).all()


def test_tangents_are_differentiable_in_positions_and_normals():
    mesh = grid(2, 2)
    rng = np.random.default_rng(0)
    vertices = t64(mesh.vertices + 0.1 * rng.standard_normal(mesh.vertices.shape))
    faces, uvs, uv_faces = torch.tensor(mesh.faces), t64(mesh.uvs), torch.tensor(mesh.uv_faces)
    groups = tangent_groups(faces, uvs, uv_faces)
    normals = vertex_normals(vertices, faces).detach()
    torch.autograd.gradcheck(
        lambda p, n: mikktspace(p, n, faces, uvs, uv_faces, groups).tangent,
        (vertices.requires_grad_(), normals.requires_grad_()),
    )
