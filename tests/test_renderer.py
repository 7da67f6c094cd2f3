"""The composed renderer: transparency through two layers, untextured views, image offsets,
and mip-mapped texturing against a supersampled reference."""

import math

import torch

from clipmesh.geometry import LimitSurface, uv_sphere
from clipmesh.render import Cameras, RenderMesh, look_at, perspective, render
from clipmesh.render.augment import downsample


def sphere_mesh(albedo, level=1):
    s = uv_sphere(24, 16)
    surface = LimitSurface(s.faces, len(s.vertices), level, uvs=s.uvs, uv_faces=s.uv_faces)
    control = torch.tensor(s.vertices, dtype=torch.float32)
    tris, uvs = torch.from_numpy(surface.faces), torch.from_numpy(surface.uvs)
    uv_faces = torch.from_numpy(surface.uv_faces)
    return RenderMesh(surface(control), surface.normals(control), tris, uvs, uv_faces, albedo)


def front_camera(distance=3.0, fov=45.0):
    eye = torch.tensor([[0.0, -distance, 0.0]])
    return Cameras(view=look_at(eye, torch.zeros(3)), proj=perspective(fov), eye=eye,
                   fov_deg=torch.tensor([fov]))  # fmt: skip


def test_transparent_surface_shows_the_layer_behind():
    """Seen from -Y the sphere's front is u in [0.5, 1) (half-transparent red) and its back
    u in [0, 0.5) (opaque blue): two layers mix red with blue, one layer with the background."""
    res = 48
    albedo = torch.zeros(8, 8, 4)
    albedo[:, 4:] = torch.tensor([1.0, 0.0, 0.0, 0.5])
    albedo[:, :4] = torch.tensor([0.0, 0.0, 1.0, 1.0])
    mesh = sphere_mesh(albedo)
    green = torch.tensor([0.0, 1.0, 0.0]).expand(1, res, res, 3)
    two = render(mesh, front_camera(), res, green, layers=2, antialiased=False).image[0]
    one = render(mesh, front_camera(), res, green, layers=1, antialiased=False).image[0]
    centre = slice(res // 2 - 4, res // 2 + 4)
    assert torch.allclose(two[centre, centre], torch.tensor([0.5, 0.0, 0.5]), atol=1e-5)
    assert torch.allclose(one[centre, centre], torch.tensor([0.5, 0.5, 0.0]), atol=1e-5)


def test_untextured_views_are_flat_grey_and_opaque():
    res = 32
    albedo = torch.rand(16, 16, 4)
    albedo[..., 3] = 0.3
    mesh = sphere_mesh(albedo)
    cameras = Cameras(
        view=front_camera().view.expand(2, 4, 4), proj=perspective(torch.tensor([45.0, 45.0])),
        eye=front_camera().eye.expand(2, 3), fov_deg=torch.tensor([45.0, 45.0]),
    )  # fmt: skip
    out = render(mesh, cameras, res, torch.zeros(1, res, res, 3),
                 textured=torch.tensor([True, False]), antialiased=False)  # fmt: skip
    covered = out.alpha[1, ..., 0] > 0
    assert torch.allclose(out.image[1][covered], torch.tensor(0.5))
    assert not torch.allclose(out.image[0][covered], torch.tensor(0.5))


def test_image_offsets_translate_the_image():
    res = 40
    mesh = sphere_mesh(torch.ones(4, 4, 4))
    still = render(mesh, front_camera(), res, torch.zeros(1, res, res, 3), antialiased=False)
    moved = render(mesh, front_camera(), res, torch.zeros(1, res, res, 3), antialiased=False,
                   offsets=torch.tensor([[0.25, 0.0]]))  # fmt: skip
    # 0.25 NDC = 5 pixels to the right at 40 pixels.
    assert torch.equal(moved.alpha[0, :, 5:], still.alpha[0, :, :-5])


def test_mipmapping_is_closer_to_a_supersampled_render():
    res, factor = 32, 8
    checker = ((torch.arange(256)[:, None] // 2 + torch.arange(256)[None] // 2) % 2).float()
    albedo = torch.stack([checker, checker, checker, torch.ones_like(checker)], -1)
    mesh = sphere_mesh(albedo)
    camera = front_camera(distance=5.0)
    black = torch.zeros(1, res * factor, res * factor, 3)
    reference = downsample(render(mesh, camera, res * factor, black, antialiased=False).image, res)
    small = torch.zeros(1, res, res, 3)
    bilinear = render(mesh, camera, res, small, antialiased=False).image
    trilinear = render(mesh, camera, res, small, antialiased=False,
                       filter="linear-mipmap-linear").image  # fmt: skip
    inside = render(mesh, camera, res, small, antialiased=False).alpha[0, ..., 0] > 0
    error_bilinear = (bilinear - reference)[0][inside].abs().mean()
    error_trilinear = (trilinear - reference)[0][inside].abs().mean()
    assert error_trilinear < 0.5 * error_bilinear, (error_trilinear, error_bilinear)
    assert math.isfinite(error_trilinear.item())


def test_a_view_that_sees_nothing_is_its_background_with_zero_gradients():
    """Every stage on zero fragments (an object out of view, or only a first layer): the
    background, zero coverage, and gradients that are zeros, with every option that has a
    per-fragment path on (two layers, mipmaps, a normal map, light, antialiasing)."""
    res = 16
    albedo = torch.rand(8, 8, 4, requires_grad=True)
    mesh = sphere_mesh(albedo)
    mesh.positions = (mesh.positions + torch.tensor([0.0, 0.0, 50.0])).requires_grad_()
    mesh.normal_map = torch.full((8, 8, 3), 0.5, requires_grad=True)
    background = torch.rand(1, res, res, 3)
    out = render(mesh, front_camera(), res, background, light_pos=torch.tensor([[0.0, -5.0, 0]]),
                 layers=2, filter="linear-mipmap-linear")  # fmt: skip
    assert all(len(layer.pixel) == 0 for layer in out.layers)
    assert torch.equal(out.image, background) and not out.alpha.any()
    out.image.sum().backward()
    for leaf in (mesh.positions, albedo, mesh.normal_map):
        assert leaf.grad is None or not leaf.grad.any()
