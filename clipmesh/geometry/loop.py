"""Loop subdivision (Loop 1987) as sparse matrices: one refinement step, limit positions, tangents.

Rules, with the weights libigl's ``igl.loop`` uses (Warren's simplification of Loop's beta):

- old (even) interior vertex of valence n: ``(1 - n beta) v + beta * sum(ring)``, with
  ``beta = 3/16`` for n = 3 and ``3 / (8 n)`` otherwise;
- old boundary vertex: ``3/4 v + 1/8 (b0 + b1)`` over its two boundary neighbours;
- new (odd) vertex on an interior edge (a, b) with opposite vertices c, d:
  ``3/8 (a + b) + 1/8 (c + d)``; on a boundary edge: ``1/2 (a + b)``.

Boundaries therefore follow the cubic B-spline of the boundary polygon (the standard crease
rule), and loose vertices stay where they are.

The limit masks come from the eigenvectors of the local subdivision matrix of a vertex and its
one-ring (Halstead et al. 1993; Stam 1998):

- interior limit position ``(omega v + sum(ring)) / (omega + n)`` with ``omega = 3 / (8 beta)``;
- boundary limit position ``1/6 b0 + 2/3 v + 1/6 b1``;
- interior tangents ``sum_i cos(2 pi i / n) v_i`` and ``sum_i sin(2 pi i / n) v_i``;
- boundary tangents: along the boundary ``b0 - b1``; across it, the left eigenvector of the
  local matrix that belongs to its largest interior eigenvalue ``3/8 + 1/4 cos(pi / k)`` (k = the
  number of faces at the vertex; for k = 1, the eigenvalue 1/4 mode ``b0 + b1 - 2 v``).

With these rules the limit surface is tangent-plane continuous at every interior vertex of any
valence and at boundary vertices with up to 5 faces. At boundary vertices with 6 or more faces
the standard boundary rules are not (Biermann et al. 2000); there the normal returned is still
the one spanned by the boundary tangent and the dominant across-boundary direction.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import scipy.sparse as sp

from .topology import Topology, edge_index

__all__ = [
    "limit_matrix",
    "loop_beta",
    "loop_subdivide",
    "midpoint_matrix",
    "subdivision_matrix",
    "tangent_matrices",
]


def loop_beta(valence: np.ndarray) -> np.ndarray:
    """Weight of each ring vertex in the even-vertex rule, per valence (float64 array)."""
    valence = np.asarray(valence, dtype=np.float64)
    return np.where(valence == 3, 3.0 / 16.0, 3.0 / (8.0 * np.maximum(valence, 1.0)))


def _split_faces(faces: np.ndarray, face_edges: np.ndarray, n_vertices: int) -> np.ndarray:
    """Split every triangle into four, the new vertex of edge e being ``n_vertices + e``.

    Face f becomes faces 4f..4f+3: three corner triangles, then the middle one, all keeping
    the orientation of f. Returns [4F,3] int64.
    """
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    ab, bc, ca = (n_vertices + face_edges[:, k] for k in range(3))
    new = np.stack(
        [
            np.stack([a, ab, ca], axis=1),
            np.stack([b, bc, ab], axis=1),
            np.stack([c, ca, bc], axis=1),
            np.stack([ab, bc, ca], axis=1),
        ],
        axis=1,
    )
    return new.reshape(-1, 3)


def _coo(rows, cols, vals, shape) -> sp.csr_matrix:
    matrix = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape
    )
    return matrix.tocsr()  # duplicate entries are summed


def subdivision_matrix(topology: Topology) -> tuple[sp.csr_matrix, np.ndarray]:
    """One Loop step: the matrix mapping old vertices to new ones, and the new faces.

    Args:
        topology: connectivity of the coarse mesh (V vertices, F faces, E edges).

    Returns:
        S: [V+E, V] float64 CSR; rows 0..V-1 are the moved old vertices (same indices),
            row V+e the new vertex on edge e.
        faces: [4F,3] int64 faces of the refined mesh (see ``_split_faces``).
    """
    n = topology.n_vertices
    edges, boundary = topology.edges, topology.boundary_edges
    valence, on_boundary = topology.valence, topology.boundary_vertices
    interior = ~on_boundary & (valence > 0)
    beta = loop_beta(valence)

    vertices = np.arange(n)
    centre = np.select([interior, on_boundary], [1.0 - valence * beta, 0.75], 1.0)
    rows, cols, vals = [vertices], [vertices], [centre]
    for i, j in ((0, 1), (1, 0)):  # each edge contributes to both of its end points
        src, dst = edges[:, i], edges[:, j]
        weight = np.where(on_boundary[src], np.where(boundary, 0.125, 0.0), beta[src])
        keep = weight != 0.0
        rows.append(src[keep])
        cols.append(dst[keep])
        vals.append(weight[keep])

    odd = n + np.arange(len(edges))
    end_weight = np.where(boundary, 0.5, 0.375)
    rows += [odd, odd]
    cols += [edges[:, 0], edges[:, 1]]
    vals += [end_weight, end_weight]
    inner = ~boundary
    for slot in (0, 1):
        rows.append(odd[inner])
        cols.append(topology.edge_opposite[inner, slot])
        vals.append(np.full(inner.sum(), 0.125))

    matrix = _coo(rows, cols, vals, (n + len(edges), n))
    return matrix, _split_faces(topology.faces, topology.face_edges, n)


def loop_subdivide(
    vertices: np.ndarray, faces: np.ndarray, steps: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``steps`` Loop subdivision steps to a mesh.

    Args:
        vertices: [V,3] positions.
        faces: [F,3] triangle indices.
        steps: number of refinement steps.

    Returns:
        The refined positions [V_k,3] (float64) and faces [4^k F,3]. The first V vertices are
        the old ones, moved.
    """
    positions = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    for _ in range(steps):
        matrix, faces = subdivision_matrix(Topology.from_faces(faces, len(positions)))
        positions = matrix @ positions
    return positions, faces


