"""What the optimizer works on: objects with control meshes, maps, transforms and roles.

A :class:`Scene` is plain data (numpy arrays), so every front (the CLI, the Blender worker,
tests) builds one the same way; :func:`clipmesh.generate` turns it into torch state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import MeshError, icosphere, uv_sphere, validate_mesh
from .targets import Target, check_targets

__all__ = [
    "MAX_COORDINATE",
    "MAX_LEVEL",
    "MIN_EXTENT",
    "TRAINABLE",
    "Scene",
    "SceneObject",
    "initial_albedo",
    "plain_color",
    "template_sphere",
]

#: What an object may optimize; an empty set means frozen (it only gives context).
TRAINABLE = frozenset({"vertices", "texture", "normal_map"})

#: The paper's prose starts the texture's alpha at 0.85 (transparency can be learned, so the
#: shape may cheat its genus); the reference code's ``init_c`` is parsed but never used, so its
#: alpha starts uniform random like the colour (``Config.initial_alpha`` None).
INITIAL_ALPHA = 0.85

#: Condition number above which an object's transform counts as singular (a zero scale).
MAX_CONDITION = 1e10

#: Largest coordinate of a vertex, in object and in world space (10,000 km in metres): far past
#: any scene, and small enough that its squares and the renderer's float32 stay finite.
MAX_COORDINATE = 1e7

#: Smallest world-space extent (longest side of the bounding box of its face vertices) of an
#: object that is optimized: the views are framed on it, and a point has no size to frame.
MIN_EXTENT = 1e-6

#: Longest name of an object (Blender's own stop at 63 bytes).
MAX_NAME = 1024

#: Largest limit-surface level of one object. Blender's own property stops at 3; each level
#: quadruples the rendered triangles, so a larger one would only exhaust the worker.
MAX_LEVEL = 6

#: Side of the map that paints an object with one colour (:func:`plain_color`).
PLAIN_SIZE = 4


@dataclass
class SceneObject:
    """One object taking part in a generation.

    Attributes:
        name: unique within the scene; names the output files.
        vertices: [n,3] control vertices in object coordinates.
        faces: [F,3] triangles (``geometry.triangulate`` makes them from polygons).
        uvs, uv_faces: [T,2] UVs and their [F,3] index per face corner; None: an xatlas
            atlas is made.
        albedo: [H,W,4] RGBA in [0,1] (row 0 at the top), or None: the paper's start (random
            colour, alpha 0.85, at the configured texture size) when the texture is optimized,
            plain opaque grey when it is not.
        normal_map: [H,W,3] tangent-space normal map in [0,1], or None for flat (0.5, 0.5, 1).
        transform: [4,4] object-to-world matrix.
        trainable: subset of ``TRAINABLE``; empty = frozen context.
        prompt: an optional prompt of its own (it also gets views framed on it).
        level: limit-surface level of this object, or None for the configured one.
        images: reference images of its own (``Target`` images), pulled toward on its framed
            views beside its prompt.
        negatives: texts or images its framed views are pushed away from.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None = None
    uv_faces: np.ndarray | None = None
    albedo: np.ndarray | None = None
    normal_map: np.ndarray | None = None
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    trainable: frozenset[str] = TRAINABLE
    prompt: str | None = None
    level: int | None = None
    images: list[Target] = field(default_factory=list)
    negatives: list[Target] = field(default_factory=list)

    def __post_init__(self) -> None:
        """Every check of one object, on whichever side builds it: Blender (where the user
        reads the message first) and the worker (where the same data arrives untrusted).

        Raises:
            MeshError: for the mesh or its UVs; ValueError: for anything else; both name the
                object.
        """
        if not isinstance(self.name, str) or not 0 < len(self.name) <= MAX_NAME:
            raise ValueError(f"an object's name must be 1 to {MAX_NAME} characters, got "
                             f"{_shown(self.name)}")  # fmt: skip
        try:
            self._validate()
        except MeshError as error:
            raise MeshError(f"object {self.name!r}: {error}") from None
        except ValueError as error:
            raise ValueError(f"object {self.name!r}: {error}") from None

    def _validate(self) -> None:
        self.vertices = _array(self.vertices, np.float64, "vertices")
        self.faces = _array(self.faces, np.int64, "faces")
        validate_mesh(self.vertices, self.faces)
        if not isinstance(self.trainable, set | frozenset | list | tuple) or not all(
            isinstance(part, str) for part in self.trainable
        ):
            raise ValueError(f"trainable must be a set of part names, got {_shown(self.trainable)}")
        self.trainable = frozenset(self.trainable)
        unknown = self.trainable - TRAINABLE
        if unknown:
            raise ValueError(
                f"unknown trainable parts {sorted(unknown)}; choose from {sorted(TRAINABLE)}"
            )
        self.transform = _array(self.transform, np.float64, "transform")
        if self.transform.shape != (4, 4) or not np.isfinite(self.transform).all():
            raise ValueError("transform must be a finite 4x4 matrix")
        if np.linalg.cond(self.transform[:3, :3]) > MAX_CONDITION:
            # Flat in world space: no normals to shade, no area for the guidance to see.
            raise ValueError("its transform is singular (a zero scale?); fix or apply its scale")
        world = self.world_vertices()
        for space, points in (("", self.vertices), (" in world space", world)):
            beyond = np.flatnonzero((np.abs(points) > MAX_COORDINATE).any(axis=1))
            if len(beyond):
                raise ValueError(
                    f"vertex {beyond[0]} lies beyond {MAX_COORDINATE:g} from the origin{space} "
                    f"({', '.join(f'{x:g}' for x in points[beyond[0]])}); move it or apply a "
                    "smaller scale"
                )
        if (self.uvs is None) != (self.uv_faces is None):
            raise MeshError("UVs need both uvs and uv_faces")
        if self.uvs is not None:
            self._validate_uvs()
        self.albedo = _map(self.albedo, 4, "albedo")
        self.normal_map = _map(self.normal_map, 3, "normal_map")
        if self.level is not None and (
            not isinstance(self.level, int | np.integer)
            or isinstance(self.level, bool)
            or not 0 <= self.level <= MAX_LEVEL
        ):
            raise ValueError(
                f"its level must be an integer in 0..{MAX_LEVEL} or None, got {self.level!r}"
            )
        if self.prompt is not None and not isinstance(self.prompt, str):
            raise ValueError("its prompt must be a string or None")
        check_targets(self.images, self.negatives)
        self.images, self.negatives = list(self.images), list(self.negatives)
        if not self.frozen:
            used = world[self.face_vertex_mask()]
            extent = float((used.max(0) - used.min(0)).max())
            if extent < MIN_EXTENT:
                raise ValueError(
                    f"its faces have no size to frame: their vertices span {extent:g} in world "
                    f"space, below the {MIN_EXTENT:g} needed (all at one point?)"
                )

    def _validate_uvs(self) -> None:
        self.uvs = _array(self.uvs, np.float64, "uvs")
        self.uv_faces = _array(self.uv_faces, np.int64, "uv_faces")
        if self.uvs.ndim != 2 or self.uvs.shape[1] != 2:
            raise MeshError(f"uvs must be a [T,2] array, got shape {self.uvs.shape}")
        if self.uv_faces.shape != self.faces.shape:
            raise MeshError(
                f"uv_faces has shape {self.uv_faces.shape}, the faces {self.faces.shape}"
            )
        if self.uv_faces.size and (self.uv_faces.min() < 0 or self.uv_faces.max() >= len(self.uvs)):
            raise MeshError(f"UV indices out of range 0..{len(self.uvs) - 1}")
        if not np.isfinite(self.uvs).all():
            raise MeshError("non-finite UV coordinates")

    @property
    def frozen(self) -> bool:
        return not self.trainable

    @property
    def has_own_targets(self) -> bool:
        """Whether it has a prompt, images or negatives of its own (and so framed views)."""
        return bool(self.prompt or self.images or self.negatives)

    def world_vertices(self) -> np.ndarray:
        """[n,3] control vertices in world coordinates."""
        return self.vertices @ self.transform[:3, :3].T + self.transform[:3, 3]

    def face_vertex_mask(self) -> np.ndarray:
        """[n] bool: the vertices some face uses. Only they render, so only they size the
        object's unit frame and the cameras' framing; loose vertices (common in Blender
        meshes) ride along where they are."""
        mask = np.zeros(len(self.vertices), dtype=bool)
        mask[self.faces.reshape(-1)] = True
        return mask


