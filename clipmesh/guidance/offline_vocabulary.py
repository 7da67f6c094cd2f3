"""The vocabulary of the shipped offline CLIP models (docs/OFFLINE_MODEL.md; issue 7).

Six closed primitives (``clipmesh.geometry.primitives``) in nine colours, captioned
"a red cube": what ``tools/train_offline_model.py`` trains ``offline-shapes`` and
``offline-shapes-eval`` on, and what the end-to-end judges (``clipmesh.eval.judges``) and the
quality benchmark (``clipmesh.bench.quality``) rank. The order of SHAPES and COLOURS is the
order of the captions (``classes``): changing it changes what the training script makes.
"""

from __future__ import annotations

from collections.abc import Sequence

from ..geometry import primitives as prim
from ..render.renderer import UNTEXTURED_GREY

__all__ = ["COLOURS", "SHAPES", "TEMPLATES", "caption", "captions", "classes", "parse_caption"]

#: Shape word -> closed primitive (clipmesh.geometry.primitives).
SHAPES = {
    "cube": prim.cube,
    "sphere": prim.uv_sphere,
    "cylinder": prim.cylinder,
    "cone": prim.cone,
    "torus": prim.torus,
    "pyramid": prim.pyramid,
}
#: Colour word -> linear RGB albedo. "gray" is the optimizer's untextured grey.
COLOURS = {
    "red": (0.85, 0.08, 0.08),
    "green": (0.1, 0.65, 0.15),
    "blue": (0.1, 0.2, 0.85),
    "yellow": (0.9, 0.82, 0.1),
    "white": (0.95, 0.95, 0.95),
    "black": (0.04, 0.04, 0.04),
    "orange": (0.95, 0.45, 0.05),
    "purple": (0.5, 0.1, 0.65),
    "gray": (UNTEXTURED_GREY,) * 3,
}
#: Caption templates; the first is the evaluation caption.
TEMPLATES = (
    "a {colour} {shape}",
    "a photo of a {colour} {shape}",
    "a 3d render of a {colour} {shape}",
    "a rendering of a {colour} {shape}",
    "a {shape} that is {colour}",
)


def classes(colours: Sequence[str] = tuple(COLOURS)) -> list[tuple[str, str]]:
    """(shape, colour) pairs, shape-major."""
    return [(s, c) for s in SHAPES for c in colours]


def caption(shape: str, colour: str, template: int = 0) -> str:
    """A caption such as "a red cube"."""
    return TEMPLATES[template].format(colour=colour, shape=shape)


def captions() -> list[str]:
    """The evaluation captions of all 54 classes, in ``classes`` order."""
    return [caption(shape, colour) for shape, colour in classes()]


def parse_caption(text: str) -> tuple[str, str]:
    """(shape, colour) of an evaluation caption ("a red cube" -> ("cube", "red")).

    Raises:
        ValueError: ``text`` is not the evaluation caption of a class.
    """
    for shape, colour in classes():
        if caption(shape, colour) == text:
            return shape, colour
    raise ValueError(f"not a caption of the offline vocabulary: {text!r}")
