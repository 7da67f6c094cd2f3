"""The shading normals our renderer lights with against Cycles' after Blender's Normal Map node:
same normal-mapped limit surface (UV seam in view), same map, same camera.

The issue's bound is a mean angle of at most 1 degree over the pixels both cover. The frame
the renderer used before (the limit surface's exact normals, area-weighted dP/du tangents per
(vertex, UV point), Gram-Schmidt and z >= 0 per pixel) is measured in the same test, so the
change shows as two numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from blender_render import render_cycles_normals
from meshes import bumpy_limit_surface

from clipmesh.render.camera import Cameras, look_at, perspective, transform
from clipmesh.render.raster import depth_peel, interpolate
from clipmesh.render.renderer import RenderMesh, shading_normals
from clipmesh.render.tangents import vertex_normals
from clipmesh.render.texture import texture

pytestmark = pytest.mark.blender

RES = 160
#: The issue's bound on the mean angle, degrees.
MAX_MEAN_DEG = 1.0


def normal_map(size: int = 64) -> np.ndarray:
    """A smooth bumpy tangent-space map, stored (n + 1) / 2, tilts up to about 35 degrees;
    periodic in u so the seam carries no jump of its own."""
    u, v = np.meshgrid((np.arange(size) + 0.5) / size, 1 - (np.arange(size) + 0.5) / size)
    dx = 0.6 * np.cos(2 * np.pi * 3 * u) * np.sin(np.pi * 4 * v)
    dy = 0.5 * np.sin(2 * np.pi * 2 * u + 1.0) * np.cos(np.pi * 3 * v)
    n = np.stack([dx, dy, np.ones_like(dx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return (n + 1) / 2


def camera(eye, target, fov):
    eye_t = torch.tensor([eye], dtype=torch.float64)
    return Cameras(view=look_at(eye_t, torch.tensor(target, dtype=torch.float64)),
                   proj=perspective(fov, dtype=torch.float64), eye=eye_t,
                   fov_deg=torch.tensor([fov], dtype=torch.float64))  # fmt: skip


def previous_frame_normals(surface, control, mesh, cameras, nmap) -> np.ndarray:
    """[H,W,3] the normals of the frame the renderer used before this change."""
    positions = mesh.positions
    normals = surface.normals(control)
    faces, uv_faces = mesh.tris, mesh.uv_faces
    key_code = uv_faces.reshape(-1) * len(positions) + faces.reshape(-1)
    _, key = torch.unique(key_code, return_inverse=True)
    key = key.reshape(faces.shape)
    p = positions[faces]
    w = mesh.uvs[uv_faces]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    d1, d2 = w[:, 1] - w[:, 0], w[:, 2] - w[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    dpdu = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * torch.sign(det)[:, None]
    area2 = torch.linalg.cross(e1, e2).norm(dim=-1, keepdim=True)
    face_t = dpdu / dpdu.norm(dim=-1, keepdim=True) * area2
    tangent = torch.zeros(int(key.max()) + 1, 3, dtype=positions.dtype)
    sign = torch.zeros(int(key.max()) + 1, 1, dtype=positions.dtype)
    for k in range(3):
        tangent = tangent.index_add(0, key[:, k], face_t)
        sign = sign.index_add(0, key[:, k], torch.sign(det)[:, None] * area2)
    sign = torch.where(sign >= 0, 1.0, -1.0).to(positions.dtype)

    clip = transform(positions, cameras.clip_matrix)
    frags = depth_peel(clip, faces, RES, 1)[0]
    n = interpolate(normals, frags, faces)
    n = n / n.norm(dim=-1, keepdim=True)
    t = interpolate(tangent, frags, key)
    t = t - n * (n * t).sum(-1, keepdim=True)
    t = t / t.norm(dim=-1, keepdim=True)
    s = torch.sign(interpolate(sign, frags, key))
    uv = interpolate(mesh.uvs, frags, uv_faces)
    m = texture(torch.from_numpy(nmap), uv, filter="linear", boundary="wrap") * 2 - 1
    m = torch.cat([m[:, :2], m[:, 2:].clamp_min(0)], dim=-1)
    out = m[:, :1] * t + m[:, 1:2] * s * torch.linalg.cross(n, t) + m[:, 2:] * n
    out = out / out.norm(dim=-1, keepdim=True)
    return frags.scatter(out)[0].numpy()


def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def interior(mask: np.ndarray) -> np.ndarray:
    """Pixels whose 4 neighbours are covered too: no silhouette pixel, where a sub-pixel
    difference in the edge decides which surface a pixel sees."""
    inner = mask.copy()
    inner[1:] &= mask[:-1]
    inner[:-1] &= mask[1:]
    inner[:, 1:] &= mask[:, :-1]
    inner[:, :-1] &= mask[:, 1:]
    return inner


@pytest.mark.parametrize(
    ("eye", "fov"), [((2.6, 0.4, 1.2), 45.0), ((-1.2, -2.4, -1.6), 55.0)], ids=["seam", "below"]
)
def test_shading_normals_match_cycles_normal_map_node(eye, fov):
    surface, control = bumpy_limit_surface(level=2)
    positions = surface(control)
    faces = torch.from_numpy(surface.faces)
    uvs = torch.from_numpy(np.asarray(surface.uvs)).double()
    uv_faces = torch.from_numpy(surface.uv_faces)
    nmap = normal_map()
    target = (0.0, 0.0, 0.0)

    reference, covered = render_cycles_normals(
        positions.numpy(), surface.faces, surface.uvs, surface.uv_faces, nmap,
        eye=eye, target=target, fov_deg=fov, resolution=RES,
    )  # fmt: skip
    cameras = camera(eye, target, fov)
    albedo = torch.ones(4, 4, 4, dtype=torch.float64)
    mesh = RenderMesh(positions, vertex_normals(positions, faces), faces, uvs, uv_faces, albedo,
                      normal_map=torch.from_numpy(nmap))  # fmt: skip
    ours, ours_covered = shading_normals(mesh, cameras, RES)
    ours = ours[0].numpy()
    both = interior(covered & ours_covered[0].numpy())
    assert both.sum() > 0.2 * RES * RES

    error = angles_deg(ours[both], reference[both])
    before = angles_deg(previous_frame_normals(surface, control, mesh, cameras, nmap)[both],
                        reference[both])  # fmt: skip
    print(f"{both.sum()} pixels: mean angle to Cycles {error.mean():.3f} deg (before this "
          f"frame: {before.mean():.3f}), 99th percentile {np.percentile(error, 99):.3f} "
          f"({np.percentile(before, 99):.3f})")  # fmt: skip
    assert error.mean() <= MAX_MEAN_DEG
    assert error.mean() < before.mean()
    # The map matters: without it the normals are tens of degrees off in places.
    mesh.normal_map = None
    unmapped = angles_deg(shading_normals(mesh, cameras, RES)[0][0].numpy()[both], reference[both])
    assert np.percentile(unmapped, 90) > 10.0
