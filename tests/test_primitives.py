"""The icosphere template (the reference's primitives/sphere.obj) and template_sphere's kinds."""

import numpy as np
import pytest

from clipmesh.geometry import icosphere, uv_sphere, validate_mesh
from clipmesh.scene import template_sphere

LEVELS = [0, 1, 2, 3, 4]


def _edges(faces):
    """Directed edges (f[k], f[k+1]) of every face, [3F,2]."""
    return np.stack([faces, np.roll(faces, -1, axis=1)], axis=-1).reshape(-1, 2)


def _uv_areas(mesh):
    a, b, c = (mesh.uvs[mesh.uv_faces[:, k]] for k in range(3))
    ab, ac = b - a, c - a
    return 0.5 * (ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0])


def _longitude_latitude(points):
    x, y, z = points.T
    return (np.arctan2(y, x) / (2 * np.pi)) % 1.0, 0.5 + np.arctan2(z, np.hypot(x, y)) / np.pi


def test_icosphere_default_has_the_reference_size_642_vertices_1280_faces():
    mesh = icosphere()
    assert mesh.vertices.shape == (642, 3) and mesh.faces.shape == (1280, 3)
    assert mesh.faces.dtype == np.int64 and mesh.uv_faces.dtype == np.int64
    assert mesh.uv_faces.shape == mesh.faces.shape


@pytest.mark.parametrize("level", LEVELS)
def test_icosphere_sizes_follow_four_way_splits(level):
    mesh = icosphere(level)
    assert len(mesh.faces) == 20 * 4**level
    assert len(mesh.vertices) == 10 * 4**level + 2


def test_icosphere_valences_are_twelve_fives_and_the_rest_sixes_no_poles():
    mesh = icosphere()
    undirected = np.unique(np.sort(_edges(mesh.faces), axis=1), axis=0)
    valence = np.bincount(undirected.reshape(-1), minlength=len(mesh.vertices))
    assert dict(zip(*np.unique(valence, return_counts=True), strict=True)) == {5: 12, 6: 630}
    topology = validate_mesh(mesh.vertices, mesh.faces)
    assert np.array_equal(topology.valence, valence)


@pytest.mark.parametrize("level", LEVELS)
def test_icosphere_is_a_closed_consistently_oriented_two_manifold_of_genus_0(level):
    mesh = icosphere(level)
    directed = _edges(mesh.faces)
    # Each directed edge once (consistent winding), each undirected edge in exactly two faces.
    assert len(np.unique(directed, axis=0)) == len(directed)
    undirected, count = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert (count == 2).all()
    # Welded: every vertex used, none repeated at the same position.
    assert np.array_equal(np.unique(mesh.faces), np.arange(len(mesh.vertices)))
    assert len(np.unique(np.round(mesh.vertices, 9), axis=0)) == len(mesh.vertices)
    euler = len(mesh.vertices) - len(undirected) + len(mesh.faces)
    assert euler == 2


def test_icosphere_passes_validate_mesh_without_boundary():
    mesh = icosphere()
    topology = validate_mesh(mesh.vertices, mesh.faces)
    assert not topology.boundary_edges.any()
    assert topology.n_vertices == 642


@pytest.mark.parametrize("radius", [1.0, 2.5])
def test_icosphere_vertices_lie_exactly_on_the_sphere(radius):
    mesh = icosphere(radius=radius)
    np.testing.assert_allclose(np.linalg.norm(mesh.vertices, axis=1), radius, rtol=1e-14)


def test_icosphere_faces_point_outward_and_enclose_about_the_ball_volume():
    mesh = icosphere()
    p = mesh.vertices[mesh.faces]
    normals = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert (np.einsum("ij,ij->i", normals, p.mean(axis=1)) > 0).all()
    volume = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6
    # The inscribed polyhedron is a little smaller than the ball (4/3 pi = 4.19): 4.15.
    assert 0.98 * 4 / 3 * np.pi < volume < 4 / 3 * np.pi


def test_icosphere_has_twelve_valence_5_vertices_spread_evenly_and_no_high_valence_pole():
    mesh = icosphere()
    valence = validate_mesh(mesh.vertices, mesh.faces).valence
    fives = mesh.vertices[valence == 5]
    # They are the icosahedron's corners: the nearest two are an icosahedron edge apart.
    distance = np.linalg.norm(fives[:, None] - fives[None], axis=-1) + 9 * np.eye(12)
    np.testing.assert_allclose(distance.min(axis=1), 4 / np.sqrt(10 + 2 * np.sqrt(5)))
    assert valence.max() == 6


