"""The CLIP models shipped with the project and the vocabulary they know (docs/OFFLINE_MODEL.md).

Each model is an open_clip ``local-dir:`` folder under ``clipmesh/guidance/models/`` (an
``open_clip_config.json`` and an ``open_clip_model.safetensors``), trained by
``tools/train_offline_model.py`` (``clipmesh.training.offline_clip``) on renders of coloured
primitives. They need no network, so tests and demos can run end to end on machines that
cannot fetch real CLIP weights. ``ModelSpec("offline-shapes", None)`` (and
``--clip offline-shapes``) loads one through the same open_clip path as every other
``local-dir:`` model.

Their vocabulary: six closed primitives (``clipmesh.geometry.primitives``) in nine colours,
captioned "a red cube": what the models are trained on, and what the end-to-end judges
(``clipmesh.eval.judges``) and the quality benchmark (``clipmesh.bench.quality``) rank. The
order of SHAPES and COLOURS is the order of the captions (``classes``): changing it changes
what the training makes.

Numpy and the standard library only (no torch), so the Blender side may list the models.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ..geometry import primitives as prim

__all__ = [
    "COLOURS",
    "MODELS_DIR",
    "SHAPES",
    "SHIPPED_MODELS",
    "TEMPLATES",
    "caption",
    "captions",
    "classes",
    "parse_caption",
    "shipped_model_dir",
]

#: Where the shipped model folders live (package data of ``clipmesh``).
MODELS_DIR = Path(__file__).resolve().parent / "models"

#: Name -> what it is for. ``offline-shapes`` guides; ``offline-shapes-eval``, trained alike
#: from another seed, evaluates (the paper scores with models other than the generator).
SHIPPED_MODELS: dict[str, str] = {
    "offline-shapes": "shapes-and-colours model that guides generation (seed 1)",
    "offline-shapes-eval": "shapes-and-colours model for evaluation (seed 2)",
}

#: Shape word -> closed primitive (clipmesh.geometry.primitives).
SHAPES = {
    "cube": prim.cube,
    "sphere": prim.uv_sphere,
    "cylinder": prim.cylinder,
    "cone": prim.cone,
    "torus": prim.torus,
    "pyramid": prim.pyramid,
}
#: Colour word -> linear RGB albedo. "gray" is the optimizer's untextured grey
#: (``clipmesh.render.renderer.UNTEXTURED_GREY``, which imports torch; tests/test_offline_model.py
#: holds the two equal), so that untextured views read as "a gray <shape>".
COLOURS = {
    "red": (0.85, 0.08, 0.08),
    "green": (0.1, 0.65, 0.15),
    "blue": (0.1, 0.2, 0.85),
    "yellow": (0.9, 0.82, 0.1),
    "white": (0.95, 0.95, 0.95),
    "black": (0.04, 0.04, 0.04),
    "orange": (0.95, 0.45, 0.05),
    "purple": (0.5, 0.1, 0.65),
    "gray": (0.5, 0.5, 0.5),
}
#: Caption templates; the first is the evaluation caption.
TEMPLATES = (
    "a {colour} {shape}",
    "a photo of a {colour} {shape}",
    "a 3d render of a {colour} {shape}",
    "a rendering of a {colour} {shape}",
    "a {shape} that is {colour}",
)


def shipped_model_dir(name: str) -> Path | None:
    """The folder of the shipped model ``name``, or None if no shipped model has that name.

    Raises:
        FileNotFoundError: ``name`` is a shipped model but its files are missing (a broken
            install, or a checkout without the package data).
    """
    if name not in SHIPPED_MODELS:
        return None
    folder = MODELS_DIR / name
    missing = [
        f
        for f in ("open_clip_config.json", "open_clip_model.safetensors")
        if not (folder / f).is_file()
    ]
    if missing:
        raise FileNotFoundError(
            f"The shipped CLIP model {name!r} is incomplete: {missing} missing in {folder}; "
            f"retrain it with: python tools/train_offline_model.py --name {name} "
            "(seeds and settings in docs/OFFLINE_MODEL.md)"
        )
    return folder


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
