"""The tangent space Blender and game engines use: angle-weighted normals and MikkTSpace tangents.

A tangent-space normal map only shades right in the frame it was made in. Blender's Normal Map
node, its glTF exporter, Unity and Unreal all use MikkTSpace (Morten Mikkelsen's reference
implementation, ``mikktspace.c``; Blender's ``Mesh.calc_tangents()``), on Blender's smooth
vertex normals. So the renderer uses exactly those, and the normal map the optimizer trains is
the one they apply.

**Normals** (:func:`vertex_normals`): each face's unit normal weighted by its corner angle,
summed per vertex, Blender's definition for a smooth-shaded mesh.

**MikkTSpace, as the reference computes it** (for triangles):

1. *Welding.* Face corners with the same position vertex and the same UV *value* are one
   vertex (the reference welds equal position, normal and UV values; here the position is the
   vertex index, since positions move while the topology does not).
2. *Per face*: ``dP/du`` from the edge vectors and UV differences (the reference's ``vOs``),
   unit, flipped where the UV triangle is clockwise; the face's orientation is the sign of its
   UV area. A face of zero UV area has no tangent: it joins a neighbour's group and adds
   nothing (the reference's ``GROUP_WITH_ANY``; which neighbour is order-dependent there,
   so such corners may differ from Blender's), or, with no neighbour, keeps the reference's
   default frame.
3. *Groups*: around each welded vertex, the faces reachable through shared edges (both ends
   welded alike) with the same orientation form one group, which gets one tangent. A mirrored
   UV layout whose halves share UV values on the mirror line therefore gets two tangents there,
   one per side, with opposite bitangent signs.
4. *Per group*: each face's ``dP/du`` projected on the plane of the vertex normal, unit,
   weighted by the face's corner angle measured in that plane, summed, normalized. The
   bitangent is ``sign * cross(normal, tangent)``, the sign being the group's orientation.

The grouping depends on the topology and the UVs only (:func:`tangent_groups`, once per run);
the tangents themselves (:func:`mikktspace`) are a few gathers and one scatter-add per call,
differentiable in the positions and normals. The reference's angular sub-groups (its 180
degree default threshold splits only exactly opposite tangents) and its quad handling are
left out: the renderer's meshes are triangles.

Pixel side (``shading.perturb_normals``), as MikkTSpace prescribes: interpolate the tangent and
the normal without normalizing, ``B = sign * cross(N, T)``, shading normal
``normalize(x T + y B + z N)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .shading import _dot, _normalize

__all__ = ["TangentFrames", "TangentGroups", "mikktspace", "tangent_groups", "vertex_normals"]


@dataclass(frozen=True)
class TangentGroups:
    """MikkTSpace's grouping of face corners: the part of the tangent space fixed by the
    topology and the UVs.

    Attributes:
        index: [F,3] int64 group of each face corner.
        vertex: [G] int64 position vertex of each group.
        uv: [G] int64 UV point of each group (one of its corners'; all hold the same UV value).
        sign: [G,1] float32 bitangent sign of each group: +1 where the UV chart keeps the
            (counter-clockwise) face orientation, -1 where it is mirrored.
        face_sign: [F,1] float32 the same per face (its UV orientation).
        contributes: [F,1] float32 1 for faces with a UV area, 0 for the others (they take
            their group's tangent but add nothing to it).
        lonely: [G,1] bool groups of such faces alone, which get the reference's default
            frame (+X, sign -1).
    """

    index: Tensor
    vertex: Tensor
    uv: Tensor
    sign: Tensor
    face_sign: Tensor
    contributes: Tensor
    lonely: Tensor


@dataclass(frozen=True)
class TangentFrames:
    """Tangent frames, one per MikkTSpace group (see ``TangentGroups``).

    Interpolate ``tangent`` (or ``tangent4``) as a vertex attribute with ``index`` as its
    triangle index array (nvdiffrast's ``attr`` / ``tri`` pair) to get per-pixel tangents.

    Attributes:
        tangent: [G,3] or [B,G,3] unit tangents, orthogonal to their vertex's normal.
        sign: [G,1] bitangent sign, +1 or -1: the bitangent is ``sign * cross(N, T)``.
        index: [F,3] int64 group of each face corner.
        vertex: [G] int64 position vertex of each group, or None.
        uv: [G] int64 UV point of each group, or None.
    """

    tangent: Tensor
    sign: Tensor
    index: Tensor
    vertex: Tensor | None = None
    uv: Tensor | None = None

    @property
    def tangent4(self) -> Tensor:
        """[B?,G,4]: (tangent, sign), the glTF TANGENT layout; one attribute to interpolate."""
        sign = self.sign.expand(*self.tangent.shape[:-1], 1)
        return torch.cat([self.tangent, sign.to(self.tangent.dtype)], dim=-1)


def _corner_angles(corners: Tensor, normal: Tensor | None = None) -> Tensor:
    """[...,F,3,1] angle (radians) at each corner of each triangle [...,F,3,3], measured in the
    plane of ``normal`` [...,F,3,3] (one per corner) when given, in 3D otherwise."""
    to_next = corners.roll(-1, dims=-2) - corners
    to_prev = corners.roll(1, dims=-2) - corners
    if normal is not None:
        to_next = to_next - normal * _dot(normal, to_next)
        to_prev = to_prev - normal * _dot(normal, to_prev)
    to_next, to_prev = _normalize(to_next), _normalize(to_prev)
    # atan2(|a x b|, a . b): the reference's acos(a . b) without acos's infinite gradient at
    # 0 and pi.
    sine = torch.linalg.cross(to_next, to_prev, dim=-1).norm(dim=-1, keepdim=True)
    return torch.atan2(sine, _dot(to_next, to_prev))


def vertex_normals(positions: Tensor, faces: Tensor) -> Tensor:
    """Blender's smooth vertex normals: unit face normals weighted by the corner angle.

    Args:
        positions: [V,3] or [B,V,3] vertex positions.
        faces: [F,3] int vertex indices, counter-clockwise seen from outside.

    Returns:
        [B?,V,3] unit normals (zero for a vertex of no face). Differentiable.
    """
    faces = faces.long()
    corners = positions[..., faces, :]  # [B?,F,3,3]
    a, b, c = corners.unbind(-2)
    face_normal = _normalize(torch.linalg.cross(b - a, c - a, dim=-1))
    weighted = face_normal.unsqueeze(-2) * _corner_angles(corners)  # [B?,F,3,3]
    out = positions.new_zeros(positions.shape)
    out = out.index_add(-2, faces.reshape(-1), weighted.reshape(*positions.shape[:-2], -1, 3))
    return _normalize(out)


def _components(count: int, pairs: np.ndarray) -> np.ndarray:
    """[count] component id (0..C-1) of each of ``count`` nodes joined by ``pairs`` [P,2]."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    ones = np.ones(len(pairs), dtype=np.int8)
    graph = coo_matrix((ones, (pairs[:, 0], pairs[:, 1])), shape=(count, count))
    return connected_components(graph, directed=False)[1]


def tangent_groups(faces: Tensor, uvs: Tensor, uv_faces: Tensor) -> TangentGroups:
    """MikkTSpace's corner groups (see the module docstring); depends on topology and UVs only.

    Args:
        faces: [F,3] int vertex indices, counter-clockwise seen from outside.
        uvs: [T,2] UV coordinates.
        uv_faces: [F,3] int UV-point indices per face corner.

    Returns:
        ``TangentGroups`` on ``faces``' device.
    """
    if faces.shape != uv_faces.shape or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(
            f"faces and uv_faces must both be [F,3], got {tuple(faces.shape)}, "
            f"{tuple(uv_faces.shape)}"
        )
    device = faces.device
    f_np = faces.detach().cpu().numpy().astype(np.int64)
    uv_idx = uv_faces.detach().cpu().numpy().astype(np.int64)
    # float32, as Blender hands its UVs to MikkTSpace: the orientation of a sliver UV
    # triangle is then decided by the same arithmetic.
    uv_np = uvs.detach().cpu().numpy().astype(np.float32)
    n_faces = len(f_np)

    # 1. Weld: one key per (vertex, UV value).
    _, uv_value = np.unique(uv_np, axis=0, return_inverse=True)
    corner_code = f_np * (int(uv_value.max(initial=0)) + 1) + uv_value.reshape(-1)[uv_idx]
    _, key = np.unique(corner_code.reshape(-1), return_inverse=True)
    key = key.reshape(n_faces, 3)

    # 2. UV orientation per face; faces without a UV area group with anything.
    w = uv_np[uv_idx]
    t21, t31 = w[:, 1] - w[:, 0], w[:, 2] - w[:, 0]
    area2 = t21[:, 0] * t31[:, 1] - t21[:, 1] * t31[:, 0]
    preserving = area2 > 0
    any_face = np.abs(area2) <= np.finfo(np.float32).tiny

    # 3. Neighbours across edges: face f's edge (k, k+1) with keys (a, b) meets the edge
    # (b, a) of another face. Corner c = 3 f + k.
    start, end = key, np.roll(key, -1, axis=1)
    n_keys = int(key.max(initial=-1)) + 1
    edge = (start * n_keys + end).reshape(-1)
    twin_code = (end * n_keys + start).reshape(-1)
    order = np.argsort(edge, kind="stable")
    found = np.searchsorted(edge[order], twin_code)
    found = np.minimum(found, len(order) - 1)
    has_twin = edge[order[found]] == twin_code
    this_edge = np.nonzero(has_twin)[0]
    other_edge = order[found[has_twin]]

    # Edge e = 3 f + k runs from corner e to corner 3 f + (k + 1) % 3.
    def next_corner(e: np.ndarray) -> np.ndarray:
        return 3 * (e // 3) + (e % 3 + 1) % 3

    this_face, other_face = this_edge // 3, other_edge // 3
    # Corners at the same key across the edge: start of one with end of the other.
    pairs = np.concatenate(
        [
            np.stack([this_edge, next_corner(other_edge)], axis=1),
            np.stack([next_corner(this_edge), other_edge], axis=1),
        ]
    )
    pair_faces = np.concatenate([this_face, this_face]), np.concatenate([other_face, other_face])
    good = ~any_face[pair_faces[0]] & ~any_face[pair_faces[1]]
    same_orientation = preserving[pair_faces[0]] == preserving[pair_faces[1]]
    group = _components(3 * n_faces, pairs[good & same_orientation])

    # A face without a UV area takes the group of a neighbouring corner (the first found).
    if any_face.any():
        joins = pairs[any_face[pair_faces[0]] & ~any_face[pair_faces[1]]]
        first = np.unique(joins[:, 0], return_index=True)[1]
        group[joins[first, 0]] = group[joins[first, 1]]
    group = np.unique(group, return_inverse=True)[1]  # drop the ids no corner kept
    n_groups = int(group.max(initial=-1)) + 1
    representative = np.zeros(n_groups, dtype=np.int64)
    representative[group[::-1]] = np.arange(3 * n_faces)[::-1]  # its first corner
    face_sign = np.where(preserving, 1.0, -1.0).astype(np.float32)
    # The group's orientation is its contributing faces' (all alike, by construction). A group
    # with none gets what the reference leaves there: sign -1 and, in mikktspace(), +X.
    sign = np.full(n_groups, -1.0, dtype=np.float32)
    contributing = np.repeat(~any_face, 3)
    sign[group[contributing]] = np.repeat(face_sign, 3)[contributing]
    lonely = np.ones(n_groups, dtype=bool)
    lonely[group[contributing]] = False

    def tensor(array: np.ndarray, dtype: torch.dtype) -> Tensor:
        return torch.as_tensor(np.ascontiguousarray(array), dtype=dtype, device=device)

    return TangentGroups(
        index=tensor(group.reshape(n_faces, 3), torch.int64),
        vertex=tensor(f_np.reshape(-1)[representative], torch.int64),
        uv=tensor(uv_idx.reshape(-1)[representative], torch.int64),
        sign=tensor(sign[:, None], torch.float32),
        face_sign=tensor(face_sign[:, None], torch.float32),
        contributes=tensor((~any_face)[:, None], torch.float32),
        lonely=tensor(lonely[:, None], torch.bool),
    )


def mikktspace(
    positions: Tensor,
    normals: Tensor,
    faces: Tensor,
    uvs: Tensor,
    uv_faces: Tensor,
    groups: TangentGroups | None = None,
) -> TangentFrames:
    """MikkTSpace tangent frames, differentiable in ``positions`` and ``normals``.

    Args:
        positions: [V,3] or [B,V,3] vertex positions.
        normals: [V,3] or [B,V,3] unit vertex normals (the ones shading uses; Blender's are
            :func:`vertex_normals`).
        faces: [F,3] int vertex indices, counter-clockwise seen from outside.
        uvs: [T,2] UV coordinates; uv_faces: [F,3] their index per face corner.
        groups: ``tangent_groups(faces, uvs, uv_faces)``, computed here when None (callers
            with a fixed topology compute it once).

    Returns:
        ``TangentFrames``: tangent [B?,G,3] (as in the reference: +X for a group whose faces
        all lack a UV area, zero where they all lack a 3D area), sign [G,1], index [F,3], and
        each group's vertex and UV point.
    """
    if groups is None:
        groups = tangent_groups(faces, uvs, uv_faces)
    dtype = positions.dtype
    faces = faces.long()
    corners = positions[..., faces, :]  # [B?,F,3,3]
    d1 = corners[..., 1, :] - corners[..., 0, :]
    d2 = corners[..., 2, :] - corners[..., 0, :]
    w = uvs.to(dtype)[uv_faces.long()]  # [F,3,2]
    t21, t31 = w[:, 1] - w[:, 0], w[:, 2] - w[:, 0]
    # dP/du up to a positive factor (the reference's vOs, eq. 18), turned to +u.
    face_tangent = _normalize(d1 * t31[:, 1:2] - d2 * t21[:, 1:2])
    face_tangent = face_tangent * groups.face_sign.to(dtype) * groups.contributes.to(dtype)

    corner_normal = normals[..., faces, :]  # [B?,F,3,3]
    projected = face_tangent.unsqueeze(-2)
    projected = _normalize(projected - corner_normal * _dot(corner_normal, projected))
    weighted = projected * _corner_angles(corners, corner_normal)
    total = positions.new_zeros(*positions.shape[:-2], len(groups.vertex), 3)
    flat = weighted.reshape(*positions.shape[:-2], -1, 3)
    total = total.index_add(-2, groups.index.reshape(-1), flat)
    x_axis = torch.tensor([1.0, 0.0, 0.0], dtype=dtype, device=total.device)
    return TangentFrames(
        tangent=torch.where(groups.lonely, x_axis, _normalize(total)),
        sign=groups.sign.to(dtype),
        index=groups.index,
        vertex=groups.vertex,
        uv=groups.uv,
    )
