"""Geometry: mesh validation and triangulation, Loop subdivision and the Loop limit surface.

``LimitSurface`` imports torch; everything else here is numpy and scipy only.
"""

from .loop import (
    limit_matrix,
    loop_subdivide,
    midpoint_matrix,
    subdivision_matrix,
    tangent_matrices,
)
from .mesh import Triangulation, triangulate, triangulate_loops, validate_mesh
from .primitives import TriangleMesh, grid, icosahedron, uv_sphere
from .topology import MeshError, Topology

__all__ = [
    "LimitSurface",
    "MeshError",
    "Topology",
    "TriangleMesh",
    "Triangulation",
    "grid",
    "icosahedron",
    "limit_matrix",
    "loop_subdivide",
    "midpoint_matrix",
    "subdivision_matrix",
    "tangent_matrices",
    "triangulate",
    "triangulate_loops",
    "uv_sphere",
    "validate_mesh",
]


def __getattr__(name: str):
    # LimitSurface needs torch: import it only when asked for, so that numpy-only users of this
    # package (the Blender side) never pay for torch.
    if name == "LimitSurface":
        from .limit_surface import LimitSurface

        return LimitSurface
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
