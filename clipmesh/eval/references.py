"""Reference images of ``python -m clipmesh.eval run --images`` and their scoring candidates.

A run from reference images makes one shape per image (``run.py``); its root keeps the whole
list (``references.json`` and ``references/*.png``) and each shape folder its own image
(``reference.png``), stored as 8-bit sRGB: exactly what guided. ``score.py`` ranks each
shape's held-out renders against every distinct reference image of the run
(``reference_candidates``).
"""

from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..io.export import to_uint8, write_json, write_png
from ..io.images import read_image
from ..targets import Target, parse_weighted
from .captions import CAPTIONS_FILE, caption_slug

__all__ = [
    "IMAGE_SUFFIXES",
    "REFERENCES_DIR",
    "REFERENCES_FILE",
    "REFERENCE_FILE",
    "ReferenceCandidates",
    "ReferenceImage",
    "entry_name",
    "read_references",
    "reference_candidates",
    "reference_digest",
    "write_references",
]

REFERENCES_FILE = "references.json"
REFERENCES_DIR = "references"
REFERENCE_FILE = "reference.png"
#: The files a folder given to ``--images`` contributes (case-insensitive).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")


def entry_name(index: int, text: str, count: int) -> str:
    """``<index>-<slug>``, the index zero-padded to the width of ``count - 1`` (at least 3
    digits), so that folders sort in list order."""
    width = max(3, len(str(count - 1)))
    return f"{index:0{width}d}-{caption_slug(text)}"


def reference_digest(pixels: np.ndarray) -> str:
    """SHA-256 (hex) of an 8-bit image [H,W,3] and its size: the identity of a reference image
    (two files with the same pixels are the same candidate)."""
    pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
    return hashlib.sha256(repr(pixels.shape).encode() + pixels.tobytes()).hexdigest()


@dataclass(frozen=True, eq=False)
class ReferenceImage:
    """One reference image of ``run --images``.

    Attributes:
        pixels: [H,W,3] uint8 sRGB, ``read_image``'s prepared image quantized as
            ``reference.png`` stores it (so the stored file is exactly what guided).
        weight: its weight beside the prompt (``PATH:WEIGHT``).
        caption: the prompt given with it, or "" (the prompt is then empty).
        source: the path it was read from, for the records.
    """

    pixels: np.ndarray
    weight: float = 1.0
    caption: str = ""
    source: str = ""

    @property
    def name(self) -> str:
        """The source file's stem (names the unit folders)."""
        return Path(self.source).stem or "image"

    @functools.cached_property
    def digest(self) -> str:
        return reference_digest(self.pixels)

    @property
    def image(self) -> np.ndarray:
        """[H,W,3] float32 in [0, 1]: what guides, and what ``write_png`` stores exactly."""
        return self.pixels.astype(np.float32) / 255.0

    def target(self) -> Target:
        """The scene's image ``Target``."""
        return Target(image=self.image, weight=self.weight, label=Path(self.source).name)

    def record(self) -> dict[str, Any]:
        """What ``unit.json`` and ``result.json`` say of it (``file``: the copy in the folder)."""
        return {
            "file": REFERENCE_FILE,
            "source": self.source,
            "weight": self.weight,
            "sha256": self.digest,
        }


def read_references(specs: list[str]) -> list[ReferenceImage]:
    """The reference images of ``--images`` arguments, in order.

    Each argument is a folder (its image files, IMAGE_SUFFIXES, sorted by name), a ``.txt``
    list (a line ``PATH[:WEIGHT]``, optionally a tab and a caption; blank lines and ``#``
    comments skipped; relative paths from the list's folder), or one ``PATH[:WEIGHT]``.

    Raises:
        ValueError: naming the file (and the list's line) for a missing or unreadable image, a
            bad weight, an empty folder or list, the same image (pixels) twice or the same
            caption twice: R-precision needs each candidate once.
    """
    entries: list[tuple[str, Path, float, str]] = []  # (where, path, weight, caption)
    for spec in specs:
        path = Path(spec)
        if path.is_dir():
            files = sorted(
                p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
            )
            if not files:
                raise ValueError(
                    f"--images {spec}: no image files ({' '.join(IMAGE_SUFFIXES)}) in the folder"
                )
            entries += [(str(p), p, 1.0, "") for p in files]
        elif path.suffix.lower() == ".txt":
            entries += _read_image_list(path)
        else:
            value, weight = parse_weighted(spec, "--images")
            entries.append((value, Path(value), weight, ""))
    references: list[ReferenceImage] = []
    for where, path, weight, caption in entries:
        try:
            pixels = to_uint8(read_image(path))
        except (OSError, ValueError) as error:
            prefix = "" if where == str(path) else f"{where}: "
            raise ValueError(f"{prefix}{error}") from None
        references.append(ReferenceImage(pixels, weight, caption, str(path)))
    if not references:
        raise ValueError("--images: no reference images")
    seen: dict[str, str] = {}
    captions: set[str] = set()
    for ref in references:
        if ref.digest in seen:
            raise ValueError(
                f"--images: {seen[ref.digest]} and {ref.source} are the same image; "
                "each reference may appear once (it is a candidate of the image R-precision)"
            )
        seen[ref.digest] = ref.source
        if ref.caption and ref.caption in captions:
            raise ValueError(f"--images: the caption {ref.caption!r} appears more than once")
        captions.add(ref.caption)
    return references


