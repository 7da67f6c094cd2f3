"""The torch side of a scene: per-object parameters and the combined mesh the renderer draws."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import xatlas

from ..geometry import LimitSurface
from ..render.augment import gaussian_blur
from ..render.renderer import RenderMesh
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


def _vertex_normals(positions: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals [V,3] of a triangle mesh (for the no-limit ablation)."""
    a, b, c = (positions[faces[:, k]] for k in range(3))
    face_normal = torch.linalg.cross(b - a, c - a)
    normals = torch.zeros_like(positions)
    for k in range(3):
        normals = normals.index_add(0, faces[:, k], face_normal)
    return normals / normals.norm(dim=1, keepdim=True).clamp_min(1e-12)


@dataclass
class ObjectState:
    """One object's parameters (trainable or frozen) and fixed operators, on a device.

    Attributes:
        obj: the scene object it came from.
        control: [n,3] control vertices, object coordinates (a leaf tensor).
        albedo: [H,W,4] and normal_map: [H,W,3] maps (leaf tensors).
        surface: the limit-surface operator, or None when rendering the control mesh itself.
        faces, uvs, uv_faces: the rendered mesh's topology (tensors).
        rotation [3,3], translation [3]: the object-to-world transform.
        laplacian: the regularizer on the control mesh.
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
    laplacian: UniformLaplacian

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
            albedo = initial_albedo(size, rng)
        normal_map = obj.normal_map
        if normal_map is None:
            shape = albedo.shape[:2] if obj.frozen else (size, size)
            normal_map = np.broadcast_to(np.array([0.5, 0.5, 1.0]), (*shape, 3))
        level = config.level if obj.level is None else obj.level
        surface = None
        faces, render_uvs, render_uv_faces = obj.faces, uvs, uv_faces
        if config.limit_surface:
            surface = LimitSurface(
                obj.faces, len(obj.vertices), level, uvs=uvs, uv_faces=uv_faces, device=device
            )
            faces, render_uvs, render_uv_faces = surface.faces, surface.uvs, surface.uv_faces

        def tensor(array, trainable: bool) -> torch.Tensor:
            t = torch.tensor(np.ascontiguousarray(array), dtype=torch.float32, device=device)
            return t.requires_grad_(trainable)

        return cls(
            obj=obj,
            control=tensor(obj.vertices, "vertices" in obj.trainable),
            albedo=tensor(albedo, "texture" in obj.trainable),
            normal_map=tensor(normal_map, "normal_map" in obj.trainable),
            surface=surface,
            faces=torch.as_tensor(faces, dtype=torch.int64, device=device),
            uvs=torch.as_tensor(np.asarray(render_uvs), dtype=torch.float32, device=device),
            uv_faces=torch.as_tensor(render_uv_faces, dtype=torch.int64, device=device),
            rotation=tensor(obj.transform[:3, :3], False),
            translation=tensor(obj.transform[:3, 3], False),
            laplacian=UniformLaplacian(obj.faces, len(obj.vertices), device),
        )

    def parameters(self) -> list[torch.Tensor]:
        return [t for t in (self.control, self.albedo, self.normal_map) if t.requires_grad]

    def rendered_points(self, world: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions and unit normals [N,3] of the rendered mesh, in world (or object)
        coordinates."""
        control = self.control
        if world:
            control = control @ self.rotation.T + self.translation
        if self.surface is None:
            return control, _vertex_normals(control, self.faces)
        return self.surface(control), self.surface.normals(control)

    def render_maps(self, config: Config) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The maps as rendered: optimized maps blurred (the paper's kernel 5, sigma 3), the
        user's frozen maps as they are."""
        albedo, normal_map = self.albedo, self.normal_map
        if albedo.requires_grad:
            albedo = gaussian_blur(albedo, config.blur_kernel, config.blur_sigma)
        if normal_map.requires_grad:
            normal_map = gaussian_blur(normal_map, config.blur_kernel, config.blur_sigma)
        return albedo, normal_map

    @torch.no_grad()
    def clamp_maps(self) -> None:
        """Keep the maps in [0, 1] after each step (colours, alpha, encoded normals)."""
        for t in (self.albedo, self.normal_map):
            if t.requires_grad:
                t.clamp_(0.0, 1.0)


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
