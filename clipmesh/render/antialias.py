"""Analytic antialiasing of silhouette edges, which gives silhouettes their gradients.

The method of nvdiffrast (Laine et al. 2020, section 3.3): where two neighbouring pixels see
different triangles and a silhouette edge of the front one passes between their centres, the
pixel on the far side of the midpoint is blended toward the other by how far the edge reaches
past the midpoint. The blend weight is a function of the edge's projected vertices, so the
loss reaches vertex positions at visibility boundaries, where rasterization alone has no
gradient. Edges are handled by the pixel pairs across them: horizontal pairs for edges that run
more vertically, vertical pairs for the others, so that each edge is counted once.
"""

from __future__ import annotations

import torch

from .raster import Fragments, _screen, gather_corners, pixel_coordinates

__all__ = ["antialias", "edge_neighbours"]


def twin_half_edges(tris: torch.Tensor) -> torch.Tensor:
    """[F,3] int64: the half-edge across edge k (corner k to k+1) of each triangle, as a flat
    index ``3 f + k`` into the triangles' half-edges, or -1 where the edge is open or shared
    by more than two triangles."""
    tris = tris.to(torch.int64)
    a, b = tris, tris.roll(-1, dims=1)
    n = int(tris.max()) + 1 if tris.numel() else 1
    key = (torch.minimum(a, b) * n + torch.maximum(a, b)).reshape(-1)
    _, edge, counts = torch.unique(key, return_inverse=True, return_counts=True)
    # For an edge with exactly two half-edges, the other one is (sum of both) - this one.
    half_edge = torch.arange(len(key), device=tris.device)
    total = torch.zeros_like(counts).scatter_add_(0, edge, half_edge)
    return torch.where(counts[edge] == 2, total[edge] - half_edge, -1).reshape(tris.shape)


def edge_neighbours(tris: torch.Tensor) -> torch.Tensor:
    """[F,3] int64: the triangle across edge k (corner k to k+1) of each triangle, or -1 where
    the edge is open or shared by more than two triangles (then it always counts as a
    silhouette). Compute once per mesh and pass to :func:`antialias`."""
    twin = twin_half_edges(tris)
    return torch.where(twin >= 0, torch.div(twin, 3, rounding_mode="floor"), -1)


def antialias(
    color: torch.Tensor,
    frags: Fragments,
    clip_pos: torch.Tensor,
    tris: torch.Tensor,
    neighbours: torch.Tensor | None = None,
) -> torch.Tensor:
    """Antialias the silhouettes of an image rendered from ``frags`` (the nearest layer).

    Args:
        color: [B,H,W,C] shaded image, background included.
        frags: the fragments the image was shaded from.
        clip_pos: [B,V,4] (or [V,4]) clip positions used to rasterize ``frags``.
        tris: [F,3] the triangles rasterized.
        neighbours: ``edge_neighbours(tris)``, computed here when not given.

    Returns:
        [B,H,W,C], differentiable in ``color`` and in ``clip_pos``.
    """
    if clip_pos.dim() == 2:
        clip_pos = clip_pos[None].expand(frags.shape[0], -1, -1)
    n_views, height, width = frags.shape
    if tuple(color.shape[:3]) != frags.shape:
        raise ValueError(f"color is {tuple(color.shape)}, fragments are {frags.shape}")
    tris = tris.to(device=color.device, dtype=torch.int64)
    if neighbours is None:
        neighbours = edge_neighbours(tris)
    neighbours = neighbours.to(color.device)

    screen = _screen(clip_pos, height, width)  # [B,V,3], differentiable
    with torch.no_grad():
        tri_img = torch.full(
            (n_views * height * width,), -1, dtype=torch.int64, device=color.device
        ).index_copy_(0, frags.pixel, frags.triangle)
        depth_img = torch.full(
            (n_views * height * width,), float("inf"), device=color.device, dtype=frags.depth.dtype
        ).index_copy_(0, frags.pixel, frags.depth.detach())
        corner = screen.detach()[:, tris]  # [B,F,3,3]
        e1, e2 = (
            corner[:, :, 1, :2] - corner[:, :, 0, :2],
            corner[:, :, 2, :2] - corner[:, :, 0, :2],
        )
        facing = torch.sign(e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0])  # [B,F]
    flat = color.reshape(-1, color.shape[-1])
    blends = []  # (source, target, weight) of each direction and side's pixel pairs
    _, row, col = pixel_coordinates(frags.pixel, height, width)
    for horizontal in (True, False):
        # Only pairs with a covered pixel can straddle a silhouette: list them from the
        # fragments (each pair named by its first pixel) instead of scanning the image.
        # Two waits on a GPU a direction (the unique and the nonzero): masks rather than
        # boolean indexing everywhere else, since each compaction would be one more.
        step = 1 if horizontal else width
        along, size = (col, width) if horizontal else (row, height)
        first = torch.cat(
            [
                torch.where(along < size - 1, frags.pixel, -1),  # -1: no pair that way
                torch.where(along > 0, frags.pixel - step, -1),
            ]
        )
        p = torch.unique(first)
        q = p + step
        keep = torch.nonzero((p >= 0) & (tri_img[p] != tri_img[q])).squeeze(1)
        p, q = p[keep], q[keep]
        for s, o in ((p, q), (q, p)):
            blends.append(
                _blend(
                    s,
                    o,
                    tri_img,
                    depth_img,
                    screen,
                    tris,
                    neighbours,
                    facing,
                    horizontal,
                    height,
                    width,
                )
            )
    base, *rows = _Pixels.apply(
        flat, *[i for source, target, _ in blends for i in (source, target)]
    )
    deltas = [
        (rows[2 * k] - rows[2 * k + 1]) * weight[:, None] for k, (_, _, weight) in enumerate(blends)
    ]
    targets = torch.cat([target for _, target, _ in blends])
    return base.index_add_(0, targets, torch.cat(deltas)).view_as(color)


