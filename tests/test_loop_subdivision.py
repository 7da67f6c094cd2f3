"""One Loop step against libigl's igl.loop, and the face-varying (UV) refinement."""

import igl
import numpy as np
import pytest
from meshes import boundary_fan, perturbed
from scipy.spatial import cKDTree

from clipmesh.geometry import (
    Topology,
    grid,
    icosahedron,
    loop_subdivide,
    midpoint_matrix,
    subdivision_matrix,
    uv_sphere,
)

CASES = {
    "icosahedron (closed)": lambda: (perturbed(icosahedron().vertices, 0.05), icosahedron().faces),
    "grid (open)": lambda: (perturbed(grid(5, 4).vertices, 0.05), grid(5, 4).faces),
    "uv sphere (closed, valence 32)": lambda: (uv_sphere().vertices, uv_sphere().faces),
    "boundary fan of 5": lambda: boundary_fan(5),
}


@pytest.mark.parametrize("case", CASES)
def test_one_step_equals_libigl(case):
    vertices, faces = CASES[case]()
    ours_v, ours_f = loop_subdivide(vertices, faces, 1)
    ref_v, ref_f = igl.loop(vertices, faces.astype(np.int32), 1)

    assert ours_v.shape == ref_v.shape and ours_f.shape == ref_f.shape
    distance, match = cKDTree(ref_v).query(ours_v)
    assert distance.max() < 1e-6
    assert len(np.unique(match)) == len(ref_v), "vertex correspondence must be one-to-one"
    # Same faces (as vertex sets) once our vertices are renamed to libigl's.
    ours = {tuple(sorted(f)) for f in match[ours_f].tolist()}
    theirs = {tuple(sorted(f)) for f in ref_f.tolist()}
    assert ours == theirs


def test_old_vertices_keep_their_indices_and_orientation_is_kept():
    mesh = icosahedron()
    new_v, new_f = loop_subdivide(mesh.vertices, mesh.faces, 1)
    # Every new face's normal points outward like the old ones (the sphere is centred).
    a, b, c = (new_v[new_f[:, k]] for k in range(3))
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), a + b + c)
    assert (outward > 0).all()
    # Old vertex i is still vertex i: it moved toward the centre of its ring, not elsewhere.
    assert np.allclose(
        new_v[:12] / np.linalg.norm(new_v[:12], axis=1, keepdims=True),
        mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True),
    )


def test_rows_are_affine_combinations():
    mesh = uv_sphere()
    matrix, _ = subdivision_matrix(Topology.from_faces(mesh.faces, len(mesh.vertices)))
    assert np.allclose(matrix.sum(axis=1), 1.0)


def test_uvs_refine_linearly_per_face_corner_and_seams_stay_seams():
    mesh = uv_sphere(segments=8, rings=5)
    corner_uv = mesh.uvs[mesh.uv_faces]  # [F,3,2]
    matrix, new_uv_faces = midpoint_matrix(mesh.uv_faces, len(mesh.uvs))
    new_uvs = matrix @ mesh.uvs
    got = new_uvs[new_uv_faces].reshape(-1, 4, 3, 2)

    # Independent reference: split each face's own corner UVs, face by face.
    a, b, c = corner_uv[:, 0], corner_uv[:, 1], corner_uv[:, 2]
    ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
    expected = np.stack(
        [np.stack(t, axis=1) for t in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))],
        axis=1,
    )
    assert np.allclose(got, expected)
    # The seam (u = 0 and u = 1 at the same 3D points) is still two separate UV columns.
    assert np.isclose(new_uvs[:, 0], 0.0).sum() > 0 and np.isclose(new_uvs[:, 0], 1.0).sum() > 0


def test_vertex_and_uv_faces_split_in_the_same_order():
    mesh = uv_sphere(segments=8, rings=5)
    _, faces = subdivision_matrix(Topology.from_faces(mesh.faces, len(mesh.vertices)))
    _, uv_faces = midpoint_matrix(mesh.uv_faces, len(mesh.uvs))
    # Corner 0 of the first three children of face f is corner k of f, in both.
    for k in range(3):
        assert (faces.reshape(-1, 4, 3)[:, k, 0] == mesh.faces[:, k]).all()
        assert (uv_faces.reshape(-1, 4, 3)[:, k, 0] == mesh.uv_faces[:, k]).all()
