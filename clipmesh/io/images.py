"""Reference images from files, for the command lines: read with PIL, prepared for CLIP.

``read_image`` reads what PIL can (PNG, JPEG, TIFF, WebP, BMP...), at full depth: 16-bit
files stay 16-bit until ``clipmesh.targets.prepare_image`` scales them, and float TIFFs count
as linear light. Grey images become grey RGB, alpha is composited over white, and images
larger than ``MAX_IMAGE_SIDE`` are shrunk (not refused). Every failure is one ``ValueError``
(``FileNotFoundError`` for a missing file) naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from ..targets import Target, parse_weighted, prepare_image

__all__ = ["image_target", "read_image"]

#: PIL's own guard against decompression bombs is a warning up to 2x its limit and an error
#: beyond; a reference image is shrunk to a megapixel anyway, so the limit only has to stop
#: absurd files (a 1-gigapixel PNG would need 4 GB of memory to decode).
MAX_PIXELS = 1 << 28


def read_image(path: str | Path) -> np.ndarray:
    """[H,W,3] float32 sRGB in [0, 1] (``prepare_image``'s form) of an image file.

    Raises:
        FileNotFoundError: for a missing file; ValueError: for one PIL cannot read, or too
            large to decode.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"reference image {str(path)!r} does not exist")
    try:
        with Image.open(path) as image:
            if image.width * image.height > MAX_PIXELS:
                raise ValueError(
                    f"reference image {str(path)!r} is {image.width}x{image.height}, over "
                    f"{MAX_PIXELS} pixels: too large to read; shrink it first"
                )
            image.draft("RGB", (2048, 2048))  # JPEG: decode at a reduced scale where it can
            pixels, linear = _pixels(image)
    except (UnidentifiedImageError, OSError, SyntaxError) as error:
        raise ValueError(f"cannot read {str(path)!r} as an image: {error}") from None
    return prepare_image(pixels, linear=linear, label=path.name)


def _pixels(image: Image.Image) -> tuple[np.ndarray, bool]:
    """(an array prepare_image takes, whether it is linear) of a PIL image of any mode."""
    mode = image.mode
    if mode in ("I;16", "I;16L", "I;16B", "I;16N"):
        return np.asarray(image).astype(np.uint16), False
    if mode == "I":  # 32-bit integer: how PIL opens some 16-bit files (TIFF, older PNG readers)
        values = np.clip(np.asarray(image, dtype=np.int64), 0, 65535)
        return values.astype(np.uint16), False
    if mode == "F":  # float TIFF: scene-linear by convention
        return np.asarray(image, dtype=np.float32), True
    if mode in ("L", "LA", "RGB", "RGBA"):
        return np.asarray(image), False
    if mode == "1":
        return np.asarray(image.convert("L")), False
    # Palette, CMYK, YCbCr, LAB, HSV, "PA", "RGBa"...: PIL's own conversion, keeping alpha.
    keeps_alpha = "A" in mode or "transparency" in image.info
    return np.asarray(image.convert("RGBA" if keeps_alpha else "RGB")), False


def image_target(spec: str) -> Target:
    """A ``PATH[:WEIGHT]`` command-line argument as a reference image ``Target``.

    Raises:
        FileNotFoundError, ValueError: as ``read_image``, or for a weight that is not a
            finite number above 0.
    """
    path, weight = parse_weighted(spec, "--image")
    return Target(image=read_image(path), weight=weight, label=Path(path).name)
