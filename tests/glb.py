"""Reading a .glb in the tests, independently of any writer: its JSON, its accessors as numpy
arrays, its embedded images' bytes (glTF 2.0 spec, "Binary glTF Layout")."""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
               5126: np.float32}  # fmt: skip
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
#: glTF's Y up -> Blender's Z up: (x, y, z) -> (x, -z, y), the inverse of the exporters'.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class Glb:
    """A parsed .glb: ``doc`` its JSON, ``binary`` its BIN chunk."""

    doc: dict
    binary: bytes

    def view(self, index: int) -> bytes:
        view = self.doc["bufferViews"][index]
        start = view.get("byteOffset", 0)
        return self.binary[start : start + view["byteLength"]]

    def accessor(self, index: int) -> np.ndarray:
        """[count, width] (or [count] for scalars) values of accessor ``index`` (tightly
        packed views only, which both writers tested here produce)."""
        accessor = self.doc["accessors"][index]
        assert "byteStride" not in self.doc["bufferViews"][accessor["bufferView"]]
        dtype = np.dtype(_COMPONENTS[accessor["componentType"]]).newbyteorder("<")
        width = _WIDTH[accessor["type"]]
        data = self.view(accessor["bufferView"])[accessor.get("byteOffset", 0) :]
        values = np.frombuffer(data, dtype=dtype, count=accessor["count"] * width)
        return values.reshape(-1, width) if width > 1 else values

    def image(self, index: int) -> bytes:
        """The bytes of embedded image ``index``."""
        return self.view(self.doc["images"][index]["bufferView"])

    def texture_image(self, texture_info: dict) -> bytes:
        """The image bytes a material's texture reference (``{"index": ...}``) points at."""
        return self.image(self.doc["textures"][texture_info["index"]]["source"])


def read_glb(path: str | Path) -> Glb:
    data = Path(path).read_bytes()
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert (magic, version, length) == (0x46546C67, 2, len(data)), (magic, version, length)
    json_length, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A
    doc = json.loads(data[20 : 20 + json_length])
    offset = 20 + json_length
    binary = b""
    if offset < len(data):
        bin_length, bin_type = struct.unpack_from("<II", data, offset)
        assert bin_type == 0x004E4942
        binary = data[offset + 8 : offset + 8 + bin_length]
    return Glb(doc, binary)
