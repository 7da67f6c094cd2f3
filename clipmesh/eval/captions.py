"""Caption files: one caption a line; the 153 object-centric COCO captions ship with the package."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from ..io.export import sanitize_name

__all__ = ["CAPTIONS_FILE", "DEFAULT_CAPTIONS", "caption_slug", "read_captions"]

#: A run folder's candidate captions (``run`` writes it, ``score`` ranks against it).
CAPTIONS_FILE = "captions.txt"

#: The paper's caption set (Dream Fields' object-centric COCO validation split), package data.
DEFAULT_CAPTIONS = "coco_val_153.txt"
_SLUG_LENGTH = 40  # keeps folder names readable and paths well under the usual limits


def read_captions(path: str | os.PathLike | None = None) -> list[str]:
    """The captions of a file in file order, stripped, blank lines skipped.

    ``None`` reads the shipped 153 COCO captions. Raises ``ValueError`` for a file without
    captions or with a caption twice (R-precision needs each caption once among the candidates:
    a duplicate would always tie with itself).
    """
    if path is None:
        text = resources.files(__package__).joinpath("data", DEFAULT_CAPTIONS).read_text("utf-8")
        source = DEFAULT_CAPTIONS
    else:
        text = Path(path).read_text(encoding="utf-8")
        source = str(path)
    captions = [line.strip() for line in text.splitlines() if line.strip()]
    if not captions:
        raise ValueError(f"{source}: no captions")
    seen: set[str] = set()
    for caption in captions:
        if caption in seen:
            raise ValueError(f"{source}: the caption {caption!r} appears more than once")
        seen.add(caption)
    return captions


def caption_slug(caption: str) -> str:
    """A short file-system-safe name for a caption: ``"a blue bicycle."`` -> ``a_blue_bicycle``."""
    slug = sanitize_name(caption.lower())[:_SLUG_LENGTH].strip("._-")
    return slug or "caption"
