"""Bad input raises MeshError naming the first offending element; triangulation; OBJ files."""

import numpy as np
import pytest
from meshes import bipyramid

from clipmesh.geometry import (
    LimitSurface,
    MeshError,
    Topology,
    icosahedron,
    triangulate,
    triangulate_loops,
    validate_mesh,
)

TRIANGLE = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])


def tetrahedron(offset=0):
    faces = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]) + offset
    return faces


@pytest.mark.parametrize(
    ("vertices", "faces", "message"),
    [
        (TRIANGLE, np.zeros((0, 3), dtype=int), "the mesh is empty"),
        (np.zeros((0, 3)), np.zeros((0, 3), dtype=int), "no vertices"),
        (TRIANGLE, np.array([[0, 1, 3]]), "face 0 (0, 1, 3) refers to vertex 3, but the mesh has"),
        (TRIANGLE, np.array([[0, 1, 2], [0, -1, 2]]), "face 1 (0, -1, 2) refers to vertex -1"),
        (TRIANGLE, np.array([[0, 1, 2], [1, 1, 2]]), "face 1 (1, 1, 2) uses the same vertex twice"),
        (TRIANGLE, np.array([[0, 1, 2, 0]]), "faces must be an [F,3] array"),
        (
            np.array([[0.0, 0, 0], [1, np.nan, 0], [0, 1, 0]]),
            np.array([[0, 1, 2]]),
            "vertex 1 has a non-finite coordinate",
        ),
        (
            np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, np.inf]]),
            np.array([[0, 1, 2]]),
            "vertex 3 has a non-finite coordinate",
        ),
        (
            np.random.default_rng(0).random((5, 3)),
            np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]),
            "edge (0, 1) is shared by 3 faces (0, 1, 2)",
        ),
        (
            np.random.default_rng(0).random((4, 3)),
            np.array([[0, 1, 2], [0, 1, 3]]),
            "faces 0 and 1 run along edge (0, 1) in the same direction",
        ),
        (  # two tetrahedra sharing vertex 0 only: a closed, non-manifold vertex
            np.random.default_rng(0).random((7, 3)),
            np.vstack([tetrahedron(), np.where(tetrahedron() == 0, 0, tetrahedron() + 3)]),
            "vertex 0 joins 2 separate fans",
        ),
        (  # a bow tie: two triangles touching at vertex 0
            np.random.default_rng(0).random((5, 3)),
            np.array([[0, 1, 2], [0, 3, 4]]),
            "vertex 0 joins 2 separate fans",
        ),
    ],
    ids=[
        "no faces", "no vertices", "index too large", "negative index", "repeated index",
        "not triangles", "nan", "inf", "non-manifold edge", "flipped face",
        "non-manifold closed vertex", "bow tie",
    ],
)  # fmt: skip
def test_bad_input_names_the_offender(vertices, faces, message):
    with pytest.raises(MeshError) as caught:
        validate_mesh(vertices, faces)
    assert message in str(caught.value)
    assert isinstance(caught.value, ValueError)


def test_limit_surface_rejects_bad_topology_too():
    with pytest.raises(MeshError, match="shared by 3 faces"):
        LimitSurface(np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]), 5)
    with pytest.raises(ValueError, match="levels must be an integer >= 0"):
        LimitSurface(icosahedron().faces, 12, -1)
    with pytest.raises(MeshError, match="uv face 0"):
        LimitSurface(icosahedron().faces, 12, uvs=np.zeros((3, 2)), uv_faces=np.full((20, 3), 5))


def test_high_valence_and_loose_vertices_are_fine():
    vertices, faces = bipyramid(80)
    topology = validate_mesh(vertices, faces)
    assert topology.valence.max() == 80
    # A loose vertex (in no face) is carried along unchanged, with a zero normal.
    import torch

    with_loose = np.vstack([vertices, [[5.0, 5.0, 5.0]]])
    surface = LimitSurface(faces, len(with_loose), 1, dtype=torch.float64)
    control = torch.from_numpy(with_loose)
    assert torch.equal(surface(control)[len(vertices)], control[-1])
    assert torch.equal(surface.normals(control)[len(vertices)], torch.zeros(3, dtype=torch.float64))


def test_rings_are_counter_clockwise_and_complete():
    mesh = icosahedron()
    rings = Topology.from_faces(mesh.faces, 12).rings
    for v in range(12):
        ring = rings.neighbours[rings.start[v] : rings.start[v + 1]]
        assert len(ring) == 5
        # Consecutive ring vertices form a face (v, ring[i], ring[i+1]) in its own orientation.
        faces = {tuple(np.roll(f, -list(f).index(v))) for f in mesh.faces.tolist() if v in f}
        assert {(v, int(ring[i]), int(ring[(i + 1) % 5])) for i in range(5)} == faces


def polygon_area(points):
    """Vector area of a planar polygon (shoelace in 3D)."""
    return 0.5 * np.cross(points, np.roll(points, -1, axis=0)).sum(axis=0)


def test_triangulation_preserves_area_orientation_and_corners():
    # A unit quad, a regular pentagon and a triangle, as Blender's loops.
    angles = 2 * np.pi * np.arange(5) / 5
    vertices = np.vstack(
        [
            [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]],
            np.column_stack([np.cos(angles) + 3, np.sin(angles), np.zeros(5)]),
            [[0, 0, 1], [1, 0, 1], [0, 1, 1]],
        ]
    )
    polygons = [[0, 1, 2, 3], [4, 5, 6, 7, 8], [9, 10, 11]]
    result = triangulate(polygons, vertices)
    assert len(result.faces) == 2 + 3 + 1
    assert result.polygon.tolist() == [0, 0, 1, 1, 1, 2]
    loops = np.concatenate(polygons)
    assert (loops[result.corners] == result.faces).all()
    for p, polygon in enumerate(polygons):
        tris = vertices[result.faces[result.polygon == p]]
        tri_area = 0.5 * np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]).sum(axis=0)
        assert np.allclose(tri_area, polygon_area(vertices[polygon]))


def test_quads_split_along_the_shorter_diagonal():
    # A kite whose 1-3 diagonal is much shorter than 0-2.
    vertices = np.array([[0.0, 0, 0], [2, 0.4, 0], [4, 0, 0], [2, -0.4, 0]])
    result = triangulate_loops(np.array([0, 3, 2, 1]), np.array([4]), vertices)
    edges = {tuple(sorted(e)) for f in result.faces for e in zip(f, np.roll(f, -1), strict=True)}
    assert (1, 3) in edges and (0, 2) not in edges
    assert triangulate([[0, 3, 2, 1]]).faces.tolist() == [[0, 3, 2], [0, 2, 1]]  # no positions


def test_triangulate_rejects_short_polygons():
    with pytest.raises(MeshError, match="polygon 1 has 2 corners"):
        triangulate([[0, 1, 2], [2, 3]])
    with pytest.raises(MeshError, match="the mesh is empty"):
        triangulate([])
