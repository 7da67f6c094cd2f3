"""The fields and arrays of each worker message: one definition both sides call.

``clipmesh.protocol`` frames a message (JSON header + raw arrays); this module says what goes
inside each type, so that the Blender side (which builds ``start`` and reads the rest) and the
worker (the other way round) cannot drift apart. numpy and the standard library only.

Arrays of object ``i`` are named ``"<i>.<what>"``: object names are the user's and may contain
anything, indices do not.

Blender -> worker
    ``start``: ``prompt``, ``preset`` (a ``Config`` preset name), ``config`` (overrides of the
    preset), ``streaming`` (:class:`Streaming` as a dict) and ``objects``: per
    :class:`~clipmesh.scene.SceneObject` its ``name``, ``trainable`` (a list, empty: frozen),
    ``transform`` (4x4 nested lists, object to world), ``prompt`` and ``level`` (each null for
    none). Arrays per object: ``vertices`` [V,3] float64 object-local, ``faces`` [F,3] int32,
    optional ``uvs`` [T,2] float32 + ``uv_faces`` [F,3] int32, optional ``albedo`` [H,W,4] and
    ``normal_map`` [H,W,3] float32 (row 0 at the top). The worker decodes them into the very
    ``SceneObject`` Blender built, whose own checks run again on the untrusted copy.
    ``stop``: no fields. The run ends at its next update (within ``Streaming.every``
    iterations) and the worker sends ``done``; closing the worker's stdin does the same.

Worker -> Blender (vertices come back in each object's local space, maps in Blender's pixel
layout, so that applying them is one ``foreach_set`` each)
    ``topology``: ``objects`` (indices of the optimized objects); per object ``faces`` [F,3]
    int32, ``uvs`` [T,2] float32, ``uv_faces`` [F,3] int32 of the rendered mesh. Sent once,
    before the first ``update``. At every report the worker sends ``update`` before
    ``progress``, so the iteration shown is never ahead of the mesh shown.
    ``progress``: ``iteration``, ``iterations``, ``loss``, ``parts``, ``elapsed_s``, ``eta_s``.
    ``update``: ``iteration``, ``objects``; per object ``vertices`` [N,3] float32 and, every
    ``Streaming.maps_every`` updates, ``albedo`` and ``normal`` [h,w,4] float32 pixels.
    ``done``: as ``update`` with the maps always present at full resolution, plus ``stopped``
    (the user stopped the run) and ``iterations`` (how many ran).
    ``error``: ``message``, ``kind`` (``input``: the scene or settings; ``setup``: the worker's
    Python lacks a dependency; ``offline``: weights missing offline; ``numerical``;
    ``internal``: a bug, with its ``traceback``).
    ``log``: ``level``, ``message``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from ..protocol import Message, ProtocolError
from ..scene import SceneObject

__all__ = [
    "ObjectUpdate",
    "StartRequest",
    "Streaming",
    "decode_start",
    "decode_topology",
    "decode_update",
    "encode_start",
    "encode_topology",
    "encode_update",
    "pixels_from_map",
]


@dataclass
class Streaming:
    """How often the viewport hears from a run.

    Attributes:
        every: iterations between updates (the config's ``progress_every``).
        maps_every: updates between refreshes of the maps (they cost far more than vertices).
        maps_res: largest side of the streamed maps in pixels (``done`` is full resolution).

    Raises:
        ValueError: for a value that is not a positive integer.
    """

    every: int = 10
    maps_every: int = 3
    maps_res: int = 256

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"streaming.{name} must be a positive integer, got {value!r}")


@dataclass
class StartRequest:
    """A ``start`` message: the scene's objects and prompt, and the run's settings."""

    prompt: str
    objects: list[SceneObject]
    preset: str = "draft"
    config: dict[str, Any] = field(default_factory=dict)
    streaming: Streaming = field(default_factory=Streaming)


@dataclass
class ObjectUpdate:
    """One optimized object in an ``update`` or ``done`` message (local space, Blender layout).

    Attributes:
        index: the object's index in the ``start`` message.
        vertices: [N,3] float32 rendered-mesh vertices in object-local coordinates.
        albedo, normal: [h,w,4] float32 pixels, bottom row first (Blender's), or None.
    """

    index: int
    vertices: np.ndarray
    albedo: np.ndarray | None = None
    normal: np.ndarray | None = None


def _index_list(value: Any, n: int, what: str) -> list[int]:
    if not isinstance(value, list) or not all(isinstance(i, int) for i in value):
        raise ProtocolError(f"{what}: 'objects' must be a list of object indices")
    bad = [i for i in value if not 0 <= i < n]
    if bad:
        raise ProtocolError(f"{what}: object indices {bad} out of range (0..{n - 1})")
    return value


def _array(message: Message, name: str, dtype: str, shape: Sequence[int | None]) -> np.ndarray:
    """The array ``name`` of ``message``, checked for dtype and shape (None: any length)."""
    array = message.arrays.get(name)
    if array is None:
        raise ProtocolError(f"{message.type} message lacks the array {name!r}")
    if array.dtype != np.dtype(dtype):
        raise ProtocolError(f"array {name!r} is {array.dtype}, expected {dtype}")
    fits = array.ndim == len(shape) and all(
        s is None or s == d for s, d in zip(shape, array.shape, strict=True)
    )
    if not fits:
        want = "x".join("?" if s is None else str(s) for s in shape)
        raise ProtocolError(f"array {name!r} has shape {array.shape}, expected {want}")
    return array


def _optional(message: Message, name: str, dtype: str, shape: Sequence[int | None]):
    return _array(message, name, dtype, shape) if name in message.arrays else None


# --------------------------------------------------------------------------------------------
# start


def _object_arrays(i: int, obj: SceneObject) -> dict[str, np.ndarray]:
    arrays = {
        f"{i}.vertices": np.asarray(obj.vertices, dtype=np.float64),
        f"{i}.faces": np.asarray(obj.faces, dtype=np.int32),
    }
    if obj.uvs is not None:
        arrays[f"{i}.uvs"] = np.asarray(obj.uvs, dtype=np.float32)
        arrays[f"{i}.uv_faces"] = np.asarray(obj.uv_faces, dtype=np.int32)
    for what in ("albedo", "normal_map"):
        image = getattr(obj, what)
        if image is not None:
            arrays[f"{i}.{what}"] = np.asarray(image, dtype=np.float32)
    return arrays


def encode_start(request: StartRequest) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(fields, arrays) of the ``start`` message for ``request``."""
    objects, arrays = [], {}
    for i, obj in enumerate(request.objects):
        objects.append(
            {
                "name": obj.name,
                "trainable": sorted(obj.trainable),
                "transform": obj.transform.tolist(),
                "prompt": obj.prompt,
                "level": obj.level,
            }
        )
        arrays.update(_object_arrays(i, obj))
    fields = {
        "prompt": request.prompt,
        "preset": request.preset,
        "config": dict(request.config),
        "streaming": asdict(request.streaming),
        "objects": objects,
    }
    return fields, arrays


def _field(fields: Mapping[str, Any], key: str, kind: type | tuple[type, ...], what: str) -> Any:
    """``fields[key]``, which must be present and of ``kind``."""
    if key not in fields:
        raise ProtocolError(f"start message: {what} lacks {key!r}")
    value = fields[key]
    if not isinstance(value, kind):
        raise ProtocolError(f"start message: {what} has a bad {key!r}: {value!r:.80}")
    return value


def _decode_object(message: Message, i: int, fields: Mapping[str, Any]) -> SceneObject:
    what = f"object {i}"
    trainable = _field(fields, "trainable", list, what)
    if not all(isinstance(part, str) for part in trainable):
        raise ProtocolError(f"start message: {what}: 'trainable' must be a list of names")
    faces = _array(message, f"{i}.faces", "int32", (None, 3))
    # SceneObject checks the rest (names, transform, mesh, UVs, maps, level): one place.
    return SceneObject(
        name=_field(fields, "name", str, what),
        vertices=_array(message, f"{i}.vertices", "float64", (None, 3)),
        faces=faces.astype(np.int64),
        uvs=_optional(message, f"{i}.uvs", "float32", (None, 2)),
        uv_faces=_optional(message, f"{i}.uv_faces", "int32", (len(faces), 3)),
        albedo=_optional(message, f"{i}.albedo", "float32", (None, None, 4)),
        normal_map=_optional(message, f"{i}.normal_map", "float32", (None, None, 3)),
        transform=_field(fields, "transform", list, what),
        trainable=trainable,
        prompt=_field(fields, "prompt", (str, type(None)), what),
        level=_field(fields, "level", (int, type(None)), what),
    )


def decode_start(message: Message) -> StartRequest:
    """The :class:`StartRequest` of a ``start`` message.

    Raises:
        ProtocolError: for a malformed message; ``ValueError`` (``MeshError`` among them),
            naming the object, for an object its own checks refuse.
    """
    f = message.fields
    prompt = _field(f, "prompt", str, "the message")
    objects = _field(f, "objects", list, "the message")
    config = _field(f, "config", dict, "the message")
    streaming = _field(f, "streaming", dict, "the message")
    try:
        streaming = Streaming(**streaming)
    except TypeError as error:
        raise ProtocolError(f"start message: bad 'streaming': {error}") from None
    if not all(isinstance(o, dict) for o in objects):
        raise ProtocolError("start message: 'objects' must be a list of objects")
    decoded = [_decode_object(message, i, o) for i, o in enumerate(objects)]
    preset = _field(f, "preset", str, "the message")
    return StartRequest(prompt, decoded, preset, config, streaming)


# --------------------------------------------------------------------------------------------
# topology


def encode_topology(
    meshes: Mapping[int, tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(fields, arrays) of ``topology``: object index -> (faces [F,3], uvs [T,2], uv_faces)."""
    arrays = {}
    for i, (faces, uvs, uv_faces) in meshes.items():
        arrays[f"{i}.faces"] = np.asarray(faces, dtype=np.int32)
        arrays[f"{i}.uvs"] = np.asarray(uvs, dtype=np.float32)
        arrays[f"{i}.uv_faces"] = np.asarray(uv_faces, dtype=np.int32)
    return {"objects": list(meshes)}, arrays


def decode_topology(
    message: Message, n_objects: int
) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Object index -> (faces, uvs, uv_faces) of a ``topology`` message."""
    result = {}
    for i in _index_list(message.fields.get("objects"), n_objects, "topology message"):
        faces = _array(message, f"{i}.faces", "int32", (None, 3))
        uvs = _array(message, f"{i}.uvs", "float32", (None, 2))
        uv_faces = _array(message, f"{i}.uv_faces", "int32", (len(faces), 3))
        if faces.size and faces.min() < 0:
            raise ProtocolError(f"topology of object {i} has negative vertex indices")
        if uv_faces.size and (uv_faces.min() < 0 or uv_faces.max() >= len(uvs)):
            raise ProtocolError(f"topology of object {i}: UV indices out of range")
        result[i] = (faces, uvs, uv_faces)
    return result


# --------------------------------------------------------------------------------------------
# update and done


def pixels_from_map(image: np.ndarray) -> np.ndarray:
    """An engine map ([H,W,3|4] in [0,1], row 0 at the top) as Blender pixels: [H,W,4]
    float32, bottom row first, alpha 1 where the map has none."""
    image = np.asarray(image, dtype=np.float32)
    if image.shape[-1] == 3:
        image = np.concatenate([image, np.ones((*image.shape[:2], 1), np.float32)], axis=-1)
    return np.ascontiguousarray(image[::-1])


def encode_update(
    iteration: int, objects: Iterable[ObjectUpdate]
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(fields, arrays) of an ``update`` (or, with more fields added, ``done``) message."""
    indices, arrays = [], {}
    for state in objects:
        indices.append(state.index)
        arrays[f"{state.index}.vertices"] = np.asarray(state.vertices, dtype=np.float32)
        for what in ("albedo", "normal"):
            pixels = getattr(state, what)
            if pixels is not None:
                arrays[f"{state.index}.{what}"] = np.asarray(pixels, dtype=np.float32)
    return {"iteration": int(iteration), "objects": indices}, arrays


def decode_update(message: Message, n_objects: int) -> list[ObjectUpdate]:
    """The objects of an ``update`` or ``done`` message."""
    states = []
    for i in _index_list(message.fields.get("objects"), n_objects, f"{message.type} message"):
        states.append(
            ObjectUpdate(
                index=i,
                vertices=_array(message, f"{i}.vertices", "float32", (None, 3)),
                albedo=_optional(message, f"{i}.albedo", "float32", (None, None, 4)),
                normal=_optional(message, f"{i}.normal", "float32", (None, None, 4)),
            )
        )
    return states
