"""Where UV islands end: seam edges, boundary edges, and the map across a seam.

A *seam* is a mesh edge shared by two faces whose UV points differ on it: the same 3D edge
appears twice in UV space, once on the border of each island (or twice on one island's
border). A *UV boundary* half-edge is a face's edge with no UV neighbour across it: a seam
side, or a mesh boundary edge (no second face), or a non-manifold edge (treated as a boundary).

Across a seam, a point just outside island A beside the edge lies on the face across it (the
twin), whose UVs are in island B. ``across_seam`` finds that point: unfold the twin into A's
UV space across the edge (the twin's own UV shape, placed on the shared edge: a similarity, so
angles and the ratio of lengths are kept), take the point's barycentrics in that unfolded
triangle and evaluate them with the twin's UVs. A texture that is linear in the twin's UVs thus
continues linearly across the edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..render.antialias import twin_half_edges
from .islands import work_dtype

__all__ = ["UVBoundary", "across_seam", "seam_edges", "uv_boundary"]


@dataclass(frozen=True)
class UVBoundary:
    """The UV boundary half-edges of a mesh, one row per (face, edge).

    Attributes:
        face: [E] int64, the face the half-edge belongs to.
        uv: [E,2,2] that face's UV points at the edge's start and end vertex.
        third: [E,2] that face's third UV point (which side of the edge the island is on).
        twin: [E] bool, the edge is a seam with a usable twin (not a mesh boundary, and the
            edge has length in both UV copies).
        twin_face: [E] int64, the face across the seam (-1 where ``twin`` is False).
        twin_uv: [E,2,2] the twin face's UV points at the same start and end vertex (0 where
            there is no twin).
        twin_third: [E,2] the twin face's third UV point (0 where there is no twin).
    """

    face: Tensor
    uv: Tensor
    third: Tensor
    twin: Tensor
    twin_face: Tensor
    twin_uv: Tensor
    twin_third: Tensor


def _twins(faces: Tensor) -> Tensor:
    """[3F] int64: the flat half-edge across each half-edge's mesh edge, -1 where the edge
    has not exactly two faces (a mesh boundary or a non-manifold edge)."""
    return twin_half_edges(faces).reshape(-1)


def _corner_uvs(faces: Tensor, uvs: Tensor, uv_faces: Tensor, twin: Tensor):
    """Per flat half-edge h [3F]: this face's UV points at its start and end vertex [3F,2,2],
    and the twin face's UV points at the same vertices (matched by vertex, so faces of either
    winding pair up) [3F,2,2] with the twin's third point [3F,2] (garbage where twin < 0)."""
    dtype = work_dtype(uvs.device)
    points = uvs.to(dtype)
    start_v = faces.reshape(-1)
    start_uv, end_uv = uv_faces.reshape(-1), uv_faces.roll(-1, dims=1).reshape(-1)
    third_uv = uv_faces.roll(-2, dims=1).reshape(-1)
    own = torch.stack([points[start_uv], points[end_uv]], dim=1)
    t = twin.clamp_min(0)
    same_way = start_v[t] == start_v  # a twin of the other winding would start at our start
    other = torch.stack(
        [
            points[torch.where(same_way, start_uv[t], end_uv[t])],
            points[torch.where(same_way, end_uv[t], start_uv[t])],
        ],
        dim=1,
    )
    return own, points[third_uv], other, points[third_uv[t]]


def seam_edges(faces: Tensor, uvs: Tensor, uv_faces: Tensor) -> Tensor:
    """[S,2] int64 vertex pairs (smaller index first, sorted) of the seams: mesh edges shared
    by two faces whose UV points differ on the edge.

    Args:
        faces: [F,3] vertex indices; uvs: [T,2] UV points; uv_faces: [F,3] indices into uvs.
    """
    faces = faces.to(torch.int64)
    twin = _twins(faces)
    own, _, other, _ = _corner_uvs(faces, uvs, uv_faces.to(torch.int64), twin)
    seam = (twin >= 0) & (own != other).any(dim=2).any(dim=1)
    start, end = faces.reshape(-1)[seam], faces.roll(-1, dims=1).reshape(-1)[seam]
    pairs = torch.stack([torch.minimum(start, end), torch.maximum(start, end)], dim=1)
    return torch.unique(pairs, dim=0)


