"""The bake margin and unseen-texel fill of an optimized map.

An optimized map starts as noise; the texels no view ever saw keep it, and so do the texels
outside every UV island, which no surface samples directly but which an engine's mip levels
and bilinear taps at island edges mix in. ``TexelFill`` replaces every texel that holds no
trustworthy value:

1. Inside the islands, texels that are not ``valid`` (no gradient ever reached them) get the
   colour of the valid texels around them (``pull_push``).
2. Outside the islands, within ``margin`` texels (square dilation, as Blender's bake margin),
   each texel copies the surface it continues: beside a seam, the island across the seam at
   the corresponding point (``seams.across_seam``, sampled bilinearly), so the two sides of a
   seam hold the same colour within the margin and mip levels stay continuous; beside a mesh
   boundary edge, its nearest island texel (plain dilation).
3. Texels further out get a pull-push fill of everything above, so no texel keeps the start.

Everything that depends only on the UVs and the map size is computed once (``build``); a call
is two pull-push passes and one gather.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from .islands import chunk_runs, texel_centres, to_texel, uv_coverage, uv_islands, work_dtype
from .pull_push import pull_push
from .seams import UVBoundary, across_seam, uv_boundary

__all__ = ["MARGIN_AT_1024", "TexelFill", "margin_width", "nearest_edges", "nearest_texels"]

#: Blender's default bake margin, in texels of a 1024^2 map.
MARGIN_AT_1024 = 16

_NO_KEY = torch.iinfo(torch.int64).max


def margin_width(side: int) -> int:
    """The margin in texels for a map whose longer side is ``side``: Blender's 16 at 1024,
    scaled with the side (8 at 512, 32 at 2048), at least 1."""
    return max(1, round(MARGIN_AT_1024 * side / 1024))


def nearest_texels(labels: Tensor, targets: Tensor, wanted: Tensor, radius: int) -> Tensor:
    """For each target texel, the nearest texel of its wanted island.

    Args:
        labels: [H,W] int64, each texel's island (-1: outside every island).
        targets: [N] int64 flat texel indices.
        wanted: [N] int64, the island each target looks for; -1 takes any island.
        radius: how far to look, in texels.

    Returns:
        [N] int64 flat indices (Euclidean nearest at texel centres; ties to the first offset in
        (distance, row, column) order), -1 where none lies within ``radius``. Offsets are tried
        nearest first and each target keeps its first hit, so the work is the targets times
        the offsets out to their own answer.
    """
    h, w = labels.shape
    device = labels.device
    flat = labels.reshape(-1)
    found_at = torch.full_like(targets, -1)
    todo = torch.arange(len(targets), device=device)
    r = torch.arange(-radius, radius + 1, device=device)
    dy, dx = (t.reshape(-1) for t in torch.meshgrid(r, r, indexing="ij"))
    d2 = dy * dy + dx * dx
    keep = (d2 > 0) & (d2 <= radius * radius)
    dy, dx, d2 = dy[keep], dx[keep], d2[keep]
    side = 2 * radius + 1
    order = torch.argsort(d2 * side * side + (dy + radius) * side + (dx + radius))
    dy, dx, d2 = dy[order], dx[order], d2[order]
    # Offsets at one distance form a ring, tried together; one compaction per ring.
    _, ring_sizes = torch.unique_consecutive(d2, return_counts=True)
    for ring in torch.split(torch.stack([dy, dx], 1), ring_sizes.tolist()):
        if len(todo) == 0:
            break
        texel = targets[todo]
        rr = (texel // w)[:, None] + ring[:, 0]  # [U,R]
        cc = (texel % w)[:, None] + ring[:, 1]
        inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        cand = rr.clamp(0, h - 1) * w + cc.clamp(0, w - 1)
        label = flat[cand]
        want = wanted[todo, None]
        hit = inside & (label >= 0) & ((label == want) | (want < 0))
        found = hit.any(1)
        first = hit.to(torch.uint8).argmax(1)  # the first hit in ring order
        found_at[todo[found]] = cand.gather(1, first[:, None]).squeeze(1)[found]
        todo = todo[~found]
    return found_at


def _segment_distance2(p: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """[N] squared distance from points p [N,2] to segments (a, b) [N,2] (a == b: a point)."""
    ab, ap = b - a, p - a
    t = ((ap * ab).sum(1) / (ab * ab).sum(1).clamp_min(torch.finfo(ab.dtype).tiny)).clamp(0, 1)
    return (ap - t[:, None] * ab).square().sum(1)


def nearest_edges(
    boundary: UVBoundary,
    targets: Tensor,
    height: int,
    width: int,
    reach: float,
    *,
    max_candidates: int = 1 << 22,
) -> Tensor:
    """[H*W] int64: for each texel of ``targets`` [H,W] bool, the row of ``boundary`` whose
    edge passes nearest its centre (Euclidean, in texels), among those within ``reach``
    texels; -1 elsewhere and where none is that near.

    Each edge visits the texels of its bounding box grown by ``reach``; a per-texel minimum
    of a 64-bit key (the distance's float bits, then the row) picks the nearest,
    deterministically."""
    dtype = work_dtype(targets.device)
    device = targets.device
    ends = to_texel(boundary.uv.to(dtype), height, width)  # [E,2,2] texel space
    low = (ends.amin(1) - reach).ceil()
    high = (ends.amax(1) + reach).floor()
    x0 = low[:, 0].clamp_min(0).long()
    y0 = low[:, 1].clamp_min(0).long()
    nx = (high[:, 0].clamp_max(width - 1).long() - x0 + 1).clamp_min(0)
    ny = (high[:, 1].clamp_max(height - 1).long() - y0 + 1).clamp_min(0)
    counts = nx * ny
    best = torch.full((height * width,), _NO_KEY, dtype=torch.int64, device=device)
    flat_targets = targets.reshape(-1)
    for ids in chunk_runs(counts, max_candidates):
        n = counts[ids]
        edge = torch.repeat_interleave(ids, n)
        start = torch.cumsum(n, 0) - n
        local = torch.arange(len(edge), device=device) - torch.repeat_interleave(start, n)
        texel = (y0[edge] + local // nx[edge]) * width + x0[edge] + local % nx[edge]
        wanted = flat_targets[texel]
        edge, texel = edge[wanted], texel[wanted]
        centre = torch.stack([texel % width, texel // width], 1).to(dtype)
        d2 = _segment_distance2(centre, ends[edge, 0], ends[edge, 1]).float()
        near = d2 <= reach * reach
        # Non-negative float32 bits order as the floats do.
        key = (d2[near].view(torch.int32).to(torch.int64) << 32) | edge[near]
        best.scatter_reduce_(0, texel[near], key, "amin")
    return torch.where(best == _NO_KEY, -1, best & 0xFFFFFFFF)


@dataclass(frozen=True)
class TexelFill:
    """The precomputed fill of one object's maps of one size (see the module docstring).

    Attributes:
        island: [H,W] bool, texels whose centre lies in some UV triangle.
        band: [H,W] bool, the islands and their margin (everything the gather sets).
        margin: the margin's width in texels.
        target: [M] int64 flat indices of the margin texels.
        source: [M,4] int64 flat indices of the island texels each one reads.
        weight: [M,4] their weights (float32, summing to 1): bilinear taps on the island
            across a seam, (1, 0, 0, 0) for plain dilation.
        across: [M] bool, the margin texel reads across a seam.
    """

    island: Tensor
    band: Tensor
    margin: int
    target: Tensor
    source: Tensor
    weight: Tensor
    across: Tensor

    @classmethod
    def build(
        cls,
        faces: Tensor,
        uvs: Tensor,
        uv_faces: Tensor,
        height: int,
        width: int,
        margin: int | None = None,
    ) -> TexelFill:
        """The fill of [H,W] maps of a mesh, on the device of ``uvs``.

        Args:
            faces: [F,3] vertex indices (which edges are shared); uvs: [T,2];
                uv_faces: [F,3] indices into uvs.
            height, width: the map size in texels.
            margin: the margin in texels; ``margin_width(max(height, width))`` by default.
        """
        device = uvs.device
        faces = faces.to(device=device, dtype=torch.int64)
        uv_faces = uv_faces.to(device=device, dtype=torch.int64)
        margin = margin_width(max(height, width)) if margin is None else int(margin)
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        face = uv_coverage(uvs, uv_faces, height, width)[0].reshape(-1)
        island = (face >= 0).view(height, width)
        chart = uv_islands(uvs, uv_faces)  # [F]
        labels = torch.where(face >= 0, chart[face.clamp_min(0)], -1).view(height, width)
        band = _dilate(island, margin)
        in_margin = band & ~island
        target = torch.nonzero(in_margin.reshape(-1)).squeeze(1)
        boundary = uv_boundary(faces, uvs, uv_faces)
        # A margin texel's nearest island texel is at most sqrt(2) margin away (square
        # dilation), and the island's edge lies between them; one texel of slack.
        reach = math.sqrt(2.0) * margin + 1.0
        edge = torch.full_like(target, -1)
        if len(target) and len(boundary.face):
            edge = nearest_edges(boundary, in_margin, height, width, reach)[target]
        own = _dilation_sources(labels, target, chart, boundary, edge, math.ceil(reach) + 1)
        source = own[:, None].repeat(1, 4)
        weight = torch.zeros(len(target), 4, device=device)
        weight[:, 0] = 1.0
        across = torch.zeros_like(edge, dtype=torch.bool)
        if len(boundary.face):
            across = (edge >= 0) & boundary.twin[edge.clamp_min(0)]
        rows = torch.nonzero(across).squeeze(1)
        if len(rows):
            taps, tap_weights = _across_seam_taps(labels, target[rows], chart, boundary, edge[rows])
            usable = tap_weights.sum(1) > 0
            across[rows[~usable]] = False  # nothing of the twin's island there: plain dilation
            rows, taps, tap_weights = rows[usable], taps[usable], tap_weights[usable]
            source[rows] = torch.where(tap_weights > 0, taps, own[rows, None])
            weight[rows] = tap_weights.float()
        return cls(island, band, margin, target, source, weight, across)

    def __call__(self, tex: Tensor, valid: Tensor | None = None) -> Tensor:
        """The filled map.

        Args:
            tex: [H,W,C] map (colours, or normals in whichever form, as long as it is the
                same every call: the fill only takes convex combinations of texels).
            valid: [H,W] bool, the texels to trust inside the islands (the ones some
                gradient reached); None trusts all of them.

        Returns:
            [H,W,C]: ``tex`` at valid island texels (bit for bit), filled everywhere else.
        """
        h, w, c = tex.shape
        if self.island.shape != (h, w):
            raise ValueError(f"this fill is for {tuple(self.island.shape)} maps, got {(h, w)}")
        x = tex
        if valid is not None:
            x = torch.where(self.island[..., None], pull_push(tex, self.island & valid), tex)
        flat = x.reshape(-1, c)
        taps = flat.index_select(0, self.source.reshape(-1)).view(*self.source.shape, c)
        margin = torch.bmm(self.weight.to(tex.dtype)[:, None], taps)[:, 0]  # [M,C]
        x = flat.index_copy(0, self.target, margin).view(h, w, c)
        return pull_push(x, self.band)


def _dilation_sources(
    labels: Tensor, target: Tensor, chart: Tensor, boundary: UVBoundary, edge: Tensor, radius: int
) -> Tensor:
    """[M] int64: the texel each margin texel ``target`` [M] copies by plain dilation. Each
    continues the island of its nearest edge (``edge`` [M], rows of ``boundary``, -1 for
    none): that island's nearest texel, not another island's that happens to be nearer in a
    tight atlas; any island's nearest where its own has none within ``radius``."""
    home = torch.full_like(target, -1)
    if len(boundary.face):
        home = torch.where(edge >= 0, chart[boundary.face[edge.clamp_min(0)]], -1)
    own = nearest_texels(labels, target, home, radius)
    lost = own < 0
    own[lost] = nearest_texels(labels, target[lost], torch.full_like(own[lost], -1), radius)
    return own


def _across_seam_taps(
    labels: Tensor, target: Tensor, chart: Tensor, boundary: UVBoundary, edge: Tensor
) -> tuple[Tensor, Tensor]:
    """The bilinear taps [N,4] (flat texel indices) and weights [N,4] with which margin
    texels ``target`` [N] read the island across their seam edges ``edge`` [N]: at the
    texel centre carried across by ``seams.across_seam``, from the twin's island only (a tap
    outside it, or on another island packed beside it, gets weight 0, the others are
    renormalized); all-zero rows where no tap lies on the twin's island."""
    h, w = labels.shape
    device = labels.device
    centres = texel_centres(h, w, device, work_dtype(device)).reshape(-1, 2)
    there = to_texel(across_seam(boundary, edge, centres[target]), h, w)
    taps, weights = _bilinear_taps(there, h, w)
    twin_chart = chart[boundary.twin_face[edge]]
    weights = weights * (labels.reshape(-1)[taps] == twin_chart[:, None])
    total = weights.sum(1, keepdim=True)
    return taps, torch.where(total > 0, weights / total.clamp_min(1e-30), 0.0)


def _dilate(mask: Tensor, n: int) -> Tensor:
    """[H,W] bool grown by n texels in the chessboard metric: a (2n + 1)^2 square, applied as
    a row pass and a column pass (separable, so 2 (2n + 1) instead of (2n + 1)^2 reads)."""
    x = mask[None, None].to(torch.float32)
    x = F.max_pool2d(x, (1, 2 * n + 1), stride=1, padding=(0, n))
    x = F.max_pool2d(x, (2 * n + 1, 1), stride=1, padding=(n, 0))
    return x[0, 0] > 0


def _bilinear_taps(points: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """[N,2] continuous texel positions (x, y) -> the [N,4] flat indices and [N,4] weights of
    their bilinear taps, clamped to the map (edge texels repeat, as a clamp sampler)."""
    base = points.floor()
    frac = points - base
    x0, y0 = base[:, 0].long(), base[:, 1].long()
    fx, fy = frac[:, 0], frac[:, 1]
    xs = torch.stack([x0, x0 + 1, x0, x0 + 1], 1).clamp(0, width - 1)
    ys = torch.stack([y0, y0, y0 + 1, y0 + 1], 1).clamp(0, height - 1)
    weights = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    return ys * width + xs, weights
