"""Tests for clipmesh.render.texture against independent references.

References: torch's grid_sample (in its own normalised convention, converted here by hand), a
scalar bilinear sampler written from docs/RENDERING.md's texel-centre rule, and brute-force
area averages for the mip pyramid.
"""

import importlib
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from clipmesh.render.texture import build_mipmaps, texture

TRI = "linear-mipmap-linear"
# The module itself (``clipmesh.render.texture`` the name is the function, re-exported).
TEXTURE_MODULE = importlib.import_module("clipmesh.render.texture")


def rng(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def rand(*shape: int, seed: int = 0, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.rand(*shape, generator=rng(seed), dtype=dtype)


# ----------------------------------------------------------------------------- references


def grid_sample_ref(tex: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Edge-clamped bilinear via grid_sample: [H, W, C] at [N, 2] -> [N, C].

    grid_sample's grid is (x, y) in [-1, 1] with y = -1 at the *first* row; our v = 0 is the
    bottom, so y_grid = 1 - 2 v (the v flip); x_grid = 2 u - 1.
    """
    grid = torch.stack([2 * uv[:, 0] - 1, 1 - 2 * uv[:, 1]], dim=-1)[None, None]
    out = F.grid_sample(
        tex.permute(2, 0, 1)[None],
        grid,
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )
    return out[0, :, 0].t()


def grid_sample_wrap_ref(tex: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Repeat-wrapped bilinear for uv in (-1, 2): grid_sample on the 3 x 3 tiled texture, whose
    centre tile is UV [0, 1]; tiled UV = (uv + 1) / 3 stays away from its outer border."""
    assert uv.min() > -0.9 and uv.max() < 1.9
    return grid_sample_ref(tex.repeat(3, 3, 1), (uv + 1) / 3)


def scalar_bilinear(tex: np.ndarray, uv: np.ndarray, boundary: str, w=None) -> tuple:
    """Bilinear by the book, one sample at a time: x = u W - 0.5, y = (1 - v) H - 0.5, row 0
    at the top. Returns (values [N, C], d sum(w * values) / d tex [H, W, C])."""
    h, wd, c = tex.shape
    out = np.zeros((len(uv), c))
    grad = np.zeros_like(tex)
    for n, (u, v) in enumerate(uv):
        x, y = u * wd - 0.5, (1 - v) * h - 0.5
        x0, y0 = math.floor(x), math.floor(y)
        fx, fy = x - x0, y - y0
        for di, dj, wt in [
            (0, 0, (1 - fy) * (1 - fx)),
            (0, 1, (1 - fy) * fx),
            (1, 0, fy * (1 - fx)),
            (1, 1, fy * fx),
        ]:
            i, j = y0 + di, x0 + dj
            if boundary == "wrap":
                i, j = i % h, j % wd
            else:
                i, j = min(max(i, 0), h - 1), min(max(j, 0), wd - 1)
            out[n] += wt * tex[i, j]
            if w is not None:
                grad[i, j] += wt * w[n]
    return out, grad


def area_average_halving(tex: np.ndarray) -> np.ndarray:
    """Next mip level by brute force: upsample each axis of length n by m = max(1, n // 2)
    (np.repeat), then average blocks of n cells: the exact area average of floor-size texels."""
    for axis in (0, 1):
        n = tex.shape[axis]
        m = max(1, n // 2)
        fine = np.moveaxis(np.repeat(tex, m, axis=axis), axis, 0)  # [n m, ...]
        coarse = fine.reshape(m, n, *fine.shape[1:]).mean(axis=1)
        tex = np.moveaxis(coarse, 0, axis)
    return tex


def uv_away_from_kinks(n, sizes, seed, lo=-0.3, hi=1.3, margin=0.02):
    """Random uv [n, 2] whose texel coordinates are >= margin texels from an integer (bilinear's
    derivative jumps there) at every (W, H) in sizes, for finite differences."""
    g = np.random.default_rng(seed)
    uv = g.uniform(lo, hi, size=(20 * n, 2))
    ok = np.ones(len(uv), bool)
    for w, h in sizes:
        for coord in (uv[:, 0] * w - 0.5, (1 - uv[:, 1]) * h - 0.5):
            f = coord - np.floor(coord)
            ok &= (f > margin) & (f < 1 - margin)
    assert ok.sum() >= n
    return torch.from_numpy(uv[ok][:n])


# ----------------------------------------------------------------------------- bilinear


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_linear_clamp_matches_grid_sample(dtype, tol):
    tex = rand(13, 21, 3, seed=1, dtype=dtype)
    uv = rand(5000, 2, seed=2, dtype=dtype) * 1.4 - 0.2  # some outside [0, 1]
    got = texture(tex, uv, boundary="clamp")
    assert got.shape == (5000, 3) and got.dtype == dtype
    torch.testing.assert_close(got, grid_sample_ref(tex, uv), atol=tol, rtol=0)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-12)])
def test_linear_wrap_matches_tiled_grid_sample(dtype, tol):
    tex = rand(13, 21, 3, seed=3, dtype=dtype)
    uv = rand(5000, 2, seed=4, dtype=dtype) * 2.6 - 0.8
    got = texture(tex, uv, boundary="wrap")
    torch.testing.assert_close(got, grid_sample_wrap_ref(tex, uv), atol=tol, rtol=0)


@pytest.mark.parametrize("boundary", ["wrap", "clamp"])
def test_linear_matches_scalar_reference(boundary):
    tex = rand(5, 7, 2, seed=5)
    uv = rand(300, 2, seed=6) * 1.6 - 0.3
    want, _ = scalar_bilinear(tex.numpy(), uv.numpy(), boundary)
    got = texture(tex, uv, boundary=boundary)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-12)