def uv_boundary(faces: Tensor, uvs: Tensor, uv_faces: Tensor) -> UVBoundary:
    """The UV boundary half-edges (seam sides and mesh boundary edges) with what
    ``across_seam`` needs.

    Args:
        faces: [F,3] vertex indices of the mesh; uvs: [T,2]; uv_faces: [F,3].
    """
    faces, uv_faces = faces.to(torch.int64), uv_faces.to(torch.int64)
    twin = _twins(faces)
    own, third, other, other_third = _corner_uvs(faces, uvs, uv_faces, twin)
    paired = twin >= 0
    seam = paired & (own != other).any(dim=2).any(dim=1)
    rows = torch.nonzero(~paired | seam).squeeze(1)
    own, third, other, other_third = own[rows], third[rows], other[rows], other_third[rows]

    def length(edge: Tensor) -> Tensor:
        return (edge[:, 1] - edge[:, 0]).norm(dim=1)

    # A zero-length edge or a flat twin has no similarity to unfold by.
    twin_area = _cross(other[:, 1] - other[:, 0], other_third - other[:, 0])
    usable = seam[rows] & (length(own) > 0) & (length(other) > 0) & (twin_area != 0)
    zero = ~usable
    return UVBoundary(
        face=rows // 3,
        uv=own,
        third=third,
        twin=usable,
        twin_face=torch.where(usable, twin[rows] // 3, -1),
        twin_uv=other.masked_fill(zero[:, None, None], 0.0),
        twin_third=other_third.masked_fill(zero[:, None], 0.0),
    )


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def unfolded_twin(boundary: UVBoundary) -> Tensor:
    """[E,2] the twin's third UV point unfolded into this face's UV space: the twin's UV
    triangle placed on this face's copy of the edge (start on start, end on end) by a
    similarity, on the far side of the edge from this face. Rows without a twin are garbage.

    The similarity keeps orientation (z -> a0 + (z - b0) (a1 - a0) / (b1 - b0) in complex
    numbers) unless that would fold the twin back over this face, which happens when one of
    the two charts is mirrored; then it is the reflected one (with conjugates)."""
    a0, a1 = boundary.uv.unbind(1)
    b0, b1 = boundary.twin_uv.unbind(1)
    ea, eb = a1 - a0, b1 - b0
    w = boundary.twin_third - b0
    # (w * ea / eb) and (conj(w) * ea / conj(eb)) in complex arithmetic, /|eb|^2 folded in.
    scale = (eb * eb).sum(-1).clamp_min(torch.finfo(eb.dtype).tiny)[:, None]

    def times(x: Tensor, y: Tensor) -> Tensor:  # complex x * y
        return torch.stack(
            [x[:, 0] * y[:, 0] - x[:, 1] * y[:, 1], x[:, 0] * y[:, 1] + x[:, 1] * y[:, 0]], 1
        )

    conj = torch.tensor([1.0, -1.0], dtype=eb.dtype, device=eb.device)
    kept = a0 + times(times(w, ea), eb * conj) / scale
    mirrored = a0 + times(times(w * conj, ea), eb) / scale
    same_side = _cross(ea, kept - a0) * _cross(ea, boundary.third - a0) > 0
    return torch.where(same_side[:, None], mirrored, kept)


def across_seam(boundary: UVBoundary, edge: Tensor, points: Tensor) -> Tensor:
    """UV points of island A carried across seam edges into the twin's island.

    Args:
        boundary: from ``uv_boundary``.
        edge: [N] rows of ``boundary`` (seams with a twin).
        points: [N,2] UV points in A's UV space (near the edge, on the twin's side).

    Returns:
        [N,2] UV points: each point's barycentrics in its edge's unfolded twin
        (``unfolded_twin``), evaluated with the twin's UV points.
    """
    a0, a1 = boundary.uv[edge].unbind(1)
    k = unfolded_twin(boundary)[edge]
    p = points.to(a0.dtype)
    area = _cross(a1 - a0, k - a0)
    w1 = _cross(p - a0, k - a0) / area
    w2 = _cross(a1 - a0, p - a0) / area
    b0, b1 = boundary.twin_uv[edge].unbind(1)
    b2 = boundary.twin_third[edge]
    return (1.0 - w1 - w2)[:, None] * b0 + w1[:, None] * b1 + w2[:, None] * b2
