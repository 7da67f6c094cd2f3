"""Which texels of a map lie on the mesh: the UV triangles rasterized at texel centres.

Conventions (docs/RENDERING.md): a map is ``[H, W, C]`` with row 0 at the top; UV (0, 0) is
the bottom-left corner of the image, so texel (row i, column j) has its centre at
``u = (j + 0.5) / W``, ``v = 1 - (i + 0.5) / H``, and UV (u, v) lies at the continuous texel
position ``x = u W - 0.5`` (column), ``y = (1 - v) H - 0.5`` (row).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["island_mask", "texel_centres", "to_texel", "uv_coverage", "uv_islands"]

# (triangle, texel) candidates tested at once: bounds one chunk's temporary memory (some
# 100 bytes each) whatever the map size and triangle count.
MAX_CANDIDATES = 1 << 22


def work_dtype(device: torch.device) -> torch.dtype:
    """float64 for the inside tests and the precomputed lookups where the device has it (MPS
    has no float64): texel positions up to 4096 keep ~1e-12 texel of precision, so coverage
    does not depend on rounding except for centres on an edge to the last bit."""
    return torch.float32 if device.type == "mps" else torch.float64


def texel_centres(
    height: int, width: int, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float64
) -> Tensor:
    """[H,W,2] UV of every texel centre: ``((j + 0.5) / W, 1 - (i + 0.5) / H)``."""
    rows = torch.arange(height, device=device, dtype=dtype)
    cols = torch.arange(width, device=device, dtype=dtype)
    u = ((cols + 0.5) / width).expand(height, width)
    v = (1.0 - (rows + 0.5) / height)[:, None].expand(height, width)
    return torch.stack([u, v], dim=-1)


def to_texel(uv: Tensor, height: int, width: int) -> Tensor:
    """[..., 2] UV -> [..., 2] continuous texel position (x = column, y = row), texel
    centres at integers."""
    return torch.stack([uv[..., 0] * width - 0.5, (1.0 - uv[..., 1]) * height - 0.5], dim=-1)


def _barycentrics(corners: Tensor, points: Tensor) -> Tensor:
    """[N,3,2] triangle corners and [N,2] points (same units) -> [N,3] barycentrics; NaN or
    inf rows for degenerate (zero-area) triangles, which no inside test then accepts."""
    a, b, c = corners.unbind(1)
    e1, e2, d = b - a, c - a, points - a
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    w1 = (d[:, 0] * e2[:, 1] - d[:, 1] * e2[:, 0]) / area
    w2 = (e1[:, 0] * d[:, 1] - e1[:, 1] * d[:, 0]) / area
    return torch.stack([1.0 - w1 - w2, w1, w2], dim=1)


def uv_coverage(
    uvs: Tensor, uv_faces: Tensor, height: int, width: int, *, max_candidates: int = MAX_CANDIDATES
) -> tuple[Tensor, Tensor]:
    """The UV triangle under every texel centre, and the centre's barycentrics in it.

    Each triangle's candidate texels are those of its bounding box in texel space; a centre is
    covered when its three barycentrics are >= 0 (edges included, so a centre on an edge shared
    in UV belongs to both faces and a closed chart has no cracks). Where triangles overlap in
    UV, the one of largest index wins (deterministic; any choice is as good).

    Args:
        uvs: [T,2] UV points; uv_faces: [F,3] indices into them (int64).
        height, width: the map size in texels.
        max_candidates: (triangle, texel) pairs tested per chunk.

    Returns:
        face [H,W] int64, the covering triangle or -1; bary [H,W,3] (float64, float32 on MPS),
        the centre's barycentrics in it, 0 where uncovered.
    """
    device = uvs.device
    dtype = work_dtype(device)
    faces = uv_faces.to(device=device, dtype=torch.int64)
    corners = to_texel(uvs.to(dtype)[faces], height, width)  # [F,3,2] texel space
    low, high = corners.amin(1), corners.amax(1)
    x0 = low[:, 0].ceil().clamp_min(0).long()
    y0 = low[:, 1].ceil().clamp_min(0).long()
    nx = (high[:, 0].floor().clamp_max(width - 1).long() - x0 + 1).clamp_min(0)
    ny = (high[:, 1].floor().clamp_max(height - 1).long() - y0 + 1).clamp_min(0)
    counts = nx * ny
    best = torch.full((height * width,), -1, dtype=torch.int64, device=device)
    for ids in chunk_runs(counts, max_candidates):
        n = counts[ids]
        tri = torch.repeat_interleave(ids, n)
        start = torch.cumsum(n, 0) - n
        local = torch.arange(len(tri), device=device) - torch.repeat_interleave(start, n)
        col = x0[tri] + local % nx[tri]
        row = y0[tri] + local // nx[tri]
        centre = torch.stack([col, row], dim=1).to(dtype)
        inside = (_barycentrics(corners[tri], centre) >= 0).all(1)
        best.scatter_reduce_(0, (row * width + col)[inside], tri[inside], "amax")
    face = best.view(height, width)
    bary = torch.zeros(height * width, 3, dtype=dtype, device=device)
    covered = torch.nonzero(best >= 0).squeeze(1)
    if len(covered):
        centre = torch.stack([covered % width, covered // width], dim=1).to(dtype)
        bary[covered] = _barycentrics(corners[best[covered]], centre)
    return face, bary.view(height, width, 3)


def island_mask(uvs: Tensor, uv_faces: Tensor, height: int, width: int) -> Tensor:
    """[H,W] bool: texels whose centre lies in some UV triangle (``uv_coverage``)."""
    return uv_coverage(uvs, uv_faces, height, width)[0] >= 0


def uv_islands(uvs: Tensor, uv_faces: Tensor) -> Tensor:
    """[F] int64: the UV island of each face, named by its smallest face index. Faces are in
    one island when a chain of edges shared in UV space (the same two UV coordinates, whatever
    the indices) joins them; a shared corner alone does not join (as Blender's islands).

    Connected components by hooking and pointer jumping: each round hooks every root to the
    smallest root across an edge, then compresses the paths; a few rounds for any layout.
    """
    faces = uv_faces.to(torch.int64)
    n = len(faces)
    parent = torch.arange(n, device=faces.device)
    if n == 0:
        return parent
    _, point = torch.unique(uvs, dim=0, return_inverse=True)  # one index per coordinate
    corners = point[faces]
    start, end = corners.reshape(-1), corners.roll(-1, dims=1).reshape(-1)
    key, order = torch.sort(torch.minimum(start, end) * len(uvs) + torch.maximum(start, end))
    pair = torch.nonzero(key[1:] == key[:-1]).squeeze(1)
    a, b = order[pair] // 3, order[pair + 1] // 3
    while True:
        pa, pb = parent[a], parent[b]
        if bool((pa == pb).all()):
            return parent
        parent.scatter_reduce_(0, torch.maximum(pa, pb), torch.minimum(pa, pb), "amin")
        while True:
            jumped = parent[parent]
            if bool((jumped == parent).all()):
                break
            parent = jumped


def chunk_runs(counts: Tensor, budget: int) -> list[Tensor]:
    """Consecutive runs of indices into ``counts`` [N] whose counts sum to less than twice
    ``budget`` (or a run of one larger count); empty counts are left out. One host read (this
    is set-up work, done once per map)."""
    keep = torch.nonzero(counts > 0).squeeze(1)
    if len(keep) == 0:
        return []
    total = torch.cumsum(counts[keep], 0)
    # Run k holds the entries whose cumulative count ends in (k budget, (k + 1) budget].
    run = torch.div(total - 1, budget, rounding_mode="floor")
    cuts = torch.nonzero(run[1:] != run[:-1]).squeeze(1) + 1
    return list(torch.tensor_split(keep, cuts.cpu()))
