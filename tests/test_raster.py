"""Rasterize, interpolate, antialias and depth peeling: exact coverage rules, perspective
correctness against ray casting, and position gradients against central finite differences."""

import math

import numpy as np
import pytest
import torch
from devices import device_params

from clipmesh.render.antialias import antialias, edge_neighbours
from clipmesh.render.raster import (
    depth_peel,
    interpolate,
    interpolate_derivatives,
    rasterize,
    rasterize_fragments,
)


def ortho_clip(xy_depth: torch.Tensor) -> torch.Tensor:
    """[V,3] (x_ndc, y_ndc, z_ndc) -> clip [V,4] with w = 1."""
    return torch.cat([xy_depth, torch.ones_like(xy_depth[:, :1])], dim=1)


def grid_quads(n: int, z: float = 0.0, extent: float = 1.0):
    """An n x n grid of quads (two triangles each) spanning [-extent, extent]^2 at depth z."""
    t = torch.linspace(-extent, extent, n + 1, dtype=torch.float64)
    yy, xx = torch.meshgrid(t, t, indexing="ij")
    verts = torch.stack([xx.reshape(-1), yy.reshape(-1), torch.full_like(xx.reshape(-1), z)], 1)
    i, j = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    a = (i * (n + 1) + j).reshape(-1)
    b, c, d = a + 1, a + n + 2, a + n + 1
    faces = torch.cat([torch.stack([a, b, c], 1), torch.stack([a, c, d], 1)])
    return verts, faces


def test_shared_edges_have_no_cracks_and_no_double_coverage():
    # Grid lines at 0, +-0.25, ... fall exactly on pixel centres of a 7x7 image? No: on a
    # 16 x 16 image the centres are at odd multiples of 1/16, and a 4 x 4 grid of quads has
    # diagonals through many centres, the worst case for the tie rule.
    verts, faces = grid_quads(4)
    frags = depth_peel(ortho_clip(verts), faces, 16, layers=2)
    assert frags[0].pixel.numel() == 16 * 16, "every pixel is covered once"
    assert frags[1].pixel.numel() == 0, "no pixel is covered twice"
    # And where pixel centres lie exactly on axis-aligned edges (an 8-pixel image, grid 1/4).
    for res in (8, 9, 32):
        layers = depth_peel(ortho_clip(verts), faces, res, layers=2)
        assert layers[0].pixel.numel() == res * res and layers[1].pixel.numel() == 0


def test_barycentrics_are_perspective_correct():
    # A triangle in camera space, seen through a pinhole (f = 1 / tan(fov / 2)).
    f, near, far = 1.0 / math.tan(math.radians(30)), 0.1, 10.0
    cam = torch.tensor(
        [[-1.0, -0.8, -2.0], [1.2, -0.6, -4.0], [0.1, 1.0, -3.0]], dtype=torch.float64
    )
    proj = torch.tensor(
        [[f, 0, 0, 0], [0, f, 0, 0],
         [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)], [0, 0, -1, 0]],
        dtype=torch.float64,
    )  # fmt: skip
    clip = torch.cat([cam, torch.ones(3, 1, dtype=torch.float64)], 1) @ proj.T
    res = 24
    frags = rasterize_fragments(clip, torch.tensor([[0, 1, 2]]), res)
    assert frags.pixel.numel() > 50
    point = interpolate(cam, frags, torch.tensor([[0, 1, 2]]))  # camera-space 3D points
    # Independent reference: intersect each pixel's ray with the triangle's plane.
    row = torch.div(frags.pixel, res, rounding_mode="floor")
    col = frags.pixel % res
    ray = torch.stack(
        [((2 * col + 1) / res - 1) / f, (1 - (2 * row + 1) / res) / f, -torch.ones_like(col)], 1
    ).double()
    normal = torch.linalg.cross(cam[1] - cam[0], cam[2] - cam[0])
    hit = ray * ((cam[0] @ normal) / (ray @ normal))[:, None]
    assert torch.allclose(point, hit, atol=1e-10)
    # Depth channel: z/w of that point.
    hom = torch.cat([hit, torch.ones_like(hit[:, :1])], 1) @ proj.T
    assert torch.allclose(frags.depth, hom[:, 2] / hom[:, 3], atol=1e-10)


