"""Our tangent space against Blender's own: ``Mesh.calc_tangents()`` (MikkTSpace) and
Blender's smooth vertex normals, on the meshes a run meets: the template, a limit surface with
UV seams, and a user mesh with mirrored UVs.

The issue's bound: per face corner, the tangent within 0.5 degree and the same bitangent
sign. Ours run on our own normals (``vertex_normals``, what the renderer uses), so the
normals are checked on the way.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from blender_render import blender_tangent_space

from clipmesh.geometry import LimitSurface, uv_sphere
from clipmesh.render.tangents import mikktspace, vertex_normals
from clipmesh.scene import template_sphere

pytestmark = pytest.mark.blender

#: The issue's bound on the tangents, degrees.
MAX_TANGENT_DEG = 0.5


def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def bumpy(vertices: np.ndarray, seed: int = 0) -> np.ndarray:
    """Vertices pushed in and out radially: tangents that are not those of a sphere."""
    rng = np.random.default_rng(seed)
    return vertices * (1.0 + 0.15 * rng.random((len(vertices), 1)))


def template():
    obj = template_sphere()
    return bumpy(obj.vertices), obj.faces, obj.uvs, obj.uv_faces


def limit_surface():
    """Level 2 of the bumpy UV sphere: 58k corners, the seam at +X and the two poles."""
    sphere = uv_sphere(32, 20)
    surface = LimitSurface(sphere.faces, len(sphere.vertices), 2, uvs=sphere.uvs,
                           uv_faces=sphere.uv_faces, dtype=torch.float64)  # fmt: skip
    positions = surface(torch.from_numpy(bumpy(sphere.vertices))).numpy()
    return positions, surface.faces, np.asarray(surface.uvs), surface.uv_faces


def mirrored_user_mesh():
    """A sphere whose UVs are mirrored at x = 0, the way artists lay out a symmetric model:
    u = 0.5 - |x| / 2 (a projection along Y), so both halves share one chart and the mirror
    line's corners share their UV values across it. The UV sphere has meridians of edges at
    x = 0, so no triangle straddles the mirror line and none has a zero UV area (their
    tangents are order-dependent in the reference)."""
    mesh = uv_sphere(32, 20)
    vertices = bumpy(mesh.vertices, seed=1)
    uvs = np.stack([0.5 - 0.5 * np.abs(mesh.vertices[:, 0]), 0.5 + 0.5 * mesh.vertices[:, 2]], 1)
    return vertices, mesh.faces, uvs, mesh.faces


@pytest.mark.parametrize(
    "make", [template, limit_surface, mirrored_user_mesh], ids=["template", "limit", "mirrored"]
)
def test_tangents_match_blender_calc_tangents(make):
    vertices, faces, uvs, uv_faces = make()
    blender = blender_tangent_space(vertices, faces, uvs, uv_faces)

    positions = torch.tensor(vertices, dtype=torch.float32)  # as Blender holds them
    faces_t = torch.as_tensor(np.asarray(faces))
    normals = vertex_normals(positions, faces_t)
    normal_error = angles_deg(normals.numpy(), blender["vertex_normal"])
    assert normal_error.max() < 0.05, f"vertex normals differ by up to {normal_error.max()} deg"

    frames = mikktspace(positions, normals, faces_t, torch.as_tensor(np.asarray(uvs)),
                        torch.as_tensor(np.asarray(uv_faces)))  # fmt: skip
    corner = frames.index.reshape(-1)
    tangent = frames.tangent[corner].numpy()
    sign = frames.sign[corner, 0].numpy()
    error = angles_deg(tangent, blender["tangent"])
    print(f"{make.__name__}: {len(corner)} corners, {len(frames.vertex)} groups, tangent error "
          f"max {error.max():.4f} mean {error.mean():.5f} deg")  # fmt: skip
    assert error.max() <= MAX_TANGENT_DEG
    np.testing.assert_array_equal(sign, blender["sign"])
    if make is mirrored_user_mesh:
        assert (sign < 0).any() and (sign > 0).any()  # the mirrored half really is mirrored
