"""Blender objects and settings -> the engine's ``SceneObject`` and the ``start`` request.

The one place where a Blender object's role becomes the engine's description of it: the
object's panel settings become its ``trainable`` set, a frozen object's look (its image, or its
plain colour) becomes its albedo map, its and the scene's reference images and negatives become
``Target`` lists (``image_targets`` reads the pixels), and ``SceneObject`` and ``Scene``
themselves check the result. The worker receives these very objects
(``clipmesh.worker.messages``) and checks them again as untrusted input, with the same code.
"""

from __future__ import annotations

from collections.abc import Iterable

import bpy
import numpy as np

from ..clipmesh.optim.config import PRESETS
from ..clipmesh.scene import Scene, SceneObject, plain_color
from ..clipmesh.targets import Target
from ..clipmesh.worker.messages import StartRequest, Streaming
from . import scene_arrays
from .image_targets import image_target

__all__ = ["StartError", "config_overrides", "guidance_targets", "scene_object", "start_request"]


class StartError(ValueError):
    """A run cannot start; the message lists every object that cannot take part and why."""


def config_overrides(settings) -> tuple[str, dict]:
    """(preset, overrides) of the scene's ``clipmesh`` settings, as the start message has them.

    The panel's schedule and camera fields are always sent (choosing a preset fills them in);
    the preset supplies everything the panel does not show. A camera range is sent as
    (min, max) whichever order its two fields hold.
    """
    tag = settings.clip_tag.strip() or None
    overrides = {
        "iterations": settings.iterations,
        "batch": settings.batch,
        "render_res": settings.render_res,
        "texture_res": settings.texture_res,
        "distance": sorted(float(v) for v in settings.camera_distance),
        "fov_deg": sorted(float(v) for v in settings.camera_fov),
        "clip_models": [[settings.clip_model.strip(), tag]],
        "seed": settings.seed,
        "device": settings.device,
        "prior_weight": settings.prior_weight if settings.use_prior else 0.0,
        "prior_checkpoint": _prior_checkpoint(settings),
        "guidance": settings.guidance,
        # A folder relative to the .blend ("//models/sd") made absolute; a name or hub id as is.
        "diffusion_model": bpy.path.abspath(settings.diffusion_model.strip()),
        "guidance_scale": settings.guidance_scale,
    }
    return settings.preset, overrides


# The prior an empty Prior Weights field means: the paper preset's, the published one by name.
DEFAULT_PRIOR = PRESETS["paper"]["prior_checkpoint"]


def _prior_checkpoint(settings) -> str | None:
    """The run's ``prior_checkpoint``: None without the prior, the file the user chose, or
    the published prior's name when the field is empty."""
    if not settings.use_prior:
        return None
    path = settings.prior_checkpoint.strip()
    return bpy.path.abspath(path) if path else DEFAULT_PRIOR


def _trainable(props) -> frozenset[str]:
    """The object's panel settings as the engine's trainable parts (empty: frozen)."""
    if props.role == "FROZEN":
        return frozenset()
    flags = (
        ("vertices", props.train_shape),
        ("texture", props.train_texture),
        ("normal_map", props.train_normal),
    )
    return frozenset(part for part, on in flags if on)


def _linear_to_srgb(color: Iterable[float]) -> np.ndarray:
    """RGBA: the engine's maps hold display (sRGB-encoded) values, as CLIP sees images;
    Blender's colour sockets are linear."""
    c = np.clip(np.asarray(list(color), dtype=np.float64), 0.0, 1.0)
    rgb = np.where(c[:3] <= 0.0031308, 12.92 * c[:3], 1.055 * c[:3] ** (1 / 2.4) - 0.055)
    return np.array([*rgb.tolist(), float(c[3]) if len(c) > 3 else 1.0])


def _frozen_look(obj: bpy.types.Object, arrays: scene_arrays.MeshArrays):
    """(albedo, uvs, uv_faces) of a frozen object: its image where it has UVs to map it with,
    else one colour (the image's mean, or the material's colour) painted over it."""
    base = scene_arrays.base_color(obj)
    if isinstance(base, np.ndarray) and arrays.uvs is not None:
        return base, arrays.uvs, arrays.uv_faces
    mean = base.reshape(-1, 4).mean(0) if isinstance(base, np.ndarray) else base
    return plain_color(_linear_to_srgb(mean), len(arrays.triangles), arrays.uvs, arrays.uv_faces)


