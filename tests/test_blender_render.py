"""The Cycles reference renderer (tests/blender_render.py) checked against analytic expectations.

Before it can judge our rasterizer it has to get right, on its own: colour (an emission-only
material returns the texture value), the silhouette (pixel centres per docs/RENDERING.md), the
image's orientation (row 0 at the top, world +X on the right when looking along +Y) and the
texture lookup (UV (0, 0) at the bottom-left, bilinear with texel centres at integers, wrap and
clamp).
"""

import math

import numpy as np
import pytest
from blender_render import look_at_rotation, render_cycles

pytestmark = pytest.mark.blender

RES = 64  # small images are enough for most checks and keep this file fast
QUAD_FACES = np.array([[0, 1, 2], [0, 2, 3]])
QUAD_UVS = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
EYE, TARGET = (0.0, -3.0, 0.0), (0.0, 0.0, 0.0)  # looking along +Y, image up = world +Z


def xz_quad(x0, x1, z0, z1):
    """A quad in the plane y = 0, corners counter-clockwise from (x0, z0): UV u along +X, v +Z."""
    return np.array([[x0, 0.0, z0], [x1, 0.0, z0], [x1, 0.0, z1], [x0, 0.0, z1]])


def half_extent(fov_deg, distance=3.0):
    """Half the side of the square the view covers in a plane ``distance`` from the eye."""
    return distance * math.tan(math.radians(fov_deg) / 2)


def pixel_centres(res):
    """NDC (x, y) of the pixel centres [res, res], row 0 at the top (docs/RENDERING.md)."""
    c = (2 * np.arange(res) + 1) / res - 1
    return np.broadcast_to(c[None, :], (res, res)), np.broadcast_to(-c[:, None], (res, res))


def bilinear(texture, u, v, mode):
    """docs/RENDERING.md's lookup: texel position x = u W - 0.5, y = (1 - v) H - 0.5."""
    h, w = texture.shape[:2]
    x, y = u * w - 0.5, (1 - v) * h - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]

    def index(i, n):
        return np.mod(i, n) if mode == "wrap" else np.clip(i, 0, n - 1)

    def texel(dy, dx):
        return texture[index(y0 + dy, h), index(x0 + dx, w)]

    top = texel(0, 0) * (1 - fx) + texel(0, 1) * fx
    bottom = texel(1, 0) * (1 - fx) + texel(1, 1) * fx
    return top * (1 - fy) + bottom * fy


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_look_at_rotation_is_a_right_handed_camera_frame():
    rotation = look_at_rotation(EYE, TARGET)
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation[:, 0], [1, 0, 0], atol=1e-12)  # right: +X
    np.testing.assert_allclose(rotation[:, 1], [0, 0, 1], atol=1e-12)  # up: +Z
    np.testing.assert_allclose(rotation[:, 2], [0, -1, 0], atol=1e-12)  # looks down -Z = +Y
    # Looking straight down the up axis still gives a valid frame.
    down = look_at_rotation((0, 0, 5), (0, 0, 0))
    np.testing.assert_allclose(down[:, 2], [0, 0, 1], atol=1e-12)
    assert np.linalg.det(down) == pytest.approx(1.0)


@pytest.mark.parametrize("colour", [(0.2, 0.55, 0.9), (1.0, 0.0, 0.5), (0.01, 0.999, 0.3)])
def test_constant_colour_comes_back_exactly(colour):
    texture = np.broadcast_to(np.float32(colour), (8, 8, 3))
    image = render_cycles(
        xz_quad(-5, 5, -5, 5), QUAD_FACES, QUAD_UVS, QUAD_FACES, texture,
        eye=EYE, target=TARGET, fov_deg=60, resolution=RES,
    )  # fmt: skip
    assert image.shape == (RES, RES, 4)
    assert image.dtype == np.float32
    np.testing.assert_array_equal(image[..., 3], 1.0)  # the quad fills the view
    np.testing.assert_allclose(image[..., :3], np.broadcast_to(colour, (RES, RES, 3)), atol=1e-3)


