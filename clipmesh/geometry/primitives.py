"""Procedural meshes: the paper's UV-sphere template and small test shapes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TriangleMesh", "grid", "icosahedron", "uv_sphere"]


@dataclass(frozen=True)
class TriangleMesh:
    """A triangle mesh with optional face-varying UVs.

    Attributes:
        vertices: [V,3] float64 positions.
        faces: [F,3] int64 counter-clockwise triangles (normals point outward).
        uvs: [T,2] float64 UV coordinates, or None.
        uv_faces: [F,3] int64 indices into ``uvs`` per face corner, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None = None
    uv_faces: np.ndarray | None = None


def uv_sphere(segments: int = 32, rings: int = 20, radius: float = 1.0) -> TriangleMesh:
    """A UV sphere around the origin, poles on the Z axis, already in triangles.

    The default 32 x 20 has 610 vertices, the size of the paper's template (about 600). UVs
    are an equirectangular map with a seam at +X (u = 0 and u = 1 are separate UV points).
    """
    if segments < 3 or rings < 2:
        raise ValueError("a UV sphere needs at least 3 segments and 2 rings")
    theta = np.pi * np.arange(1, rings) / rings  # polar angle of each inner ring
    phi = 2.0 * np.pi * np.arange(segments) / segments
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring_points = np.stack(
        [st * np.cos(phi), st * np.sin(phi), np.broadcast_to(ct, (rings - 1, segments))], axis=-1
    ).reshape(-1, 3)
    north, south = len(ring_points), len(ring_points) + 1
    vertices = radius * np.vstack([ring_points, [[0.0, 0.0, 1.0]], [[0.0, 0.0, -1.0]]])

    def ring_vertex(r, s):
        return r * segments + s % segments

    r, s = np.meshgrid(np.arange(rings - 2), np.arange(segments), indexing="ij")
    r, s = r.reshape(-1), s.reshape(-1)
    a, b = ring_vertex(r, s), ring_vertex(r, s + 1)
    c, d = ring_vertex(r + 1, s + 1), ring_vertex(r + 1, s)
    s_all = np.arange(segments)
    top = np.stack(
        [np.full(segments, north), ring_vertex(0, s_all), ring_vertex(0, s_all + 1)], axis=1
    )
    bottom_ring = rings - 2
    bottom = np.stack(
        [
            np.full(segments, south),
            ring_vertex(bottom_ring, s_all + 1),
            ring_vertex(bottom_ring, s_all),
        ],
        axis=1,
    )
    faces = np.vstack([top, np.stack([a, d, c], 1), np.stack([a, c, b], 1), bottom])

    # UV points: a (segments + 1) x (rings - 1) grid (the seam column doubled) plus one pole
    # point per segment, so that pole triangles do not collapse in UV space.
    u = np.arange(segments + 1) / segments
    v = 1.0 - np.arange(1, rings) / rings
    grid_uv = np.stack(np.meshgrid(u, v, indexing="xy"), axis=-1).reshape(-1, 2)
    pole_u = (np.arange(segments) + 0.5) / segments
    north_uv = np.stack([pole_u, np.ones(segments)], axis=1)
    south_uv = np.stack([pole_u, np.zeros(segments)], axis=1)
    uvs = np.vstack([grid_uv, north_uv, south_uv])
    n_grid = len(grid_uv)

    def grid_point(rr, ss):
        return rr * (segments + 1) + ss

    ua, ub = grid_point(r, s), grid_point(r, s + 1)
    uc, ud = grid_point(r + 1, s + 1), grid_point(r + 1, s)
    uv_top = np.stack([n_grid + s_all, grid_point(0, s_all), grid_point(0, s_all + 1)], axis=1)
    uv_bottom = np.stack(
        [
            n_grid + segments + s_all,
            grid_point(bottom_ring, s_all + 1),
            grid_point(bottom_ring, s_all),
        ],
        axis=1,
    )
    uv_faces = np.vstack([uv_top, np.stack([ua, ud, uc], 1), np.stack([ua, uc, ub], 1), uv_bottom])
    return TriangleMesh(vertices, faces.astype(np.int64), uvs, uv_faces.astype(np.int64))


def icosahedron(radius: float = 1.0) -> TriangleMesh:
    """The regular icosahedron (12 vertices of valence 5, 20 faces) on a sphere of ``radius``."""
    g = (1.0 + 5.0**0.5) / 2.0
    vertices = np.array(
        [
            [-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0],
            [0, -1, g], [0, 1, g], [0, -1, -g], [0, 1, -g],
            [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1],
        ],
        dtype=np.float64,
    )  # fmt: skip
    faces = np.array(
        [
            [0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
            [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
            [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
            [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1],
        ],
        dtype=np.int64,
    )  # fmt: skip
    return TriangleMesh(radius * vertices / np.linalg.norm(vertices[0]), faces)


def grid(nx: int = 4, ny: int = 3, size: float = 1.0) -> TriangleMesh:
    """An open, flat, triangulated grid of nx x ny cells in the XY plane (normals +Z), with UVs
    equal to its normalised XY coordinates."""
    x = np.linspace(-size / 2, size / 2, nx + 1)
    y = np.linspace(-size / 2, size / 2, ny + 1)
    xx, yy = np.meshgrid(x, y, indexing="xy")
    vertices = np.stack([xx, yy, np.zeros_like(xx)], axis=-1).reshape(-1, 3)
    j, i = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    a = (j * (nx + 1) + i).reshape(-1)
    b, c, d = a + 1, a + nx + 2, a + nx + 1
    faces = np.vstack([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    uvs = (vertices[:, :2] - vertices[:, :2].min(0)) / size
    return TriangleMesh(vertices, faces.astype(np.int64), uvs, faces.astype(np.int64))