def guidance_targets(
    props, scene: bpy.types.Scene, cache: dict[str, Target] | None = None
) -> tuple[list[Target], list[Target]]:
    """(images, negatives) of a scene's or an object's settings (``properties._Guidance``).

    The negatives are the Negative Prompt field, the further negative prompts, then the image
    rows marked negative; the images are the other image rows. Rows with no image or an empty
    text are skipped (an artist's unused row); an image that has no pixels is an error.

    Args:
        cache: the targets already read, by image name: an image used in several rows, or by
            several objects, is read once per run (its target is re-weighted, not re-read).

    Raises:
        ValueError: naming every image that cannot be read.
    """
    cache = {} if cache is None else cache
    images, negatives, problems = [], [], []
    texts = [(props.negative_prompt, props.negative_weight)]
    texts += [(row.text, row.weight) for row in props.negative_prompts]
    for text, weight in texts:
        if text.strip():
            negatives.append(Target(text=text.strip(), weight=weight))
    for row in props.image_targets:
        if row.image is None:
            continue
        key = row.image.name_full
        try:
            if key not in cache:
                cache[key] = image_target(row.image, scene=scene)
        except ValueError as error:
            problems.append(str(error))
            continue
        read = cache[key]
        target = Target(image=read.image, weight=row.weight, label=read.label)
        (negatives if row.negative else images).append(target)
    if problems:
        raise ValueError("; ".join(dict.fromkeys(problems)))
    return images, negatives


def scene_object(
    obj: bpy.types.Object,
    depsgraph: bpy.types.Depsgraph,
    image_cache: dict[str, Target] | None = None,
) -> SceneObject:
    """The object as the engine takes it: its evaluated mesh in local space, its
    ``matrix_world``, what it optimizes, its look when frozen, its own prompt, reference
    images, negatives and level.

    Args:
        image_cache: shared by the objects of one run (see ``guidance_targets``).

    Raises:
        ValueError (``MeshError`` among them): naming the object, when it cannot take part.
    """
    arrays = scene_arrays.object_arrays(obj, depsgraph)
    props = obj.clipmesh
    try:
        images, negatives = guidance_targets(props, depsgraph.scene, image_cache)
    except ValueError as error:
        raise ValueError(f"object {obj.name!r}: {error}") from None
    trainable = _trainable(props)
    albedo, uvs, uv_faces = None, arrays.uvs, arrays.uv_faces
    if not trainable:
        albedo, uvs, uv_faces = _frozen_look(obj, arrays)
    return SceneObject(
        obj.name,
        arrays.vertices,
        arrays.triangles,
        uvs,
        uv_faces,
        albedo=albedo,
        transform=arrays.matrix_world,
        trainable=trainable,
        prompt=props.prompt.strip() or None,
        level=props.level,
        images=images,
        negatives=negatives,
    )


def start_request(context: bpy.types.Context, objects: Iterable[bpy.types.Object]) -> StartRequest:
    """The request that starts a run on ``objects`` with the scene's settings: its prompt,
    reference images and negatives, and each object's own.

    Raises:
        StartError: listing every object that cannot take part and why, every image that
            cannot be read, or what the scene lacks (a prompt or a reference image, an object
            to optimize); nothing is started then.
    """
    settings = context.scene.clipmesh
    prompt = settings.prompt.strip()
    objects = list(objects)
    problems, scene_objects, cache = [], [], {}
    images, negatives = [], []
    if not objects:
        problems.append("no objects are selected")
    try:
        images, negatives = guidance_targets(settings, context.scene, cache)
    except ValueError as error:
        problems.append(f"the scene: {error}")
    depsgraph = context.evaluated_depsgraph_get()
    for obj in objects:
        try:
            scene_objects.append(scene_object(obj, depsgraph, cache))
        except ValueError as error:
            problems.append(str(error))
    if not problems:
        try:  # the scene's own checks: a prompt or an image, unique names, something to optimize
            Scene(scene_objects, prompt, images, negatives)
        except ValueError as error:
            problems.append(str(error))
    if problems:
        raise StartError("Cannot start: " + "; ".join(problems))
    preset, overrides = config_overrides(settings)
    streaming = Streaming(every=settings.update_every)
    return StartRequest(
        prompt, scene_objects, preset, overrides, streaming, images=images, negatives=negatives
    )