def test_edges_slightly_outside():
    """At u = 0 (x = -0.5, halfway between column 0 and the column left of it) wrap blends in
    the last column and clamp repeats column 0; v = 0 is the bottom edge (last row)."""
    tex = rand(4, 6, 3, seed=7)
    h, w = 4, 6
    i, j = 1, 2  # a texel centre elsewhere in the other coordinate
    u_c, v_c = (j + 0.5) / w, 1 - (i + 0.5) / h
    uv = torch.tensor([[0.0, v_c], [1.0, v_c], [u_c, 0.0], [u_c, 1.0]], dtype=tex.dtype)
    wrap = texture(tex, uv, boundary="wrap")
    clamp = texture(tex, uv, boundary="clamp")
    seam_u = 0.5 * (tex[i, 0] + tex[i, w - 1])
    seam_v = 0.5 * (tex[0, j] + tex[h - 1, j])
    torch.testing.assert_close(wrap, torch.stack([seam_u, seam_u, seam_v, seam_v]))
    torch.testing.assert_close(
        clamp, torch.stack([tex[i, 0], tex[i, w - 1], tex[h - 1, j], tex[0, j]])
    )
    # A quarter texel outside: wrap weights 0.75 / 0.25 across the seam, clamp the edge texel.
    uv = torch.tensor([[-0.25 / w, v_c], [u_c, 1 + 0.25 / h]], dtype=tex.dtype)
    torch.testing.assert_close(
        texture(tex, uv, boundary="wrap"),
        torch.stack(
            [0.75 * tex[i, w - 1] + 0.25 * tex[i, 0], 0.75 * tex[h - 1, j] + 0.25 * tex[0, j]]
        ),
    )
    torch.testing.assert_close(
        texture(tex, uv, boundary="clamp"), torch.stack([tex[i, 0], tex[0, j]])
    )


def test_shapes_and_batched_texture():
    tex = rand(6, 8, 3, seed=8)
    uv = rand(2, 4, 5, 2, seed=9)
    out = texture(tex, uv)
    assert out.shape == (2, 4, 5, 3)
    torch.testing.assert_close(out.reshape(-1, 3), texture(tex, uv.reshape(-1, 2)))
    # Per-batch textures: item b samples tex_b[b] only.
    tex_b = rand(2, 6, 8, 3, seed=10)
    for filt in ["nearest", "linear", TRI]:
        da = rand(2, 4, 5, 4, seed=11) * 0.3 if filt == TRI else None
        out = texture(tex_b, uv, filter=filt, uv_da=da, boundary="clamp")
        assert out.shape == (2, 4, 5, 3)
        for b in range(2):
            want = texture(
                tex_b[b], uv[b], filter=filt, uv_da=None if da is None else da[b], boundary="clamp"
            )
            torch.testing.assert_close(out[b], want)


