"""The torch side of a scene: per-object parameters and the combined mesh the renderer draws."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
import xatlas

from ..geometry import LimitSurface
from ..maps import TexelFill
from ..render.augment import gaussian_blur
from ..render.renderer import RenderMesh
from ..render.tangents import vertex_normals
from ..scene import SceneObject, initial_albedo
from .config import Config
from .losses import UniformLaplacian

__all__ = ["ObjectState", "scene_mesh"]


def _atlas(obj: SceneObject) -> tuple[np.ndarray, np.ndarray]:
    """UVs [T,2] and UV faces [F,3] for an object without UVs, from xatlas."""
    _, indices, uvs = xatlas.parametrize(
        obj.vertices.astype(np.float32), obj.faces.astype(np.uint32)
    )
    return uvs.astype(np.float64), indices.astype(np.int64)


def _erode(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """[H,W] bool: the texels of ``mask`` whose (2 radius + 1)^2 square lies in ``mask`` (the
    map's outside counts as in): those a blur of that reach computes from ``mask`` alone."""
    if radius <= 0:
        return mask
    outside = (~mask).to(torch.float32)[None, None]
    hit = torch.nn.functional.max_pool2d(outside, 2 * radius + 1, stride=1, padding=radius)
    return hit[0, 0] == 0


def unit_frame(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """The reference's unit-size frame of a mesh: centre [3] and scale.

    nvdiffmodeling's ``mesh.unit_size`` (which the reference applies to every mesh it loads):
    ``(v - centre) * scale`` puts the bounding box's centre at the origin and its longest side
    into [-1, 1], so the learning rate and the Laplacian weights mean the same for a 1 cm prop
    as for a 10 m house. A mesh with no extent keeps scale 1.
    """
    low, high = vertices.min(0), vertices.max(0)
    extent = float((high - low).max())
    return (low + high) / 2, (2.0 / extent if extent > 0 else 1.0)


@dataclass
class ObjectState:
    """One object's parameters (trainable or frozen) and fixed operators, on a device.

    Only an object whose vertices train is rendered as its Loop limit surface, and it trains
    in its unit-size frame (``unit_frame``); every other object (frozen context, texture
    only) is rendered as its own mesh, whose world positions and normals are computed once.

    Attributes:
        obj: the scene object it came from.
        control: [n,3] control vertices (a leaf tensor): in the unit-size frame when the
            vertices train, else object coordinates.
        albedo: [H,W,4] RGBA in [0,1] (a leaf tensor).
        normal_map: [H,W,3] tangent-space normals in [-1,1] (a leaf tensor), the reference's
            parameterization: an Adam step moves a normal by the learning rate, not twice it.
        surface: the limit-surface operator, or None when rendering the mesh itself.
        faces, uvs, uv_faces: the rendered mesh's topology (tensors).
        rotation [3,3], translation [3]: ``control`` -> world (the unit frame folded in).
        frame_centre [3] (float64), frame_scale: ``control`` -> object coordinates is
            ``control / frame_scale + frame_centre``.
        laplacian: the regularizer on the control mesh.
        fixed: world positions and normals of an object whose vertices do not train.
        albedo_seen, normal_seen: [H,W] bool per trainable map, the texels some gradient
            ever reached (``note_seen``); None for a map that does not train. Not
            parameters: the optimizer never sees them.
    """

    obj: SceneObject
    control: torch.Tensor
    albedo: torch.Tensor
    normal_map: torch.Tensor
    surface: LimitSurface | None
    faces: torch.Tensor
    uvs: torch.Tensor
    uv_faces: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor
    frame_centre: np.ndarray
    frame_scale: float
    laplacian: UniformLaplacian
    fixed: tuple[torch.Tensor, torch.Tensor] | None = None
    albedo_seen: torch.Tensor | None = None
    normal_seen: torch.Tensor | None = None

    def __post_init__(self) -> None:
        self._start = self.control.detach().cpu().numpy().astype(np.float64)
        for name, param in (("albedo_seen", self.albedo), ("normal_seen", self.normal_map)):
            if getattr(self, name) is None and param.requires_grad:
                seen = torch.zeros(param.shape[:2], dtype=torch.bool, device=param.device)
                setattr(self, name, seen)
        # The fill of this object's maps by map size: its lookups depend only on the UVs.
        self._fills: dict[tuple[int, int], TexelFill] = {}

    @classmethod
    def build(
        cls, obj: SceneObject, config: Config, device: torch.device, rng: np.random.Generator
    ) -> ObjectState:
        uvs, uv_faces = (obj.uvs, obj.uv_faces) if obj.uvs is not None else _atlas(obj)
        size = config.texture_res
        if obj.albedo is not None:
            albedo = obj.albedo
        elif obj.frozen or "texture" not in obj.trainable:
            # An untextured object whose texture is not optimized: plain opaque grey, not the
            # random start the optimized textures get.
            albedo = np.broadcast_to(np.array([0.5, 0.5, 0.5, 1.0]), (4, 4, 4))
        else:
            albedo = initial_albedo(size, rng, config.initial_alpha)
        if obj.normal_map is None:
            shape = albedo.shape[:2] if obj.frozen else (size, size)
            normal_map = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (*shape, 3))
        else:
            normal_map = 2.0 * np.asarray(obj.normal_map, dtype=np.float64) - 1.0
        moves = "vertices" in obj.trainable
        if moves:
            centre, scale = unit_frame(obj.vertices[obj.face_vertex_mask()])
        else:
            centre, scale = np.zeros(3), 1.0
        surface = None
        faces, render_uvs, render_uv_faces = obj.faces, uvs, uv_faces
        if moves and config.limit_surface:
            level = config.level if obj.level is None else obj.level
            surface = LimitSurface(
                obj.faces, len(obj.vertices), level, uvs=uvs, uv_faces=uv_faces, device=device
            )
            faces, render_uvs, render_uv_faces = surface.faces, surface.uvs, surface.uv_faces

        def tensor(array, trainable: bool) -> torch.Tensor:
            t = torch.tensor(np.ascontiguousarray(array), dtype=torch.float32, device=device)
            return t.requires_grad_(trainable)

        # control -> world: R (p / s + c) + t = (R / s) p + (R c + t).
        rotation, translation = obj.transform[:3, :3], obj.transform[:3, 3]
        state = cls(
            obj=obj,
            control=tensor((obj.vertices - centre) * scale, moves),
            albedo=tensor(albedo, "texture" in obj.trainable),
            normal_map=tensor(normal_map, "normal_map" in obj.trainable),
            surface=surface,
            faces=torch.as_tensor(faces, dtype=torch.int64, device=device),
            uvs=torch.as_tensor(np.asarray(render_uvs), dtype=torch.float32, device=device),
            uv_faces=torch.as_tensor(render_uv_faces, dtype=torch.int64, device=device),
            rotation=tensor(rotation / scale, False),
            translation=tensor(rotation @ centre + translation, False),
            frame_centre=centre,
            frame_scale=scale,
            laplacian=UniformLaplacian(obj.faces, len(obj.vertices), device),
        )
        if not moves:
            # Its own mesh where the user put it: world positions from float64, as Blender
            # places it, then Blender's smooth normals.
            world = torch.tensor(obj.world_vertices(), dtype=torch.float32, device=device)
            state.fixed = (world, vertex_normals(world, state.faces))
        return state

    def parameters(self) -> list[torch.Tensor]:
        return [t for t in (self.control, self.albedo, self.normal_map) if t.requires_grad]

    @torch.no_grad()
    def note_seen(self) -> None:
        """After a backward pass: mark the texels of each trainable map that its gradient
        reached (a texel no view sampled, through the blur and the mip levels, gets exactly
        0). On the device, no host sync."""
        for param, seen in ((self.albedo, self.albedo_seen), (self.normal_map, self.normal_seen)):
            if seen is not None and param.grad is not None:
                seen |= param.grad.ne(0).any(-1)

    def seen_masks(self) -> list[torch.Tensor]:
        """The seen masks [H,W] of the trainable maps, albedo first (for checkpoints)."""
        return [m for m in (self.albedo_seen, self.normal_seen) if m is not None]

    @torch.no_grad()
    def restore_seen(self, masks: list[torch.Tensor] | None) -> None:
        """Set the seen masks from ``seen_masks()`` of a checkpoint; None (a checkpoint from
        before they were kept) marks every texel seen, so the fill overwrites nothing inside
        the islands that training may have painted."""
        own = self.seen_masks()
        if masks is None:
            for mask in own:
                mask.fill_(True)
            return
        if [tuple(m.shape) for m in masks] != [tuple(m.shape) for m in own]:
            raise ValueError("the checkpoint does not match this scene (different seen masks)")
        for mask, saved in zip(own, masks, strict=True):
            mask.copy_(saved.to(device=mask.device, dtype=torch.bool))

    @torch.no_grad()
    def result_maps(self, config: Config) -> tuple[torch.Tensor, torch.Tensor]:
        """The maps a result carries: ``render_maps`` (what the guidance saw), each optimized
        map then filled (``maps.TexelFill``: texels whose blur read an unseen texel from the
        trusted ones around them, a bake margin that continues each island across its seams,
        the rest of the atlas); the user's frozen maps as they are. Blurring first keeps every
        texel a view sampled exactly as rendered (filling first would change them where the
        blur reaches past the seen ones)."""
        albedo, normal_map = self.render_maps(config)
        reach = config.blur_kernel // 2
        if self.albedo_seen is not None:
            albedo = self.map_fill(albedo)(albedo, _erode(self.albedo_seen, reach))
        if self.normal_seen is not None:
            normal_map = self.map_fill(normal_map)(normal_map, _erode(self.normal_seen, reach))
        return albedo, normal_map

    def map_fill(self, tex: torch.Tensor) -> TexelFill:
        """The fill for maps of ``tex``'s size [H,W,C] on this object's rendered mesh, built on
        first use."""
        size = (int(tex.shape[0]), int(tex.shape[1]))
        if size not in self._fills:
            self._fills[size] = TexelFill.build(self.faces, self.uvs, self.uv_faces, *size)
        return self._fills[size]

    @functools.cached_property
    def face_vertices(self) -> torch.Tensor:
        """[m] int64: the rendered mesh's vertices some face uses (what renders), once."""
        return self.faces.unique()

    def rendered_points(self, world: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions and unit normals [N,3] of the rendered mesh, in world (or object)
        coordinates."""
        if world and self.fixed is not None:
            return self.fixed
        return self._points(world)

    def _points(self, world: bool) -> tuple[torch.Tensor, torch.Tensor]:
        control = self.control
        if world:
            control = control @ self.rotation.T + self.translation
        else:
            centre = torch.as_tensor(self.frame_centre, dtype=control.dtype, device=control.device)
            control = control / self.frame_scale + centre
        points = control if self.surface is None else self.surface(control)
        # Blender's smooth normals of the rendered mesh, not the limit surface's exact ones:
        # they are what Blender, the .glb and engines shade the result with, and the frame
        # the normal map is trained in (render/tangents.py).
        return points, vertex_normals(points, self.faces)

    def object_vertices(self) -> np.ndarray:
        """[n,3] float64 control vertices in object coordinates: the user's own plus what
        training moved them by, mapped out of the unit-size frame (so an untrained vertex
        comes back exactly, not rounded through the float32 parameter)."""
        own = np.array(self.obj.vertices, dtype=np.float64)
        if not self.control.requires_grad:
            return own
        moved = self.control.detach().cpu().numpy().astype(np.float64) - self._start
        return own + moved / self.frame_scale

    def object_points(self) -> np.ndarray:
        """[N,3] float64 rendered vertices in object coordinates: the limit surface of
        ``object_vertices`` (its float64 operator), or the vertices themselves."""
        control = self.object_vertices()
        return control if self.surface is None else self.surface.matrix @ control

    def render_maps(self, config: Config) -> tuple[torch.Tensor, torch.Tensor]:
        """The maps as rendered, the normal map stored as (n + 1) / 2 (the renderer's
        convention): optimized maps blurred (the paper's kernel 5, sigma 3), the user's frozen
        maps as they are."""
        albedo, normal_map = self.albedo, self.normal_map
        if albedo.requires_grad:
            albedo = gaussian_blur(albedo, config.blur_kernel, config.blur_sigma)
        if normal_map.requires_grad:
            normal_map = gaussian_blur(normal_map, config.blur_kernel, config.blur_sigma)
        return albedo, (normal_map + 1.0) * 0.5

    @torch.no_grad()
    def clamp_maps(self) -> None:
        """Keep the maps in range after each step: colours and alpha in [0, 1], normals in
        [-1, 1] (the reference's clamps), and the normals' z at least 0: the reference clamps
        z in its shader; clamped in the map instead, the map holds what was rendered and
        shades the same in Blender and engines, which do not clamp."""
        if self.albedo.requires_grad:
            self.albedo.clamp_(0.0, 1.0)
        if self.normal_map.requires_grad:
            self.normal_map.clamp_(-1.0, 1.0)
            self.normal_map[..., 2].clamp_(min=0.0)


def scene_mesh(states: list[ObjectState], config: Config) -> RenderMesh:
    """All objects as one mesh with one material each, in world coordinates."""
    positions, normals, tris, uvs, uv_faces, material = [], [], [], [], [], []
    albedos, normal_maps = [], []
    vertex_offset = uv_offset = 0
    for index, state in enumerate(states):
        p, n = state.rendered_points()
        albedo, normal_map = state.render_maps(config)
        positions.append(p)
        normals.append(n)
        tris.append(state.faces + vertex_offset)
        uvs.append(state.uvs)
        uv_faces.append(state.uv_faces + uv_offset)
        material.append(torch.full((len(state.faces),), index, device=p.device))
        albedos.append(albedo)
        normal_maps.append(normal_map)
        vertex_offset += len(p)
        uv_offset += len(state.uvs)
    return RenderMesh(
        positions=torch.cat(positions),
        normals=torch.cat(normals),
        tris=torch.cat(tris),
        uvs=torch.cat(uvs),
        uv_faces=torch.cat(uv_faces),
        albedo=albedos,
        normal_map=normal_maps,
        material=torch.cat(material),
    )
