"""Our renderer against Blender's Cycles (an independent renderer) on the same textured mesh,
from the same camera: silhouettes and texture lookups must agree."""

import numpy as np
import pytest
import torch
from blender_render import render_cycles
from meshes import bumpy_limit_surface

from clipmesh.render.camera import Cameras, look_at, perspective
from clipmesh.render.renderer import RenderMesh, render

RES = 256


def bumpy_surface():
    surface, control = bumpy_limit_surface(level=1)
    return surface(control), surface.normals(control), surface


def smooth_texture(size=32, seed=0):
    g = np.random.default_rng(seed)
    coarse = g.random((size // 4, size // 4, 3))
    return np.kron(coarse, np.ones((4, 4, 1))) * 0.6 + 0.4 * g.random((size, size, 3))


@pytest.mark.blender
@pytest.mark.parametrize(
    ("eye", "fov"), [((2.2, -2.6, 1.5), 50.0), ((-0.8, 1.9, -2.4), 65.0)], ids=["above", "below"]
)
def test_matches_cycles(eye, fov):
    positions, normals, surface = bumpy_surface()
    texture = smooth_texture()
    target = (0.0, 0.0, 0.1)

    reference = render_cycles(
        positions.numpy(), surface.faces, surface.uvs, surface.uv_faces, texture,
        eye=eye, target=target, fov_deg=fov, resolution=RES, extension="wrap",
    )  # fmt: skip
    eye_t = torch.tensor([eye], dtype=torch.float64)
    cameras = Cameras(
        view=look_at(eye_t, torch.tensor(target, dtype=torch.float64)),
        proj=perspective(fov, dtype=torch.float64),
        eye=eye_t,
        fov_deg=torch.tensor([fov], dtype=torch.float64),
    )
    albedo = torch.from_numpy(np.concatenate([texture, np.ones_like(texture[..., :1])], -1))
    mesh = RenderMesh(positions, normals, torch.from_numpy(surface.faces),
                      torch.from_numpy(surface.uvs).double(), torch.from_numpy(surface.uv_faces),
                      albedo)  # fmt: skip
    ours = render(mesh, cameras, RES, torch.zeros(1, RES, RES, 3, dtype=torch.float64),
                  layers=1, antialiased=False)  # fmt: skip

    ours_mask = ours.alpha[0, ..., 0].numpy() > 0.5
    cycles_mask = reference[..., 3] > 0.5
    iou = (ours_mask & cycles_mask).sum() / (ours_mask | cycles_mask).sum()
    assert ours_mask.sum() > 0.15 * RES * RES, "the mesh should fill a good part of the view"
    assert iou >= 0.995, iou

    both = ours_mask & cycles_mask
    error = ours.image[0].numpy()[both] - reference[..., :3][both]
    psnr = 10 * np.log10(1.0 / np.mean(error**2))
    print(f"vs Cycles: silhouette IoU {iou:.4f}, PSNR {psnr:.1f} dB over {both.sum()} pixels")
    assert psnr >= 30.0, psnr