# ----------------------------------------------------------------------------- nearest


def test_nearest_exact_at_texel_centres():
    h, w = 5, 7
    tex = rand(h, w, 4, seed=12, dtype=torch.float32)
    i, j = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    uv = torch.stack([(j + 0.5) / w, 1 - (i + 0.5) / h], dim=-1)
    for boundary in ["wrap", "clamp"]:
        assert torch.equal(texture(tex, uv, filter="nearest", boundary=boundary), tex)
    # Wrap: whole-number shifts of uv read the same texels.
    shifted = uv + torch.tensor([2.0, -1.0])
    assert torch.equal(texture(tex, shifted, filter="nearest", boundary="wrap"), tex)
    # Clamp: far outside reads the edge (v < 0 is below the bottom row).
    uv = torch.tensor([[-3.0, -3.0], [4.0, 4.0], [-1.0, 5.0]])
    got = texture(tex, uv, filter="nearest", boundary="clamp")
    assert torch.equal(got, torch.stack([tex[h - 1, 0], tex[0, w - 1], tex[0, 0]]))


def test_nearest_on_texel_boundaries_takes_the_upper_texel():
    """x = u W - 0.5 rounded half up: u = j / W exactly (a boundary) reads column j, and
    v = 1 - i / H reads row i (the boundary above row i, rows counted from the top)."""
    h, w = 4, 8
    tex = torch.arange(h * w, dtype=torch.float32).reshape(h, w, 1)
    j = torch.arange(w, dtype=torch.float32)
    i = torch.arange(h, dtype=torch.float32)
    cols = texture(tex, torch.stack([j / w, torch.full_like(j, 0.9)], -1), filter="nearest")
    rows = torch.stack([torch.full_like(i, 0.01), 1 - i / h], -1)  # v = 1: top edge, not wrapped
    rows = texture(tex, rows, filter="nearest", boundary="clamp")
    assert torch.equal(cols[:, 0], tex[0, :, 0])
    assert torch.equal(rows[:, 0], tex[:, 0, 0])


def test_nearest_texture_gradient_is_one_hot():
    tex = rand(3, 4, 2, seed=13).requires_grad_()
    uv = torch.tensor([[0.1, 0.9], [0.1, 0.9], [0.8, 0.2]], dtype=tex.dtype)
    (texture(tex, uv, filter="nearest") * torch.tensor([[1.0], [2.0], [5.0]])).sum().backward()
    want = torch.zeros(3, 4, 2, dtype=tex.dtype)
    want[0, 0] = 3.0  # u 0.1 -> column 0, v 0.9 -> row 0 (top)
    want[2, 3] = 5.0
    torch.testing.assert_close(tex.grad, want)


# ----------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("boundary", ["wrap", "clamp"])
def test_texture_gradient_is_scattered_bilinear_weights(boundary):
    tex = rand(6, 9, 3, seed=14).requires_grad_()
    uv = rand(400, 2, seed=15) * 1.6 - 0.3
    w = rand(400, 3, seed=16)
    (w * texture(tex, uv, boundary=boundary)).sum().backward()
    _, want = scalar_bilinear(tex.detach().numpy(), uv.numpy(), boundary, w.numpy())
    np.testing.assert_allclose(tex.grad.numpy(), want, atol=1e-12)
    # And against the gradient of the grid_sample reference (tiles folded back for wrap).
    ref_tex = tex.detach().clone().requires_grad_()
    if boundary == "clamp":
        (w * grid_sample_ref(ref_tex, uv)).sum().backward()
        ref_grad = ref_tex.grad
    else:
        tiled = ref_tex.detach().repeat(3, 3, 1).requires_grad_()
        (w * grid_sample_ref(tiled, (uv + 1) / 3)).sum().backward()
        ref_grad = tiled.grad.reshape(3, 6, 3, 9, 3).sum(dim=(0, 2))
    torch.testing.assert_close(tex.grad, ref_grad, atol=1e-12, rtol=0)