def test_depth_peeling_recovers_the_second_surface_of_two_planes():
    near_v, near_f = grid_quads(2, z=-0.2, extent=0.5)  # a small square in front
    far_v, far_f = grid_quads(2, z=0.3, extent=0.9)  # a larger one behind
    verts = torch.cat([near_v, far_v])
    faces = torch.cat([near_f, far_f + len(near_v)])
    layers = depth_peel(ortho_clip(verts), faces, 40, layers=3)
    first = layers[0].to_rast()[0]
    second = layers[1].to_rast()[0]
    in_near = (first[..., 3] > 0) & (first[..., 3] <= len(near_f))
    assert in_near.sum() == 20 * 20  # the front square covers the centre 20 x 20 pixels
    assert torch.allclose(first[..., 2][in_near], torch.tensor(-0.2, dtype=torch.float64))
    # Behind the front square, the second layer is the back plane; elsewhere nothing.
    assert (second[..., 3][in_near] > len(near_f)).all()
    assert torch.allclose(second[..., 2][in_near], torch.tensor(0.3, dtype=torch.float64))
    assert (second[..., 3][~in_near] == 0).all()
    assert layers[2].pixel.numel() == 0
    # Peeling one layer at a time gives the same result.
    again = rasterize(ortho_clip(verts), faces, 40, behind=layers[0])
    assert torch.equal(again, layers[1].to_rast())


def test_coincident_triangles_peel_in_id_order_and_near_plane_rule():
    verts = ortho_clip(torch.tensor([[-1.0, -1, 0], [1, -1, 0], [-1, 1, 0]]))
    faces = torch.tensor([[0, 1, 2], [0, 1, 2]])
    first, second = depth_peel(verts, faces, 8, layers=2)
    assert (first.triangle == 0).all() and (second.triangle == 1).all()
    assert torch.equal(first.pixel, second.pixel)
    # A vertex in front of the near plane (z < -w) drops the whole triangle.
    behind = verts.clone()
    behind[0, 2] = -1.5
    assert rasterize_fragments(behind, faces[:1], 8).pixel.numel() == 0


def test_interpolate_per_corner_attributes_with_their_own_index():
    verts, faces = grid_quads(1)
    corner_values = torch.tensor([[0.0], [1.0], [2.0], [3.0], [4.0], [5.0]], dtype=torch.float64)
    corner_faces = torch.tensor([[0, 1, 2], [3, 4, 5]])  # each triangle its own values
    frags = rasterize_fragments(ortho_clip(verts), faces, 8)
    values = interpolate(corner_values, frags, corner_faces)
    in_second = frags.triangle == 1
    assert (values[in_second] >= 3.0).all() and (values[~in_second] <= 2.0).all()


def _random_triangle_scene(seed):
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(4, 2, generator=g, dtype=torch.float64) * 1.4 - 0.7
    w = 1.0 + torch.rand(4, 1, generator=g, dtype=torch.float64)
    z = torch.rand(4, 1, generator=g, dtype=torch.float64) * 0.5
    clip = torch.cat([xy * w, z * w, w], 1)
    colors = torch.rand(4, 3, generator=g, dtype=torch.float64)
    weights = torch.rand(1, 24, 24, 3, generator=g, dtype=torch.float64)
    direction = torch.randn(4, 4, generator=g, dtype=torch.float64)
    direction[:, 2:] = 0  # move in x, y (depth changes nothing smooth in the image)
    return clip, colors, weights, direction


def _loss(clip, colors, weights, tris, neighbours, background=0.2):
    frags = rasterize_fragments(clip, tris, 24)
    shaded = frags.scatter(interpolate(colors, frags, tris), fill=background)
    return (antialias(shaded, frags, clip, tris, neighbours) * weights).sum()


@pytest.mark.parametrize("seed", range(8))
def test_position_gradients_match_central_differences(seed):
    """Silhouettes and interior together: a triangle over another, moving in random
    directions. Rasterization alone would give no gradient at the silhouettes."""
    clip, colors, weights, direction = _random_triangle_scene(seed)
    tris = torch.tensor([[0, 1, 2], [1, 3, 2]])
    neighbours = edge_neighbours(tris)
    clip.requires_grad_(True)
    _loss(clip, colors, weights, tris, neighbours).backward()
    analytic = (clip.grad * direction).sum().item()
    h = 1e-6
    with torch.no_grad():
        plus = _loss(clip + h * direction, colors, weights, tris, neighbours).item()
        minus = _loss(clip - h * direction, colors, weights, tris, neighbours).item()
    numeric = (plus - minus) / (2 * h)
    assert np.sign(analytic) == np.sign(numeric)
    assert abs(analytic - numeric) <= 0.1 * abs(numeric), (analytic, numeric)