@pytest.mark.parametrize("level", LEVELS)
def test_icosphere_uvs_lie_in_the_unit_square_with_no_degenerate_or_flipped_triangle(level):
    mesh = icosphere(level)
    assert mesh.uvs.min() >= 0.0 and mesh.uvs.max() <= 1.0
    # u spans the square; v too from level 1 on, where the poles are vertices.
    np.testing.assert_allclose([mesh.uvs[:, 0].min(), mesh.uvs[:, 0].max()], [0.0, 1.0])
    if level > 0:
        np.testing.assert_allclose([mesh.uvs[:, 1].min(), mesh.uvs[:, 1].max()], [0.0, 1.0])
    areas = _uv_areas(mesh)
    assert areas.min() > 1e-2 / len(mesh.faces)  # positive and far from zero, every one
    # The charts tile the square once over (no overlaps): the areas add up to less than 1.
    assert areas.sum() < 1.0


@pytest.mark.parametrize("level", LEVELS)
def test_icosphere_uv_jacobian_has_one_sign_relative_to_the_outward_direction(level):
    """d position / du x d position / dv points out of the sphere on every face, the way the
    UV sphere's does (tangents along +u, bitangents along +v, normal outward)."""
    for mesh in (icosphere(level), uv_sphere(12, 8)):
        p = mesh.vertices[mesh.faces]
        q = mesh.uvs[mesh.uv_faces]
        edges_3d = np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]], axis=-1)  # [F,3,2]
        edges_uv = np.stack([q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]], axis=-1)  # [F,2,2]
        jacobian = edges_3d @ np.linalg.inv(edges_uv)  # [F,3,2]: d position / d(u, v)
        normal = np.cross(jacobian[..., 0], jacobian[..., 1])
        assert (np.einsum("ij,ij->i", normal, p.mean(axis=1)) > 0).all()


def test_icosphere_uvs_are_the_equirectangular_map_cut_along_one_seam():
    mesh = icosphere()
    corner_uv = mesh.uvs[mesh.uv_faces]
    longitude, latitude = _longitude_latitude(mesh.vertices[mesh.faces].reshape(-1, 3))
    longitude, latitude = longitude.reshape(-1, 3), latitude.reshape(-1, 3)
    # v is the latitude at every corner; a pole is v = 0 or 1.
    np.testing.assert_allclose(corner_uv[..., 1], latitude, atol=1e-12)
    pole = np.isclose(np.abs(mesh.vertices[mesh.faces][..., 2]), 1.0)
    # u is the longitude (in turns), scaled by one factor a few percent over 1 to fit [0, 1].
    scale = (longitude / np.maximum(corner_uv[..., 0], 1e-9))[~pole & (longitude > 0.1)]
    assert 1.0 < scale.min() and np.ptp(scale) < 1e-9 and scale[0] < 1.05
    np.testing.assert_allclose((scale[0] * corner_uv[..., 0])[~pole] % 1.0, longitude[~pole])
    # No UV triangle wraps around: each spans far less than a turn.
    assert np.ptp(corner_uv[..., 0], axis=1).max() < 0.25
    # The cut leaves one chart, a disc: V - E + F = 1 in UV space.
    uv_edges = np.unique(np.sort(_edges(mesh.uv_faces), axis=1), axis=0)
    assert len(mesh.uvs) - len(uv_edges) + len(mesh.faces) == 1
    # Only the seam and the poles have more than one UV point per vertex.
    points_per_vertex = np.bincount(
        np.unique(np.stack([mesh.faces, mesh.uv_faces], -1).reshape(-1, 2), axis=0)[:, 0]
    )
    split = np.flatnonzero(points_per_vertex > 1)
    at_pole = np.isclose(np.abs(mesh.vertices[split, 2]), 1.0)
    assert at_pole.sum() == 2 and (points_per_vertex[split[at_pole]] == 6).all()
    assert (points_per_vertex[split[~at_pole]] == 2).all()
    near_seam = _longitude_latitude(mesh.vertices[split[~at_pole]])[0]
    assert (np.minimum(near_seam, 1 - near_seam) < 0.1).all()


def test_icosphere_rejects_negative_subdivisions():
    with pytest.raises(ValueError, match="subdivisions"):
        icosphere(-1)


def test_template_sphere_is_the_icosphere_by_default():
    template, mesh = template_sphere(), icosphere()
    assert template.name == "sphere" and len(template.vertices) == 642
    for got, want in [
        (template.vertices, mesh.vertices),
        (template.faces, mesh.faces),
        (template.uvs, mesh.uvs),
        (template.uv_faces, mesh.uv_faces),
    ]:
        assert np.array_equal(got, want)
    assert template_sphere("Sphere.001", "a red apple").prompt == "a red apple"


def test_template_sphere_keeps_the_uv_sphere_by_name():
    template, mesh = template_sphere(kind="uv_sphere"), uv_sphere()
    assert len(template.vertices) == 610
    assert np.array_equal(template.vertices, mesh.vertices)
    assert np.array_equal(template.uv_faces, mesh.uv_faces)


def test_template_sphere_rejects_an_unknown_kind_naming_the_choices():
    with pytest.raises(ValueError, match=r"'cube'.*icosphere, uv_sphere"):
        template_sphere(kind="cube")