@pytest.mark.parametrize("boundary", ["wrap", "clamp"])
def test_gradcheck_linear(boundary):
    tex = rand(4, 5, 2, seed=17).requires_grad_()
    uv = uv_away_from_kinks(12, [(5, 4)], seed=18).requires_grad_()
    assert torch.autograd.gradcheck(lambda t, c: texture(t, c, boundary=boundary), (tex, uv))


@pytest.mark.parametrize("boundary", ["wrap", "clamp"])
def test_gradcheck_trilinear(boundary):
    tex = rand(8, 8, 2, seed=19).requires_grad_()
    uv = uv_away_from_kinks(12, [(8, 8), (4, 4), (2, 2), (1, 1)], seed=20).requires_grad_()
    da = rand(12, 4, seed=21) * 0.5  # footprints of ~1 to 4 texels: LODs 0 .. 2, fractional
    assert torch.autograd.gradcheck(
        lambda t, c: texture(t, c, uv_da=da, filter=TRI, boundary=boundary), (tex, uv)
    )


@pytest.mark.parametrize("boundary", ["wrap", "clamp"])
@pytest.mark.parametrize("shape", [(1, 9, 6, 4), (2, 2, 1, 3), (1, 1, 1, 2)])
def test_border_padding_has_index_select_values_and_gradient_bits(shape, boundary):
    # The padded texture and its gradient are those of two index_selects (whose backward
    # is the reference: index_adds into zeros), to the bit, the sign of zeros included.
    tex = rand(*shape, seed=22).requires_grad_()
    h, w = shape[1:3]
    rows = TEXTURE_MODULE._border(h, boundary, tex.device)
    cols = TEXTURE_MODULE._border(w, boundary, tex.device)
    reference = tex.index_select(1, rows).index_select(2, cols)
    padded = TEXTURE_MODULE._pad(tex, boundary)
    assert torch.equal(padded, reference)
    grad = torch.randn(reference.shape, generator=rng(23), dtype=reference.dtype)
    grad[grad.abs() < 0.4] = -0.0
    (want,) = torch.autograd.grad(reference, tex, grad)
    (got,) = torch.autograd.grad(padded, tex, grad)
    assert torch.equal(got, want) and torch.equal(got.signbit(), want.signbit())


@pytest.mark.parametrize("n", [1, 2, 5])
def test_border_indices_wrap_around_or_repeat_the_edge(n):
    # Border position i (0 .. n + 1) reads texel i - 1, wrapped modulo n or clamped to the edge.
    positions = np.arange(n + 2) - 1
    wrap = TEXTURE_MODULE._border(n, "wrap", torch.device("cpu"))
    clamp = TEXTURE_MODULE._border(n, "clamp", torch.device("cpu"))
    assert wrap.tolist() == (positions % n).tolist()
    assert clamp.tolist() == np.clip(positions, 0, n - 1).tolist()


def test_a_border_first_made_in_inference_mode_serves_a_differentiable_lookup():
    # The border indices are kept from one call to the next; ones first asked for inside
    # inference mode must still be indices that autograd can save for a backward (plain
    # index_selects save them).
    TEXTURE_MODULE._border.cache_clear()
    tex = rand(1, 5, 3, 2, seed=25)
    with torch.inference_mode():
        TEXTURE_MODULE._pad(tex, "wrap")
    trained = tex.clone().requires_grad_()
    rows = TEXTURE_MODULE._border(5, "wrap", trained.device)
    cols = TEXTURE_MODULE._border(3, "wrap", trained.device)
    trained.index_select(1, rows).index_select(2, cols).sum().backward()
    # A texel is read (1 + its row's border copies) x (1 + its column's) times: twice for an
    # edge row or column, four times at a corner.
    row_reads = torch.tensor([2.0, 1, 1, 1, 2], dtype=tex.dtype)
    col_reads = torch.tensor([2.0, 1, 2], dtype=tex.dtype)
    assert torch.equal(trained.grad[0, ..., 0], row_reads[:, None] * col_reads[None, :])


