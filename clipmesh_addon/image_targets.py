"""Blender image datablocks -> the engine's image ``Target`` (numpy, no torch).

A reference image picked in the panel travels to the worker as ``[H,W,3]`` float32 sRGB-encoded
pixels, row 0 at the top (``clipmesh.targets``). This module reads a datablock's pixels and
says how they are encoded; ``clipmesh.targets.prepare_image`` does the rest (encoding,
alpha over white, shrinking), as it does for the command line's image files:

- ``Image.pixels`` has the bottom row first: flipped here.
- A byte image's pixels are its stored values, display-encoded (sRGB) for a photo or a
  painting: passed as they are. A byte image in a linear colour space (*Linear Rec.709*,
  *ACEScg*, ...) holds linear values: encoded once. *Non-Color* and the other display or log
  spaces (*Display P3*, *Filmic Log*, ...) are passed as they are: close enough for CLIP, which
  has seen every kind of photo.
- A float image (an EXR, a 16-bit PNG, a float painting) is scene-linear, with its colour
  premultiplied by its alpha, as Blender keeps every float buffer: un-premultiplied and encoded
  once; a *Non-Color* float image is data, passed as it is.
- The *Render Result* (and the compositor's *Viewer Node*) has no pixels in Python: it is saved
  through the scene's colour management (its view transform, as the render window shows it) to
  a temporary 8-bit PNG and read back.
"""

from __future__ import annotations

import logging
import os
import tempfile

import bpy
import numpy as np

from ..clipmesh.targets import Target, prepare_image, shrink_image

__all__ = ["image_pixels", "image_target"]

log = logging.getLogger(__name__)

#: Colour spaces (Blender's OpenColorIO names) whose values are linear light; besides these,
#: every name starting "Linear" (Linear Rec.709, Linear Rec.2020, Linear CIE-XYZ D65, ...).
LINEAR_SPACES = frozenset({"ACEScg", "ACES2065-1", "scene_linear"})

#: Images Blender composes on the fly and keeps no Python-readable pixels for.
_RENDERED = frozenset({"RENDER_RESULT", "COMPOSITING"})


def is_linear_space(name: str) -> bool:
    """Whether the colour space ``name`` holds linear light (not display-encoded values)."""
    return name in LINEAR_SPACES or name.lower().startswith("linear")


def _no_pixels(image: bpy.types.Image) -> ValueError:
    """The error for an image that has nothing to read, saying what to do about it."""
    if image.packed_file is None and image.filepath:
        path = bpy.path.abspath(image.filepath, library=image.library)
        why = "cannot be read as an image" if os.path.isfile(path) else "is missing"
        return ValueError(
            f"image {image.name!r} has no pixels: its file {path!r} {why} (pick or reload "
            "the file in the Image Editor)"
        )
    return ValueError(f"image {image.name!r} has no pixels")


def _read_pixels(image: bpy.types.Image) -> np.ndarray:
    """The image's pixels as [H,W,C] float32, row 0 at the top.

    ``foreach_get`` copies the whole buffer as float32 (16 bytes a pixel for RGBA: an 8k x 8k
    image takes 1 GiB for the moment of the copy); there is no cheaper read of part of it.
    """
    width, height = image.size
    count = len(image.pixels)  # triggers the load of a file image; 0 when it fails
    if width * height == 0 or count == 0 or count % (width * height):
        raise _no_pixels(image)
    channels = count // (width * height)
    pixels = np.empty(count, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    return pixels.reshape(height, width, channels)[::-1]


def _saved_render(image: bpy.types.Image, scene: bpy.types.Scene | None) -> np.ndarray:
    """[H,W,4] byte-encoded pixels (as float32 in [0, 1], row 0 at the top) of a Render Result
    or Viewer image: saved as the render window shows it, through ``scene``'s colour
    management, to a temporary 8-bit PNG, read back, and both removed again."""
    scene = scene or bpy.context.scene
    settings = scene.render.image_settings
    # Saved as a still PNG whatever the scene's output is (a movie, an EXR); put back after.
    saved = {
        "file_format": settings.file_format,
        "color_mode": settings.color_mode,
        "color_depth": settings.color_depth,
    }
    if hasattr(settings, "media_type"):  # Blender 5.0 and later
        saved = {"media_type": settings.media_type, **saved}
    handle, path = tempfile.mkstemp(prefix="clipmesh-render-", suffix=".png")
    os.close(handle)
    loaded = None
    try:
        if "media_type" in saved:
            settings.media_type = "IMAGE"
        # With its alpha (a transparent film's), which prepare_image puts over white.
        settings.file_format, settings.color_mode, settings.color_depth = "PNG", "RGBA", "8"
        try:
            image.save_render(path, scene=scene)
        except RuntimeError as error:
            raise ValueError(
                f"image {image.name!r} has no pixels yet ({str(error).strip()}): render first "
                "(F12), or save the render as an image and pick that"
            ) from None
        loaded = bpy.data.images.load(path)
        return _read_pixels(loaded)
    finally:
        for name, value in saved.items():
            setattr(settings, name, value)
        if loaded is not None:
            bpy.data.images.remove(loaded)
        os.unlink(path)


def image_pixels(
    image: bpy.types.Image, scene: bpy.types.Scene | None = None
) -> tuple[np.ndarray, bool]:
    """(pixels, linear) of an image datablock: [H,W,C] float32 (C = 1 to 4), row 0 at the top,
    at most ``MAX_IMAGE_SIDE`` a side (a larger one is shrunk here, by area averaging, before
    any colour work), straight alpha; ``linear`` says whether the values are linear light (to
    be sRGB-encoded once) or already encoded.

    Args:
        image: any image datablock (a file, a packed, generated or painted image, the Render
            Result).
        scene: whose colour management saves a Render Result (default: the context's).

    Raises:
        ValueError: naming the image, when it has no pixels (a missing file, nothing rendered).
    """
    if image.type in _RENDERED:
        return shrink_image(_saved_render(image, scene)), False
    pixels = shrink_image(_read_pixels(image))
    space = image.colorspace_settings
    data = space.is_data or space.name == "Non-Color"
    if pixels.shape[2] == 4 and image.alpha_mode in ("CHANNEL_PACKED", "NONE"):
        pixels = pixels[..., :3]  # the alpha holds other data, or is to be ignored
    if not image.is_float:
        return pixels, not data and is_linear_space(space.name)
    if pixels.shape[2] == 4 and not data:
        # Blender keeps float buffers premultiplied; prepare_image composites straight alpha.
        alpha = pixels[..., 3:]
        colour = np.divide(pixels[..., :3], alpha, out=pixels[..., :3].copy(), where=alpha > 0)
        pixels = np.concatenate([colour, alpha], axis=2)
    return pixels, not data


def image_target(
    image: bpy.types.Image, weight: float = 1.0, scene: bpy.types.Scene | None = None
) -> Target:
    """The image as the engine's ``Target`` (labelled with the datablock's name).

    Raises:
        ValueError: naming the image, when it has no pixels or the weight is no positive
            number.
    """
    pixels, linear = image_pixels(image, scene)
    log.debug(
        "image %r: %dx%d, %s",
        image.name,
        pixels.shape[1],
        pixels.shape[0],
        "linear" if linear else "encoded",
    )
    return Target(
        image=prepare_image(pixels, linear=linear, label=image.name),
        weight=weight,
        label=image.name,
    )
