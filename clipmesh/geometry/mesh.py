"""Mesh input: triangulation of polygons and validation of positions and connectivity."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .topology import MeshError, Topology

__all__ = ["Triangulation", "triangulate", "triangulate_loops", "validate_mesh", "vertex_normals"]


@dataclass(frozen=True)
class Triangulation:
    """Triangles made from polygons, with the bookkeeping to carry face-varying data along.

    Attributes:
        faces: [T,3] int64 vertex indices of the triangles.
        corners: [T,3] int64 index of each triangle corner in the flat list of polygon corners
            (Blender's loops): per-corner data such as UVs is ``data[corners]``.
        polygon: [T] int64 the polygon each triangle came from.
    """

    faces: np.ndarray
    corners: np.ndarray
    polygon: np.ndarray


def triangulate_loops(
    loop_vertices: np.ndarray, loop_totals: np.ndarray, vertices: np.ndarray | None = None
) -> Triangulation:
    """Triangulate polygons given as flat corner lists (Blender's ``loops`` layout).

    Polygon p owns corners ``sum(loop_totals[:p]) ..`` in order. Triangles fan out from each
    polygon's first corner, which is right for the convex polygons that meshes are mostly made
    of; with ``vertices`` given [V,3], quads are split along their shorter diagonal. Concave
    n-gons should be triangulated by Blender (its loop triangles) before they come here.

    Raises:
        MeshError: for a polygon with fewer than three corners.
    """
    loop_vertices = np.asarray(loop_vertices, dtype=np.int64)
    loop_totals = np.asarray(loop_totals, dtype=np.int64)
    if (loop_totals < 3).any():
        p = int(np.flatnonzero(loop_totals < 3)[0])
        raise MeshError(f"polygon {p} has {loop_totals[p]} corners; a face needs at least 3")
    if loop_totals.sum() != len(loop_vertices):
        raise MeshError(
            f"the polygon sizes add up to {loop_totals.sum()} corners, "
            f"but {len(loop_vertices)} corner vertices were given"
        )
    loop_start = np.r_[0, np.cumsum(loop_totals)[:-1]]
    polygon = np.repeat(np.arange(len(loop_totals)), loop_totals - 2)
    # Fan triangle j of polygon p uses its corners 0, j+1, j+2.
    j = np.arange(len(polygon)) - np.repeat(
        np.r_[0, np.cumsum(loop_totals - 2)[:-1]], loop_totals - 2
    )
    first = loop_start[polygon]
    corners = np.stack([first, first + j + 1, first + j + 2], axis=1)

    if vertices is not None:
        positions = np.asarray(vertices, dtype=np.float64)
        quad = np.flatnonzero(loop_totals == 4)
        if quad.size:
            c = loop_start[quad][:, None] + np.arange(4)
            p = positions[loop_vertices[c]]
            diagonal_02 = np.linalg.norm(p[:, 2] - p[:, 0], axis=1)
            diagonal_13 = np.linalg.norm(p[:, 3] - p[:, 1], axis=1)
            flip = quad[diagonal_13 < diagonal_02]
            # The quad's two fan triangles are consecutive rows; re-split them along 1-3.
            rows = np.flatnonzero(np.isin(polygon, flip) & (j == 0))
            s = loop_start[polygon[rows]]
            corners[rows] = np.stack([s + 1, s + 2, s + 3], axis=1)
            corners[rows + 1] = np.stack([s + 3, s, s + 1], axis=1)

    return Triangulation(faces=loop_vertices[corners], corners=corners, polygon=polygon)


def triangulate(
    polygons: Sequence[Sequence[int]] | np.ndarray, vertices: np.ndarray | None = None
) -> Triangulation:
    """Triangulate a list of polygons (each a sequence of vertex indices); see
    :func:`triangulate_loops` for the rule and the result."""
    if isinstance(polygons, np.ndarray) and polygons.ndim == 2:
        sizes = np.full(len(polygons), polygons.shape[1])
        flat = polygons.reshape(-1)
    else:
        sizes = np.array([len(p) for p in polygons], dtype=np.int64)
        flat = np.fromiter((v for p in polygons for v in p), dtype=np.int64, count=int(sizes.sum()))
    if len(sizes) == 0:
        raise MeshError("the mesh is empty: it has no faces")
    return triangulate_loops(flat, sizes, vertices)


def validate_mesh(vertices: np.ndarray, faces: np.ndarray) -> Topology:
    """Check a triangle mesh for everything the geometry code needs, and return its topology.

    Args:
        vertices: [V,3] finite positions.
        faces: [F,3] triangles.

    Raises:
        MeshError: naming the first offending element (vertex, face or edge) and what to do.
    """
    vertices = np.asarray(vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        if vertices.size == 0:
            raise MeshError("the mesh has no vertices")
        raise MeshError(f"vertices must be a [V,3] array, got shape {vertices.shape}")
    finite = np.isfinite(vertices).all(axis=1)
    if not finite.all():
        v = int(np.flatnonzero(~finite)[0])
        raise MeshError(
            f"vertex {v} has a non-finite coordinate {tuple(vertices[v].tolist())}; "
            "fix or delete it before generating"
        )
    return Topology.from_faces(faces, len(vertices))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[V,3] area-weighted unit vertex normals of a triangle mesh ([V,3] positions, [F,3]
    counter-clockwise faces); a vertex on no face gets zero."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    face_normals = np.cross(b - a, c - a)
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_normals)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
