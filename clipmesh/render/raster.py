"""Rasterization and attribute interpolation, differentiable in the vertex positions.

Rasterizing is split in two, as in nvdiffrast. Which triangle covers which pixel is found
without gradients: every triangle's candidate pixels (its screen bounding box) are tested
against its three edges, and a per-pixel minimum over a 64-bit key (depth, then triangle id)
keeps the nearest one, deterministically. Then, for the covered pixels only, the
perspective-correct barycentrics are computed from the clip-space positions in one
differentiable formula, so gradients reach the vertices through u, v and depth (coverage itself
has none: ``antialias`` supplies the silhouette gradients).

Results are kept compact as :class:`Fragments` (one row per covered pixel), which is what the
shading code works on; ``to_rast()`` gives nvdiffrast's dense [B,H,W,4] layout. Conventions
(pixel centres, row 0 at the top, barycentric order) are in docs/RENDERING.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = [
    "Fragments",
    "depth_peel",
    "gather_corners",
    "interpolate",
    "interpolate_derivatives",
    "pixel_coordinates",
    "rasterize",
    "rasterize_fragments",
]

# Candidates (triangle, pixel) tested at once; bounds the temporary memory of one chunk
# (about 60 bytes each) independently of the number of views.
MAX_CANDIDATES = 1 << 22
# log2 of the smallest candidate block side. Triangles a few pixels wide would otherwise
# spread over a dozen block shapes (1x1, 1x2, 2x1, ...), each one more pass of the test's
# two dozen tensor operations; below 4x4 a pass costs more than the candidates it saves.
MIN_BLOCK_LOG2 = 2
_NO_KEY = torch.iinfo(torch.int64).max


@dataclass
class Fragments:
    """The visible surface at each covered pixel of B images of H x W pixels.

    Attributes:
        shape: (B, H, W).
        pixel: [N] int64 flat index ``(b * H + row) * W + column`` of each covered pixel,
            ascending.
        triangle: [N] int64 index of the triangle seen there.
        bary: [N,2] perspective-correct barycentrics (u, v) of vertices 0 and 1 of the
            triangle; vertex 2 has 1 - u - v. Differentiable in the clip positions.
        depth: [N] z/w in [-1, 1], differentiable in the clip positions.
        key: [N] int64 ordering key (depth bits, then triangle id) used by depth peeling.
    """

    shape: tuple[int, int, int]
    pixel: torch.Tensor
    triangle: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor
    key: torch.Tensor

    @property
    def view(self) -> torch.Tensor:
        """[N] int64 index of the image each fragment belongs to."""
        return pixel_coordinates(self.pixel, self.shape[1], self.shape[2])[0]

    def to_rast(self) -> torch.Tensor:
        """Dense [B,H,W,4] (u, v, z/w, triangle id + 1), zeros where nothing is covered."""
        b, h, w = self.shape
        values = torch.cat(
            [self.bary, self.depth[:, None], (self.triangle + 1).to(self.bary.dtype)[:, None]],
            dim=1,
        )
        dense = values.new_zeros(b * h * w, 4).index_copy(0, self.pixel, values)
        return dense.view(b, h, w, 4)

    def scatter(self, values: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
        """Dense [B,H,W,C] image of per-fragment values [N,C], ``fill`` elsewhere."""
        b, h, w = self.shape
        dense = values.new_full((b * h * w, values.shape[-1]), fill)
        return dense.index_copy(0, self.pixel, values).view(b, h, w, -1)


def gather_corners(
    table: torch.Tensor, corners: torch.Tensor, view: torch.Tensor | None = None
) -> torch.Tensor:
    """Rows of ``table`` at triangle corners: [N,3,C] for ``corners`` [N,3] indexing rows of
    ``table`` [V,C], or of its ``view`` [N]-th slice when ``table`` is [B,V,C].

    One ``index_select`` on the flattened table: the same values as advanced indexing
    (``table[view[:, None], corners]``), with a backward of one ``index_add`` (advanced
    indexing's runs a sort under deterministic algorithms).
    """
    if table.dim() == 3:
        corners = corners + view[:, None] * table.shape[1]
        table = table.reshape(-1, table.shape[-1])
    rows = table.index_select(0, corners.reshape(-1))
    return rows.view(*corners.shape, table.shape[-1])


def _ordered_bits(depth: torch.Tensor) -> torch.Tensor:
    """float32 -> int64 whose integer order is the float order (for the depth keys)."""
    bits = depth.to(torch.float32).contiguous().view(torch.int32).to(torch.int64)
    return torch.where(bits >= 0, bits, bits ^ 0x7FFFFFFF)


def _screen(clip: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Clip [B,V,4] -> [B,V,3] (column, row, z/w) in continuous pixel units (centres at
    integers, row 0 at the top)."""
    w = clip[..., 3:4]
    ndc = clip[..., :3] / w
    col = (ndc[..., 0] + 1.0) * (0.5 * width) - 0.5
    row = (1.0 - ndc[..., 1]) * (0.5 * height) - 0.5
    return torch.stack([col, row, ndc[..., 2]], dim=-1)


def rasterize_fragments(
    clip_pos: torch.Tensor,
    tris: torch.Tensor,
    resolution: tuple[int, int] | int,
    *,
    behind: Fragments | None = None,
) -> Fragments:
    """Find the visible triangle at every pixel.

    Args:
        clip_pos: [B,V,4] clip-space vertex positions, or [V,4] shared by all views.
        tris: [F,3] integer triangle indices.
        resolution: (H, W) or one int for square images.
        behind: the previous layer, for depth peeling: only surfaces strictly behind it (in
            the order of depth, then triangle id) are considered. :func:`depth_peel` makes
            several layers at once for less work.

    Returns:
        The fragments (see :class:`Fragments`).

    Near plane: a triangle with any vertex in front of the near plane (clip z < -w) is not
    drawn at all (no clipping); triangles are drawn from both sides (no culling). A pixel
    centre exactly on an edge shared by two triangles belongs to exactly one of them (the one
    whose inside lies toward +x, or toward +y for horizontal edges), so closed meshes have no
    cracks and no double coverage.
    """
    return depth_peel(clip_pos, tris, resolution, layers=1, behind=behind)[0]


def depth_peel(
    clip_pos: torch.Tensor,
    tris: torch.Tensor,
    resolution: tuple[int, int] | int,
    layers: int = 2,
    *,
    behind: Fragments | None = None,
) -> list[Fragments]:
    """The first ``layers`` surfaces at every pixel, nearest first (depth peeling).

    Layer i+1 holds, per pixel, the nearest surface strictly behind layer i's (in the order of
    depth, then triangle id, so coincident surfaces are peeled one at a time). The pixel tests
    run once for all layers. Arguments and rules as :func:`rasterize_fragments`.
    """
    clip_pos, tris, (height, width) = _check(clip_pos, tris, resolution)
    n_views = clip_pos.shape[0]
    size = n_views * height * width
    with torch.no_grad():
        pixel, key = _covering_candidates(clip_pos.detach(), tris, height, width)
        floor = None
        if behind is not None:
            if tuple(behind.shape) != (n_views, height, width):
                raise ValueError(
                    f"behind has shape {behind.shape}, expected {(n_views, height, width)}"
                )
            floor = key.new_full((size,), _NO_KEY).index_copy_(0, behind.pixel, behind.key)
    result = []
    for _ in range(layers):
        with torch.no_grad():
            if floor is not None:
                # Candidates in front of the floor drop out as _NO_KEY, not by compaction
                # (which would make a GPU wait once a layer).
                key = torch.where(key > floor[pixel], key, _NO_KEY)
            nearest = key.new_full((size,), _NO_KEY).scatter_reduce_(0, pixel, key, reduce="amin")
            covered = torch.nonzero(nearest != _NO_KEY).squeeze(1)
            layer_key = nearest[covered]
            floor = nearest  # uncovered pixels hold _NO_KEY: nothing lies behind them
        triangle = layer_key & 0xFFFFFFFF
        bary, depth = _barycentrics(clip_pos, tris, covered, triangle, height, width)
        result.append(
            Fragments((n_views, height, width), covered, triangle, bary, depth, layer_key)
        )
    return result


def rasterize(
    clip_pos: torch.Tensor,
    tris: torch.Tensor,
    resolution: tuple[int, int] | int,
    *,
    behind: Fragments | None = None,
) -> torch.Tensor:
    """nvdiffrast-style dense output of :func:`rasterize_fragments`: [B,H,W,4] holding
    (u, v, z/w, triangle id + 1), 0 in the last channel where nothing is covered."""
    return rasterize_fragments(clip_pos, tris, resolution, behind=behind).to_rast()


def _check(clip_pos, tris, resolution):
    if clip_pos.dim() == 2:
        clip_pos = clip_pos[None]
    if clip_pos.dim() != 3 or clip_pos.shape[-1] != 4:
        raise ValueError(f"clip_pos must be [B,V,4] or [V,4], got {tuple(clip_pos.shape)}")
    if not clip_pos.is_floating_point():
        raise ValueError(f"clip_pos must be floating point, got {clip_pos.dtype}")
    if tris.dim() != 2 or tris.shape[1] != 3:
        raise ValueError(f"tris must be [F,3], got {tuple(tris.shape)}")
    height, width = (resolution, resolution) if isinstance(resolution, int) else resolution
    if height <= 0 or width <= 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    return clip_pos, tris.to(device=clip_pos.device, dtype=torch.int64), (int(height), int(width))


def _covering_candidates(
    clip: torch.Tensor, tris: torch.Tensor, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every (pixel, key) where a drawable triangle covers a pixel centre.

    Returns flat pixel indices [M] and keys [M] (ordered depth bits << 32 | triangle id).

    Pairs (view, triangle) are grouped by the size of their bounding box, rounded up to
    powers of two of at least 2**MIN_BLOCK_LOG2; within a group each pair tests a dense block
    of candidate pixels, so the per-pair coefficients broadcast instead of being gathered per
    candidate (the memory traffic that dominates on a CPU).
    """
    n_tris, device = tris.shape[0], clip.device
    setup = _triangle_setup(clip, tris, height, width)
    pairs = torch.nonzero(setup.count).squeeze(1)  # drawable (view, triangle) pairs
    pixels, keys = [], []
    if pairs.numel() == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        return empty, empty
    packed = setup.packed[pairs]
    rows_log2 = _ceil_log2(packed[:, 15].long()).clamp_min(MIN_BLOCK_LOG2)
    group = rows_log2 * 32 + _ceil_log2(packed[:, 14].long()).clamp_min(MIN_BLOCK_LOG2)
    order = torch.argsort(group)
    group_ids, group_sizes = torch.unique_consecutive(group[order], return_counts=True)
    start = 0
    for gid, size in zip(group_ids.tolist(), group_sizes.tolist(), strict=True):
        members = order[start : start + size]
        start += size
        block_h, block_w = 1 << (gid // 32), 1 << (gid % 32)
        chunk = max(1, MAX_CANDIDATES // (block_h * block_w))
        for first in range(0, size, chunk):
            sel = members[first : first + chunk]
            pixel, key = _test_block(
                packed[sel], pairs[sel], block_h, block_w, n_tris, height, width
            )
            pixels.append(pixel)
            keys.append(key)
    return torch.cat(pixels), torch.cat(keys)


def _ceil_log2(n: torch.Tensor) -> torch.Tensor:
    """ceil(log2(n)) for n >= 1, exactly, as int64."""
    k = torch.frexp((n - 1).clamp_min(0).to(torch.float64))[1].long()
    return torch.where(n <= 1, 0, k)


def _test_block(
    p: torch.Tensor,
    pair: torch.Tensor,
    block_h: int,
    block_w: int,
    n_tris: int,
    height: int,
    width: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Test a [block_h, block_w] block of pixels from each pair's bounding-box corner.

    Args:
        p: [P,17] packed setup of the pairs (see ``_Setup``); pair: [P] their flat indices.

    Returns:
        Flat pixel indices and keys of the covered candidates.
    """
    dx = torch.arange(block_w, device=p.device, dtype=p.dtype)
    dy = torch.arange(block_h, device=p.device, dtype=p.dtype)[:, None]
    per_pair = p.t()[:, :, None, None]  # [17,P,1,1]: each setup column broadcast over a block
    col = per_pair[12] + dx  # [P,1,bw]
    row = per_pair[13] + dy  # [P,bh,1]
    inside = (dx < per_pair[14]) & (dy < per_pair[15])  # [P,bh,bw]
    edge = torch.arange(3, device=p.device)[:, None, None, None]
    owns = ((per_pair[16].long() >> edge) & 1).bool()  # [3,P,1,1]: edge k owns its centres
    for k in range(3):
        # Written out the same way for every triangle: shared edges round identically.
        e = per_pair[3 * k] * col + per_pair[3 * k + 1] * row
        e = e + per_pair[3 * k + 2]
        inside &= (e > 0) | ((e == 0) & owns[k])
    which, y, x = torch.nonzero(inside, as_tuple=True)
    q = p[which]
    px, py = q[:, 12] + x.to(p.dtype), q[:, 13] + y.to(p.dtype)
    depth = q[:, 9] * px + q[:, 10] * py + q[:, 11]
    flat = pair[which]
    view = torch.div(flat, n_tris, rounding_mode="floor")
    pixel = (view * height + py.long()) * width + px.long()
    return pixel, (_ordered_bits(depth) << 32) | (flat - view * n_tris)


@dataclass
class _Setup:
    """Per (view, triangle) pair, flattened to [B*F]: what the candidate test needs.

    ``packed`` [P,17] float: edge k's (A, B, C) in columns 3k..3k+2 (E_k = A x + B y + C,
    positive inside), the depth plane (A, B, C) in 9..11, the bounding box's first column and
    row and its numbers of columns and rows in 12..15, and in 16 the bits saying which edges
    own the pixel centres lying exactly on them. Small integers are exact in float32.
    """

    count: torch.Tensor  # [P] int64 pixels in the clamped bounding box (0: not drawn)
    packed: torch.Tensor


def _triangle_setup(clip: torch.Tensor, tris: torch.Tensor, height: int, width: int) -> _Setup:
    screen = _screen(clip, height, width)  # [B,V,3]
    # Edge k runs from corner k to corner k+1. It is evaluated in a canonical direction (from
    # its smaller vertex index to its larger) and the sign applied afterwards, so that two
    # triangles sharing an edge compute exactly opposite values: no cracks, no overlaps.
    nxt = tris.roll(-1, dims=1)
    lo, hi = screen[:, torch.minimum(tris, nxt)], screen[:, torch.maximum(tris, nxt)]
    flip = torch.where(tris < nxt, 1.0, -1.0).to(screen.dtype)  # [F,3]
    dx, dy = hi[..., 0] - lo[..., 0], hi[..., 1] - lo[..., 1]
    coeff = torch.stack([-dy, dx, dy * lo[..., 0] - dx * lo[..., 1]], dim=-1) * flip[..., None]

    corner = screen[:, tris]  # [B,F,3 corners,3]
    opposite = corner.roll(-2, dims=2)  # corner k+2 faces edge k
    area = (
        coeff[..., 0, 0] * opposite[..., 0, 0]
        + coeff[..., 0, 1] * opposite[..., 0, 1]
        + coeff[..., 0, 2]
    )
    coeff = coeff * torch.sign(area)[..., None, None]  # now positive inside, either winding
    owns = (coeff[..., 0] > 0) | ((coeff[..., 0] == 0) & (coeff[..., 1] > 0))
    safe_area = torch.where(area == 0, torch.ones_like(area), area).abs()
    plane = (coeff * (opposite[..., 2] / safe_area[..., None])[..., None]).sum(dim=2)

    w, zc = clip[..., 3][:, tris], clip[..., 2][:, tris]
    drawable = (area != 0) & torch.isfinite(area) & (w > 0).all(-1) & (zc >= -w).all(-1)
    col0 = corner[..., 0].amin(-1).ceil().clamp(0, width)
    col1 = corner[..., 0].amax(-1).floor().clamp(-1, width - 1)
    row0 = corner[..., 1].amin(-1).ceil().clamp(0, height)
    row1 = corner[..., 1].amax(-1).floor().clamp(-1, height - 1)
    drawable &= torch.isfinite(corner[..., :2]).all(-1).all(-1)
    ncols = torch.where(drawable, col1 - col0 + 1, 0).clamp_min(0).long()
    nrows = torch.where(drawable, row1 - row0 + 1, 0).clamp_min(0).long()
    flat = clip.shape[0] * tris.shape[0]
    owner_bits = (owns.long() * torch.tensor([1, 2, 4], device=owns.device)).sum(-1)
    packed = torch.cat(
        [
            coeff.reshape(*coeff.shape[:2], 9),
            plane,
            torch.stack(
                [col0, row0, ncols.to(col0.dtype), nrows.to(col0.dtype), owner_bits.to(col0.dtype)],
                dim=-1,
            ),
        ],
        dim=-1,
    )
    return _Setup(count=(ncols * nrows).reshape(flat), packed=packed.reshape(flat, 17))


def pixel_coordinates(
    pixel: torch.Tensor, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Split flat pixel indices [N] into (view, row, column), each [N] int64."""
    view = torch.div(pixel, height * width, rounding_mode="floor")
    rest = pixel - view * (height * width)
    row = torch.div(rest, width, rounding_mode="floor")
    return view, row, rest - row * width


def _barycentrics(
    clip: torch.Tensor,
    tris: torch.Tensor,
    pixel: torch.Tensor,
    triangle: torch.Tensor,
    height: int,
    width: int,
    shift: tuple[float, float] = (0.0, 0.0),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Perspective-correct barycentrics [N,2] and z/w [N] at pixel centres, differentiable.

    The point sum_i l_i P_i (sum l_i = 1) projects onto NDC (x, y) exactly when
    sum_i l_i (X_i - x W_i) = 0 and sum_i l_i (Y_i - y W_i) = 0, so l is the normalised cross
    product of those two 3-vectors: no division by w per vertex, no screen-space detour.
    """
    view, row, col = pixel_coordinates(pixel, height, width)
    x = (2.0 * (col.to(clip.dtype) + shift[0]) + 1.0) / width - 1.0
    y = 1.0 - (2.0 * (row.to(clip.dtype) + shift[1]) + 1.0) / height
    verts = tris[triangle]  # [N,3]
    cx, cy, cz, cw = gather_corners(clip, verts, view).unbind(-1)  # [N,3] each
    a = cx - x[:, None] * cw
    b = cy - y[:, None] * cw
    lam = torch.linalg.cross(a, b, dim=-1)
    lam = lam / lam.sum(dim=-1, keepdim=True)
    depth = (lam * cz).sum(-1) / (lam * cw).sum(-1)
    return lam[:, :2], depth


def interpolate(
    attr: torch.Tensor,
    frags: Fragments,
    tris: torch.Tensor,
) -> torch.Tensor:
    """Interpolate attributes [V,C] (or per view [B,V,C]) to the fragments: [N,C].

    ``tris`` [F,3] indexes ``attr`` for every triangle corner: the mesh's own faces for
    per-vertex attributes, or a separate index (such as UV faces) for per-corner attributes.
    Differentiable in ``attr`` and, through the barycentrics, in the clip positions.
    """
    corners = tris.to(device=attr.device, dtype=torch.int64)[frags.triangle]  # [N,3]
    view = frags.view if attr.dim() == 3 else None
    return _combine(gather_corners(attr, corners, view), frags.bary)


def _combine(values: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
    """sum_i l_i values_i for corner values [N,3,C] and barycentrics (u, v) [N,2].

    Barycentrics and corners 0 and 1 are taken apart with ``split``/``unbind`` (a backward of
    one concatenation each) rather than by indexing (a zero-filled full-size gradient per
    index). Corner 2 is indexed at each of its three uses: its three gradients then add up in
    the order their indexing did, which is part of the pinned results.
    """
    u, v = bary.split(1, dim=1)
    v0, v1, _ = values.unbind(1)
    return values[:, 2] + u * (v0 - values[:, 2]) + v * (v1 - values[:, 2])


def interpolate_derivatives(
    attr: torch.Tensor,
    frags: Fragments,
    attr_tris: torch.Tensor,
    clip_pos: torch.Tensor,
    tris: torch.Tensor,
) -> torch.Tensor:
    """Screen-space derivatives of interpolated attributes, per fragment: [N, 2C].

    For each channel c: (d attr_c / dx, d attr_c / dy), x one pixel to the right and y one
    pixel down, as differences over one pixel on the fragment's own triangle (exact for
    attributes linear on it, as UVs are). For C = 2 UVs the layout (du/dx, du/dy, dv/dx,
    dv/dy) is what ``texture`` takes as ``uv_da`` to choose mip levels. Not differentiable.

    Args:
        attr: [V_a,C] attribute values; attr_tris: [F,3] their index per triangle corner.
        frags: the fragments; clip_pos and tris: what they were rasterized from.
    """
    if attr.dim() != 2:
        raise ValueError(f"attr must be [V,C], got {tuple(attr.shape)}")
    with torch.no_grad():
        clip_pos, tris, _ = _check(clip_pos, tris, frags.shape[1:])
        _, height, width = frags.shape
        corner = attr_tris.to(device=attr.device, dtype=torch.int64)[frags.triangle]
        values = attr.detach()[corner]  # [N,3,C]
        base = _combine(values, frags.bary.detach())
        steps = []
        for shift in ((1.0, 0.0), (0.0, 1.0)):
            bary, _ = _barycentrics(
                clip_pos.detach(), tris, frags.pixel, frags.triangle, height, width, shift
            )
            steps.append(_combine(values, bary) - base)
        return torch.stack(steps, dim=-1).reshape(len(base), 2 * values.shape[-1])