@dataclass
class Scene:
    """The objects and what scores the whole scene: the prompt, reference images (pulled
    toward, each with its weight beside the prompt's 1) and negatives (texts or images pushed
    away from). A prompt or an image is needed; the prompt may be empty when an image is
    given."""

    objects: list[SceneObject]
    prompt: str
    images: list[Target] = field(default_factory=list)
    negatives: list[Target] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not isinstance(self.objects, list | tuple) or not self.objects:
            raise ValueError("the scene has no objects")
        if not all(isinstance(o, SceneObject) for o in self.objects):
            raise ValueError("the scene's objects must be SceneObjects")
        if not isinstance(self.prompt, str):
            raise ValueError("the prompt must be a string")
        try:
            check_targets(self.images, self.negatives)
        except ValueError as error:
            raise ValueError(f"the scene: {error}") from None
        self.images, self.negatives = list(self.images), list(self.negatives)
        if not self.prompt.strip() and not self.images:
            raise ValueError("the prompt is empty (give a prompt or a reference image)")
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError(f"object names must be unique, got {names}")
        if all(o.frozen for o in self.objects):
            raise ValueError("every object is frozen or has nothing to optimize")

    def bounding_sphere(self, include_frozen: bool = False) -> tuple[np.ndarray, float]:
        """Centre [3] and radius of the sphere around the world-space bounding box of the
        optimized objects' face vertices (the cameras frame what is generated, as the
        reference's keep unit-object distances whatever else its scene holds: a large frozen
        floor must not shrink the object to a few pixels), or of all objects'."""
        chosen = [o for o in self.objects if include_frozen or not o.frozen]
        points = np.vstack([o.world_vertices()[o.face_vertex_mask()] for o in chosen])
        low, high = points.min(0), points.max(0)
        centre = (low + high) / 2
        return centre, float(np.linalg.norm(points - centre, axis=1).max())


