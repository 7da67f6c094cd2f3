"""Fixed-camera renders of a result, for preview grids and held-out evaluation views."""

from __future__ import annotations

import math

import numpy as np
import torch

from ..render.camera import Cameras, look_at, orbit_eye, perspective
from ..render.renderer import RenderMesh, render
from ..scene import Scene
from .loop import ObjectResult

__all__ = ["orbit_cameras", "render_result"]


def orbit_cameras(
    centre: np.ndarray,
    radius: float,
    views: int,
    elevation_deg: float = 30.0,
    fov_deg: float = 40.0,
) -> Cameras:
    """``views`` cameras evenly around the scene at one elevation, framing its bounding
    sphere (with a 10% margin)."""
    distance = 1.1 * radius / math.sin(math.radians(fov_deg) / 2)
    centre_t = torch.tensor(centre, dtype=torch.float32)
    azimuth = torch.arange(views, dtype=torch.float32) * (360.0 / views)
    eye = orbit_eye(
        centre_t,
        torch.full((views,), distance),
        azimuth,
        torch.full((views,), float(elevation_deg)),
    )
    return Cameras(
        view=look_at(eye, centre_t),
        proj=perspective(torch.full((views,), fov_deg), near=0.05 * distance, far=4.0 * distance),
        eye=eye,
        fov_deg=torch.full((views,), fov_deg),
        target=centre_t.expand(views, 3),
    )


def render_result(
    scene: Scene,
    objects: list[ObjectResult],
    cameras: Cameras,
    res: int = 256,
    background: float = 1.0,
) -> torch.Tensor:
    """Lit renders [B,res,res,3] of the objects (in their world placement), light at the
    camera."""
    positions, normals, tris, uvs, uv_faces, material, albedos, normal_maps = ([] for _ in range(8))
    vertex_offset = uv_offset = 0
    for index, (obj, result) in enumerate(zip(scene.objects, objects, strict=True)):
        rotation = torch.tensor(obj.transform[:3, :3], dtype=torch.float32)
        translation = torch.tensor(obj.transform[:3, 3], dtype=torch.float32)
        points = torch.tensor(result.vertices, dtype=torch.float32)
        positions.append(points @ rotation.T + translation)
        normals.append(torch.tensor(result.normals, dtype=torch.float32) @ rotation.T)
        tris.append(torch.from_numpy(result.faces) + vertex_offset)
        uvs.append(torch.tensor(result.uvs, dtype=torch.float32))
        uv_faces.append(torch.from_numpy(result.uv_faces) + uv_offset)
        material.append(torch.full((len(result.faces),), index))
        albedos.append(torch.tensor(result.albedo, dtype=torch.float32))
        normal_maps.append(torch.tensor(result.normal_map, dtype=torch.float32))
        vertex_offset += len(points)
        uv_offset += len(result.uvs)
    mesh = RenderMesh(
        torch.cat(positions),
        torch.cat(normals),
        torch.cat(tris),
        torch.cat(uvs),
        torch.cat(uv_faces),
        albedos,
        normal_maps,
        material=torch.cat(material),
    )
    fill = torch.full((1, res, res, 3), float(background))
    with torch.no_grad():
        return render(mesh, cameras, res, fill, light_pos=cameras.eye).image.clamp(0, 1)
