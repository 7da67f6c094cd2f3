"""Texture-map post-processing in plain torch (CPU, CUDA, MPS): UV island coverage, seams,
and the bake margin and unseen-texel fill of optimized maps (docs/RENDERING.md, "Map fill")."""

from .fill import MARGIN_AT_1024, TexelFill, margin_width
from .islands import island_mask, texel_centres, to_texel, uv_coverage, uv_islands
from .pull_push import pull_push
from .seams import UVBoundary, across_seam, seam_edges, uv_boundary

__all__ = [
    "MARGIN_AT_1024",
    "TexelFill",
    "UVBoundary",
    "across_seam",
    "island_mask",
    "margin_width",
    "pull_push",
    "seam_edges",
    "texel_centres",
    "to_texel",
    "uv_boundary",
    "uv_coverage",
    "uv_islands",
]
