"""The optimizer tests' small runs: a few iterations of two 32^2 views on a 12 x 8 UV sphere,
with the tiny in-process CLIP (tests/tiny_clip.py)."""

from __future__ import annotations

from clipmesh.geometry import uv_sphere
from clipmesh.scene import SceneObject

#: Config overrides of a small CPU run (seconds, not minutes).
SMALL = dict(
    iterations=4,
    batch=2,
    render_res=32,
    texture_res=16,
    progress_every=2,
    checkpoint_every=2,
    device="cpu",
    laplacian_start=1.0,
)


def small_sphere(scale: float = 1.0, **kwargs) -> SceneObject:
    """A UV sphere of 12 x 8 segments and radius ``scale``, with UVs; ``kwargs`` go to
    SceneObject (trainable, transform, ...)."""
    mesh = uv_sphere(12, 8)
    return SceneObject(
        "sphere", mesh.vertices * scale, mesh.faces, mesh.uvs, mesh.uv_faces, **kwargs
    )
