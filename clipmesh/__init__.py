"""CLIP-Mesh engine: text to textured meshes by optimizing Loop limit surfaces under CLIP.

This package imports nothing heavy: the Blender side may use its numpy-only modules without
pulling in torch. Subpackages: ``geometry`` (mesh validation, Loop subdivision, the limit
surface), ``render`` (the differentiable renderer), ``guidance`` (CLIP and the diffusion
prior), ``weights`` (fetching and caching their weights by name), ``optim`` (the optimizer:
``clipmesh.generate(scene, config)``), ``io`` (file formats), ``bench`` (benchmarks that
print JSON).
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    # clipmesh.generate(scene, config) without importing torch when the package is imported.
    if name == "generate":
        from .optim.loop import generate

        return generate
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