class _Pixels(torch.autograd.Function):
    """(a copy of ``flat`` [P,C], and its rows at each of the indices [n_k]), whose backward
    adds the rows' gradients onto the copy's only where they were read.

    The gradient is that of ``flat.index_select`` at each index with the copy used as is, bit
    for bit: each index's rows summed in index order (as each index_select's backward sums
    them into a zero-filled [P,C] buffer), added onto the copy's gradient in the order
    autograd adds those buffers (the last index first), but without the buffers: one P-sized
    fill and add each, eight an image.
    """

    @staticmethod
    def forward(ctx, flat: torch.Tensor, *indices: torch.Tensor):
        ctx.save_for_backward(*indices)
        return (flat.clone(), *(flat.index_select(0, index) for index in indices))

    @staticmethod
    def backward(ctx, grad: torch.Tensor, *grad_rows: torch.Tensor):
        out = grad + 0.0  # what adding a zero-filled buffer does: -0.0 becomes +0.0
        # Each pixel's rows meet in one slot (the position of one of its reads, whichever
        # the copy kept), so sums [n,C] hold them in index order and zeros elsewhere; adding
        # those zeros changes nothing. No unique(): no wait on a GPU.
        slot_of = torch.empty(len(grad), dtype=torch.int64, device=grad.device)
        for index, rows in reversed(list(zip(ctx.saved_tensors, grad_rows, strict=True))):
            positions = torch.arange(len(index), device=index.device)
            slot = slot_of.index_copy_(0, index, positions).index_select(0, index)
            sums = rows.new_zeros(rows.shape).index_add_(0, slot, rows)
            out.index_add_(0, index, sums)
        return (out, *([None] * len(grad_rows)))


def _blend(s, o, tri_img, depth_img, screen, tris, neighbours, facing, horizontal, height, width):
    """The blends of pixel pairs (s, o) where s's triangle may have a silhouette edge between
    the two centres: (source [n], target [n], weight [n]), the target pixel moving toward the
    source by the weight, zero for pairs without one (kept rather than compacted away: no wait
    on a GPU)."""
    tri = tri_img[s]
    front = (tri >= 0) & (depth_img[s] < depth_img[o])
    tri = tri.clamp_min(0)  # any triangle where s sees none: masked out by ``front``
    view, sy, sx = (c.to(screen.dtype) for c in pixel_coordinates(s, height, width))
    view = view.long()
    _, oy, ox = (c.to(screen.dtype) for c in pixel_coordinates(o, height, width))
    verts = tris[tri]  # [n,3]
    pos = gather_corners(screen, verts, view)[..., :2]  # [n,3 corners,2], differentiable
    a, b = pos, pos.roll(-1, dims=1)  # edge k: corner k -> k+1
    orient = facing[view, tri][:, None]
    (ax, ay), (bx, by) = a.unbind(-1), b.unbind(-1)  # [n,3] each: one backward, no zero fills

    def edge_at(x, y):
        return orient * ((bx - ax) * (y[:, None] - ay) - (by - ay) * (x[:, None] - ax))

    es, eo = edge_at(sx, sy), edge_at(ox, oy)  # [n,3], positive inside
    with torch.no_grad():
        across = neighbours[tri]  # [n,3]
        other_facing = facing[view[:, None], across.clamp_min(0)]
        silhouette = (across < 0) | (other_facing != orient)
        d = (b - a).detach()
        steep = d[..., 0].abs() <= d[..., 1].abs()
        handled = steep if horizontal else ~steep
        crosses = (es.detach() >= 0) & (eo.detach() < 0) & silhouette & handled & front[:, None]
        t_all = es.detach() / (es.detach() - eo.detach()).where(crosses, torch.ones_like(es))
        t_all = torch.where(crosses, t_all, torch.full_like(t_all, 2.0))
        k = t_all.argmin(dim=1)
        found = crosses.gather(1, k[:, None]).squeeze(1)
    e_s, e_o = es.gather(1, k[:, None]).squeeze(1), eo.gather(1, k[:, None]).squeeze(1)
    # Pairs without a crossing get e = (1, -1), a finite t of 0.5 and zero weight: their
    # gradients are exact zeros, not 0 * inf.
    e_s = torch.where(found, e_s, torch.ones_like(e_s))
    e_o = torch.where(found, e_o, -torch.ones_like(e_o))
    t = e_s / (e_s - e_o)  # where the edge crosses, from s (0) toward o (1)
    # The edge before the midpoint uncovers part of s; beyond it, it covers part of o.
    near = t < 0.5
    target = torch.where(near, s, o)
    source = torch.where(near, o, s)
    weight = torch.where(found, torch.where(near, 0.5 - t, t - 0.5), torch.zeros_like(t))
    return source, target, weight
