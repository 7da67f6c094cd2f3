"""Geometry: mesh validation and triangulation, Loop subdivision and the Loop limit surface.

Meshes, validation and the primitives are numpy only, so the Blender side (whose Python has
numpy but not necessarily scipy or torch) may use them; the Loop operators (scipy) and
``LimitSurface`` (torch) are imported on first use.
"""

from ..lazy import lazy_attributes
from .mesh import Triangulation, triangulate, triangulate_loops, validate_mesh, vertex_normals
from .primitives import TriangleMesh, grid, icosahedron, icosphere, uv_sphere
from .topology import MeshError, Topology

__all__ = [
    "LimitSurface",
    "MeshError",
    "Topology",
    "TriangleMesh",
    "Triangulation",
    "grid",
    "icosahedron",
    "icosphere",
    "limit_matrix",
    "loop_subdivide",
    "midpoint_matrix",
    "subdivision_matrix",
    "tangent_matrices",
    "triangulate",
    "triangulate_loops",
    "uv_sphere",
    "validate_mesh",
    "vertex_normals",
]


# Names whose modules need scipy (loop) or torch (limit_surface), by module.
_LAZY = {
    "LimitSurface": "limit_surface",
    "limit_matrix": "loop",
    "loop_subdivide": "loop",
    "midpoint_matrix": "loop",
    "subdivision_matrix": "loop",
    "tangent_matrices": "loop",
}


__getattr__ = lazy_attributes(__name__, _LAZY)