def _read_image_list(path: Path) -> list[tuple[str, Path, float, str]]:
    """The entries of an image list file (see :func:`read_references`)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ValueError(f"--images: cannot read the list {str(path)!r}: {error}") from None
    entries = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        spec, _, caption = line.partition("\t")
        where = f"{path}:{number}"
        try:
            value, weight = parse_weighted(spec.strip(), "image")
        except ValueError as error:
            raise ValueError(f"{where}: {error}") from None
        image = Path(value)
        if not image.is_absolute():
            image = path.parent / image
        entries.append((where, image, weight, caption.strip()))
    if not entries:
        raise ValueError(f"--images: the list {str(path)!r} names no images")
    return entries


def write_references(root: Path, references: list[ReferenceImage]) -> None:
    """``DIR/references.json`` and ``DIR/references/*.png``: the candidates ``score`` ranks
    the renders against (the whole list, however far the shards are). A folder run with other
    images or with a caption file is refused, so that shapes of two lists never mix (the
    caller writes ``captions.txt`` where the list gives captions)."""
    names = [entry_name(i, r.name, len(references)) for i, r in enumerate(references)]
    manifest = {
        "version": 1,
        "images": [
            {
                "index": i,
                "file": f"{REFERENCES_DIR}/{name}.png",
                "source": ref.source,
                "weight": ref.weight,
                "caption": ref.caption,
                "sha256": ref.digest,
            }
            for i, (ref, name) in enumerate(zip(references, names, strict=True))
        ],
    }
    path = root / REFERENCES_FILE

    def identity(entries: list[dict]) -> list[tuple]:
        return [(e["file"], e["weight"], e["caption"], e["sha256"]) for e in entries]

    if path.is_file():
        try:
            saved = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            saved = None
        if not isinstance(saved, dict) or identity(saved.get("images", [])) != identity(
            manifest["images"]
        ):
            raise ValueError(
                f"{root} was run with other reference images ({path}); use another --out folder"
            )
    elif (root / CAPTIONS_FILE).is_file():
        raise ValueError(
            f"{root} holds a caption run ({root / CAPTIONS_FILE}); use another --out folder"
        )
    (root / REFERENCES_DIR).mkdir(parents=True, exist_ok=True)
    for entry, ref in zip(manifest["images"], references, strict=True):
        if not (root / entry["file"]).is_file():
            write_png(root / entry["file"], ref.image)
    if not path.is_file():
        write_json(path, manifest)


@dataclass(frozen=True)
class ReferenceCandidates:
    """The image candidates: ``images`` [H,W,3] in [0, 1] (one per distinct picture),
    ``labels`` where each came from (relative to the root), ``own`` shape folder -> index of
    its reference."""

    images: list[np.ndarray]
    labels: list[str]
    own: dict[Path, int]


def reference_candidates(root: Path, own: dict[Path, Path]) -> ReferenceCandidates | None:
    """The candidate reference images of shapes under ``root`` (``own``: shape folder -> its
    reference image), or None if no shape has one: the run's list
    (``root/references.json``, in its order: every image of the run, however far the shards
    are) and then any shape's own ``reference.png`` not among them. Pictures with the same
    pixels are one candidate.

    Raises:
        ValueError, FileNotFoundError: for a listed or a shape's reference image that is
            missing or unreadable.
    """
    if not own:
        return None
    images: list[np.ndarray] = []
    labels: list[str] = []
    index: dict[str, int] = {}

    def add(path: Path) -> int:
        pixels = read_image(path)
        digest = reference_digest(to_uint8(pixels))
        if digest not in index:
            index[digest] = len(images)
            images.append(pixels)
            labels.append(path.relative_to(root).as_posix())
        return index[digest]

    manifest = root / REFERENCES_FILE
    if manifest.is_file():
        try:
            entries = json.loads(manifest.read_text("utf-8"))["images"]
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{manifest} is not a reference list: {error}") from None
        for entry in entries:
            add(root / entry["file"])
    indices = {folder: add(path) for folder, path in own.items()}
    return ReferenceCandidates(images, labels, indices)
