"""A preview image of a run's result, rendered by Blender itself (headless runs, the demo).

Cycles on the CPU, because it renders in background mode on any machine (EEVEE needs a GPU
context). The camera looks at the objects' bounding sphere from the held-out pose of the
paper's evaluation (45 degrees up, from the front: -Y); a sun and a grey world light them.
Everything the render adds to the file (camera, light, world, render settings) is removed or
put back afterwards, so the saved .blend stays the user's scene.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

__all__ = ["render_preview"]

ELEVATION_DEG = 45.0
FOV_DEG = 40.0


def _bounding_sphere(objects: Iterable[bpy.types.Object]) -> tuple[Vector, float]:
    points = np.array(
        [tuple(o.matrix_world @ Vector(corner)) for o in objects for corner in o.bound_box]
    )
    low, high = points.min(0), points.max(0)
    centre = (low + high) / 2
    return Vector(centre), float(np.linalg.norm(points - centre, axis=1).max())


def _look_at(eye: Vector, target: Vector) -> Matrix:
    # Blender cameras look down their local -Z with +Y up.
    rotation = (target - eye).to_track_quat("-Z", "Y").to_matrix().to_4x4()
    return Matrix.Translation(eye) @ rotation


def render_preview(
    objects: Iterable[bpy.types.Object], path: str | Path, size: int = 256, samples: int = 16
) -> Path:
    """Render ``objects`` to a PNG at ``path`` ([size, size] pixels); the path written."""
    objects = list(objects)
    if not objects:
        raise ValueError("nothing to render: no objects")
    scene = bpy.context.scene
    render, cycles = scene.render, scene.cycles
    saved = {
        "camera": scene.camera,
        "world": scene.world,
        "engine": render.engine,
        "resolution": (render.resolution_x, render.resolution_y, render.resolution_percentage),
        "filepath": render.filepath,
        "format": render.image_settings.file_format,
        "samples": cycles.samples,
        "device": cycles.device,
    }
    hidden = [o for o in scene.objects if o not in objects and not o.hide_render]
    centre, radius = _bounding_sphere(objects)
    distance = radius / math.sin(math.radians(FOV_DEG) / 2) * 1.1
    elevation = math.radians(ELEVATION_DEG)
    eye = centre + distance * Vector((0.0, -math.cos(elevation), math.sin(elevation)))

    camera_data = bpy.data.cameras.new("CLIP-Mesh preview")
    camera_data.angle = math.radians(FOV_DEG)
    camera = bpy.data.objects.new("CLIP-Mesh preview", camera_data)
    camera.matrix_world = _look_at(eye, centre)
    sun_data = bpy.data.lights.new("CLIP-Mesh preview", "SUN")
    sun_data.energy = 3.0
    sun = bpy.data.objects.new("CLIP-Mesh preview light", sun_data)
    sun.matrix_world = _look_at(centre + Vector((1.0, -2.0, 3.0)), centre)
    world = bpy.data.worlds.new("CLIP-Mesh preview")
    world.color = (0.35, 0.35, 0.35)
    for obj in (camera, sun):
        scene.collection.objects.link(obj)
    try:
        for obj in hidden:
            obj.hide_render = True
        scene.camera, scene.world = camera, world
        render.engine = "CYCLES"
        cycles.device, cycles.samples = "CPU", samples
        render.resolution_x = render.resolution_y = size
        render.resolution_percentage = 100
        render.image_settings.file_format = "PNG"
        render.filepath = str(Path(path).resolve())
        bpy.ops.render.render(write_still=True)
    finally:
        for obj in hidden:
            obj.hide_render = False
        scene.camera, scene.world = saved["camera"], saved["world"]
        render.engine = saved["engine"]
        render.resolution_x, render.resolution_y, render.resolution_percentage = saved["resolution"]
        render.filepath = saved["filepath"]
        render.image_settings.file_format = saved["format"]
        cycles.samples, cycles.device = saved["samples"], saved["device"]
        bpy.data.objects.remove(camera)
        bpy.data.objects.remove(sun)
        bpy.data.cameras.remove(camera_data)
        bpy.data.lights.remove(sun_data)
        bpy.data.worlds.remove(world)
    return Path(path)
