"""The limit-surface operator against dense subdivision (libigl), finite differences and itself.

Reference for positions and normals: 8 steps of libigl's igl.loop (an icosahedron's 12
vertices become 655k) and libigl's area-weighted vertex normals on that dense mesh. The error
of k steps shrinks like the subdominant eigenvalue to the k (1/4 for a vertex's position, at
any valence), so 8 steps leave about 1.5e-5 of the ring's size.
"""

import igl
import numpy as np
import pytest
import torch
from devices import device_params
from meshes import bbox_diagonal, bipyramid, boundary_fan, height, perturbed

from clipmesh.geometry import LimitSurface, grid, icosahedron, loop_subdivide, uv_sphere

DENSE_STEPS = 8


def dense_reference(vertices, faces, steps=DENSE_STEPS):
    """Positions and area-weighted normals of the control vertices after ``steps`` igl.loop."""
    dense_v, dense_f = igl.loop(vertices, faces.astype(np.int32), steps)
    normals = igl.per_vertex_normals(dense_v, dense_f, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA)
    n = len(vertices)
    return dense_v[:n], normals[:n]


def curved_grid():
    mesh = grid(5, 4)
    vertices = mesh.vertices.copy()
    vertices[:, 2] = height(vertices[:, :2])
    return vertices, mesh.faces


MESHES = {
    "icosahedron": lambda: (perturbed(icosahedron().vertices, 0.08), icosahedron().faces),
    "open curved grid": curved_grid,
    **{f"boundary fan of {k}": (lambda k=k: boundary_fan(k, seed=k)) for k in range(1, 6)},
}
# At a boundary vertex with 5 faces the dense normal converges slowly, like the ratio of the
# local matrix's third and second eigenvalues (0.452 / 0.5 per step): 0.95 degrees off after
# 8 steps, 0.74 after 10, so that case gets 10 (5 M faces, a few seconds).
STEPS = {"boundary fan of 5": 10}


def angle_degrees(a, b):
    cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@pytest.mark.parametrize("name", MESHES)
def test_limit_positions_and_normals_match_dense_subdivision(name):
    vertices, faces = MESHES[name]()
    surface = LimitSurface(faces, len(vertices), 0, dtype=torch.float64)
    control = torch.from_numpy(vertices)
    dense_positions, dense_normals = dense_reference(vertices, faces, STEPS.get(name, DENSE_STEPS))

    error = np.abs(surface(control).numpy() - dense_positions).max()
    assert error < 1e-4 * bbox_diagonal(vertices), error
    angles = angle_degrees(surface.normals(control).numpy(), dense_normals)
    assert angles.max() < 1.0, angles


def test_valence_60_works():
    # Apexes of valence 60. Positions converge at 1/4 per step whatever the valence; the
    # area-weighted normal of the dense ring converges like (lambda_2 / lambda_1)^(2k), about
    # 0.997 per step here, which leaves an error proportional to the ring's second Fourier
    # mode: small for this near-regular ring, so the 1-degree bound holds at 6 steps.
    vertices, faces = bipyramid(60, jitter=0.01)
    surface = LimitSurface(faces, len(vertices), 0, dtype=torch.float64)
    control = torch.from_numpy(vertices)
    dense_positions, dense_normals = dense_reference(vertices, faces, steps=6)
    apexes = [60, 61]
    error = np.abs(surface(control).numpy()[apexes] - dense_positions[apexes]).max()
    assert error < 1e-3 * bbox_diagonal(vertices), error  # 6 steps: 1/4^6 = 2.4e-4
    angles = angle_degrees(surface.normals(control).numpy(), dense_normals)
    assert angles.max() < 1.0, angles
    assert np.isfinite(surface(control).numpy()).all()


@pytest.mark.parametrize("levels", [1, 2])
def test_level_k_points_lie_on_the_limit_surface(levels):
    """Level-k points equal where the level-k vertices go after many more steps."""
    vertices, faces = perturbed(icosahedron().vertices, 0.08), icosahedron().faces
    surface = LimitSurface(faces, len(vertices), levels, dtype=torch.float64)
    control = torch.from_numpy(vertices)
    points = surface(control).numpy()
    # Our own refinement (checked against igl.loop step by step) keeps vertex indices, so
    # level-k vertex i is vertex i of the finer mesh too.
    dense_v, dense_f = loop_subdivide(vertices, faces, DENSE_STEPS)
    assert surface.n_points == len(loop_subdivide(vertices, faces, levels)[0])
    assert len(surface.faces) == 4**levels * len(faces)
    assert np.abs(points - dense_v[: surface.n_points]).max() < 1e-4 * bbox_diagonal(vertices)
    normals = igl.per_vertex_normals(
        dense_v, dense_f.astype(np.int32), igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA
    )[: surface.n_points]
    assert angle_degrees(surface.normals(control).numpy(), normals).max() < 1.0