def test_empty_view_is_transparent():
    texture = np.ones((2, 2, 3), dtype=np.float32)
    # The quad is behind the camera.
    image = render_cycles(
        xz_quad(-1, 1, -1, 1), QUAD_FACES, QUAD_UVS, QUAD_FACES, texture,
        eye=(0, 3, 0), target=(0, 6, 0), fov_deg=40, resolution=RES,
    )  # fmt: skip
    np.testing.assert_array_equal(image, 0.0)


def test_silhouette_of_a_square_matches_its_projection():
    fov, distance, half, centre = 50.0, 4.0, 1.0, (0.37, -0.21)
    res = 256
    focal = 1 / math.tan(math.radians(fov) / 2)
    x0, x1 = (centre[0] - half) * focal / distance, (centre[0] + half) * focal / distance
    y0, y1 = (centre[1] - half) * focal / distance, (centre[1] + half) * focal / distance
    x, y = pixel_centres(res)
    expected = (x > x0) & (x < x1) & (y > y0) & (y < y1)
    vertices = xz_quad(centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half)
    texture = np.ones((2, 2, 3), dtype=np.float32)

    image = render_cycles(
        vertices, QUAD_FACES, QUAD_UVS, QUAD_FACES, texture,
        eye=(0, -distance, 0), target=(0, 0, 0), fov_deg=fov, resolution=res,
    )  # fmt: skip
    alpha = image[..., 3]
    assert set(np.unique(alpha)) <= {0.0, 1.0}  # one sample at the pixel centre: crisp
    assert iou(alpha > 0.5, expected) >= 0.995
    # No edge passes within 0.25 px of a pixel centre here, so it is exact.
    np.testing.assert_array_equal(alpha > 0.5, expected)

    # The box filter with many samples estimates the area each pixel has covered.
    image = render_cycles(
        vertices, QUAD_FACES, QUAD_UVS, QUAD_FACES, texture,
        eye=(0, -distance, 0), target=(0, 0, 0), fov_deg=fov, resolution=res,
        samples=64, pixel_filter="box",
    )  # fmt: skip
    edges = np.arange(res + 1) * 2 / res - 1  # pixel boundaries in NDC, left to right
    cover_x = np.clip(np.minimum(edges[1:], x1) - np.maximum(edges[:-1], x0), 0, None)
    cover_y = np.clip(np.minimum(-edges[:-1], y1) - np.maximum(-edges[1:], y0), 0, None)
    area = np.outer(cover_y, cover_x) * (res / 2) ** 2
    alpha = image[..., 3]
    assert iou(alpha > 0.5, area > 0.5) >= 0.995
    assert alpha.sum() == pytest.approx(area.sum(), rel=2e-3)
    assert np.abs(alpha - area).max() <= 0.2  # 64 samples: edge pixels within a few samples


