"""The paper's renderer: the four primitives and the shading, composed for a batch of views.

Per view: project, peel the nearest ``layers`` surfaces, look up the albedo (RGBA) and the
tangent-space normal map at each fragment, shade it (diffuse point light plus ambient, or
emission only), composite the layers front to back through the albedo's alpha over the view's
background, and antialias the silhouettes of the nearest layer. All the per-pixel work runs on
the compact fragment lists; images are assembled once per layer.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .antialias import antialias, edge_neighbours
from .camera import Cameras, apply_image_offsets, transform
from .raster import Fragments, depth_peel, interpolate, interpolate_derivatives
from .shading import (
    DEFAULT_AMBIENT,
    composite_layers,
    diffuse,
    perturb_normals,
    two_sided_normals,
)
from .tangents import TangentFrames, TangentGroups, mikktspace
from .texture import MipAtlas, build_mipmaps, texture

__all__ = ["RenderMesh", "Rendered", "render", "shading_normals"]

#: The colour of untextured views (the paper renders half of each early batch flat grey).
UNTEXTURED_GREY = 0.5


@dataclass
class RenderMesh:
    """A triangle mesh with its maps, as the renderer takes it.

    Attributes:
        positions: [V,3] world-space vertex positions (differentiable).
        normals: [V,3] unit vertex normals (``tangents.vertex_normals``: Blender's, so that
            the MikkTSpace frame is the one Blender and engines apply the normal map in).
        tris: [F,3] int64 triangles, counter-clockwise from outside.
        uvs: [T,2] UV points; uv_faces: [F,3] their index per face corner.
        albedo: [H,W,4] RGBA texture, straight (not premultiplied) alpha, row 0 at the top;
            or one per material (a list) with ``material``.
        normal_map: [h,w,3] tangent-space normal map stored as (n + 1) / 2, or None; or a
            list, one per material (None entries: no normal map for that material).
        neighbours: [F,3] ``edge_neighbours(tris)``; computed on first use when None.
        material: [F] int64 material of each triangle (indexes the map lists), or None.
        tangent_groups: ``tangents.tangent_groups(tris, uvs, uv_faces)``, for normal maps;
            computed on use when None. Like ``neighbours`` it depends on the topology only,
            so an optimizer computes both once (each costs a sort and a wait on a GPU).
    """

    positions: Tensor
    normals: Tensor
    tris: Tensor
    uvs: Tensor
    uv_faces: Tensor
    albedo: Tensor | list[Tensor]
    normal_map: Tensor | list[Tensor | None] | None = None
    neighbours: Tensor | None = None
    material: Tensor | None = None
    tangent_groups: TangentGroups | None = None


@dataclass
class Rendered:
    """Images [B,H,W,3] (background included), coverage alpha [B,H,W,1] of the nearest
    layer, and the fragments of every layer."""

    image: Tensor
    alpha: Tensor
    layers: list[Fragments]


def render(
    mesh: RenderMesh,
    cameras: Cameras,
    resolution: int,
    background: Tensor,
    *,
    light_pos: Tensor | None = None,
    layers: int = 2,
    textured: Tensor | None = None,
    offsets: Tensor | None = None,
    antialiased: bool = True,
    boundary: str = "wrap",
    filter: str = "linear",
    ambient: float = DEFAULT_AMBIENT,
) -> Rendered:
    """Render B views of a mesh.

    Args:
        mesh: the mesh and its maps.
        cameras: B cameras.
        resolution: square image size in pixels.
        background: [B,H,W,3] (or broadcastable) colours behind the mesh.
        light_pos: [B,3] point-light positions; None renders emission only (the albedo as
            is), which is what the comparison with Blender uses.
        layers: depth-peeled layers composited through the albedo's alpha.
        textured: [B] bool, False for views rendered flat grey and opaque; None: all True.
        offsets: [B,2] image offsets in NDC (see ``camera.apply_image_offsets``).
        antialiased: antialias the nearest layer's silhouettes (their position gradients).
        boundary: texture addressing, "wrap" or "clamp".
        filter: texture filtering, "linear" (bilinear) or "linear-mipmap-linear" (trilinear,
            with the mip level from each pixel's UV footprint).
        ambient: the light's ambient fraction of the albedo (``shading.diffuse``); the
            reference's shading has none (0).
    """
    n_views = len(cameras)
    clip = transform(mesh.positions, cameras.clip_matrix)
    if offsets is not None:
        clip = apply_image_offsets(clip, offsets)
    tris = mesh.tris.to(device=clip.device, dtype=torch.int64)
    peeled = depth_peel(clip, tris, resolution, layers)

    frames = faces = None
    if light_pos is not None:
        frames = _frames(mesh, tris)
        faces = _Faces(mesh.positions, tris, cameras.eye.to(clip))

    # Shade each layer's fragments, then composite them on the nearest layer's pixel list
    # (every pixel a deeper layer covers, the nearest covers too): no dense per-layer images.
    covered = peeled[0].pixel
    lookup = _TextureLookup(mesh, clip, tris, boundary, filter)
    rgb_layers, alpha_layers = [], []
    for frags in peeled:
        rgb, alpha = _shade(mesh, frags, tris, frames, faces, light_pos, textured, lookup, ambient)
        if frags is not peeled[0]:
            slot = torch.searchsorted(covered, frags.pixel)
            rgb = rgb.new_zeros(len(covered), 3).index_copy(0, slot, rgb)
            alpha = alpha.new_zeros(len(covered), 1).index_copy(0, slot, alpha)
        rgb_layers.append(rgb)
        alpha_layers.append(alpha)
    flat_background = background.expand(n_views, resolution, resolution, 3).reshape(-1, 3)
    colour = composite_layers(
        torch.stack(rgb_layers), torch.stack(alpha_layers), flat_background[covered]
    )
    image = flat_background.index_copy(0, covered, colour).view(n_views, resolution, resolution, 3)
    if antialiased:
        if mesh.neighbours is None:
            mesh.neighbours = edge_neighbours(tris)
        image = antialias(image, peeled[0], clip, tris, mesh.neighbours)
    coverage = peeled[0].scatter(torch.ones_like(peeled[0].depth)[:, None])
    return Rendered(image=image, alpha=coverage, layers=peeled)


class _TextureLookup:
    """Samples the mesh's maps at fragments, per material, with mip pyramids built once."""

    def __init__(self, mesh: RenderMesh, clip: Tensor, tris: Tensor, boundary: str, filter: str):
        self.mesh, self.clip, self.tris = mesh, clip, tris
        self.boundary, self.filter = boundary, filter
        self.mipmapped = filter == "linear-mipmap-linear"
        # Each map's pyramid, packed once for every layer's lookups (forward copies shared;
        # each lookup's backward its own).
        self.pyramids: dict[tuple[str, int], MipAtlas] = {}
        # The UV footprints of the last fragments looked up: every map of a layer shares them.
        self._footprint: tuple[Fragments, Tensor] | None = None

    def __call__(self, name: str, frags: Fragments, uv: Tensor, default: Tensor) -> Tensor:
        """Samples [N,C] of map ``name``; ``default`` [C] where a material has no such map."""
        maps = getattr(self.mesh, name)
        if not isinstance(maps, (list, tuple)):
            return self._sample(name, 0, maps, frags, uv, slice(None))
        if len(maps) == 1 and maps[0] is not None:  # one material: no per-material split
            return self._sample(name, 0, maps[0], frags, uv, slice(None))
        material = self.mesh.material.to(uv.device)[frags.triangle]
        out = default.to(uv).expand(len(uv), -1).clone()
        for index, tex in enumerate(maps):
            if tex is None:
                continue
            chosen = torch.nonzero(material == index).squeeze(1)
            if chosen.numel():
                out = out.index_copy(0, chosen, self._sample(name, index, tex, frags, uv, chosen))
        return out

    def _sample(self, name, index, tex, frags, uv, chosen) -> Tensor:
        if not self.mipmapped:
            return texture(tex, uv[chosen], filter=self.filter, boundary=self.boundary)
        if (name, index) not in self.pyramids:
            self.pyramids[name, index] = MipAtlas(build_mipmaps(tex), self.boundary)
        uv_da = self._derivatives(frags)[chosen]
        return texture(
            tex,
            uv[chosen],
            uv_da=uv_da,
            filter=self.filter,
            boundary=self.boundary,
            mip=self.pyramids[name, index],
        )

    def _derivatives(self, frags: Fragments) -> Tensor:
        """[N,4] UV derivatives of ``frags`` (``interpolate_derivatives``), computed once for
        all the maps sampled at them."""
        if self._footprint is None or self._footprint[0] is not frags:
            uv_da = interpolate_derivatives(
                self.mesh.uvs, frags, self.mesh.uv_faces, self.clip, self.tris
            )
            self._footprint = (frags, uv_da)
        return self._footprint[1]


#: Tangent-space "no change" colour of a missing normal map.
FLAT_NORMAL = torch.tensor([0.5, 0.5, 1.0])


class _Faces:
    """What two-sided shading needs per fragment: its triangle's unit geometric normal and
    the camera position of its view."""

    def __init__(self, positions: Tensor, tris: Tensor, eye: Tensor):
        a, b, c = (positions[tris[:, k]] for k in range(3))
        cross = torch.linalg.cross(b - a, c - a)
        self.normals = cross / cross.norm(dim=-1, keepdim=True).clamp_min(1e-20)
        self.eye = eye


def _frames(mesh: RenderMesh, tris: Tensor) -> TangentFrames | None:
    """The MikkTSpace frames of a mesh with a normal map, else None."""
    if mesh.normal_map is None:
        return None
    return mikktspace(
        mesh.positions, mesh.normals, tris, mesh.uvs, mesh.uv_faces, mesh.tangent_groups
    )


def _mapped_normals(
    mesh: RenderMesh,
    frags: Fragments,
    tris: Tensor,
    frames: TangentFrames | None,
    lookup: _TextureLookup,
    uv: Tensor,
) -> Tensor:
    """[N,3] unit normals of the fragments, the normal map applied in the MikkTSpace frame."""
    normal = interpolate(mesh.normals, frags, tris)
    if frames is None:
        return normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    tangent = interpolate(frames.tangent, frags, frames.index)
    sign = torch.sign(interpolate(frames.sign, frags, frames.index))
    normal_rgb = lookup("normal_map", frags, uv, FLAT_NORMAL)
    return perturb_normals(normal, tangent, sign, normal_rgb)


def shading_normals(
    mesh: RenderMesh,
    cameras: Cameras,
    resolution: int,
    *,
    boundary: str = "wrap",
    filter: str = "linear",
) -> tuple[Tensor, Tensor]:
    """The normal pass: the world-space shading normal at each pixel's nearest surface, the
    normal map applied (before two-sided shading), as ``render`` lights it.

    Returns:
        (normals [B,H,W,3], zero where nothing is covered; covered [B,H,W] bool).
    """
    clip = transform(mesh.positions, cameras.clip_matrix)
    tris = mesh.tris.to(device=clip.device, dtype=torch.int64)
    frags = depth_peel(clip, tris, resolution, 1)[0]
    lookup = _TextureLookup(mesh, clip, tris, boundary, filter)
    uv = interpolate(mesh.uvs, frags, mesh.uv_faces)
    normals = frags.scatter(_mapped_normals(mesh, frags, tris, _frames(mesh, tris), lookup, uv))
    covered = frags.scatter(torch.ones_like(frags.depth)[:, None])[..., 0] > 0
    return normals, covered


def _shade(
    mesh: RenderMesh,
    frags: Fragments,
    tris: Tensor,
    frames: TangentFrames | None,
    faces: _Faces | None,
    light_pos: Tensor | None,
    textured: Tensor | None,
    lookup: _TextureLookup,
    ambient: float,
) -> tuple[Tensor, Tensor]:
    """Colour [N,3] and alpha [N,1] of one layer's fragments."""
    uv = interpolate(mesh.uvs, frags, mesh.uv_faces)
    rgba = lookup("albedo", frags, uv, torch.tensor([UNTEXTURED_GREY] * 3 + [1.0]))
    albedo, alpha = rgba[:, :3], rgba[:, 3:4]
    if textured is not None:
        flat = ~textured.to(albedo.device)[frags.view][:, None]
        albedo = torch.where(flat, torch.full_like(albedo, UNTEXTURED_GREY), albedo)
        alpha = torch.where(flat, torch.ones_like(alpha), alpha)
    if light_pos is None:
        return albedo, alpha

    normal = _mapped_normals(mesh, frags, tris, frames, lookup, uv)
    position = interpolate(mesh.positions, frags, tris)
    to_eye = faces.eye[frags.view] - position
    normal = two_sided_normals(normal, faces.normals[frags.triangle], to_eye)
    return diffuse(albedo, normal, position, light_pos[frags.view], ambient=ambient), alpha
