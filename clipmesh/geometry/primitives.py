"""Procedural meshes: the icosphere template, a UV sphere and small test shapes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "TriangleMesh",
    "cone",
    "cube",
    "cylinder",
    "grid",
    "icosahedron",
    "icosphere",
    "pyramid",
    "torus",
    "uv_sphere",
]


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


def icosphere(subdivisions: int = 3, radius: float = 1.0) -> TriangleMesh:
    """An icosphere: the icosahedron with each triangle split in four ``subdivisions`` times,
    every new vertex pushed onto the sphere of ``radius`` (12 vertices of valence 5, all others
    of valence 6: no high-valence poles).

    The default 3 gives 642 vertices and 1280 faces, like the reference implementation's
    template (``primitives/sphere.obj``: Blender's Ico Sphere of radius 1 at Subdivisions 4,
    Blender counting the icosahedron as 1). Here :func:`icosahedron` is turned a quarter turn
    about Z, so that two of its edges cross the Z axis: their midpoints, valence 6, are the
    poles (Blender puts a valence-5 vertex there), and the edges from them run along the +X
    meridian, which keeps the seam short.

    UVs are the equirectangular map (u: longitude from +X, counter-clockwise seen from +Z; v:
    latitude, 1 at the north pole), oriented like :func:`uv_sphere`'s. The seam follows mesh
    edges at +X: a triangle whose longitudes straddle it gets UV points of its own for its
    corners east of it, one turn further, so no UV triangle wraps around. No meridian is made of
    edges all the way, so u is then scaled by about 2 % to fit [0, 1]. Each triangle at a pole
    has its own UV point there, at the triangle's mean u, so no UV triangle collapses.
    """
    if subdivisions < 0:
        raise ValueError("an icosphere needs subdivisions >= 0")
    base = icosahedron()
    # (x, y, z) -> (y, -x, z) exactly: icosahedron()'s x -> -x mirror pairs become y -> -y ones,
    # so the points of the seam's half plane get y == 0 (longitude 0) exactly.
    vertices = base.vertices[:, [1, 0, 2]] * np.array([1.0, -1.0, 1.0])
    faces = base.faces
    for _ in range(subdivisions):
        # One new vertex per edge: edge (a, b) of each face corner, a < b once sorted.
        corners = np.stack([faces, np.roll(faces, -1, axis=1)], axis=-1).reshape(-1, 2)
        edges, edge_of = np.unique(np.sort(corners, axis=1), axis=0, return_inverse=True)
        midpoints = vertices[edges[:, 0]] + vertices[edges[:, 1]]
        midpoints /= np.linalg.norm(midpoints, axis=1, keepdims=True)
        mid = len(vertices) + edge_of.reshape(-1, 3)  # mid[:, k]: on the edge corner k -> k+1
        vertices = np.vstack([vertices, midpoints])
        a, b, c = faces.T
        ab, bc, ca = mid.T
        faces = np.vstack(
            [np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
        )

    # UVs, corner by corner. Contiguous coordinates: numpy's vectorized arctan2 checks for
    # overlap with its output by address range, which a strided column overreaches, and its
    # scalar fallback rounds differently, so strided columns would give heap-dependent UVs.
    x, y, z = np.ascontiguousarray(vertices.T)
    # + 0.0 turns atan2's -0.0 on the seam into 0.0.
    longitude = np.arctan2(y, x) + 0.0
    u_vertex = np.where(longitude < 0.0, longitude + 2.0 * np.pi, longitude) / (2.0 * np.pi)
    v_vertex = 0.5 + np.arctan2(z, np.hypot(x, y)) / np.pi
    pole = (x == 0.0) & (y == 0.0)
    u = u_vertex[faces]
    off_pole = ~pole[faces]
    u_max = np.where(off_pole, u, -np.inf).max(axis=1, keepdims=True)
    u_min = np.where(off_pole, u, np.inf).min(axis=1, keepdims=True)
    east = off_pole & (u_max - u_min > 0.5) & (u < 0.5)  # corners past the seam
    u = u + east
    u_pole = (u * off_pole).sum(axis=1, keepdims=True) / off_pole.sum(axis=1, keepdims=True)
    u = np.where(off_pole, u, u_pole)
    u /= u.max()
    # One UV point per (vertex, side of the seam), one per corner on a pole.
    key = np.where(off_pole, 2 * faces + east, -1 - np.arange(faces.size).reshape(faces.shape))
    _, first, uv_faces = np.unique(key.reshape(-1), return_index=True, return_inverse=True)
    corner_uv = np.stack([u.reshape(-1), v_vertex[faces].reshape(-1)], axis=1)
    return TriangleMesh(
        radius * vertices,
        faces.astype(np.int64),
        corner_uv[first],
        uv_faces.reshape(faces.shape).astype(np.int64),
    )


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


# --------------------------------------------------------------------------------------------
# Closed primitives for the shapes-and-colours model and the end-to-end tests (cube, cylinder,
# cone, torus, pyramid). Each is built from parametric quad patches (one UV tile each in a
# grid atlas) that are welded along shared edges by position; a patch edge that collapses to
# a point (a cone's apex, a cap's centre) leaves degenerate triangles behind, which are
# dropped, so the result is a closed, consistently oriented manifold.


def _patch(surface, nu: int, nv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample ``surface(u, v)`` on an (nu+1) x (nv+1) grid of [0,1]^2.

    Returns points [(nu+1)(nv+1),3], their (u, v) [.,2], and triangles [2 nu nv,3] ordered so
    that a surface whose (d/du x d/dv) points outward is counter-clockwise from outside.
    """
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="xy")
    points = np.asarray(surface(u.reshape(-1), v.reshape(-1)), dtype=np.float64).T
    uv = np.stack([u.reshape(-1), v.reshape(-1)], axis=1)
    j, i = np.meshgrid(np.arange(nv), np.arange(nu), indexing="ij")
    a = (j * (nu + 1) + i).reshape(-1)
    b, c, d = a + 1, a + nu + 2, a + nu + 1
    tris = np.vstack([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return points, uv, tris


def _weld(patches: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> TriangleMesh:
    """Join patches into one mesh: equal positions become one vertex; each patch gets its own
    tile of a square grid UV atlas (so UV seams run along patch edges)."""
    tiles = int(np.ceil(np.sqrt(len(patches))))
    points, uvs, tris, offset = [], [], [], 0
    for k, (p, uv, t) in enumerate(patches):
        tile = np.array([k % tiles, k // tiles], dtype=np.float64)
        # A small margin inside each tile keeps bilinear lookups from bleeding across tiles.
        uvs.append((tile + 0.02 + 0.96 * uv) / tiles)
        points.append(p)
        tris.append(t + offset)
        offset += len(p)
    points, uvs, tris = np.vstack(points), np.vstack(uvs), np.vstack(tris)
    # Rounding before np.unique: points computed by different patches (cos(2 pi) against
    # cos(0), say) agree to ~1e-15 but not bit for bit.
    key = np.round(points, 9) + 0.0  # + 0.0 turns -0.0 into 0.0
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    faces = inverse[tris]
    keep = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
    )
    return TriangleMesh(
        points[first], faces[keep].astype(np.int64), uvs, tris[keep].astype(np.int64)
    )


def _square_faces(half: float, n: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The six n x n faces of the cube [-half, half]^3, each with outward d/du x d/dv."""
    patches = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            # (e1, e2, normal) right-handed times sign: e1 x e2 = sign * e_axis.
            e1, e2 = np.eye(3)[(axis + 1) % 3], np.eye(3)[(axis + 2) % 3]
            if sign < 0:
                e1, e2 = e2, e1
            normal = sign * np.eye(3)[axis]

            def surface(u, v, e1=e1, e2=e2, normal=normal):
                s, t = (2 * u - 1) * half, (2 * v - 1) * half
                return (s[:, None] * e1 + t[:, None] * e2 + half * normal).T

            patches.append(_patch(surface, n, n))
    return patches


def cube(size: float = 2.0, subdivisions: int = 8) -> TriangleMesh:
    """The axis-aligned cube of edge ``size`` around the origin, each face an n x n grid.

    Fine faces keep smooth (area-weighted) vertex normals bent only within one grid cell of
    each edge, so a smooth-shaded render still looks like a cube; 8 gives 386 vertices.
    """
    if subdivisions < 1:
        raise ValueError("a cube needs at least 1 subdivision per face")
    return _weld(_square_faces(size / 2, subdivisions))


def _disc(z: float, radius: float, segments: int, rings: int, up: bool):
    """A disc at height z, outward normal +Z (up) or -Z, its centre a collapsed patch edge."""

    def surface(u, v):
        phi = 2 * np.pi * (u if up else 1 - u)
        r = radius * (1 - v)
        return np.stack([r * np.cos(phi), r * np.sin(phi), np.full_like(u, z)])

    return _patch(surface, segments, rings)


def _frustum(
    bottom: float, top: float, height: float, segments: int, rows: int, cap_rings: int
) -> TriangleMesh:
    """A closed solid of revolution around Z: radius ``bottom`` at z = -height/2 tapering
    linearly to ``top`` at +height/2 (0: an apex), with flat caps where the radius is not 0."""
    h = height / 2

    def side(u, v):
        phi = 2 * np.pi * u
        r = bottom + (top - bottom) * v
        return np.stack([r * np.cos(phi), r * np.sin(phi), -h + height * v])

    parts = [_patch(side, segments, rows)]
    if top > 0:
        parts.append(_disc(h, top, segments, cap_rings, up=True))
    parts.append(_disc(-h, bottom, segments, cap_rings, up=False))
    return _weld(parts)


def cylinder(
    radius: float = 1.0,
    height: float = 2.0,
    segments: int = 32,
    rows: int = 8,
    cap_rings: int = 4,
) -> TriangleMesh:
    """A closed cylinder around the Z axis, centred at the origin, with flat capped ends."""
    if segments < 3 or rows < 1 or cap_rings < 1:
        raise ValueError("a cylinder needs >= 3 segments, >= 1 row and >= 1 cap ring")
    return _frustum(radius, radius, height, segments, rows, cap_rings)


def cone(
    radius: float = 1.0,
    height: float = 2.0,
    segments: int = 32,
    rows: int = 8,
    cap_rings: int = 4,
) -> TriangleMesh:
    """A closed cone around the Z axis: base disc at z = -height/2, apex at +height/2."""
    if segments < 3 or rows < 1 or cap_rings < 1:
        raise ValueError("a cone needs >= 3 segments, >= 1 row and >= 1 cap ring")
    return _frustum(radius, 0.0, height, segments, rows, cap_rings)


def torus(
    major_radius: float = 0.7, minor_radius: float = 0.3, segments: int = 32, sides: int = 16
) -> TriangleMesh:
    """A torus around the Z axis (outer radius major + minor, 1 by default), centred at 0."""
    if segments < 3 or sides < 3 or not 0 < minor_radius < major_radius:
        raise ValueError("a torus needs >= 3 segments and sides and 0 < minor < major radius")

    def surface(u, v):
        phi, theta = 2 * np.pi * u, 2 * np.pi * v
        ring = major_radius + minor_radius * np.cos(theta)
        return np.stack([ring * np.cos(phi), ring * np.sin(phi), minor_radius * np.sin(theta)])

    return _weld([_patch(surface, segments, sides)])


def pyramid(base: float = 2.0, height: float = 2.0, subdivisions: int = 6) -> TriangleMesh:
    """A square pyramid: base [-base/2, base/2]^2 at z = -height/2, apex (0, 0, height/2).

    Each side is a patch whose top edge collapses into the apex; the base an n x n grid.
    """
    if subdivisions < 1:
        raise ValueError("a pyramid needs at least 1 subdivision per face")
    b, h = base / 2, height / 2
    corners = np.array([[-b, -b], [b, -b], [b, b], [-b, b]])
    patches = []
    for k in range(4):
        p0, p1 = corners[k], corners[(k + 1) % 4]  # counter-clockwise seen from above

        def side(u, v, p0=p0, p1=p1):
            edge = p0[:, None] * (1 - u) + p1[:, None] * u  # [2, N] along the base edge
            xy = edge * (1 - v)
            return np.vstack([xy, -h + height * v])

        patches.append(_patch(side, subdivisions, subdivisions))

    def bottom(u, v):  # seen from below: u along -x... d/du x d/dv = -Z
        return np.stack([b - 2 * b * u, -b + 2 * b * v, np.full_like(u, -h)])

    patches.append(_patch(bottom, subdivisions, subdivisions))
    return _weld(patches)