@pytest.mark.parametrize(
    ("shape", "boundary"),
    [((1, 12, 7, 3), "wrap"), ((2, 5, 9, 2), "clamp"), ((1, 1, 6, 3), "wrap")],
)
def test_a_shared_mip_atlas_has_slice_assignment_values_and_gradient_bits(shape, boundary):
    # The atlas packed once (MipAtlas) and used twice, as the renderer's layers use it,
    # against one packed for each use by slice assignments into zeros: the same values and
    # the same gradient to the texture, bit for bit (the signs of its zeros included);
    # per-batch textures and levels one texel high included.
    nb, c = shape[0], shape[-1]
    # Each level its own leaf, so that each one's gradient is the atlas's alone.
    levels = [level.requires_grad_() for level in build_mipmaps(rand(*shape, seed=24))]

    def packed_by_slices() -> torch.Tensor:
        padded = [TEXTURE_MODULE._pad(level, boundary) for level in levels]
        origins, row = [(0, 0)], 0
        for level in padded[1:]:
            origins.append((padded[0].shape[2], row))
            row += level.shape[1]
        height, width = max(padded[0].shape[1], row), padded[0].shape[2] + padded[1].shape[2]
        atlas = padded[0].new_zeros(nb, height, width, c)
        for (x, y), level in zip(origins, padded, strict=True):
            atlas[:, y : y + level.shape[1], x : x + level.shape[2]] = level
        return atlas

    mip = TEXTURE_MODULE.MipAtlas(levels, boundary)
    first, second = mip.atlas(), mip.atlas()
    reference = [packed_by_slices(), packed_by_slices()]
    assert torch.equal(first, reference[0]) and first.shape == (nb, mip.height, mip.width, c)
    grads = [torch.randn(first.shape, generator=rng(25 + k), dtype=first.dtype) for k in (0, 1)]
    for grad in grads:  # negative zeros too: a sum of two of them is -0.0, 0.0 + them 0.0
        grad.masked_fill_(grad.abs() < 0.5, -0.0)
    want = torch.autograd.grad(
        [(r * g).sum() for r, g in zip(reference, grads, strict=True)], levels, retain_graph=True
    )
    got = torch.autograd.grad([(first * grads[0]).sum(), (second * grads[1]).sum()], levels)
    for a, b in zip(got, want, strict=True):  # bit for bit: torch.equal holds -0.0 == 0.0
        assert torch.equal(a.contiguous().view(torch.int64), b.contiguous().view(torch.int64))


# ----------------------------------------------------------------------------- mipmaps


def test_mip_level_is_mean_of_2x2_blocks():
    tex = rand(8, 6, 3, seed=22)
    mip = build_mipmaps(tex)
    assert [tuple(m.shape) for m in mip] == [(8, 6, 3), (4, 3, 3), (2, 1, 3), (1, 1, 3)]
    assert mip[0] is tex
    blocks = tex.reshape(4, 2, 3, 2, 3).mean(dim=(1, 3))
    torch.testing.assert_close(mip[1], blocks, atol=1e-15, rtol=0)
    torch.testing.assert_close(mip[1][2, 1], tex[4:6, 2:4].mean(dim=(0, 1)))


@pytest.mark.parametrize("shape", [(8, 6), (7, 5), (12, 7), (1, 9), (3, 3)])
def test_mip_levels_match_area_average(shape):
    tex = rand(*shape, 2, seed=23)
    mip = build_mipmaps(tex)
    want = tex.numpy()
    for level in mip[1:]:
        want = area_average_halving(want)
        np.testing.assert_allclose(level.numpy(), want, atol=1e-13)
    assert mip[-1].shape[:2] == (1, 1)
    assert len(mip) == 1 + int(math.log2(max(shape)))
    np.testing.assert_allclose(mip[-1].numpy()[0, 0], tex.numpy().mean(axis=(0, 1)), atol=1e-13)


