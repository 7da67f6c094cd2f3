"""Inverse rendering: recover a textured target from its renders by optimizing the template
sphere's limit-surface control mesh and texture through the renderer (gradients through
rasterize, interpolate, texture, shading and the antialiased silhouettes).

The property: the geometry comes 5x closer to the target (chamfer) and the held-out views
reach 25 dB. 64^2 renders show it as 96^2 did (6.3x and 25.7 dB against 6.4x and 26.6 dB, one
torch thread) in two thirds of the time."""

import math

import numpy as np
import pytest
import torch
from meshes import chamfer, sample_surface

from clipmesh.geometry import LimitSurface, uv_sphere
from clipmesh.render.camera import Cameras, look_at, orbit_eye, perspective
from clipmesh.render.renderer import RenderMesh, render

RES = 64
ITERATIONS = 200


def superellipsoid(segments=40, rings=24, exponent=0.5, scale=(1.0, 0.75, 0.6)):
    """A rounded box: the unit sphere pushed toward its bounding box (|x|^e sign(x) ...)."""
    mesh = uv_sphere(segments, rings)
    v = mesh.vertices
    boxy = np.sign(v) * np.abs(v) ** exponent
    boxy /= np.linalg.norm(boxy, axis=1, keepdims=True) / np.linalg.norm(v, axis=1, keepdims=True)
    boxy = boxy * np.asarray(scale) / np.abs(boxy).max(0)
    return boxy, mesh


def cameras_around(n, elevation, seed):
    g = torch.Generator().manual_seed(seed)
    azimuth = torch.rand(n, generator=g, dtype=torch.float64) * 360
    elev = torch.full((n,), float(elevation), dtype=torch.float64) + 40 * (
        torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    )
    eye = orbit_eye(torch.zeros(3, dtype=torch.float64), torch.full((n,), 3.2, dtype=torch.float64),
                    azimuth, elev)  # fmt: skip
    return Cameras(view=look_at(eye, torch.zeros(3, dtype=torch.float64)),
                   proj=perspective(torch.full((n,), 45.0, dtype=torch.float64)), eye=eye,
                   fov_deg=torch.full((n,), 45.0, dtype=torch.float64))  # fmt: skip


@pytest.mark.slow(seconds=40)
def test_template_sphere_recovers_a_rounded_box():
    torch.manual_seed(0)
    target_v, target_mesh = superellipsoid()
    target_surface = LimitSurface(target_mesh.faces, len(target_v), 0, dtype=torch.float64)
    tv = torch.from_numpy(target_v)
    # A smooth colour field as the target's texture (in its own UV layout).
    u = torch.linspace(0, 1, 32, dtype=torch.float64)
    uu, vv = torch.meshgrid(u, u, indexing="xy")
    target_tex = torch.stack([0.5 + 0.4 * torch.sin(2 * math.pi * uu), 0.3 + 0.5 * vv,
                              0.6 - 0.4 * uu * vv, torch.ones_like(uu)], -1)  # fmt: skip
    target = RenderMesh(target_surface(tv), target_surface.normals(tv),
                        torch.from_numpy(target_mesh.faces), torch.from_numpy(target_mesh.uvs),
                        torch.from_numpy(target_mesh.uv_faces), target_tex)  # fmt: skip

    train, held_out = cameras_around(12, 15, seed=1), cameras_around(4, 25, seed=2)

    def lights(cams):
        return cams.eye + torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64)

    black = torch.zeros(1, RES, RES, 3, dtype=torch.float64)
    with torch.no_grad():
        target_train = render(target, train, RES, black, light_pos=lights(train)).image
        target_held = render(target, held_out, RES, black, light_pos=lights(held_out)).image

    template = uv_sphere(24, 16)
    surface = LimitSurface(template.faces, len(template.vertices), 1, uvs=template.uvs,
                           uv_faces=template.uv_faces, dtype=torch.float64)  # fmt: skip
    control = torch.tensor(template.vertices, dtype=torch.float64, requires_grad=True)
    texture = torch.full((32, 32, 3), 0.5, dtype=torch.float64, requires_grad=True)
    tris = torch.from_numpy(surface.faces)
    uvs, uv_faces = torch.from_numpy(surface.uvs).double(), torch.from_numpy(surface.uv_faces)
    edges = torch.from_numpy(np.unique(np.sort(np.concatenate(
        [template.faces[:, [0, 1]], template.faces[:, [1, 2]], template.faces[:, [2, 0]]]), 1),
        axis=0))  # fmt: skip
    degree = torch.bincount(edges.reshape(-1), minlength=len(template.vertices)).double()

    def mesh_now():
        rgba = torch.cat([texture, torch.ones_like(texture[..., :1])], -1)
        return RenderMesh(surface(control), surface.normals(control), tris, uvs, uv_faces, rgba)

    def laplacian():
        total = torch.zeros_like(control).index_add(0, edges[:, 0], control[edges[:, 1]])
        total = total.index_add(0, edges[:, 1], control[edges[:, 0]])
        return ((control - total / degree[:, None]) ** 2).sum(1).mean()

    with torch.no_grad():
        before = chamfer(
            sample_surface(mesh_now().positions, tris),
            sample_surface(target.positions, target.tris),
        )
    optimizer = torch.optim.Adam([control, texture], lr=0.01)
    for _ in range(ITERATIONS):
        optimizer.zero_grad()
        views = render(mesh_now(), train, RES, black, light_pos=lights(train)).image
        loss = ((views - target_train) ** 2).mean() + 1.0 * laplacian()
        loss.backward()
        optimizer.step()
        with torch.no_grad():
            texture.clamp_(0, 1)

    with torch.no_grad():
        mesh = mesh_now()
        after = chamfer(
            sample_surface(mesh.positions, tris), sample_surface(target.positions, target.tris)
        )
        held = render(mesh, held_out, RES, black, light_pos=lights(held_out)).image
    psnr = 10 * math.log10(1.0 / ((held - target_held) ** 2).mean().item())
    print(
        f"chamfer {before:.4f} -> {after:.4f} ({before / after:.1f}x), held-out PSNR {psnr:.1f} dB"
    )
    assert before / after >= 5.0
    assert psnr >= 25.0