def test_coverage_gradient_equals_the_area_derivative():
    """Moving one vertex sideways changes the covered area at the rate given by the triangle's
    geometry: dA/dx1 = (y2 - y0) / 2. The antialiased coverage must follow it."""
    res = 32
    per_ndc = res / 2  # pixels per NDC unit
    base = torch.tensor([[-0.5, -0.5, 0, 1], [0.5, -0.45, 0, 1], [-0.1, 0.6, 0, 1.0]],
                        dtype=torch.float64)  # fmt: skip
    tris = torch.tensor([[0, 1, 2]])
    for start in (0.0, 0.013, 0.031):
        shift = torch.tensor(start, dtype=torch.float64, requires_grad=True)
        clip = base + torch.stack([torch.zeros(4, dtype=torch.float64),
                                   torch.stack([shift, shift * 0, shift * 0, shift * 0]),
                                   torch.zeros(4, dtype=torch.float64)])  # fmt: skip
        frags = rasterize_fragments(clip, tris, res)
        ones = frags.scatter(torch.ones(frags.pixel.numel(), 1, dtype=torch.float64))
        coverage = antialias(ones, frags, clip, tris).sum()
        coverage.backward()
        expected = 0.5 * (0.6 - (-0.5)) * per_ndc**2  # pixels of area per NDC unit moved
        assert abs(shift.grad.item() - expected) <= 0.05 * expected, (start, shift.grad.item())
        # The covered area itself, to within a pixel's worth along the perimeter.
        v = base[:, :2].numpy().copy()
        v[1, 0] += start
        area = 0.5 * abs(np.cross(v[1] - v[0], v[2] - v[0])) * per_ndc**2
        assert abs(coverage.item() - area) < 3.0, (coverage.item(), area)


@pytest.mark.parametrize("device", device_params())
def test_same_code_on_every_available_device(device):
    verts, faces = grid_quads(3)
    clip = ortho_clip(verts.float()) * torch.tensor([0.8, 0.7, 1.0, 1.0])
    reference = rasterize(clip, faces, 20)
    moved = rasterize(clip.to(device), faces.to(device), 20).cpu()
    assert torch.equal(moved[..., 3], reference[..., 3])
    assert torch.allclose(moved, reference, atol=1e-5)


def test_uv_derivatives_are_exact_on_a_screen_aligned_quad():
    """A quad filling the view with UVs equal to its screen position: du/dx = 1/W per pixel,
    dv/dy = -1/H (rows go down, v goes up), cross terms 0 - even under perspective tilt the
    per-triangle plane makes the differences exact for UVs at w = 1."""
    verts, faces = grid_quads(1)
    uvs = (verts[:, :2] + 1) / 2
    clip = ortho_clip(verts)
    res = 16
    frags = rasterize_fragments(clip, faces, res)
    d = interpolate_derivatives(uvs, frags, faces, clip, faces)
    expected = torch.tensor([1 / res, 0.0, 0.0, -1 / res], dtype=torch.float64)
    assert torch.allclose(d, expected.expand_as(d), atol=1e-12)
    # Under perspective the footprint grows with depth: farther pixels span more UV.
    tilted = clip.clone()
    tilted[:, 3] = 1.0 + 0.8 * (verts[:, 1] + 1)  # the top is farther away
    tilted[:, :3] *= tilted[:, 3:4]
    tilted[:, 1] = verts[:, 1] * tilted[:, 3]
    frags = rasterize_fragments(tilted, faces, res)
    d = interpolate_derivatives(uvs, frags, faces, tilted, faces)
    rows = torch.div(frags.pixel, res, rounding_mode="floor")
    top, bottom = d[rows == rows.min(), 0].mean(), d[rows == rows.max(), 0].mean()
    assert top > bottom > 0


def test_antialias_gradients_are_plain_autograd_bits(monkeypatch):
    """The antialiasing's own backward for the image (``_Pixels``) gives what plain autograd
    gives through one index_select per pixel list, to the bit: pixels at silhouette corners
    are read by several lists, so the order of the sums is tested too."""
    import importlib

    module = importlib.import_module("clipmesh.render.antialias")
    gen = torch.Generator().manual_seed(5)
    verts, tris = grid_quads(3, extent=0.6)
    clip = ortho_clip(verts.float())[None].repeat(2, 1, 1)
    clip[..., :2] += 0.05 * torch.randn(clip[..., :2].shape, generator=gen)
    clip[1, :, :2] *= 0.7  # a second view of another size
    tris = torch.cat([tris, tris[:5].flip(1)])  # some back faces: more silhouettes
    frags = rasterize_fragments(clip, tris, 24)
    colour = torch.rand(2, 24, 24, 3, generator=gen)
    weights = torch.randn(2, 24, 24, 3, generator=gen)
    weights[weights.abs() < 0.3] = -0.0

    def gradients() -> tuple[torch.Tensor, torch.Tensor]:
        c, p = colour.clone().requires_grad_(), clip.clone().requires_grad_()
        (antialias(c, frags, p, tris) * weights).sum().backward()
        return c.grad, p.grad

    ours = gradients()

    class PlainPixels:
        """The same values through plain autograd: an index_select per list, then the copy
        (made last, so that autograd adds its gradient first, as the image's own use in
        ``index_add`` has it)."""

        @staticmethod
        def apply(flat, *indices):
            rows = [flat.index_select(0, index) for index in indices]
            return (flat.clone(), *rows)

    monkeypatch.setattr(module, "_Pixels", PlainPixels)
    plain = gradients()
    for got, want in zip(ours, plain, strict=True):
        assert torch.equal(got, want) and torch.equal(got.signbit(), want.signbit())
    assert (ours[0] != weights).sum() > 10  # silhouettes were blended: the check can fail