@pytest.mark.parametrize("shape", [(16, 16), (12, 7), (5, 9)])
def test_mip_of_constant_is_constant(shape):
    tex = torch.full((2, *shape, 3), 0.3, dtype=torch.float32)  # batched too
    for level in build_mipmaps(tex):
        torch.testing.assert_close(level, torch.full_like(level, 0.3), atol=1e-6, rtol=0)


def test_mip_gradient_and_max_levels():
    tex = rand(8, 8, 1, seed=24).requires_grad_()
    mip = build_mipmaps(tex, max_levels=3)
    assert len(mip) == 3
    mip[1].sum().backward()
    torch.testing.assert_close(tex.grad, torch.full_like(tex, 0.25))


# ----------------------------------------------------------------------------- trilinear


def footprint_da(n: int, texels: float, w: int, axis: str = "dudx") -> torch.Tensor:
    """uv_da whose longer footprint is `texels` level-0 texels, along one derivative."""
    da = torch.zeros(n, 4, dtype=torch.float64)
    col = {"dudx": 0, "dudy": 1, "dvdx": 2, "dvdy": 3}[axis]
    da[:, col] = texels / w  # w is the texture size along that derivative's axis
    return da


@pytest.mark.parametrize("boundary", ["wrap", "clamp"])
def test_trilinear_power_of_two_footprint_is_that_level(boundary):
    tex = rand(16, 32, 3, seed=25)
    mip = build_mipmaps(tex)
    uv = rand(500, 2, seed=26) * 1.4 - 0.2
    for k in range(len(mip)):
        for axis, size in [("dudx", 32), ("dvdy", 16), ("dvdx", 16)]:
            da = footprint_da(500, 2.0**k, size, axis)
            got = texture(tex, uv, uv_da=da, filter=TRI, boundary=boundary)
            want = texture(mip[k], uv, boundary=boundary)
            torch.testing.assert_close(got, want, atol=1e-12, rtol=0)
    # Footprints below one texel use level 0; beyond the pyramid, the 1 x 1 level.
    for texels, k in [(0.25, 0), (0.0, 0), (2.0**12, len(mip) - 1)]:
        got = texture(tex, uv, uv_da=footprint_da(500, texels, 32), filter=TRI, boundary=boundary)
        torch.testing.assert_close(got, texture(mip[k], uv, boundary=boundary), atol=1e-12, rtol=0)


def test_trilinear_interpolates_linearly_in_lod():
    tex = rand(16, 16, 2, seed=27)
    mip = build_mipmaps(tex)
    uv = rand(300, 2, seed=28)
    for k, t in [(0, 0.25), (1, 0.5), (2, 0.9)]:
        da = footprint_da(300, 2.0 ** (k + t), 16)
        got = texture(tex, uv, uv_da=da, filter=TRI)
        want = (1 - t) * texture(mip[k], uv) + t * texture(mip[k + 1], uv)
        torch.testing.assert_close(got, want, atol=1e-12, rtol=0)


def test_trilinear_footprint_is_longer_axis_length():
    """LOD uses the longer of the two pixel-step vectors, each as a length in texels."""
    tex = rand(16, 8, 2, seed=29)  # H = 16, W = 8
    mip = build_mipmaps(tex)
    uv = rand(200, 2, seed=30)
    # x step: (du, dv) = (3/8, 4/16) -> (3, 4) texels, length 5; y step: 1 texel.
    da = torch.tensor([3 / 8, 1 / 8, 4 / 16, 0.0], dtype=torch.float64).expand(200, 4)
    t = math.log2(5) - 2
    want = (1 - t) * texture(mip[2], uv) + t * texture(mip[3], uv)
    torch.testing.assert_close(texture(tex, uv, uv_da=da, filter=TRI), want, atol=1e-12, rtol=0)


