"""What the guidance compares renders with besides the prompt: reference images and negatives.

A :class:`Target` is a text or an image with a weight. A scene and each of its objects carry
image targets (pulled toward, beside the prompt) and negative targets (texts or images,
pushed away from); ``clipmesh.guidance.objective`` turns them into the loss. This module is
plain data and numpy, so every front (the CLI, Blender, the headless script) prepares an image
the same way, once, before it travels:

- any channel count (grey, grey + alpha, RGB, RGBA) and any integer depth (8, 16 bit) or
  float becomes ``[H,W,3]`` float32 sRGB-encoded values in [0, 1], what CLIP was trained on
  (photos as files store them); linear float pixels (a render, an EXR) are encoded once;
- alpha is composited over white, as a cut-out concept sketch is seen on a page;
- an image larger than :data:`MAX_IMAGE_SIDE` is shrunk by area averaging: CLIP looks at
  224 to 512 pixels, and the wire need not carry a 50-megapixel photo.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "MAX_IMAGE_SIDE",
    "MAX_TARGETS",
    "MAX_WEIGHT",
    "Target",
    "check_targets",
    "parse_weighted",
    "prepare_image",
    "shrink_image",
    "srgb_from_linear",
]

#: Longest side of a target image as it travels and is embedded. Above every CLIP input size
#: (224 to 512), so shrinking to it loses nothing the guidance would see.
MAX_IMAGE_SIDE = 1024

#: Images, or negatives, of one scene or one object: each costs an embedding per model, and a
#: negative a term per view.
MAX_TARGETS = 16

#: Largest weight of a target, against the prompt's 1: an image a thousand times the prompt
#: already guides alone, and a larger weight only brings the loss nearer overflow.
MAX_WEIGHT = 1e3


@dataclass(eq=False)
class Target:
    """A text or an image the renders are compared with, and its weight.

    Attributes:
        text: a prompt, or None for an image.
        image: [H,W,3] float32 sRGB-encoded RGB in [0, 1], row 0 at the top, sides at most
            :data:`MAX_IMAGE_SIDE` (:func:`prepare_image` makes one from anything), or None.
        weight: a number in (0, MAX_WEIGHT]: a positive image's share of the pull beside the prompt
            (weight 1), or a negative's strength.
        label: where it came from, for messages (a file name, a Blender image's name).

    Raises:
        ValueError: for both or neither of text and image, an empty text, a bad image or a
            weight outside (0, MAX_WEIGHT].
    """

    text: str | None = None
    image: np.ndarray | None = None
    weight: float = 1.0
    label: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.label, str):
            raise ValueError(f"target: its label must be a string, got {type(self.label).__name__}")
        name = f" {self.label!r}" if self.label else ""
        if (self.text is None) == (self.image is None):
            raise ValueError(f"target{name}: give a text or an image")
        if self.text is not None and (not isinstance(self.text, str) or not self.text.strip()):
            raise ValueError(f"target{name}: the text is empty")
        if not _is_weight(self.weight):
            raise ValueError(
                f"target{name}: the weight must be a finite number above 0 and at most "
                f"{MAX_WEIGHT:g}, got {self.weight!r}"
            )
        self.weight = float(self.weight)
        if self.image is not None:
            self.image = _checked_image(self.image, name)

    @property
    def is_image(self) -> bool:
        return self.image is not None

    def describe(self) -> str:
        """Short text for logs: the prompt in quotes, or the image's label and size."""
        if self.text is not None:
            return repr(self.text)
        h, w = self.image.shape[:2]
        return f"image {self.label or '(unnamed)'} ({w}x{h})"


def _is_weight(value: object) -> bool:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        return False
    return 0 < float(value) <= MAX_WEIGHT


def _checked_image(image: np.ndarray, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or 0 in image.shape:
        raise ValueError(
            f"image{name} must be an [H,W,3] RGB array (prepare_image makes one), "
            f"got shape {image.shape}"
        )
    if max(image.shape[:2]) > MAX_IMAGE_SIDE:
        raise ValueError(
            f"image{name} is {image.shape[1]}x{image.shape[0]}, over {MAX_IMAGE_SIDE} pixels "
            "a side (prepare_image shrinks it)"
        )
    if image.dtype.kind not in "biuf":
        raise ValueError(f"image{name} must hold numbers, got {image.dtype} values")
    image = np.ascontiguousarray(image, dtype=np.float32)
    if not np.isfinite(image).all() or image.min() < 0 or image.max() > 1:
        raise ValueError(f"image{name} must hold finite values in [0, 1]")
    return image


def check_targets(images: Sequence[Target], negatives: Sequence[Target]) -> None:
    """Checks of one scene's or object's lists: images are images, counts are bounded.

    Raises:
        ValueError: naming the list.
    """
    for what, targets in (("images", images), ("negatives", negatives)):
        if not isinstance(targets, list | tuple):
            raise ValueError(f"its {what} must be a list of Targets, got {type(targets).__name__}")
        if not all(isinstance(t, Target) for t in targets):
            raise ValueError(f"its {what} must be Target objects")
        if len(targets) > MAX_TARGETS:
            raise ValueError(f"it has {len(targets)} {what}, more than {MAX_TARGETS}")
    texts = [t.describe() for t in images if not t.is_image]
    if texts:
        raise ValueError(f"its images hold texts ({', '.join(texts)}): a text is the prompt")


# --------------------------------------------------------------------------------------------
# Preparing an image for CLIP, on whichever front has it.


def srgb_from_linear(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function (IEC 61966-2-1) of linear values, clipped to [0, 1] first."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def shrink_image(image: np.ndarray, max_side: int = MAX_IMAGE_SIDE) -> np.ndarray:
    """[H,W,C] -> [h,w,C] float32 with the longer side at most ``max_side``, by area averaging
    (each output pixel the mean of the input area it covers, so nothing aliases; at whole
    factors, such as a power-of-two map halved, the mean of whole blocks); unchanged if it
    already fits. Reference images and the maps the worker streams are shrunk by it."""
    height, width = image.shape[:2]
    scale = max_side / max(height, width)
    if scale >= 1:
        return image
    out_height, out_width = max(1, round(height * scale)), max(1, round(width * scale))
    image = image.astype(np.float32, copy=False)
    if height % out_height == 0 and width % out_width == 0:
        blocks = image.reshape(out_height, height // out_height, out_width, width // out_width, -1)
        return blocks.mean(axis=(1, 3))
    rows, cols = _area_weights(height, out_height), _area_weights(width, out_width)
    return np.einsum("hH,HWc,wW->hwc", rows, image, cols, optimize=True)


def _area_weights(n: int, m: int) -> np.ndarray:
    """[m,n] matrix averaging n samples into m: row i covers [i n/m, (i + 1) n/m)."""
    edges = np.arange(m + 1) * (n / m)
    starts, ends = edges[:-1, None], edges[1:, None]
    pixel = np.arange(n)[None]
    overlap = np.clip(np.minimum(ends, pixel + 1) - np.maximum(starts, pixel), 0, None)
    return (overlap / (n / m)).astype(np.float32)


def prepare_image(pixels: np.ndarray, *, linear: bool = False, label: str = "") -> np.ndarray:
    """Any image array as CLIP's input: [H,W,3] float32 sRGB in [0, 1], at most
    :data:`MAX_IMAGE_SIDE` a side.

    Args:
        pixels: [H,W] or [H,W,C] with C 1 (grey), 2 (grey + alpha), 3 (RGB) or 4 (RGBA);
            uint8, uint16 (16-bit files), bool, or float (values in [0, 1] when encoded; any
            range when linear, clipped after encoding). Row 0 at the top.
        linear: the values are linear light (a float render, an EXR, a Blender float image):
            they are sRGB-encoded here, once.
        label: names the image in errors.

    Raises:
        ValueError: for a shape or dtype that is no image, an empty image, or non-finite
            values.
    """
    name = f" {label!r}" if label else ""
    image = np.asarray(pixels)
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[2] not in (1, 2, 3, 4):
        raise ValueError(
            f"image{name} must be [H,W] or [H,W,C] with 1 to 4 channels, got {image.shape}"
        )
    if 0 in image.shape[:2]:
        raise ValueError(f"image{name} has no pixels")
    if image.dtype == np.bool_:
        values = image.astype(np.float32)
    elif np.issubdtype(image.dtype, np.unsignedinteger) and image.dtype.itemsize <= 2:
        values = image.astype(np.float32) / np.iinfo(image.dtype).max
    elif np.issubdtype(image.dtype, np.floating):
        values = image.astype(np.float32)
        if not np.isfinite(values).all():
            raise ValueError(f"image{name} has non-finite values")
    else:
        raise ValueError(
            f"image{name} has pixels of type {image.dtype}; 8-bit, 16-bit or float ones are read"
        )
    # Shrink first: the colour work below then runs on at most a megapixel.
    values = shrink_image(values)
    channels = values.shape[2]
    colour = values[..., :1].repeat(3, axis=2) if channels <= 2 else values[..., :3]
    if linear:
        colour = srgb_from_linear(colour)
    colour = np.clip(colour, 0.0, 1.0)
    if channels in (2, 4):
        alpha = np.clip(values[..., -1:], 0.0, 1.0)
        colour = colour * alpha + (1.0 - alpha)  # over white
    return np.ascontiguousarray(colour, dtype=np.float32)


def parse_weighted(spec: str, what: str = "value") -> tuple[str, float]:
    """``VALUE[:WEIGHT]`` of the command lines -> (value, weight).

    The weight is what follows the last colon when that reads as a number; otherwise the whole
    spec is the value (a Windows path ``C:\\art.png``, a prompt ``style: baroque``).

    Raises:
        ValueError: for a weight that reads as a number outside (0, MAX_WEIGHT], or an empty
            value.
    """
    value, weight = spec, 1.0
    head, sep, tail = spec.rpartition(":")
    if sep:
        try:
            weight = float(tail)
        except ValueError:
            weight = 1.0
        else:
            value = head
            if not _is_weight(weight):
                raise ValueError(
                    f"{what} {spec!r}: the weight {tail!r} is not a finite number above 0 and "
                    f"at most {MAX_WEIGHT:g}"
                )
    if not value.strip():
        raise ValueError(f"{what} {spec!r} is empty")
    return value, weight
