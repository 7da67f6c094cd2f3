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
    Reference images and negatives (:class:`~clipmesh.targets.Target`): ``images`` and
    ``negatives``, on the message (the scene's) and on each object, are lists of
    ``{"text", "weight", "label", "size"}`` (``text`` null and ``size`` [H, W] for an image);
    every image's pixels, in the order the lists appear (the scene's images, its negatives,
    then each object's), are the rows of one array ``pixels`` [sum H*W, 3] float32
    (sRGB-encoded, row 0 at the top), absent when no target is an image: one array for any
    number of images, so they never crowd out the objects' arrays (``MAX_ARRAYS``).
    ``stop``: no fields. The run ends at its next update (within ``Streaming.every``
    iterations) and the worker sends ``done``; closing the worker's stdin does the same.

Worker -> Blender (vertices come back in each object's local space, maps in Blender's pixel
layout, so that applying them is one ``foreach_set`` each)
    ``topology``: ``objects`` (indices of the optimized objects) and ``vertex_counts`` (the
    vertex count of each one's rendered mesh, in the same order: loose vertices count too, so
    it may exceed the largest face index); per object ``faces`` [F,3] int32, ``uvs`` [T,2]
    float32, ``uv_faces`` [F,3] int32 of the rendered mesh. Sent once, before the first
    ``update``. At every report the worker sends ``update`` before ``progress``, so the
    iteration shown is never ahead of the mesh shown.
    ``progress``: ``iteration``, ``iterations``, ``loss``, ``parts``, ``elapsed_s``, ``eta_s``.
    ``update``: ``iteration``, ``objects``; per object ``vertices`` [N,3] float32 and, every
    ``Streaming.maps_every`` updates, ``albedo`` and ``normal`` [h,w,4] float32 pixels.
    ``done``: as ``update`` with the maps always present at full resolution, plus ``stopped``
    (the user stopped the run) and ``iterations`` (how many ran).
    ``error``: ``message``, ``kind`` (``input``: the scene or settings; ``setup``: the worker's
    Python lacks a dependency; ``offline``: weights missing offline; ``numerical``;
    ``internal``: a bug, with its ``traceback``).
    ``log``: ``level``, ``message``.
    ``heartbeat``: ``phase`` and ``count``, the latest progress mark of the worker's work
    (:class:`~clipmesh.liveness.Mark`: a phase's name and a counter that moves, e.g. the
    iteration, the bytes downloaded); no arrays. The worker sends one every
    :data:`HEARTBEAT_INTERVAL_S` seconds from a thread of its own, also while its main thread
    loads models or imports torch. Blender declares the worker hung when no frame at all
    arrives within its timeout, and stuck when frames arrive but the mark does not move (nor
    does a ``topology``, ``update`` or ``progress``, which only the main thread sends).

Every ``decode_*`` function treats the message as hostile: a field of the wrong JSON type, an
index or count out of its bounds, an array of the wrong dtype or shape, NaN or infinity where
values are applied are all a ``ProtocolError`` saying which field of which object. Fields a
message does not define are ignored (a newer sender may add some); the defined ones have no
defaults on the wire.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from ..liveness import MAX_COUNT, MAX_PHASE_CHARS, Mark
from ..protocol import Message, ProtocolError
from ..scene import SceneObject
from ..targets import MAX_IMAGE_SIDE, MAX_TARGETS, Target

__all__ = [
    "HEARTBEAT_INTERVAL_S",
    "MAX_ITERATIONS",
    "MAX_MAP_SIDE",
    "MAX_RESULT_VERTICES",
    "DoneReport",
    "ErrorReport",
    "LogRecord",
    "ObjectUpdate",
    "ProgressReport",
    "StartRequest",
    "Streaming",
    "decode_done",
    "decode_error",
    "decode_heartbeat",
    "decode_log",
    "decode_progress",
    "decode_start",
    "decode_topology",
    "decode_update",
    "encode_heartbeat",
    "encode_start",
    "encode_topology",
    "encode_update",
    "pixels_from_map",
]

#: Seconds between two ``heartbeat`` frames of the worker. Blender sees the progress mark only
#: as often as a beat carries it, so this is also how finely it can tell a moving mark.
HEARTBEAT_INTERVAL_S = 1.0

#: Largest vertex count of a result mesh. Blender allocates the mesh from the topology message
#: alone, before any vertex arrives: 16.7 M vertices is far beyond any generated mesh, and a
#: hostile count of 2**31 would otherwise cost tens of gigabytes there.
MAX_RESULT_VERTICES = 1 << 24

#: Largest side of a streamed or final map in pixels (Blender's images go to 65536; a side
#: over 16384 could only be a sliver within the protocol's 1 GiB per array).
MAX_MAP_SIDE = 1 << 14

#: Largest iteration count in a message: Blender's int properties are 32-bit.
MAX_ITERATIONS = 2**31 - 1

# Elements checked for finiteness per step: np.isfinite on a whole 1 GiB map would allocate a
# 256 MiB boolean array first.
_FINITE_BLOCK = 1 << 20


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
    """A ``start`` message: the scene's objects, prompt, reference images and negatives, and
    the run's settings."""

    prompt: str
    objects: list[SceneObject]
    preset: str = "draft"
    config: dict[str, Any] = field(default_factory=dict)
    streaming: Streaming = field(default_factory=Streaming)
    images: list[Target] = field(default_factory=list)
    negatives: list[Target] = field(default_factory=list)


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


@dataclass
class ProgressReport:
    """A ``progress`` message. Numbers the worker could not give (NaN on its side) are None."""

    iteration: int
    iterations: int
    loss: float | None
    parts: dict[str, float | None]
    elapsed_s: float | None
    eta_s: float | None


@dataclass
class DoneReport:
    """A ``done`` message: the final state of each optimized object and how the run ended.

    Attributes:
        iteration: the iteration of the state sent (as in ``update``).
        iterations: how many iterations ran.
        stopped: whether the user stopped the run.
        objects: the final states, maps at full resolution.
    """

    iteration: int
    iterations: int
    stopped: bool
    objects: list[ObjectUpdate]


@dataclass
class ErrorReport:
    """An ``error`` message: ``kind`` (see the module's list), its text, and a traceback for
    internal errors."""

    kind: str
    message: str
    traceback: str | None


@dataclass
class LogRecord:
    """A ``log`` message: the level's name (``INFO``, ``WARNING``...) and the line."""

    level: str
    message: str


# --------------------------------------------------------------------------------------------
# Checks of JSON values and arrays


def _short(value: Any) -> str:
    """``repr(value)``, cut short: a hostile field may hold a megabyte."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_int(value: Any) -> bool:
    # JSON true/false decode to bool, an int subclass: never a count or an index.
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    """A finite JSON number (not a bool); an int must also convert to a float."""
    if _is_int(value):
        return abs(value) <= 2**1023  # float() of a larger int raises OverflowError
    return isinstance(value, float) and math.isfinite(value)


def _is_count(value: Any) -> bool:
    return _is_int(value) and 0 <= value <= MAX_ITERATIONS


def _is_optional_number(value: Any) -> bool:
    return value is None or _is_number(value)


def _is_str_list(value: Any) -> bool:
    return isinstance(value, list) and all(isinstance(v, str) for v in value)


def _is_matrix4(value: Any) -> bool:
    return (
        isinstance(value, list)
        and len(value) == 4
        and all(
            isinstance(row, list) and len(row) == 4 and all(_is_number(x) for x in row)
            for row in value
        )
    )


def _is_level(value: Any) -> bool:
    # Only the JSON type: SceneObject checks the range, naming the object.
    return value is None or _is_int(value)


def _get(
    fields: Mapping[str, Any], key: str, ok: Callable[[Any], bool], expected: str, what: str
) -> Any:
    """``fields[key]``, which must be present and pass ``ok``; ``expected`` says what passes."""
    if key not in fields:
        raise ProtocolError(f"{what} lacks {key!r}")
    value = fields[key]
    if not ok(value):
        raise ProtocolError(f"{what}: {key!r} must be {expected}, got {_short(value)}")
    return value


def _index_list(value: Any, n: int, what: str) -> list[int]:
    """Distinct object indices in 0..n-1."""
    if not isinstance(value, list) or not all(_is_int(i) for i in value):
        raise ProtocolError(f"{what}: 'objects' must be a list of object indices")
    bad = [i for i in value if not 0 <= i < n]
    if bad:
        raise ProtocolError(f"{what}: object indices {_short(bad)} out of range (0..{n - 1})")
    if len(set(value)) != len(value):
        raise ProtocolError(f"{what}: 'objects' lists an object twice: {_short(value)}")
    return value


def _all_finite(array: np.ndarray) -> bool:
    """Whether every value is finite, in blocks (bounded scratch memory)."""
    flat = array.reshape(-1)
    return all(
        np.isfinite(flat[start : start + _FINITE_BLOCK]).all()
        for start in range(0, flat.size, _FINITE_BLOCK)
    )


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


def _finite_array(array: np.ndarray, name: str) -> np.ndarray:
    """``array``, refused if it holds NaN or infinity (Blender would show it as it is)."""
    if not _all_finite(array):
        raise ProtocolError(f"array {name!r} holds NaN or infinite values")
    return array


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


def _target_fields(targets: Sequence[Target], pixels: list[np.ndarray]) -> list[dict[str, Any]]:
    """The JSON of each target; each image's pixels appended to ``pixels`` as [H*W,3]."""
    out = []
    for target in targets:
        size = None
        if target.image is not None:
            size = list(target.image.shape[:2])
            pixels.append(target.image.reshape(-1, 3))
        out.append({"text": target.text, "weight": target.weight, "label": target.label,
                    "size": size})  # fmt: skip
    return out


def encode_start(request: StartRequest) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(fields, arrays) of the ``start`` message for ``request``."""
    objects, arrays, pixels = [], {}, []
    fields = {
        "prompt": request.prompt,
        "preset": request.preset,
        "config": dict(request.config),
        "streaming": asdict(request.streaming),
        "images": _target_fields(request.images, pixels),
        "negatives": _target_fields(request.negatives, pixels),
        "objects": objects,
    }
    for i, obj in enumerate(request.objects):
        objects.append(
            {
                "name": obj.name,
                "trainable": sorted(obj.trainable),
                "transform": obj.transform.tolist(),
                "prompt": obj.prompt,
                "level": obj.level,
                "images": _target_fields(obj.images, pixels),
                "negatives": _target_fields(obj.negatives, pixels),
            }
        )
        arrays.update(_object_arrays(i, obj))
    if pixels:
        arrays["pixels"] = np.concatenate(pixels).astype(np.float32, copy=False)
    return fields, arrays


def _is_size(value: Any) -> bool:
    return (
        isinstance(value, list)
        and len(value) == 2
        and all(_is_int(v) and 1 <= v <= MAX_IMAGE_SIDE for v in value)
    )


def _target_list(fields: Mapping[str, Any], key: str, what: str) -> list[dict[str, Any]]:
    """The checked JSON of a target list (types and bounds; values are Target's to check)."""
    targets = _get(fields, key, lambda v: isinstance(v, list), "a list", what)
    if len(targets) > MAX_TARGETS:
        raise ProtocolError(f"{what}: {len(targets)} {key}, more than {MAX_TARGETS}")
    checked = []
    for k, target in enumerate(targets):
        where = f"{what}, {key} {k}"
        if not isinstance(target, dict):
            raise ProtocolError(f"{where} must be a JSON object, got {_short(target)}")
        text = _get(target, "text", lambda v: v is None or isinstance(v, str), "a string or null",
                    where)  # fmt: skip
        size = _get(target, "size", lambda v: v is None or _is_size(v),
                    f"null or [height, width] in 1..{MAX_IMAGE_SIDE}", where)  # fmt: skip
        if (text is None) == (size is None):
            raise ProtocolError(f"{where}: give a text or an image's size")
        checked.append({
            "text": text,
            "size": size,
            "weight": _get(target, "weight", _is_number, "a number", where),
            "label": _get(target, "label", lambda v: isinstance(v, str), "a string", where),
        })  # fmt: skip
    return checked


class _Pixels:
    """Hands out the images of the ``pixels`` array in order, once its length is checked."""

    def __init__(self, message: Message, lists: Sequence[Sequence[dict[str, Any]]]) -> None:
        sizes = [t["size"] for targets in lists for t in targets if t["size"] is not None]
        total = sum(h * w for h, w in sizes)
        if total:
            rows = _array(message, "pixels", "float32", (total, 3))
            self.rows = _finite_array(rows, "pixels")
        elif "pixels" in message.arrays:
            raise ProtocolError("start message: 'pixels' is sent but no target is an image")
        self.start = 0

    def targets(
        self, fields: Sequence[dict[str, Any]], what: str, error: type[ValueError] = ValueError
    ) -> list[Target]:
        """The Targets of one list, refused as ``error`` with ``what`` first: an object's as
        the ValueError its own checks raise, the scene's as a ProtocolError (Blender checked
        them before they were sent)."""
        out = []
        for target in fields:
            image = None
            if target["size"] is not None:
                h, w = target["size"]
                image = self.rows[self.start : self.start + h * w].reshape(h, w, 3)
                self.start += h * w
            try:
                out.append(Target(target["text"], image, target["weight"], target["label"]))
            except ValueError as refused:
                raise error(f"{what}: {refused}") from None
        return out


def _object_fields(i: int, fields: Any) -> dict[str, Any]:
    """The JSON fields of object ``i``, each checked for its type before any is used."""
    what = f"start message: object {i}"
    if not isinstance(fields, dict):
        raise ProtocolError(f"{what} must be a JSON object, got {_short(fields)}")
    return {
        "name": _get(fields, "name", lambda v: isinstance(v, str), "a string", what),
        "trainable": _get(fields, "trainable", _is_str_list, "a list of strings", what),
        "transform": _get(fields, "transform", _is_matrix4, "4 rows of 4 numbers", what),
        "prompt": _get(
            fields, "prompt", lambda v: v is None or isinstance(v, str), "a string or null", what
        ),
        "level": _get(fields, "level", _is_level, "an integer or null", what),
        "images": _target_list(fields, "images", what),
        "negatives": _target_list(fields, "negatives", what),
    }


def _decode_object(
    message: Message, i: int, fields: dict[str, Any], pixels: _Pixels
) -> SceneObject:
    faces = _array(message, f"{i}.faces", "int32", (None, 3))
    arrays = {
        "vertices": _array(message, f"{i}.vertices", "float64", (None, 3)),
        "faces": faces.astype(np.int64),
        "uvs": _optional(message, f"{i}.uvs", "float32", (None, 2)),
        "uv_faces": _optional(message, f"{i}.uv_faces", "int32", (len(faces), 3)),
        "albedo": _optional(message, f"{i}.albedo", "float32", (None, None, 4)),
        "normal_map": _optional(message, f"{i}.normal_map", "float32", (None, None, 3)),
    }
    what = f"object {fields['name']!r}"
    fields = {
        **fields,
        "images": pixels.targets(fields["images"], what),
        "negatives": pixels.targets(fields["negatives"], what),
    }
    # SceneObject checks the values (mesh, UVs, maps, transform, parts, level): one place.
    try:
        return SceneObject(**fields, **arrays)
    except ValueError:
        raise  # its own checks (MeshError among them), naming the object
    except Exception as error:
        # Every field's type was checked above, so this is a gap in those checks; it is still
        # the sender's input, and must reach the worker's caller as a protocol error.
        raise ProtocolError(
            f"start message: object {i} ({fields['name']!r}): {type(error).__name__}: {error}"
        ) from error


def decode_start(message: Message) -> StartRequest:
    """The :class:`StartRequest` of a ``start`` message.

    Raises:
        ProtocolError: for a malformed message (a field missing or of the wrong JSON type, an
            array missing or of the wrong dtype or shape).
        ValueError: (``MeshError`` among them) for an object its own checks refuse; the
            message starts with ``object '<name>': ``.
    """
    f = message.fields
    what = "start message"
    prompt = _get(f, "prompt", lambda v: isinstance(v, str), "a string", what)
    preset = _get(f, "preset", lambda v: isinstance(v, str), "a string", what)
    config = _get(f, "config", lambda v: isinstance(v, dict), "an object", what)
    streaming = _get(f, "streaming", lambda v: isinstance(v, dict), "an object", what)
    objects = _get(f, "objects", lambda v: isinstance(v, list), "a list", what)
    known = {f.name for f in fields(Streaming)}
    try:
        streaming = Streaming(**{k: v for k, v in streaming.items() if k in known})
    except ValueError as error:
        raise ProtocolError(f"start message: bad 'streaming': {error}") from None
    images = _target_list(f, "images", what)
    negatives = _target_list(f, "negatives", what)
    # All types first: a bad field of the last object is refused before any mesh is checked.
    checked = [_object_fields(i, o) for i, o in enumerate(objects)]
    lists = [images, negatives, *(t for o in checked for t in (o["images"], o["negatives"]))]
    pixels = _Pixels(message, lists)
    scene_images = pixels.targets(images, "start message: the scene", ProtocolError)
    scene_negatives = pixels.targets(negatives, "start message: the scene", ProtocolError)
    decoded = [_decode_object(message, i, o, pixels) for i, o in enumerate(checked)]
    return StartRequest(prompt, decoded, preset, config, streaming, scene_images, scene_negatives)


# --------------------------------------------------------------------------------------------
# topology


def encode_topology(
    meshes: Mapping[int, tuple[int, np.ndarray, np.ndarray, np.ndarray]],
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(fields, arrays) of ``topology``: object index -> (vertex count, faces [F,3], uvs [T,2],
    uv_faces [F,3])."""
    arrays = {}
    for i, (_, faces, uvs, uv_faces) in meshes.items():
        arrays[f"{i}.faces"] = np.asarray(faces, dtype=np.int32)
        arrays[f"{i}.uvs"] = np.asarray(uvs, dtype=np.float32)
        arrays[f"{i}.uv_faces"] = np.asarray(uv_faces, dtype=np.int32)
    counts = [int(mesh[0]) for mesh in meshes.values()]
    return {"objects": list(meshes), "vertex_counts": counts}, arrays


def decode_topology(
    message: Message, n_objects: int
) -> dict[int, tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """Object index -> (vertex count, faces, uvs, uv_faces) of a ``topology`` message.

    Every count is checked against :data:`MAX_RESULT_VERTICES` before any array is looked at,
    and every index against the count it refers to, so that the mesh Blender allocates from
    this message is the size the message says and no more.
    """
    what = "topology message"
    indices = _index_list(message.fields.get("objects"), n_objects, what)
    counts = message.fields.get("vertex_counts")
    if not isinstance(counts, list) or len(counts) != len(indices):
        raise ProtocolError(f"{what}: 'vertex_counts' must be a list, one count per object")
    for i, count in zip(indices, counts, strict=True):
        if not _is_int(count) or not 0 <= count <= MAX_RESULT_VERTICES:
            raise ProtocolError(
                f"{what}: object {i} has vertex count {_short(count)}, not an integer in "
                f"0..{MAX_RESULT_VERTICES}"
            )
    result = {}
    for i, n_vertices in zip(indices, counts, strict=True):
        faces = _array(message, f"{i}.faces", "int32", (None, 3))
        uvs = _finite_array(_array(message, f"{i}.uvs", "float32", (None, 2)), f"{i}.uvs")
        uv_faces = _array(message, f"{i}.uv_faces", "int32", (len(faces), 3))
        if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
            raise ProtocolError(
                f"topology of object {i}: vertex indices out of range 0..{n_vertices - 1}"
            )
        if uv_faces.size and (uv_faces.min() < 0 or uv_faces.max() >= len(uvs)):
            raise ProtocolError(f"topology of object {i}: UV indices out of range")
        result[i] = (n_vertices, faces, uvs, uv_faces)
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


def _pixels(message: Message, name: str) -> np.ndarray | None:
    """The optional [h,w,4] float32 map ``name``: sides in 1..MAX_MAP_SIDE, values finite."""
    pixels = _optional(message, name, "float32", (None, None, 4))
    if pixels is None:
        return None
    h, w = pixels.shape[:2]
    if not (1 <= h <= MAX_MAP_SIDE and 1 <= w <= MAX_MAP_SIDE):
        raise ProtocolError(f"map {name!r} is {h}x{w}, sides must be in 1..{MAX_MAP_SIDE}")
    return _finite_array(pixels, name)


def decode_update(message: Message, n_objects: int) -> list[ObjectUpdate]:
    """The objects of an ``update`` or ``done`` message, refused if any value is not finite."""
    what = f"{message.type} message"
    _get(message.fields, "iteration", _is_count, f"an integer in 0..{MAX_ITERATIONS}", what)
    states = []
    for i in _index_list(message.fields.get("objects"), n_objects, what):
        vertices = _array(message, f"{i}.vertices", "float32", (None, 3))
        if len(vertices) > MAX_RESULT_VERTICES:
            raise ProtocolError(
                f"{what}: object {i} has {len(vertices)} vertices, over the limit of "
                f"{MAX_RESULT_VERTICES}"
            )
        states.append(
            ObjectUpdate(
                index=i,
                vertices=_finite_array(vertices, f"{i}.vertices"),
                albedo=_pixels(message, f"{i}.albedo"),
                normal=_pixels(message, f"{i}.normal"),
            )
        )
    return states


def decode_done(message: Message, n_objects: int) -> DoneReport:
    """The :class:`DoneReport` of a ``done`` message (its objects as :func:`decode_update`)."""
    what = "done message"
    f = message.fields
    iterations = _get(f, "iterations", _is_count, f"an integer in 0..{MAX_ITERATIONS}", what)
    stopped = _get(f, "stopped", lambda v: isinstance(v, bool), "true or false", what)
    objects = decode_update(message, n_objects)
    return DoneReport(f["iteration"], iterations, stopped, objects)


# --------------------------------------------------------------------------------------------
# progress, error, log


def decode_progress(message: Message) -> ProgressReport:
    """The :class:`ProgressReport` of a ``progress`` message; numbers as floats."""
    what = "progress message"
    f = message.fields
    counts = [
        _get(f, key, _is_count, f"an integer in 0..{MAX_ITERATIONS}", what)
        for key in ("iteration", "iterations")
    ]
    numbers = [
        _get(f, key, _is_optional_number, "a number or null", what)
        for key in ("loss", "elapsed_s", "eta_s")
    ]
    parts = _get(f, "parts", lambda v: isinstance(v, dict), "an object", what)
    for name, value in parts.items():
        if not _is_optional_number(value):
            raise ProtocolError(f"{what}: part {_short(name)} must be a number or null")
    loss, elapsed_s, eta_s = (None if v is None else float(v) for v in numbers)
    return ProgressReport(
        iteration=counts[0],
        iterations=counts[1],
        loss=loss,
        parts={k: None if v is None else float(v) for k, v in parts.items()},
        elapsed_s=elapsed_s,
        eta_s=eta_s,
    )


def decode_error(message: Message) -> ErrorReport:
    """The :class:`ErrorReport` of an ``error`` message."""
    what = "error message"
    f = message.fields
    return ErrorReport(
        kind=_get(f, "kind", lambda v: isinstance(v, str) and v != "", "a kind's name", what),
        message=_get(f, "message", lambda v: isinstance(v, str), "a string", what),
        traceback=_get(
            f, "traceback", lambda v: v is None or isinstance(v, str), "a string or null", what
        ),
    )


def decode_log(message: Message) -> LogRecord:
    """The :class:`LogRecord` of a ``log`` message."""
    what = "log message"
    f = message.fields
    return LogRecord(
        level=_get(f, "level", lambda v: isinstance(v, str), "a level's name", what),
        message=_get(f, "message", lambda v: isinstance(v, str), "a string", what),
    )


# --------------------------------------------------------------------------------------------
# heartbeat


def encode_heartbeat(where: Mark) -> dict[str, Any]:
    """The fields of a ``heartbeat`` carrying the progress mark ``where``."""
    return {"phase": where.phase, "count": int(where.count)}


def _is_phase(value: Any) -> bool:
    # Printable: the phase goes into a message a user reads, on one line.
    return isinstance(value, str) and 0 < len(value) <= MAX_PHASE_CHARS and value.isprintable()


def _is_mark_count(value: Any) -> bool:
    return _is_int(value) and 0 <= value <= MAX_COUNT


def decode_heartbeat(message: Message) -> Mark:
    """The progress :class:`~clipmesh.liveness.Mark` a ``heartbeat`` carries."""
    what = "heartbeat message"
    f = message.fields
    phase_text = f"a printable string of 1 to {MAX_PHASE_CHARS} characters"
    return Mark(
        phase=_get(f, "phase", _is_phase, phase_text, what),
        count=_get(f, "count", _is_mark_count, f"an integer in 0..{MAX_COUNT}", what),
    )
