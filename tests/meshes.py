"""Test meshes beyond the engine's primitives: curved open fans, high-valence bipyramids, a
bumpy limit surface with a UV seam."""

from __future__ import annotations

import numpy as np

# The geometric judge's surface sampling and chamfer distance are the library's (one
# implementation for the tests, the end-to-end judges and the quality benchmark).
from clipmesh.eval.judges import chamfer, sample_surface

__all__ = [
    "bbox_diagonal",
    "bipyramid",
    "boundary_fan",
    "bumpy_limit_surface",
    "chamfer",
    "height",
    "perturbed",
    "sample_surface",
]


def height(xy: np.ndarray) -> np.ndarray:
    """A smooth, non-symmetric height field, so that normals are not axis-aligned."""
    x, y = xy[..., 0], xy[..., 1]
    return 0.3 * x**2 - 0.2 * y**2 + 0.15 * x * y + 0.1 * x


def boundary_fan(k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A fan of k triangles around vertex 0, which lies on the boundary of the open surface.

    The ring v_1..v_{k+1} spans a half disc (angles 0..pi) with radial jitter, then everything
    is lifted onto ``height``. The outer ring is itself the boundary.
    """
    rng = np.random.default_rng(seed)
    angles = np.linspace(0.0, np.pi, k + 1)
    radii = 1.0 + 0.15 * rng.uniform(-1, 1, k + 1)
    ring = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    xy = np.vstack([[0.0, 0.0], ring])
    vertices = np.column_stack([xy, height(xy)])
    faces = np.stack([np.zeros(k, dtype=np.int64), np.arange(1, k + 1), np.arange(2, k + 2)], 1)
    return vertices, faces


def bipyramid(n: int, seed: int = 0, jitter: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Two apexes of valence n over an n-gon equator (equator vertices have valence 4)."""
    rng = np.random.default_rng(seed)
    angles = 2.0 * np.pi * np.arange(n) / n
    equator = np.stack([np.cos(angles), np.sin(angles), np.zeros(n)], axis=1)
    equator += jitter * rng.standard_normal(equator.shape)
    vertices = np.vstack([equator, [[0.0, 0.0, 0.7]], [[0.0, 0.0, -0.7]]])
    i = np.arange(n)
    top = np.stack([np.full(n, n), i, (i + 1) % n], axis=1)
    bottom = np.stack([np.full(n, n + 1), (i + 1) % n, i], axis=1)
    return vertices, np.vstack([top, bottom])


def perturbed(vertices: np.ndarray, scale: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return vertices + scale * rng.standard_normal(vertices.shape)


def bbox_diagonal(vertices: np.ndarray) -> float:
    return float(np.linalg.norm(vertices.max(0) - vertices.min(0)))


def bumpy_limit_surface(level: int = 1):
    """A 24 x 16 UV sphere bumped in 3 x 2 lobes, as a float64 ``LimitSurface`` at ``level``:
    (surface, control [V,3] tensor). The seam is at +X, the poles on Z."""
    import torch

    from clipmesh.geometry import LimitSurface, uv_sphere

    sphere = uv_sphere(24, 16)
    v = sphere.vertices
    theta, phi = np.arccos(np.clip(v[:, 2], -1, 1)), np.arctan2(v[:, 1], v[:, 0])
    control = v * (1.0 + 0.15 * np.sin(3 * theta) * np.cos(2 * phi))[:, None]
    surface = LimitSurface(sphere.faces, len(v), level, uvs=sphere.uvs,
                           uv_faces=sphere.uv_faces, dtype=torch.float64)  # fmt: skip
    return surface, torch.from_numpy(control)