@pytest.mark.parametrize("boundary", ["wrap", "clamp"])
def test_trilinear_per_sample_lod_matches_reference(boundary):
    """Random footprints (each sample its own pair of levels) against the scalar sampler."""
    tex = rand(16, 12, 2, seed=31)
    mip = [m.numpy() for m in build_mipmaps(tex)]
    uv = rand(400, 2, seed=32) * 1.6 - 0.3
    da = (rand(400, 4, seed=33) - 0.5) * 0.6
    got = texture(tex, uv, uv_da=da, filter=TRI, boundary=boundary).numpy()
    d = da.numpy()
    rho = np.maximum(np.hypot(d[:, 0] * 12, d[:, 2] * 16), np.hypot(d[:, 1] * 12, d[:, 3] * 16))
    lod = np.clip(np.log2(rho), 0, len(mip) - 1)
    assert lod.min() < 1 and lod.max() > 2.5  # several levels in one call
    for n in range(400):
        k = int(np.floor(lod[n]))
        t = lod[n] - k
        k1 = min(k + 1, len(mip) - 1)
        s0, _ = scalar_bilinear(mip[k], uv.numpy()[n : n + 1], boundary)
        s1, _ = scalar_bilinear(mip[k1], uv.numpy()[n : n + 1], boundary)
        np.testing.assert_allclose(got[n], (1 - t) * s0[0] + t * s1[0], atol=1e-12)


def test_trilinear_precomputed_mip_and_max_level():
    tex = rand(16, 16, 3, seed=34).requires_grad_()
    uv = rand(200, 2, seed=35)
    da = footprint_da(200, 8.0, 16)  # level 3
    mip = build_mipmaps(tex)
    got = texture(tex, uv, uv_da=da, filter=TRI, mip=mip)
    torch.testing.assert_close(got, texture(tex, uv, uv_da=da, filter=TRI))
    torch.testing.assert_close(got, texture(mip[3], uv), atol=1e-12, rtol=0)
    capped = texture(tex, uv, uv_da=da, filter=TRI, mip=mip, max_mip_level=1)
    torch.testing.assert_close(capped, texture(mip[1], uv), atol=1e-12, rtol=0)
    capped.sum().backward()  # gradients reach the base level through the pyramid
    assert tex.grad is not None and tex.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- errors


def test_errors():
    tex = rand(4, 4, 3, seed=36)
    uv = rand(10, 2, seed=37)
    cases = [
        (dict(filter="cubic"), "unknown filter"),
        (dict(boundary="mirror"), "unknown boundary"),
        (dict(filter=TRI), "needs uv_da"),
        (dict(filter=TRI, uv_da=torch.zeros(10, 3, dtype=tex.dtype)), "uv_da must be"),
        (dict(filter=TRI, uv_da=torch.zeros(10, 4), mip=[]), "mip must be"),
        (dict(filter=TRI, uv_da=torch.zeros(10, 4), max_mip_level=-1), "max_mip_level"),
        (
            dict(
                filter=TRI,
                uv_da=torch.zeros(10, 4, dtype=tex.dtype),
                boundary="clamp",
                mip=TEXTURE_MODULE.MipAtlas(build_mipmaps(tex), "wrap"),
            ),
            "MipAtlas of tex's pyramid with this boundary",
        ),
        (
            dict(
                filter=TRI,
                uv_da=torch.zeros(10, 4, dtype=tex.dtype),
                max_mip_level=1,
                mip=TEXTURE_MODULE.MipAtlas(build_mipmaps(tex), "wrap"),
            ),
            "needs a list of levels",
        ),
    ]
    for kwargs, msg in cases:
        with pytest.raises(ValueError, match=msg):
            texture(tex, uv, **kwargs)
    with pytest.raises(ValueError, match=r"uv must be \[\.\.\., 2\]"):
        texture(tex, rand(10, 3, seed=38))
    with pytest.raises(ValueError, match="tex must be"):
        texture(tex[0], uv)
    with pytest.raises(ValueError, match="same B"):
        texture(rand(2, 4, 4, 3, seed=39), rand(3, 10, 2, seed=40))
    with pytest.raises(ValueError, match="floating point"):
        texture(torch.zeros(4, 4, 3, dtype=torch.uint8), uv)
    with pytest.raises(ValueError, match="tex must be"):
        build_mipmaps(tex[0])
    with pytest.raises(ValueError, match="max_levels"):
        build_mipmaps(tex, max_levels=0)
