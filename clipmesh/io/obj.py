"""Wavefront OBJ: polygons with optional face-varying UVs in, triangles with UVs and normals out."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import atomic_write

__all__ = ["ObjMesh", "read_obj", "write_obj"]


@dataclass(frozen=True)
class ObjMesh:
    """Polygons as flat corner lists (Blender's loops layout).

    Attributes:
        vertices: [V,3] float64 positions.
        loop_vertices: [L] int64 vertex of every polygon corner.
        loop_totals: [P] int64 corners per polygon.
        uvs: [T,2] float64 texture coordinates, or None.
        loop_uvs: [L] int64 UV index of every corner, or None (None also when any face
            lacks UVs).
    """

    vertices: np.ndarray
    loop_vertices: np.ndarray
    loop_totals: np.ndarray
    uvs: np.ndarray | None
    loop_uvs: np.ndarray | None


def _index(token: str, count: int, path: Path, line_no: int) -> int:
    i = int(token)
    resolved = i - 1 if i > 0 else count + i  # OBJ is 1-based; negatives count from the end
    if not 0 <= resolved < count:
        raise ValueError(f"{path}:{line_no}: index {i} is out of range (have {count})")
    return resolved


def read_obj(path: str | os.PathLike) -> ObjMesh:
    """Read the geometry of an OBJ file (v, vt, f; all objects and groups merged).

    Raises:
        ValueError: with file and line for malformed content; a file without faces.
    """
    path = Path(path)
    positions: list[list[float]] = []
    texcoords: list[list[float]] = []
    loop_vertices: list[int] = []
    loop_uvs: list[int] = []
    totals: list[int] = []
    every_corner_has_uv = True
    with path.open("r", encoding="utf-8", errors="replace") as handle:
        for line_no, line in enumerate(handle, start=1):
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            try:
                if parts[0] == "v":
                    positions.append([float(x) for x in parts[1:4]])
                elif parts[0] == "vt":
                    texcoords.append([float(x) for x in parts[1:3]])
                elif parts[0] == "f":
                    corners = parts[1:]
                    if len(corners) < 3:
                        raise ValueError("a face needs at least 3 corners")
                    for corner in corners:
                        fields = corner.split("/")
                        loop_vertices.append(_index(fields[0], len(positions), path, line_no))
                        if len(fields) > 1 and fields[1]:
                            loop_uvs.append(_index(fields[1], len(texcoords), path, line_no))
                        else:
                            every_corner_has_uv = False
                    totals.append(len(corners))
            except ValueError as error:
                if str(error).startswith(str(path)):
                    raise
                raise ValueError(f"{path}:{line_no}: {error}: {line.strip()!r}") from None
    if not totals:
        raise ValueError(f"{path}: no faces found")
    has_uvs = every_corner_has_uv and bool(texcoords)
    return ObjMesh(
        vertices=np.asarray(positions, dtype=np.float64).reshape(-1, 3),
        loop_vertices=np.asarray(loop_vertices, dtype=np.int64),
        loop_totals=np.asarray(totals, dtype=np.int64),
        uvs=np.asarray(texcoords, dtype=np.float64).reshape(-1, 2) if has_uvs else None,
        loop_uvs=np.asarray(loop_uvs, dtype=np.int64) if has_uvs else None,
    )


def write_obj(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    uvs: np.ndarray | None = None,
    uv_faces: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    material_library: str | None = None,
    material: str | None = None,
) -> None:
    """Write a triangle mesh as OBJ, atomically (a partial file never replaces a good one).

    Args:
        vertices: [V,3] positions.
        faces: [F,3] triangles.
        uvs, uv_faces: optional [T,2] UVs and [F,3] per-corner indices into them.
        normals: optional [V,3] per-vertex normals.
        material_library, material: optional ``mtllib`` file name and ``usemtl`` name.
    """
    path = Path(path)
    faces = np.asarray(faces, dtype=np.int64) + 1
    lines = ["# written by clipmesh"]
    if material_library:
        lines.append(f"mtllib {material_library}")
    chunks = ["\n".join(lines) + "\n", _rows("v", vertices)]
    if uvs is not None:
        chunks.append(_rows("vt", uvs))
    if normals is not None:
        chunks.append(_rows("vn", normals))
    if material:
        chunks.append(f"usemtl {material}\n")
    if uvs is not None:
        uv_index = np.asarray(uv_faces, dtype=np.int64) + 1
        if normals is not None:
            corner = np.char.add(
                np.char.add(np.char.add(faces.astype(str), "/"), uv_index.astype(str)), "/"
            )
            corner = np.char.add(corner, faces.astype(str))
        else:
            corner = np.char.add(np.char.add(faces.astype(str), "/"), uv_index.astype(str))
    elif normals is not None:
        corner = np.char.add(np.char.add(faces.astype(str), "//"), faces.astype(str))
    else:
        corner = faces.astype(str)
    chunks.append("".join(f"f {a} {b} {c}\n" for a, b, c in corner))

    text = "".join(chunks).encode("utf-8")
    atomic_write(path, lambda handle: handle.write(text))


def _rows(tag: str, values: np.ndarray) -> str:
    values = np.asarray(values, dtype=np.float64)
    return "".join(f"{tag} " + " ".join(f"{x:.7g}" for x in row) + "\n" for row in values)
