"""The tests' small runs: a few iterations of two 32^2 views on a 12 x 8 UV sphere, with the
tiny in-process CLIP (tests/tiny_clip.py), as a Config (``small_config``) or as the command
line's flags (``small_run_flags``)."""

from __future__ import annotations

from clipmesh.geometry import uv_sphere
from clipmesh.optim.config import Config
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

# The SMALL fields that `generate` and `eval run` take as flags (--render-res, ...).
_FLAGS = ("iterations", "batch", "render_res", "texture_res", "device")


def small_config(**changes) -> Config:
    """The Config of a small run: SMALL with ``changes`` over it."""
    return Config(**{**SMALL, **changes})


def small_run_flags(**changes) -> list[str]:
    """The command-line flags of a small run: the draft preset at SMALL's sizes, with
    ``changes`` (Config field names, such as ``checkpoint_every``) over them."""
    values = {**{name: SMALL[name] for name in _FLAGS}, **changes}
    flags = ["--preset", "draft"]
    for name, value in values.items():
        flags += [f"--{name.replace('_', '-')}", str(value)]
    return flags


def small_sphere(scale: float = 1.0, **kwargs) -> SceneObject:
    """A UV sphere of 12 x 8 segments and radius ``scale``, with UVs; ``kwargs`` go to
    SceneObject (trainable, transform, ...)."""
    mesh = uv_sphere(12, 8)
    return SceneObject(
        "sphere", mesh.vertices * scale, mesh.faces, mesh.uvs, mesh.uv_faces, **kwargs
    )
