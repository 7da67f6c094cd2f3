"""CLIP-Mesh engine: text to textured meshes by optimizing Loop limit surfaces under CLIP.

This package imports nothing heavy: the Blender side may use its numpy-only modules without
pulling in torch. Subpackages: ``geometry`` (mesh validation, Loop subdivision, the limit
surface), ``io`` (file formats), ``bench`` (benchmarks that print JSON).
"""

__version__ = "0.1.0"
