"""Connectivity of a triangle mesh: edges, boundaries and the ordered one-ring of every vertex.

Everything here is vectorized numpy over faces and edges; the only Python loop walks the rings
one step at a time for all vertices together, so it runs max-valence times, not once per vertex.
Invalid connectivity raises :class:`MeshError` (a ``ValueError``) that names the first offending
element and says how to fix it in Blender.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["MeshError", "Topology", "check_faces", "edge_index"]


class MeshError(ValueError):
    """A mesh that the geometry code cannot work with; the message says what to do."""


def check_faces(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Validate a triangle index array and return it as a contiguous int64 array [F,3].

    Raises :class:`MeshError` for an empty mesh, a wrong shape, out-of-range indices and
    faces that repeat a vertex.
    """
    faces = np.asarray(faces)
    if faces.size == 0 or n_vertices <= 0:
        raise MeshError(
            "the mesh is empty: it has no faces" if n_vertices > 0 else "the mesh has no vertices"
        )
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(
            f"faces must be an [F,3] array of triangles, got shape {faces.shape}; "
            "triangulate quads and n-gons first (clipmesh.geometry.triangulate)"
        )
    if not np.issubdtype(faces.dtype, np.integer):
        raise MeshError(f"face indices must be integers, got dtype {faces.dtype}")
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    bad = np.flatnonzero(((faces < 0) | (faces >= n_vertices)).any(axis=1))
    if bad.size:
        f = int(bad[0])
        v = int(faces[f][(faces[f] < 0) | (faces[f] >= n_vertices)][0])
        raise MeshError(
            f"face {f} {tuple(faces[f].tolist())} refers to vertex {v}, but the mesh has "
            f"{n_vertices} vertices (valid indices are 0..{n_vertices - 1})"
        )
    repeated = (
        (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    )
    bad = np.flatnonzero(repeated)
    if bad.size:
        f = int(bad[0])
        raise MeshError(
            f"face {f} {tuple(faces[f].tolist())} uses the same vertex twice; remove degenerate "
            "faces first (in Blender: Mesh > Clean Up > Merge by Distance, then Degenerate "
            "Dissolve)"
        )
    return faces


def edge_index(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Number the undirected edges of a triangle index array.

    Args:
        faces: [F,3] int64 triangles (not checked for manifoldness).
        n_vertices: number of vertices the indices refer to.

    Returns:
        edges: [E,2] vertex pairs, smaller index first, in sorted order.
        half_edge_edge: [3F] the edge of each face's edge (f[k], f[k+1]), face-major.
        faces_per_edge: [E] how many faces use each edge.
    """
    start = faces.reshape(-1)
    end = faces[:, [1, 2, 0]].reshape(-1)
    lo, hi = np.minimum(start, end), np.maximum(start, end)
    keys, half_edge_edge, faces_per_edge = np.unique(
        lo * n_vertices + hi, return_inverse=True, return_counts=True
    )
    edges = np.stack([keys // n_vertices, keys % n_vertices], axis=1)
    return edges, half_edge_edge.reshape(-1), faces_per_edge


@dataclass(frozen=True)
class Topology:
    """Edges and vertex rings of a manifold, consistently oriented triangle mesh.

    Corners are numbered ``3 * face + k`` for the k-th vertex of a face. Corner ``c`` of face
    (v, a, b) sits at vertex v; its *outgoing* neighbour is a and its *incoming* neighbour b.
    Walking around v counter-clockwise (seen from the side the faces' normals point to) goes
    from corner c to the corner of the face across edge {v, b}.

    Attributes:
        faces: [F,3] int64 triangle indices.
        n_vertices: number of vertices (loose vertices, in no face, are allowed).
        edges: [E,2] int64 vertex pairs, smaller index first, sorted.
        face_edges: [F,3] edge index of each face's edge (f[k], f[k+1]).
        edge_faces: [E] number of faces on each edge (1 = boundary, 2 = interior).
        edge_opposite: [E,2] the vertex opposite each edge in its face(s); -1 where none.
    """

    faces: np.ndarray
    n_vertices: int
    edges: np.ndarray
    face_edges: np.ndarray
    edge_faces: np.ndarray
    edge_opposite: np.ndarray

    @classmethod
    def from_faces(cls, faces: np.ndarray, n_vertices: int) -> Topology:
        """Build and validate the topology; raises :class:`MeshError` on bad connectivity."""
        faces = check_faces(faces, n_vertices)
        n_faces = len(faces)
        edges, half_edge_to_edge, counts = edge_index(faces, n_vertices)
        start = faces.reshape(-1)
        end = faces[:, [1, 2, 0]].reshape(-1)
        opposite = faces[:, [2, 0, 1]].reshape(-1)

        too_many = np.flatnonzero(counts > 2)
        if too_many.size:
            e = int(too_many[0])
            on_edge = np.flatnonzero(half_edge_to_edge == e) // 3
            raise MeshError(
                f"edge ({edges[e, 0]}, {edges[e, 1]}) is shared by {counts[e]} faces "
                f"{tuple(on_edge.tolist())}: the mesh is non-manifold there, and subdivision "
                "needs at most two faces per edge (in Blender: Select > Select All by Trait > "
                "Non Manifold shows where; separate or delete the extra faces)"
            )
        directed = np.unique(start * n_vertices + end, return_counts=True)
        flipped = np.flatnonzero(directed[1] > 1)
        if flipped.size:
            key = directed[0][flipped[0]]
            a, b = int(key // n_vertices), int(key % n_vertices)
            both = np.flatnonzero((start == a) & (end == b)) // 3
            raise MeshError(
                f"faces {int(both[0])} and {int(both[1])} run along edge ({a}, {b}) in the same "
                "direction: their orientations disagree (in Blender: Mesh > Normals > "
                "Recalculate Outside)"
            )

        # Each edge's opposite vertices: slot 0 for the first half-edge met, slot 1 for the second.
        order = np.argsort(half_edge_to_edge, kind="stable")
        sorted_edges = half_edge_to_edge[order]
        slot = np.r_[0, (sorted_edges[1:] == sorted_edges[:-1]).astype(np.int64)]
        edge_opposite = np.full((len(edges), 2), -1, dtype=np.int64)
        edge_opposite[sorted_edges, slot] = opposite[order]

        topology = cls(
            faces=faces,
            n_vertices=int(n_vertices),
            edges=edges,
            face_edges=half_edge_to_edge.reshape(n_faces, 3),
            edge_faces=counts,
            edge_opposite=edge_opposite,
        )
        topology.rings  # noqa: B018 - walking the rings is what finds non-manifold vertices
        return topology

    @cached_property
    def boundary_edges(self) -> np.ndarray:
        """[E] bool, True for edges with a single face."""
        return self.edge_faces == 1

    @cached_property
    def valence(self) -> np.ndarray:
        """[V] int64 number of neighbours of each vertex (0 for loose vertices)."""
        return np.bincount(self.edges.reshape(-1), minlength=self.n_vertices)

    @cached_property
    def boundary_vertices(self) -> np.ndarray:
        """[V] bool, True for vertices on a boundary edge."""
        mask = np.zeros(self.n_vertices, dtype=bool)
        mask[self.edges[self.boundary_edges].reshape(-1)] = True
        return mask

    @cached_property
    def rings(self) -> Rings:
        """Every vertex's neighbours in counter-clockwise order (see :class:`Rings`)."""
        return _walk_rings(self)


@dataclass(frozen=True)
class Rings:
    """Ordered one-rings, stored CSR-style.

    ``neighbours[start[v]:start[v + 1]]`` are v's neighbours counter-clockwise. For an interior
    vertex of valence n they are v_0..v_{n-1} (a closed cycle). For a boundary vertex with k
    faces they are v_0..v_k, from one boundary neighbour, through the k faces, to the other.

    Attributes:
        start: [V+1] int64 offsets into ``neighbours``.
        neighbours: [sum of valences] int64 vertex indices.
        rank: [sum of valences] int64 position i of each entry within its ring.
        owner: [sum of valences] int64 the vertex each entry belongs to.
        faces_at: [V] int64 number of faces around each vertex (k).
    """

    start: np.ndarray
    neighbours: np.ndarray
    rank: np.ndarray
    owner: np.ndarray
    faces_at: np.ndarray


def _walk_rings(topology: Topology) -> Rings:
    faces, n = topology.faces, topology.n_vertices
    centre = faces.reshape(-1)
    outgoing = faces[:, [1, 2, 0]].reshape(-1)
    incoming = faces[:, [2, 0, 1]].reshape(-1)
    n_corners = len(centre)

    # The corner after c around its vertex v is the one whose outgoing neighbour is c's incoming
    # neighbour, i.e. the face across edge {v, incoming}. Directed edges are unique (checked), so
    # a sorted key lookup finds it.
    keys = centre * n + outgoing
    order = np.argsort(keys)
    sorted_keys = keys[order]
    wanted = centre * n + incoming
    pos = np.minimum(np.searchsorted(sorted_keys, wanted), n_corners - 1)
    found = sorted_keys[pos] == wanted
    successor = np.where(found, order[pos], -1)

    has_predecessor = np.zeros(n_corners, dtype=bool)
    has_predecessor[successor[found]] = True
    corners_at = np.bincount(centre, minlength=n)

    # Boundary vertices start at their corner with no predecessor; interior ones at any corner.
    # Two such corners at one vertex mean two fans meeting at a point: a non-manifold vertex.
    openings = np.bincount(centre[~has_predecessor], minlength=n)
    if (openings > 1).any():
        v = int(np.flatnonzero(openings > 1)[0])
        _raise_non_manifold_vertex(v, int(openings[v]))
    start_corner = np.full(n, -1, dtype=np.int64)
    used, first_corner = np.unique(centre, return_index=True)
    start_corner[used] = first_corner
    boundary_start = np.flatnonzero(~has_predecessor)
    start_corner[centre[boundary_start]] = boundary_start
    is_boundary = openings == 1

    # Walk all rings at once, one step per iteration.
    corner_rank = np.full(n_corners, -1, dtype=np.int64)
    active = np.flatnonzero(corners_at > 0)
    current = start_corner[active]
    step = 0
    while active.size:
        corner_rank[current] = step
        step += 1
        nxt = successor[current]
        keep = (nxt >= 0) & (step < corners_at[active])
        # Back at the start before every corner was seen: a second closed fan exists.
        closed_early = keep & (corner_rank[np.maximum(nxt, 0)] == 0)
        if closed_early.any():
            v = int(active[np.flatnonzero(closed_early)[0]])
            _raise_non_manifold_vertex(v, 2)
        active, current = active[keep], nxt[keep]
    unvisited = np.flatnonzero(corner_rank < 0)
    if unvisited.size:
        _raise_non_manifold_vertex(int(centre[unvisited[0]]), 2)

    # Ring entries: one per corner (its outgoing neighbour at its rank), plus, for boundary
    # vertices, the incoming neighbour of the last corner, which closes the open fan.
    valence = corners_at + is_boundary
    ring_start = np.r_[0, np.cumsum(valence)]
    neighbours = np.empty(ring_start[-1], dtype=np.int64)
    slot = ring_start[centre] + corner_rank
    neighbours[slot] = outgoing
    last = (corner_rank == corners_at[centre] - 1) & is_boundary[centre]
    neighbours[ring_start[centre[last]] + corners_at[centre[last]]] = incoming[last]
    owner = np.repeat(np.arange(n), valence)
    rank = np.arange(len(neighbours)) - ring_start[owner]
    return Rings(
        start=ring_start, neighbours=neighbours, rank=rank, owner=owner, faces_at=corners_at
    )


def _raise_non_manifold_vertex(vertex: int, fans: int) -> None:
    raise MeshError(
        f"vertex {vertex} joins {fans} separate fans of faces that touch only at that vertex: "
        "the mesh is non-manifold there (in Blender: Select > Select All by Trait > Non Manifold "
        "shows where; Edge > Rip or Mesh > Split > Faces by Edges separates them)"
    )
