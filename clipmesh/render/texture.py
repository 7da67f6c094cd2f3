"""Differentiable texture sampling in plain torch, after nvdiffrast's ``texture`` primitive.

Conventions (docs/RENDERING.md): textures are ``[H, W, C]`` (shared by all samples) or
``[B, H, W, C]`` (one per batch item), row 0 at the top. UV (0, 0) is the bottom-left corner of
the image, so UV (u, v) reads the continuous texel position ``x = u W - 0.5`` (column),
``y = (1 - v) H - 0.5`` (row), texel centres at integers.

Bilinear and trilinear filtering go through ``torch.nn.functional.grid_sample``: its fused
CPU/CUDA kernels (forward and backward, gradients for both the texture and the coordinates)
measured about 2.5x faster than four ``index_select`` gathers plus autograd, and faster than a
hand-written backward with ``index_add_``. We only convert coordinates into its normalised
``align_corners=False`` space, where ``g = (2 x + 1) / W - 1``. Nearest filtering is a single
gather (``grid_sample``'s nearest mode rounds half to even and has a slow backward).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

FILTERS = ("nearest", "linear", "linear-mipmap-linear")
BOUNDARIES = ("wrap", "clamp")


def _halve(x: Tensor, dim: int) -> Tensor:
    """Halve axis ``dim`` of ``x`` by area averaging (output length ``max(1, n // 2)``).

    Even n: plain 2-texel box. Odd n = 2m + 1: output texel i covers input texels
    [i n / m, (i + 1) n / m), which overlaps texels 2i, 2i + 1, 2i + 2 by (m - i) / m, 1 and
    (i + 1) / m; normalised by the footprint n / m this is the 3-tap filter
    ((m - i), m, (i + 1)) / n. It is the exact area average, so constants stay constant and the
    mean is preserved, and the level still spans UV [0, 1] with the same texel-centre rule.
    """
    n = x.shape[dim]
    if n == 1:
        return x
    m = n // 2
    if n % 2 == 0:
        return x.unflatten(dim, (m, 2)).mean(dim + 1)
    shape = [1] * x.dim()
    shape[dim] = m
    i = torch.arange(m, device=x.device, dtype=x.dtype).reshape(shape)
    a = x.narrow(dim, 0, 2 * m).unflatten(dim, (m, 2))  # texels 2i and 2i + 1
    c = x.narrow(dim, 1, 2 * m).unflatten(dim, (m, 2)).select(dim + 1, 1)  # texels 2i + 2
    return ((m - i) * a.select(dim + 1, 0) + m * a.select(dim + 1, 1) + (i + 1) * c) / n


def build_mipmaps(tex: Tensor, max_levels: int | None = None) -> list[Tensor]:
    """Box-filtered mip pyramid of ``tex``, level 0 first, down to 1 x 1.

    Args:
        tex: ``[H, W, C]`` or ``[B, H, W, C]`` texture.
        max_levels: the most levels to return, level 0 (``tex`` itself) included; ``None`` for
            all of them (``1 + floor(log2(max(H, W)))``).

    Returns:
        ``[tex, level1, ...]``: level k + 1 has ``max(1, n // 2)`` texels along each axis of
        length n in level k (OpenGL's floor rule); an even axis is averaged in pairs, an odd
        one with the exact area-average 3-tap filter of ``_halve``. Built from torch ops, so
        gradients of anything sampled from any level flow back to ``tex``.
    """
    if tex.dim() not in (3, 4):
        raise ValueError(f"tex must be [H, W, C] or [B, H, W, C], got shape {tuple(tex.shape)}")
    if max_levels is not None and max_levels < 1:
        raise ValueError(f"max_levels must be at least 1, got {max_levels}")
    levels = [tex]
    h_dim = tex.dim() - 3
    while max_levels is None or len(levels) < max_levels:
        last = levels[-1]
        if last.shape[h_dim] == 1 and last.shape[h_dim + 1] == 1:
            break
        levels.append(_halve(_halve(last, h_dim), h_dim + 1))
    return levels


def _check(tex: Tensor, uv: Tensor, uv_da: Tensor | None, filter: str, boundary: str) -> None:
    if filter not in FILTERS:
        raise ValueError(f"unknown filter {filter!r}; expected one of {FILTERS}")
    if boundary not in BOUNDARIES:
        raise ValueError(f"unknown boundary {boundary!r}; expected one of {BOUNDARIES}")
    if tex.dim() not in (3, 4):
        raise ValueError(f"tex must be [H, W, C] or [B, H, W, C], got shape {tuple(tex.shape)}")
    if not tex.is_floating_point() or not uv.is_floating_point():
        raise ValueError(f"tex and uv must be floating point, got {tex.dtype} and {uv.dtype}")
    if uv.dim() < 1 or uv.shape[-1] != 2:
        raise ValueError(f"uv must be [..., 2], got shape {tuple(uv.shape)}")
    if tex.dim() == 4 and (uv.dim() < 2 or uv.shape[0] != tex.shape[0]):
        raise ValueError(
            f"a per-batch texture {tuple(tex.shape)} needs uv [B, ..., 2] with the same B, "
            f"got uv shape {tuple(uv.shape)}"
        )
    if filter == "linear-mipmap-linear":
        if uv_da is None:
            raise ValueError("filter 'linear-mipmap-linear' needs uv_da [..., 4]")
        if uv_da.shape != (*uv.shape[:-1], 4):
            raise ValueError(
                f"uv_da must be uv.shape[:-1] + (4,) = {(*uv.shape[:-1], 4)}, "
                f"got {tuple(uv_da.shape)}"
            )


def _wrap01(uv: Tensor) -> Tensor:
    """uv reduced into [0, 1] by u - floor(u) (gradient 1). Rounding gives exactly 1.0 for a
    tiny negative u: bilinear reads the same there as at 0.0 (wrapped border), and nearest
    clamps it to the last texel, which is where such a u belongs."""
    return uv - uv.floor()


def _nearest(tex: Tensor, uv: Tensor, boundary: str) -> Tensor:
    """One gather from the flattened channels-last texture; no gradient w.r.t. uv."""
    h, w, c = tex.shape[-3:]
    with torch.no_grad():
        if boundary == "wrap":
            uv = _wrap01(uv)
        # The texel containing x = u W - 0.5 (rounded half up) is floor(u W); rows likewise.
        ij = torch.floor(torch.addcmul(uv.new_tensor([0.0, h]), uv, uv.new_tensor([w, -h])))
        ij = torch.nan_to_num_(ij, nan=0.0)  # NaN / inf would become out-of-range indices
        ij = torch.clamp(ij, min=uv.new_zeros(2), max=uv.new_tensor([w - 1, h - 1])).long()
        idx = ij[..., 1] * w + ij[..., 0]
        if tex.dim() == 4:  # offset each batch item into its own texture
            b = torch.arange(tex.shape[0], device=idx.device)
            idx = idx + (b * (h * w)).reshape((-1,) + (1,) * (idx.dim() - 1))
    out = tex.reshape(-1, c).index_select(0, idx.reshape(-1))
    return out.reshape(*uv.shape[:-1], c)


def _batched(tex: Tensor) -> Tensor:
    """``[H, W, C]`` -> ``[1, H, W, C]``; ``[B, H, W, C]`` unchanged."""
    return tex if tex.dim() == 4 else tex[None]


@functools.lru_cache(maxsize=256)
def _border(n: int, boundary: str, device: torch.device) -> Tensor:
    """Indices [n + 2] of a one-texel border around n texels: wrapped-around texels for wrap,
    edge copies for clamp.

    Made once per size, boundary and device (a render asks for them level by level, map by
    map, a few dozen times); callers only read them. Made outside any inference mode, so that
    the same tensor can index where autograd saves it.
    """
    with torch.inference_mode(False):
        ends = [n - 1, 0] if boundary == "wrap" else [0, n - 1]
        return torch.tensor([ends[0], *range(n), ends[1]], dtype=torch.long, device=device)


def _fold_border(grad: Tensor, dim: int, n: int, boundary: str) -> Tensor:
    """The gradient of ``index_select(dim, _border(n))``: [.., n + 2, ..] -> [.., n, ..].

    The very sums of its backward (an ``index_add`` into zeros), without a zero-filled
    buffer: each texel gets 0 + its inner copy, then its border copy (a sum of two terms, so
    the order of the two does not change a bit). One texel (n = 1) has three copies, whose
    sum keeps the backward's own order.
    """
    if n < 2:
        zeros = grad.new_zeros((*grad.shape[:dim], n, *grad.shape[dim + 1 :]))
        return zeros.index_add_(dim, _border(n, boundary, grad.device), grad)
    out = grad.narrow(dim, 1, n) + 0.0  # 0 + x, as the index_add: -0.0 becomes +0.0 too
    before, after = (n - 1, 0) if boundary == "wrap" else (0, n - 1)
    out.narrow(dim, before, 1).add_(grad.narrow(dim, 0, 1))
    out.narrow(dim, after, 1).add_(grad.narrow(dim, n + 1, 1))
    return out


class _BorderPad(torch.autograd.Function):
    """``[B, H, W, C]`` -> ``[B, H + 2, W + 2, C]`` (``_pad``), with a backward that adds each
    border back onto its texels in place instead of two zero-filled ``index_add``s."""

    @staticmethod
    def forward(ctx, tex: Tensor, boundary: str) -> Tensor:
        h, w = tex.shape[1:3]
        ctx.sizes, ctx.boundary = (h, w), boundary
        rows, cols = _border(h, boundary, tex.device), _border(w, boundary, tex.device)
        return tex.index_select(1, rows).index_select(2, cols)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        (h, w), boundary = ctx.sizes, ctx.boundary
        # The reverse of the forward: columns first, then rows.
        return _fold_border(_fold_border(grad, 2, w, boundary), 1, h, boundary), None


def _pad(tex: Tensor, boundary: str) -> Tensor:
    """``[B, H, W, C]`` with a one-texel border on every side -> ``[B, H + 2, W + 2, C]``.

    The border holds wrapped-around texels for wrap (so a u reduced into [0, 1] needs no second
    reduction) or edge copies for clamp (so a tap on an atlas gutter reads the edge texel, never
    a neighbouring level). The result is channels-last, which grid_sample's scattered backward
    prefers; the backward adds the borders back in place (``_BorderPad``: F.pad's circular
    mode goes through slices whose backward zero-fills a full texture per slice, and plain
    index_selects zero-fill one each).
    """
    if not torch.is_grad_enabled() or not tex.requires_grad:
        h, w = tex.shape[1:3]
        rows, cols = _border(h, boundary, tex.device), _border(w, boundary, tex.device)
        return tex.index_select(1, rows).index_select(2, cols)
    return _BorderPad.apply(tex, boundary)


def _grid_sample(tex: Tensor, grid: Tensor) -> Tensor:
    """Bilinear grid_sample of ``tex [B, H, W, C]`` at ``grid [B, R, M, 2]`` -> ``[B, C, R, M]``.

    The texture goes in as a channels-last ``[B, C, H, W]`` view, no copy.

    ``border`` padding clamps coordinates to the outermost texel centres: exactly edge
    clamping, with zero uv gradient outside (what the clamp boundary needs; harmless elsewhere).
    """
    return F.grid_sample(
        tex.permute(0, 3, 1, 2), grid, mode="bilinear", padding_mode="border", align_corners=False
    )


def _affine(w: int, h: int, ox: int, oy: int, aw: int, ah: int) -> list[float]:
    """(scale_u, scale_v, shift_u, shift_v) with grid = uv * scale + shift, for a w x h level
    whose texel (0, 0) sits at column ox, row oy of an aw x ah image: the texel-centre rule
    x = ox + u w - 0.5, y = oy + (1 - v) h - 0.5 put into grid_sample's g = (2 x + 1) / aw - 1
    (rows likewise with ah)."""
    return [2 * w / aw, -2 * h / ah, 2 * ox / aw - 1, 2 * (oy + h) / ah - 1]


def _linear(tex: Tensor, uv: Tensor, boundary: str) -> Tensor:
    h, w, c = tex.shape[-3:]
    flat = uv.reshape(uv.shape[0] if tex.dim() == 4 else 1, 1, -1, 2)
    src = _batched(tex)
    if boundary == "clamp":  # grid_sample's border padding is edge clamping
        k = _affine(w, h, 0, 0, w, h)  # = (2, -2, -1, 1): g = 2 u - 1, 1 - 2 v
    else:  # u in [0, 1] on the padded texture reads texels -1 .. W (wrapped copies)
        flat = _wrap01(flat)
        src = _pad(src, boundary)
        k = _affine(w, h, 1, 1, w + 2, h + 2)
    grid = torch.addcmul(flat.new_tensor(k[2:]), flat, flat.new_tensor(k[:2]))
    out = _grid_sample(src, grid).squeeze(2)  # [B, C, M] (squeeze: a view with a free backward)
    # Channels-last view of the channels-first result: reshape only splits M, so no copy.
    return out.transpose(1, 2).reshape(*uv.shape[:-1], c)


def _lod(uv_da: Tensor, w: int, h: int, top: int) -> Tensor:
    """OpenGL LOD: log2 of the longer pixel-step footprint in level-0 texels, in [0, top]."""
    sq = (uv_da * uv_da.new_tensor([w, w, h, h])).square()  # (du/dx W)^2, (du/dy W)^2, ...
    longest_sq = torch.maximum(sq[..., 0] + sq[..., 2], sq[..., 1] + sq[..., 3])
    lod = 0.5 * torch.log2(longest_sq)
    # `where` maps NaN and -inf (zero footprint) to 0 in one pass; then the top clamp.
    return torch.where(lod > 0, lod, 0.0).clamp_(max=top)


def _origins(sizes: list[tuple[int, int]]) -> tuple[list[tuple[int, int]], int, int]:
    """(column, row) of each level's padded block, and the atlas's height and width: level 0
    at the top left, the others stacked top to bottom in a column to its right."""
    h, w = sizes[0]
    origins, row = [(0, 0)], 0
    for lh, _ in sizes[1:]:
        origins.append((w + 2, row))
        row += lh + 2
    width = w + 2 + (sizes[1][1] + 2 if len(sizes) > 1 else 0)
    return origins, max(h + 2, row), width


@functools.lru_cache(maxsize=32)
def _pack_index(
    sizes: tuple[tuple[int, int], ...], boundary: str, device: torch.device, batch: int
) -> Tensor:
    """[batch * height * width] int64: for each texel of ``batch`` atlases of levels of
    ``sizes`` [(H_l, W_l)], the texel it copies among the batch's levels' texels, numbered
    item by item, level after level, row-major, each item's levels followed by one texel
    that reads as zero (the atlas's unused corners).

    Made once per pyramid shape, boundary and device, outside any inference mode (as
    ``_border``'s indices)."""
    origins, height, width = _origins(list(sizes))
    texels = sum(h * w for h, w in sizes)
    with torch.inference_mode(False):
        index = torch.full((height, width), texels, dtype=torch.long)
        offset = 0
        for (h, w), (ox, oy) in zip(sizes, origins, strict=True):
            rows = _border(h, boundary, torch.device("cpu"))[:, None]
            cols = _border(w, boundary, torch.device("cpu"))[None, :]
            index[oy : oy + h + 2, ox : ox + w + 2] = offset + rows * w + cols
            offset += h * w
        items = torch.arange(batch)[:, None] * (texels + 1)
        return (index.reshape(1, -1) + items).reshape(-1).to(device)


def _pack(levels: list[Tensor], boundary: str) -> Tensor:
    """The atlas [nb, height, width, C] of the levels (``_origins``): each level with its
    one-texel border (the values of ``_pad``) in its block, zeros elsewhere. One gather from
    the levels' texels."""
    first = _batched(levels[0])
    nb, c = first.shape[0], first.shape[-1]
    sizes = tuple(tuple(level.shape[-3:-1]) for level in levels)
    _, height, width = _origins(list(sizes))
    texels = [_batched(level).reshape(nb, -1, c) for level in levels]
    flat = torch.cat([*texels, first.new_zeros(nb, 1, c)], dim=1).reshape(-1, c)
    index = _pack_index(sizes, boundary, first.device, nb)
    return flat.index_select(0, index).view(nb, height, width, c)


class MipAtlas:
    """A mip pyramid (``build_mipmaps``) packed for trilinear lookups: each level with a
    one-texel border (``_pad``'s), level 0 at the top left of one atlas and the others stacked
    in a column to its right, so that both taps of every sample are one grid_sample call.

    Packed once and sampled by any number of ``texture`` calls (the renderer samples each map
    at every depth-peeled layer). Each sampling's backward is its own and does the very sums
    of an atlas packed for it alone (``_AtlasOf``), so sharing the packing changes no bit of
    any gradient; only the forward copies are saved.
    """

    def __init__(self, levels: list[Tensor], boundary: str):
        self.levels, self.boundary = levels, boundary
        self.sizes = tuple(tuple(level.shape[-3:-1]) for level in levels)  # (H_l, W_l)
        self.origins, self.height, self.width = _origins(list(self.sizes))
        # Per level, the affine uv -> atlas grid map (texel (0, 0) one texel in from its block).
        self.affine = [
            _affine(lw, lh, ox + 1, oy + 1, self.width, self.height)
            for (lh, lw), (ox, oy) in zip(self.sizes, self.origins, strict=True)
        ]
        with torch.no_grad():
            self.packed = _pack(levels, boundary)

    def atlas(self) -> Tensor:
        """[nb, height, width, C]: the packed atlas, differentiable in the levels."""
        if torch.is_grad_enabled() and any(level.requires_grad for level in self.levels):
            return _AtlasOf.apply(self.packed, self, *self.levels)
        return self.packed


@dataclass(frozen=True)
class _ColumnFold:
    """The flat indices of ``_column_folds``, for one pyramid shape, batch and channel count.

    ``columns`` sends each element of the column's gradient (batch x its rows x its columns
    x channels, row-major) to its level's padded row and folded column, among ``slots`` a
    batch item; ``rows`` sends those on to their level's texel, the border rows folded, among
    ``texels`` an item; level l's texels start at ``offsets[l - 1]``. The column's unused
    corners go to the last slot, and on to the last texel.
    """

    columns: Tensor
    rows: Tensor
    offsets: list[int]
    slots: int
    texels: int


@functools.lru_cache(maxsize=32)
def _column_folds(
    sizes: tuple[tuple[int, int], ...],
    boundary: str,
    device: torch.device,
    batch: int,
    channels: int,
) -> _ColumnFold:
    """The backward of padding levels 1.. of a pyramid of ``sizes`` [(H_l, W_l)] and stacking
    them in the atlas's column (``_origins``), as two flat ``index_add``s.

    Each ``index_add`` adds in source order: a texel's border copy after its own (two terms,
    in either order the same bits), a one-texel axis's three copies in ``_fold_border``'s
    order. Made once per pyramid shape, outside any inference mode (as ``_border``).
    """
    origins, height, width = _origins(list(sizes))
    left = origins[1][0]
    slots, texels, slot_of, offsets = 0, 0, [], []
    for h, w in sizes[1:]:
        slot_of.append(slots)
        offsets.append(texels)
        slots += (h + 2) * w
        texels += h * w
    with torch.inference_mode(False):
        columns = torch.full((height, width - left), slots, dtype=torch.long)
        rows = torch.full((slots + 1,), texels, dtype=torch.long)
        blocks = zip(sizes[1:], origins[1:], slot_of, offsets, strict=True)
        for (h, w), (_, oy), slot, offset in blocks:
            src_rows = _border(h, boundary, torch.device("cpu"))[:, None]  # [h + 2, 1]
            src_cols = _border(w, boundary, torch.device("cpu"))[None, :]  # [1, w + 2]
            padded_rows = torch.arange(h + 2)[:, None]
            columns[oy : oy + h + 2, : w + 2] = slot + padded_rows * w + src_cols
            rows[slot : slot + (h + 2) * w] = (offset + src_rows * w + torch.arange(w)).reshape(-1)
        item = torch.arange(batch)[:, None]

        def per_element(index: Tensor, targets: int) -> Tensor:
            # Element (b, i, c) of the source goes to element (b, index[i], c) of the target.
            flat = (index[None, :] + item * targets)[..., None] * channels
            return (flat + torch.arange(channels)).reshape(-1).to(device)

        return _ColumnFold(
            per_element(columns.reshape(-1), slots + 1), per_element(rows, texels + 1),
            offsets, slots + 1, texels + 1,
        )  # fmt: skip


class _AtlasOf(torch.autograd.Function):
    """A ``MipAtlas``'s packed atlas as a function of its levels. Backward: each level's block
    of the atlas's gradient, its border folded back onto its texels: what the backward of
    padding each level and packing them does, sum for sum. Level 0 by ``_fold_border``
    (slices of the largest block); the column of the smaller levels all at once by two flat
    ``index_add``s (``_column_folds``), where ``_fold_border`` would take a dozen operations
    a level."""

    @staticmethod
    def forward(ctx, packed: Tensor, mip: MipAtlas, *levels: Tensor) -> Tensor:
        ctx.mip = mip
        return packed.view_as(packed)

    @staticmethod
    def backward(ctx, grad: Tensor):
        mip, levels = ctx.mip, ctx.mip.levels
        h, w = levels[0].shape[-3:-1]
        block = grad[:, : h + 2, : w + 2]
        # The reverse of the padding: columns first, then rows.
        folded = _fold_border(_fold_border(block, 2, w, mip.boundary), 1, h, mip.boundary)
        grads = [folded if levels[0].dim() == 4 else folded[0]]
        if len(levels) > 1:
            nb, c = grad.shape[0], grad.shape[-1]
            fold = _column_folds(mip.sizes, mip.boundary, grad.device, nb, c)
            source = grad[:, :, mip.origins[1][0] :].reshape(-1)
            by_row = source.new_zeros(nb * fold.slots * c).index_add_(0, fold.columns, source)
            texel = source.new_zeros(nb * fold.texels * c).index_add_(0, fold.rows, by_row)
            texel = texel.view(nb, fold.texels, c)
            for level, offset in zip(levels[1:], fold.offsets, strict=True):
                lh, lw = level.shape[-3:-1]
                g = texel[:, offset : offset + lh * lw].view(nb, lh, lw, c)
                grads.append(g if level.dim() == 4 else g[0])
        return (None, None, *grads)


def _trilinear(mip: MipAtlas, uv: Tensor, uv_da: Tensor) -> Tensor:
    """Bilinear samples of levels floor(LOD) and floor(LOD) + 1, blended linearly in LOD: both
    taps of every sample one grid_sample call on the atlas, with per-sample level constants."""
    levels, boundary = mip.levels, mip.boundary
    h, w, c = levels[0].shape[-3:]
    nb = uv.shape[0] if levels[0].dim() == 4 else 1
    atlas = mip.atlas()

    flat = uv.reshape(nb, 1, -1, 2)
    # Both reductions are the same for every level, thanks to the one-texel borders: wrap
    # reads the wrapped copies for u in [0, 1]; for clamp, u in [0, 1] reaches at most the
    # edge copies, which read as the edge texel with zero uv gradient, and clamping u itself
    # makes the value constant (gradient zero) outside, as for edge clamping.
    flat = _wrap01(flat) if boundary == "wrap" else flat.clamp(0.0, 1.0)
    with torch.no_grad():  # LOD selection is not differentiated (as in nvdiffrast)
        lod = _lod(uv_da.reshape(nb, -1, 4).to(uv.dtype), w, h, len(levels) - 1)
        lo = lod.floor()
        frac = lod - lo
        lo = lo.long()
        taps = torch.stack([lo, (lo + 1).clamp_(max=len(levels) - 1)], dim=1)  # [nb, 2, M]
        blend = torch.stack([1 - frac, frac], dim=1)[:, None]  # [nb, 1, 2, M]
        table = flat.new_tensor(mip.affine)
        k = table.index_select(0, taps.reshape(-1)).view(*taps.shape, 4)  # [nb, 2, M, 4]
    grid = torch.addcmul(k[..., 2:4], flat, k[..., 0:2])  # [nb, 2, M, 2], broadcast over taps
    s = _grid_sample(atlas, grid)  # [nb, C, 2, M]
    # Weighted sum over the two taps: measured faster, forward and backward, than torch.lerp
    # on the unbound halves or an einsum.
    out = (s * blend).sum(2)  # [nb, C, M]
    return out.transpose(1, 2).reshape(*uv.shape[:-1], c)


def texture(
    tex: Tensor,
    uv: Tensor,
    *,
    uv_da: Tensor | None = None,
    filter: str = "linear",
    boundary: str = "wrap",
    mip: list[Tensor] | MipAtlas | None = None,
    max_mip_level: int | None = None,
) -> Tensor:
    """Sample ``tex`` at ``uv``, differentiably in ``tex`` and (except for nearest) in ``uv``.

    Args:
        tex: ``[H, W, C]`` texture shared by all samples, or ``[B, H, W, C]``, one per batch
            item (then ``uv`` is ``[B, ..., 2]``). Row 0 at the top.
        uv: ``[..., 2]`` texture coordinates, (0, 0) at the bottom-left corner of the image,
            (1, 1) at the top-right; cast to ``tex.dtype``. Typically ``[N, 2]`` (a compacted
            list of covered pixels) or ``[B, H, W, 2]``.
        uv_da: ``[..., 4]`` = (du/dx, du/dy, dv/dx, dv/dy) in UV units per screen pixel; only
            for ``"linear-mipmap-linear"``. Not differentiated.
        filter: ``"nearest"``, ``"linear"`` (bilinear) or ``"linear-mipmap-linear"``
            (trilinear): LOD = log2 of the longer of the two pixel-step footprints, in level-0
            texels (OpenGL), clamped to [0, last level]; levels floor(LOD) and floor(LOD) + 1
            sampled bilinearly and blended linearly in LOD.
        boundary: ``"wrap"`` (repeat) or ``"clamp"`` (edge texels), per mip level.
        mip: a pyramid from :func:`build_mipmaps` (``mip[0]`` the base level, normally ``tex``
            itself), to build it once and sample it many times, or a :class:`MipAtlas` of one
            (also packed once, for this ``boundary``); built here when ``None``. Only used by
            the mipmap filter.
        max_mip_level: highest mip level index used (0 = base only); ``None`` for all.

    Returns:
        ``[..., C]`` samples, in ``tex.dtype``. For the filtering modes this is a
        channels-last view of grid_sample's channels-first output (not contiguous): call
        ``.contiguous()`` if a caller needs ``.view``.
    """
    _check(tex, uv, uv_da, filter, boundary)
    uv = uv.to(tex.dtype)
    if filter == "nearest":
        return _nearest(tex, uv, boundary)
    if filter == "linear":
        return _linear(tex, uv, boundary)
    if max_mip_level is not None and max_mip_level < 0:
        raise ValueError(f"max_mip_level must be >= 0, got {max_mip_level}")
    if isinstance(mip, MipAtlas):
        if mip.levels[0].shape != tex.shape or mip.boundary != boundary:
            raise ValueError("mip must be a MipAtlas of tex's pyramid with this boundary")
        if max_mip_level is not None:
            raise ValueError("max_mip_level needs a list of levels, not a MipAtlas")
        return _trilinear(mip, uv, uv_da)
    if mip is None:
        mip = build_mipmaps(tex, None if max_mip_level is None else max_mip_level + 1)
    elif len(mip) == 0 or mip[0].shape != tex.shape:
        raise ValueError("mip must be build_mipmaps(tex): a list whose first level has tex's shape")
    if max_mip_level is not None:
        mip = mip[: max_mip_level + 1]
    return _trilinear(MipAtlas(mip, boundary), uv, uv_da)