def test_sphere_normals_point_outward():
    mesh = uv_sphere()
    surface = LimitSurface(mesh.faces, len(mesh.vertices), 1)
    control = torch.tensor(mesh.vertices, dtype=torch.float32)
    points, normals = surface(control), surface.normals(control)
    radial = points / points.norm(dim=1, keepdim=True)
    assert (normals * radial).sum(dim=1).min() > 0.99


def test_gradcheck_float64():
    vertices, faces = boundary_fan(3)
    surface = LimitSurface(faces, len(vertices), 1, dtype=torch.float64)
    control = torch.from_numpy(vertices).requires_grad_(True)
    assert torch.autograd.gradcheck(surface, (control,))
    assert torch.autograd.gradcheck(surface.normals, (control,))
    assert torch.autograd.gradgradcheck(surface, (control,))


@pytest.mark.parametrize("kernel", ["csr", "scatter"])
def test_gradient_is_the_transpose_applied_to_the_upstream_gradient(kernel):
    mesh = icosahedron()
    surface = LimitSurface(mesh.faces, 12, 2, dtype=torch.float64)
    operator = type(surface.positions)(surface.matrix, dtype=torch.float64, kernel=kernel)
    assert operator.kernel == kernel
    control = torch.from_numpy(mesh.vertices).requires_grad_(True)
    upstream = torch.randn(
        surface.n_points, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)
    )
    (operator(control) * upstream).sum().backward()
    expected = surface.matrix.T @ upstream.numpy()
    assert np.allclose(control.grad.numpy(), expected, atol=1e-12)


def test_kernels_and_batches_agree():
    mesh = uv_sphere(12, 8)
    surface = LimitSurface(mesh.faces, len(mesh.vertices), 1)
    scatter = type(surface.positions)(surface.matrix, kernel="scatter")
    batch = torch.randn(3, len(mesh.vertices), 3, generator=torch.Generator().manual_seed(1))
    together = surface(batch)
    assert together.shape == (3, surface.n_points, 3)
    for i in range(3):
        assert torch.allclose(together[i], surface(batch[i]), atol=1e-6)
        assert torch.allclose(together[i], scatter(batch[i]), atol=1e-5)
    assert surface.normals(batch).shape == (3, surface.n_points, 3)


@pytest.mark.parametrize("device", device_params())
def test_runs_on_every_available_device(device):
    mesh = uv_sphere(12, 8)
    surface = LimitSurface(mesh.faces, len(mesh.vertices), 1).to(device)
    control = torch.tensor(mesh.vertices, dtype=torch.float32, device=device, requires_grad=True)
    surface(control).sum().backward()
    reference = LimitSurface(mesh.faces, len(mesh.vertices), 1)(control.detach().cpu())
    assert torch.allclose(surface(control).detach().cpu(), reference, atol=1e-5)
    assert control.grad.device.type == torch.device(device).type


def test_uvs_follow_the_level_k_faces():
    mesh = uv_sphere(8, 5)
    surface = LimitSurface(mesh.faces, len(mesh.vertices), 2, uvs=mesh.uvs, uv_faces=mesh.uv_faces)
    assert surface.uv_faces.shape == surface.faces.shape
    corner = surface.uvs[surface.uv_faces]
    assert corner.shape == (len(surface.faces), 3, 2)
    # Each level-2 face's UVs lie inside its level-0 parent's UV triangle (linear refinement).
    parent = mesh.uvs[mesh.uv_faces][np.arange(len(surface.faces)) // 16]
    centroid = corner.mean(axis=1)
    a, b, c = parent[:, 0], parent[:, 1], parent[:, 2]

    def cross2(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    signs = np.stack(
        [cross2(b - a, centroid - a), cross2(c - b, centroid - b), cross2(a - c, centroid - c)]
    )
    assert ((signs >= -1e-9).all(axis=0) | (signs <= 1e-9).all(axis=0)).all()