def midpoint_matrix(faces: np.ndarray, n_points: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """Linear (midpoint) refinement of face-varying data such as UVs, face by face.

    The faces index their own points (UV coordinates), so faces that do not share UV points
    (a seam) do not share new midpoints either: seams stay seams.

    Args:
        faces: [F,3] indices into the points.
        n_points: number of points.

    Returns:
        M: [P+E, P] float64 CSR (old points kept, then one midpoint per edge of the index mesh).
        faces: [4F,3] refined faces, split in the same order as ``subdivision_matrix``.
    """
    faces = np.asarray(faces, dtype=np.int64)
    edges, half_edge_edge, _ = edge_index(faces, n_points)
    points = np.arange(n_points)
    odd = n_points + np.arange(len(edges))
    half = np.full(len(edges), 0.5)
    matrix = _coo(
        [points, odd, odd],
        [points, edges[:, 0], edges[:, 1]],
        [np.ones(n_points), half, half],
        (n_points + len(edges), n_points),
    )
    return matrix, _split_faces(faces, half_edge_edge.reshape(-1, 3), n_points)


def limit_matrix(topology: Topology) -> sp.csr_matrix:
    """[V,V] float64 CSR mapping the vertices of a mesh to their positions on the limit surface."""
    n = topology.n_vertices
    edges, boundary = topology.edges, topology.boundary_edges
    valence, on_boundary = topology.valence, topology.boundary_vertices
    interior = ~on_boundary & (valence > 0)
    omega = 3.0 / (8.0 * loop_beta(valence))
    ring_weight = np.where(interior, 1.0 / (omega + valence), 0.0)

    vertices = np.arange(n)
    centre = np.select([interior, on_boundary], [omega * ring_weight, 2.0 / 3.0], 1.0)
    rows, cols, vals = [vertices], [vertices], [centre]
    for i, j in ((0, 1), (1, 0)):
        src, dst = edges[:, i], edges[:, j]
        weight = np.where(on_boundary[src], np.where(boundary, 1.0 / 6.0, 0.0), ring_weight[src])
        keep = weight != 0.0
        rows.append(src[keep])
        cols.append(dst[keep])
        vals.append(weight[keep])
    return _coo(rows, cols, vals, (n, n))


@cache
def _across_boundary_mask(faces_at: int) -> tuple[float, float, tuple[float, ...]]:
    """Across-boundary tangent mask of a boundary vertex with ``faces_at`` faces (k).

    Returns the weight of the vertex itself, of each of its two boundary neighbours, and of
    the k-1 interior ring vertices v_1..v_{k-1}. It is the left eigenvector of the local
    subdivision matrix (the vertex, v_0..v_k) for the eigenvalue 3/8 + 1/4 cos(pi / k), whose
    interior part is the sine mode sin(i pi / k).
    """
    k = faces_at
    if k == 1:
        return -2.0, 1.0, ()
    inner = np.sin(np.arange(1, k) * np.pi / k)
    lam = 0.375 + 0.25 * np.cos(np.pi / k)
    # Columns of the vertex and of the boundary neighbours in l S = lam l, the interior part
    # being fixed; for k = 3 the eigenvalue 1/2 is shared with the along-boundary mode, and the
    # least-squares (minimum-norm) solution is the symmetric one, free of that mode.
    system = np.array([[0.75 - lam, 0.5, 0.5], [0.125, 0.5 - lam, 0.0], [0.125, 0.0, 0.5 - lam]])
    rhs = -np.array([0.375 * inner.sum(), 0.125 * inner[0], 0.125 * inner[-1]])
    centre, first, last = np.linalg.lstsq(system, rhs, rcond=None)[0]
    assert abs(first - last) < 1e-12, "the across-boundary mode must be symmetric"
    return float(centre), float(first), tuple(inner.tolist())


def tangent_matrices(topology: Topology) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Two [V,V] float64 CSR masks whose products with the vertices span the limit tangent plane.

    ``cross(T1 @ X, T2 @ X)`` points to the side the faces are counter-clockwise from (outward
    for a closed mesh with the usual orientation); loose vertices get zero rows.
    """
    n = topology.n_vertices
    rings = topology.rings
    valence = np.diff(rings.start)
    owner, rank, neighbour = rings.owner, rings.rank, rings.neighbours
    on_boundary = topology.boundary_vertices
    interior_entry = ~on_boundary[owner]

    angle = 2.0 * np.pi * rank[interior_entry] / valence[owner[interior_entry]]
    rows1 = [owner[interior_entry]]
    cols1 = [neighbour[interior_entry]]
    vals1 = [np.cos(angle)]
    rows2, cols2, vals2 = [owner[interior_entry]], [neighbour[interior_entry]], [np.sin(angle)]

    # Along the boundary: v_0 - v_k.
    boundary_vertex = np.flatnonzero(on_boundary)
    first = rings.start[boundary_vertex]
    last = rings.start[boundary_vertex + 1] - 1
    rows1 += [boundary_vertex, boundary_vertex]
    cols1 += [neighbour[first], neighbour[last]]
    vals1 += [np.ones(len(boundary_vertex)), -np.ones(len(boundary_vertex))]

    # Across the boundary: per number of faces k, the eigenvector mask.
    faces_at = rings.faces_at[boundary_vertex]
    for k in np.unique(faces_at):
        centre, end, inner = _across_boundary_mask(int(k))
        group = boundary_vertex[faces_at == k]
        starts = rings.start[group]
        rows2 += [group, group, group]
        cols2 += [group, neighbour[starts], neighbour[starts + k]]
        vals2 += [np.full(len(group), centre), np.full(len(group), end), np.full(len(group), end)]
        for i, weight in enumerate(inner, start=1):
            rows2.append(group)
            cols2.append(neighbour[starts + i])
            vals2.append(np.full(len(group), weight))

    return _coo(rows1, cols1, vals1, (n, n)), _coo(rows2, cols2, vals2, (n, n))
