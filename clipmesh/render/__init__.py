"""The differentiable renderer, in plain torch (CPU, CUDA, MPS: one code path).

nvdiffrast's four primitives (``rasterize``, ``interpolate``, ``texture``, ``antialias``) plus
depth peeling, the paper's cameras, shading and augmentations, and ``render``, which composes
them for a batch of views. Conventions: docs/RENDERING.md.
"""

from .antialias import antialias, edge_neighbours
from .augment import composite, downsample, gaussian_blur, random_backgrounds
from .camera import (
    Cameras,
    apply_image_offsets,
    held_out_camera,
    image_offsets,
    light_directions,
    look_at,
    perspective,
    sample_cameras,
    transform,
)
from .raster import Fragments, depth_peel, interpolate, rasterize, rasterize_fragments
from .renderer import Rendered, RenderMesh, render
from .shading import composite_layers, diffuse, perturb_normals
from .tangents import TangentFrames, TangentGroups, mikktspace, tangent_groups, vertex_normals
from .texture import build_mipmaps, texture

__all__ = [
    "Cameras",
    "Fragments",
    "RenderMesh",
    "Rendered",
    "TangentFrames",
    "TangentGroups",
    "antialias",
    "apply_image_offsets",
    "build_mipmaps",
    "composite",
    "composite_layers",
    "depth_peel",
    "diffuse",
    "downsample",
    "edge_neighbours",
    "gaussian_blur",
    "held_out_camera",
    "image_offsets",
    "interpolate",
    "light_directions",
    "look_at",
    "mikktspace",
    "perspective",
    "perturb_normals",
    "random_backgrounds",
    "rasterize",
    "rasterize_fragments",
    "render",
    "sample_cameras",
    "tangent_groups",
    "texture",
    "transform",
    "vertex_normals",
]
