"""How an exported result's alpha is drawn: opaque, alpha-tested (mask) or blended.

The method paints transparency into the albedo's alpha (so that a sphere can fake a handle's
hole). Drawn as blended transparency, as the optimizer composites it, it sorts badly in every
real-time engine: triangles of one mesh are not drawn back to front, so a closed shape shows
its far side through its near side in random patches. Most maps the method paints are either
opaque (alpha near 1 everywhere) or hold holes it carved (alpha near 0 there): alpha testing
against a cutoff (glTF's ``MASK``) draws both correctly, with depth writes and no sorting.
``BLEND`` stays available for those who want the soft edges and sort themselves.

The same choice goes into the glTF written by Blender's exporter (the Blender side builds the
matching material, ``clipmesh_addon/result_objects.py``), into our own glTF writer
(``clipmesh/io/gltf.py``) and into the MTL of the OBJ export (``clipmesh/io/export.py``).

numpy only (the Blender side imports it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = [
    "ALPHA_OPTIONS",
    "BLEND",
    "DEFAULT_CUTOFF",
    "MASK",
    "OPAQUE",
    "OPAQUE_ALPHA",
    "AlphaMode",
    "alpha_mode",
    "binarize_alpha",
    "double_sided",
]

OPAQUE: Literal["OPAQUE"] = "OPAQUE"
MASK: Literal["MASK"] = "MASK"
BLEND: Literal["BLEND"] = "BLEND"
#: The exports' option (``--alpha``): opaque or mask as the map asks ("auto"), or blended
#: where the map has transparency ("blend").
ALPHA_OPTIONS = ("auto", "blend")
#: glTF's own default ``alphaCutoff``.
DEFAULT_CUTOFF = 0.5
#: A map whose alpha is above this everywhere is opaque: the last 1% is the 8-bit rounding and
#: blur of a map meant to be solid (the optimizer's sigmoid never reaches 1 exactly).
OPAQUE_ALPHA = 0.99


@dataclass(frozen=True)
class AlphaMode:
    """How to draw a map's alpha: glTF's ``alphaMode`` and, for ``MASK``, its ``alphaCutoff``.

    Attributes:
        mode: ``"OPAQUE"`` (alpha ignored), ``"MASK"`` (a texel is drawn fully where its alpha
            is >= ``cutoff``, else not at all) or ``"BLEND"`` (alpha blended).
        cutoff: the mask's threshold in (0, 1] for ``MASK``; None otherwise.
    """

    mode: Literal["OPAQUE", "MASK", "BLEND"]
    cutoff: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in (OPAQUE, MASK, BLEND):
            raise ValueError(f"alpha mode must be OPAQUE, MASK or BLEND, got {self.mode!r}")
        if self.mode == MASK:
            _check_cutoff(self.cutoff)
        elif self.cutoff is not None:
            raise ValueError(f"only MASK has a cutoff; {self.mode} got {self.cutoff}")


def _check_cutoff(cutoff: float | None) -> None:
    # 0 would draw every texel (that is OPAQUE); above 1 none.
    if cutoff is None or not 0.0 < cutoff <= 1.0:
        raise ValueError(f"alpha cutoff must be in (0, 1], got {cutoff}")


def alpha_mode(
    alpha: np.ndarray, *, keep_blend: bool = False, cutoff: float = DEFAULT_CUTOFF
) -> AlphaMode:
    """The alpha mode a map's alpha asks for.

    Args:
        alpha: [H,W] (or any shape) alpha in [0, 1], straight (not premultiplied).
        keep_blend: blended transparency where the map has any (the optimizer's own look);
            without it, alpha testing.
        cutoff: the mask's threshold, in (0, 1].

    Returns:
        ``OPAQUE`` when the alpha is above :data:`OPAQUE_ALPHA` everywhere (whatever
        ``keep_blend`` says: blending an opaque map costs sorting and gains nothing); else
        ``BLEND`` with ``keep_blend``, ``MASK`` at ``cutoff`` without.

    Raises:
        ValueError: for an empty or non-finite alpha, or a cutoff outside (0, 1].
    """
    _check_cutoff(cutoff)
    alpha = np.asarray(alpha, dtype=np.float64)
    if alpha.size == 0 or not np.isfinite(alpha).all():
        raise ValueError("alpha must be a non-empty array of finite values")
    if alpha.min() > OPAQUE_ALPHA:
        return AlphaMode(OPAQUE)
    return AlphaMode(BLEND) if keep_blend else AlphaMode(MASK, float(cutoff))


def binarize_alpha(alpha: np.ndarray, cutoff: float) -> np.ndarray:
    """``alpha`` [...] as a mask draws it: 1 where ``alpha >= cutoff`` (glTF's rule), else 0;
    float64, the same shape. For formats that cannot say "alpha test" (MTL's ``map_d`` is
    blended by every reader): a blended 0/1 alpha is the mask."""
    _check_cutoff(cutoff)
    return (np.asarray(alpha, dtype=np.float64) >= cutoff).astype(np.float64)


def double_sided(mode: AlphaMode, faces: np.ndarray) -> bool:
    """Whether a mesh drawn with ``mode`` needs its back faces: unless it is opaque and closed
    (every edge shared by exactly two of ``faces`` [F,3]), its inside can show (through a
    hole the alpha cuts, past an open border), and culling it would show nothing there."""
    if mode.mode != OPAQUE:
        return True
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"faces: expected a non-empty [F,3] array, got shape {faces.shape}")
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return not bool(np.all(counts == 2))