def test_orientation_of_the_geometry():
    """A small square at world +X, +Z shows in the image's top-right quarter."""
    texture = np.ones((2, 2, 3), dtype=np.float32)
    image = render_cycles(
        xz_quad(0.3, 0.8, 0.3, 0.8), QUAD_FACES, QUAD_UVS, QUAD_FACES, texture,
        eye=EYE, target=TARGET, fov_deg=60, resolution=RES,
    )  # fmt: skip
    alpha = image[..., 3]
    assert alpha.sum() > 0
    assert alpha[: RES // 2, RES // 2 :].sum() == alpha.sum()


@pytest.mark.parametrize("split", ["top_bottom", "left_right"])
def test_orientation_of_the_texture(split):
    red, blue = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    texture = np.empty((16, 16, 3), dtype=np.float32)
    if split == "top_bottom":  # row 0 at the top: red on top
        texture[:8], texture[8:] = red, blue
    else:  # red on the left
        texture[:, :8], texture[:, 8:] = red, blue
    # v = 1 at world +Z, u = 1 at world +X; the quad fills the view exactly, so a texel spans
    # 4 pixels and the bilinear blend between the halves stays within 2 pixels of the middle
    # (clamp: with wrap the border pixels would blend with the opposite edge).
    fov = 60.0
    h = half_extent(fov)
    image = render_cycles(
        xz_quad(-h, h, -h, h), QUAD_FACES, QUAD_UVS, QUAD_FACES, texture,
        eye=EYE, target=TARGET, fov_deg=fov, resolution=RES, extension="clamp",
    )  # fmt: skip
    rgb = image[..., :3] if split == "top_bottom" else image[..., :3].transpose(1, 0, 2)
    first, second = rgb[: RES // 2 - 2], rgb[RES // 2 + 2 :]  # top and bottom, or left and right
    np.testing.assert_allclose(first, np.broadcast_to(red, first.shape), atol=1e-3)
    np.testing.assert_allclose(second, np.broadcast_to(blue, second.shape), atol=1e-3)


def test_texture_lookup_at_pixel_centres():
    """A quad that fills the view exactly maps pixel centres to texel centres: UV = (j + 0.5) /
    W, 1 - (i + 0.5) / H. A texture of the image's size then comes back texel for texel."""
    fov = 40.0
    h = half_extent(fov)
    texture = np.random.default_rng(0).uniform(size=(RES, RES, 3)).astype(np.float32)
    image = render_cycles(
        xz_quad(-h, h, -h, h), QUAD_FACES, QUAD_UVS, QUAD_FACES, texture,
        eye=EYE, target=TARGET, fov_deg=fov, resolution=RES,
    )  # fmt: skip
    np.testing.assert_array_equal(image[..., 3], 1.0)
    np.testing.assert_allclose(image[..., :3], texture, atol=1e-3)


@pytest.mark.parametrize("mode", ["wrap", "clamp"])
def test_bilinear_lookup_and_extension(mode):
    """A smaller, non-square texture, UVs from -0.6 to 1.7: bilinear filtering and wrap/clamp
    as in docs/RENDERING.md."""
    fov, lo, hi = 40.0, -0.6, 1.7
    h = half_extent(fov)
    texture = np.random.default_rng(1).uniform(size=(12, 20, 3)).astype(np.float32)
    uvs = lo + (hi - lo) * QUAD_UVS
    image = render_cycles(
        xz_quad(-h, h, -h, h), QUAD_FACES, uvs, QUAD_FACES, texture,
        eye=EYE, target=TARGET, fov_deg=fov, resolution=RES, extension=mode,
    )  # fmt: skip
    x, y = pixel_centres(RES)
    u, v = lo + (hi - lo) * (x + 1) / 2, lo + (hi - lo) * (y + 1) / 2
    np.testing.assert_allclose(image[..., :3], bilinear(texture, u, v, mode), atol=2e-3)
    other = bilinear(texture, u, v, "clamp" if mode == "wrap" else "wrap")
    assert np.abs(image[..., :3] - other).max() > 0.1  # the two modes differ here


def test_oblique_view_matches_ray_casting():
    """Seen from an oblique, tilted camera, every pixel centre shows the point where its ray
    (camera frame from look_at_rotation, focal 1 / tan(fov / 2)) meets the quad's plane."""
    fov, eye, target = 45.0, np.array([1.3, -2.6, 1.1]), np.array([0.2, 0.0, -0.3])
    texture = np.random.default_rng(2).uniform(size=(16, 16, 3)).astype(np.float32)
    image = render_cycles(
        xz_quad(-1, 1.5, -1.2, 1), QUAD_FACES, QUAD_UVS, QUAD_FACES, texture,
        eye=eye, target=target, fov_deg=fov, resolution=RES, extension="clamp",
    )  # fmt: skip
    x, y = pixel_centres(RES)
    focal = 1 / math.tan(math.radians(fov) / 2)
    rays = np.stack([x / focal, y / focal, -np.ones_like(x)], axis=-1)
    rays = rays @ look_at_rotation(eye, target).T  # camera to world
    hits = eye + rays * (-eye[1] / rays[..., 1])[..., None]  # the plane y = 0
    u, v = (hits[..., 0] + 1) / 2.5, (hits[..., 2] + 1.2) / 2.2
    inside = (u > 0) & (u < 1) & (v > 0) & (v < 1)
    covered = image[..., 3] > 0.5
    assert 0.2 < inside.mean() < 0.9  # edges in view, and plenty of surface
    assert iou(covered, inside) >= 0.995
    both = covered & inside
    np.testing.assert_allclose(image[both, :3], bilinear(texture, u, v, "clamp")[both], atol=2e-3)
