"""A small binary glTF 2.0 (``.glb``) writer: textured triangle meshes with tangent frames.

What a game engine needs of a result and nothing more: per mesh one primitive with
``POSITION``, ``NORMAL``, ``TANGENT`` (vec4, w = bitangent sign) and ``TEXCOORD_0``, its
triangle indices, and a material with the RGBA albedo PNG as ``baseColorTexture``, the
tangent-space normal map PNG as ``normalTexture``, ``alphaMode`` / ``alphaCutoff``
(``clipmesh/io/alpha.py``) and ``doubleSided``; the PNGs are embedded. Checked with the Khronos
glTF validator (``tests/test_gltf.py``).

Conventions, the same as Blender's own exporter (``io_scene_gltf2``) so the two files agree:

- axes: the engine's world is Z up, glTF's Y up: (x, y, z) -> (x, z, -y) for positions,
  normals and tangents. A rotation: the winding (counter-clockwise outside) and the bitangent
  signs stay.
- UVs: glTF's V axis points down the image (its origin is the image's top-left), OBJ's and
  Blender's up: v_gltf = 1 - v. The tangent frame stays the image's (T along +u, B toward the
  image's top), which is glTF's too, so the signs do not flip.
- vertices: a glTF vertex carries one position, normal, UV and tangent, so a mesh's vertices
  are its tangent groups (MikkTSpace's: one per position vertex, UV point and UV orientation,
  ``clipmesh/render/tangents.py``); :func:`split_vertices` makes them.
- the material: metallic 0, roughness 1 and ``KHR_materials_specular`` with factor 0, the
  optimizer's matte Lambert shading (Blender exports its result material alike).

numpy and the standard library only.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .alpha import MASK, AlphaMode
from .atomic import atomic_write

__all__ = ["GltfMesh", "glb_bytes", "split_vertices", "write_glb"]

_GLB_MAGIC = 0x46546C67  # "glTF"
_CHUNK_JSON = 0x4E4F534A  # "JSON"
_CHUNK_BIN = 0x004E4942  # "BIN\0"
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_FLOAT, _UNSIGNED_SHORT, _UNSIGNED_INT = 5126, 5123, 5125
_LINEAR, _LINEAR_MIPMAP_LINEAR, _REPEAT = 9729, 9987, 10497
_TRIANGLES = 4
# The renderer samples bilinear with wrapped addressing (clipmesh/render/texture.py).
_SAMPLER = {
    "magFilter": _LINEAR,
    "minFilter": _LINEAR_MIPMAP_LINEAR,
    "wrapS": _REPEAT,
    "wrapT": _REPEAT,
}
# Z up -> Y up: row i of the result is this matrix's row i dotted with (x, y, z).
_Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class GltfMesh:
    """One mesh of a .glb, its vertices already split (:func:`split_vertices`); world space,
    Z up, UVs with v up (the engine's conventions: the writer converts).

    Attributes:
        name: the mesh's (and its node's and material's) name.
        positions: [G,3] vertex positions.
        normals: [G,3] unit normals.
        tangents: [G,4] unit tangent (xyz) and bitangent sign (w, +1 or -1).
        uvs: [G,2] texture coordinates, (0, 0) at the image's bottom-left.
        indices: [F,3] triangles into the G vertices, counter-clockwise seen from outside.
        albedo_png: the RGBA albedo as PNG bytes (straight alpha).
        normal_png: the tangent-space normal map as PNG bytes, or None.
        alpha: how the albedo's alpha is drawn.
        double_sided: whether back faces are drawn.
    """

    name: str
    positions: np.ndarray
    normals: np.ndarray
    tangents: np.ndarray
    uvs: np.ndarray
    indices: np.ndarray
    albedo_png: bytes
    normal_png: bytes | None
    alpha: AlphaMode
    double_sided: bool

    def __post_init__(self) -> None:
        count = len(self.positions)
        for field, columns in (("positions", 3), ("normals", 3), ("tangents", 4), ("uvs", 2)):
            shape = np.shape(getattr(self, field))
            if shape != (count, columns):
                raise ValueError(f"{self.name}: {field} must be [{count},{columns}], got {shape}")
        indices = np.asarray(self.indices)
        if indices.ndim != 2 or indices.shape[1] != 3 or len(indices) == 0:
            raise ValueError(f"{self.name}: indices must be [F,3] with F >= 1, got {indices.shape}")
        if indices.min() < 0 or indices.max() >= count:
            raise ValueError(f"{self.name}: indices outside 0..{count - 1}")
        for field in ("albedo_png", "normal_png"):
            data = getattr(self, field)
            if data is not None and not bytes(data[:8]) == b"\x89PNG\r\n\x1a\n":
                raise ValueError(f"{self.name}: {field} is not a PNG file's bytes")


def _unit(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit vectors [N,3], [N] whether each had a length to normalize)."""
    length = np.linalg.norm(vectors, axis=1)
    good = length > 1e-12
    out = np.zeros_like(vectors)
    out[good] = vectors[good] / length[good, None]
    return out, good


def split_vertices(
    positions: np.ndarray,
    normals: np.ndarray,
    uvs: np.ndarray,
    tangent: np.ndarray,
    sign: np.ndarray,
    index: np.ndarray,
    vertex: np.ndarray,
    uv: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """glTF vertices from a mesh and its tangent groups (``TangentFrames`` as numpy arrays).

    Vertex g is group g: position ``positions[vertex[g]]``, normal ``normals[vertex[g]]``, UV
    ``uvs[uv[g]]``, tangent ``(tangent[g], sign[g])``; the triangles are ``index``.

    Args:
        positions: [V,3]; normals: [V,3] (normalized here; a zero one becomes +Z).
        uvs: [T,2].
        tangent: [G,3] (normalized here; a zero one, a group without a UV area, becomes a
            unit vector orthogonal to its normal: glTF wants unit tangents everywhere).
        sign: [G] or [G,1], its sign is kept (+1 or -1).
        index: [F,3] group of each face corner; vertex, uv: [G].

    Returns:
        (positions [G,3] float32, normals [G,3] float32, tangents [G,4] float32, uvs [G,2]
        float32, indices [F,3] int64).
    """
    vertex, uv = np.asarray(vertex, dtype=np.int64), np.asarray(uv, dtype=np.int64)
    normal, good = _unit(np.asarray(normals, dtype=np.float64)[vertex])
    normal[~good] = (0.0, 0.0, 1.0)
    tangent, good = _unit(np.asarray(tangent, dtype=np.float64).reshape(-1, 3))
    if not good.all():
        # Any unit vector in the normal's plane: the cross product with the axis farthest
        # from the normal.
        bad = normal[~good]
        axis = np.eye(3)[np.argmin(np.abs(bad), axis=1)]
        tangent[~good] = _unit(np.cross(bad, axis))[0]
    w = np.where(np.asarray(sign, dtype=np.float64).reshape(-1) < 0, -1.0, 1.0)
    return (
        np.asarray(positions, dtype=np.float32)[vertex],
        normal.astype(np.float32),
        np.concatenate([tangent, w[:, None]], axis=1).astype(np.float32),
        np.asarray(uvs, dtype=np.float32)[uv],
        np.asarray(index, dtype=np.int64),
    )


class _Binary:
    """The BIN chunk being assembled, and the bufferViews and accessors into it."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, payload: bytes, target: int | None = None) -> int:
        # Every view starts 4-byte aligned: the largest component here is 4 bytes.
        self.data += b"\x00" * (-len(self.data) % 4)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": len(payload)}
        if target is not None:
            view["target"] = target
        self.data += payload
        self.views.append(view)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, kind: str, target: int, bounds: bool = False) -> int:
        component = {np.float32: _FLOAT, np.uint16: _UNSIGNED_SHORT, np.uint32: _UNSIGNED_INT}
        array = np.ascontiguousarray(array)
        accessor = {
            "bufferView": self.view(array.astype(array.dtype.newbyteorder("<")).tobytes(), target),
            "componentType": component[array.dtype.type],
            "count": len(array),
            "type": kind,
        }
        if bounds:  # POSITION must have them; float32 values, exactly as stored
            accessor["min"] = [float(v) for v in array.min(axis=0)]
            accessor["max"] = [float(v) for v in array.max(axis=0)]
        self.accessors.append(accessor)
        return len(self.accessors) - 1


def _gltf_json(meshes: Sequence[GltfMesh], binary: _Binary) -> dict:
    doc: dict = {
        "asset": {"version": "2.0", "generator": "clipmesh"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(meshes)))}],
        "nodes": [],
        "meshes": [],
        "materials": [],
        "textures": [],
        "images": [],
        "samplers": [_SAMPLER],
        "extensionsUsed": ["KHR_materials_specular"],
    }

    def texture(png: bytes, name: str) -> dict:
        image = {"name": name, "bufferView": binary.view(png), "mimeType": "image/png"}
        doc["images"].append(image)
        doc["textures"].append({"sampler": 0, "source": len(doc["images"]) - 1})
        return {"index": len(doc["textures"]) - 1}

    for i, mesh in enumerate(meshes):
        rotate = _Z_UP_TO_Y_UP.T.astype(np.float32)
        tangents = np.asarray(mesh.tangents, dtype=np.float32)
        uvs = np.asarray(mesh.uvs, dtype=np.float32) * np.float32([1, -1]) + np.float32([0, 1])
        attributes = {
            "POSITION": binary.accessor(
                np.asarray(mesh.positions, np.float32) @ rotate, "VEC3", _ARRAY_BUFFER, True
            ),
            "NORMAL": binary.accessor(
                np.asarray(mesh.normals, np.float32) @ rotate, "VEC3", _ARRAY_BUFFER
            ),
            "TANGENT": binary.accessor(
                np.concatenate([tangents[:, :3] @ rotate, tangents[:, 3:]], axis=1),
                "VEC4",
                _ARRAY_BUFFER,
            ),
            "TEXCOORD_0": binary.accessor(uvs, "VEC2", _ARRAY_BUFFER),
        }
        # 16-bit indices where they fit; 65535 is the primitive-restart value, never an index.
        dtype = np.uint16 if len(mesh.positions) < 65535 else np.uint32
        indices = binary.accessor(
            np.asarray(mesh.indices).astype(dtype).reshape(-1), "SCALAR", _ELEMENT_ARRAY_BUFFER
        )
        material = {
            "name": mesh.name,
            "pbrMetallicRoughness": {
                "baseColorTexture": texture(mesh.albedo_png, f"{mesh.name}_albedo"),
                "metallicFactor": 0.0,
                "roughnessFactor": 1.0,
            },
            "alphaMode": mesh.alpha.mode,
            "doubleSided": bool(mesh.double_sided),
            "extensions": {"KHR_materials_specular": {"specularFactor": 0.0}},
        }
        if mesh.alpha.mode == MASK:
            material["alphaCutoff"] = float(mesh.alpha.cutoff)
        if mesh.normal_png is not None:
            material["normalTexture"] = texture(mesh.normal_png, f"{mesh.name}_normal")
        doc["materials"].append(material)
        primitive = {
            "attributes": attributes,
            "indices": indices,
            "material": i,
            "mode": _TRIANGLES,
        }
        doc["meshes"].append({"name": mesh.name, "primitives": [primitive]})
        doc["nodes"].append({"name": mesh.name, "mesh": i})
    return doc


def glb_bytes(meshes: Sequence[GltfMesh]) -> bytes:
    """The .glb file of ``meshes``: one node, mesh and material each, in one scene."""
    if not meshes:
        raise ValueError("a .glb needs at least one mesh")
    binary = _Binary()
    doc = _gltf_json(meshes, binary)
    binary.data += b"\x00" * (-len(binary.data) % 4)
    doc["bufferViews"] = binary.views
    doc["accessors"] = binary.accessors
    doc["buffers"] = [{"byteLength": len(binary.data)}]
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)  # the JSON chunk is padded with spaces, BIN with zeros
    chunks = b"".join(
        struct.pack("<II", len(payload), kind) + payload
        for payload, kind in ((text, _CHUNK_JSON), (bytes(binary.data), _CHUNK_BIN))
    )
    return struct.pack("<III", _GLB_MAGIC, 2, 12 + len(chunks)) + chunks


def write_glb(path: str | os.PathLike, meshes: Sequence[GltfMesh]) -> Path:
    """Write ``meshes`` as one .glb file at ``path``, atomically (``atomic.atomic_write``)."""
    path = Path(path)
    data = glb_bytes(meshes)
    atomic_write(path, lambda handle: handle.write(data))
    return path