def template_sphere(
    name: str = "sphere", prompt: str | None = None, kind: str = "icosphere"
) -> SceneObject:
    """The starting shape, with UVs.

    ``"icosphere"`` (the default) is the reference implementation's template
    (``primitives/sphere.obj``): an icosphere of radius 1 with 642 vertices of valence 5 and 6,
    three subdivisions of the icosahedron. ``"uv_sphere"`` is the 32 x 20 UV sphere of 610
    vertices used before, whose two valence-32 poles the uniform Laplacian pulls on harder.

    Raises:
        ValueError: for another ``kind``.
    """
    kinds = {"icosphere": icosphere, "uv_sphere": uv_sphere}
    if kind not in kinds:
        raise ValueError(f"unknown template kind {kind!r}; choose one of {', '.join(kinds)}")
    mesh = kinds[kind]()
    return SceneObject(name, mesh.vertices, mesh.faces, mesh.uvs, mesh.uv_faces, prompt=prompt)


def initial_albedo(
    size: int, generator: np.random.Generator, alpha: float | None = INITIAL_ALPHA
) -> np.ndarray:
    """[size,size,4] uniform random colour; alpha constant, or uniform random too (None, the
    reference code's start)."""
    rgb = generator.random((size, size, 3))
    if alpha is None:
        return np.concatenate([rgb, generator.random((size, size, 1))], axis=-1)
    return np.concatenate([rgb, np.full((size, size, 1), alpha)], axis=-1)


def plain_color(
    color: np.ndarray, faces: int, uvs: np.ndarray | None, uv_faces: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(albedo [4,4,4], uvs, uv_faces) that paint a mesh of ``faces`` triangles with one RGBA
    ``color``: its own UVs when it has them; else one UV point that every corner samples (an
    xatlas atlas of a large context mesh would cost seconds for nothing)."""
    albedo = np.tile(np.asarray(color, dtype=np.float64), (PLAIN_SIZE, PLAIN_SIZE, 1))
    if uvs is None or uv_faces is None:
        uvs, uv_faces = np.full((1, 2), 0.5), np.zeros((faces, 3), dtype=np.int64)
    return albedo, uvs, uv_faces


def _shown(value: object) -> str:
    """``value`` for a message: its repr, cut to 60 characters."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _array(value: object, dtype: type | None, what: str) -> np.ndarray:
    """``value`` as a numeric array of ``dtype`` (None: its own); ValueError naming ``what``
    for anything that is not numbers (a string, a dict, ragged lists), or integers for
    integers."""
    try:
        array = np.asarray(value)  # strings, dicts, None: dtypes of no number kind
    except (TypeError, ValueError, OverflowError):  # ragged lists, ints past int64
        array = None
    kinds = "biu" if dtype is np.int64 else "biuf"
    if array is None or array.dtype.kind not in kinds:
        kind = "an integer" if dtype is np.int64 else "a numeric"
        raise ValueError(f"{what} must be {kind} array, got {_shown(value)}")
    return array if dtype is None else array.astype(dtype)


def _map(image: np.ndarray | None, channels: int, what: str) -> np.ndarray | None:
    """A map as a [H,W,channels] array with finite values, or None."""
    if image is None:
        return None
    image = _array(image, None, what)
    if image.ndim != 3 or image.shape[2] != channels or 0 in image.shape:
        raise ValueError(f"{what} must be an [H,W,{channels}] image, got shape {image.shape}")
    if not np.isfinite(image).all():
        raise ValueError(f"{what} has non-finite values")
    return image
