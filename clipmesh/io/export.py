"""Writing an optimization result to a folder: OBJ + MTL + PNG maps (and a .glb), preview
grids, JSON.

Every file is written atomically: into a temporary file in the destination folder, flushed and
fsynced, then moved over the destination with ``os.replace``. A crash or an exception part way
through therefore leaves either the previous complete file or the new complete file, never a
half-written one, and no temporary file behind (except after a hard kill between the two steps,
when a hidden ``.NAME.*.tmp`` may remain next to the intact destination).

The MTL statements are chosen for what Blender's own OBJ importer (``bpy.ops.wm.obj_import``,
the C++ importer of Blender 3.x-5.x, ``source/blender/io/wavefront_obj/importer``) builds from
them, read in its source and checked by ``tests/test_export.py`` with bpy 5.0.1:

- ``map_Kd FILE``: an Image Texture node, Color -> Principled BSDF Base Color.
- ``map_d FILE``: a second Image Texture node on the same image datablock (Blender reuses an
  already loaded file), its **Alpha** output -> BSDF Alpha, and the material switched to
  blended/dithered transparency. So pointing ``map_d`` at the RGBA albedo PNG wires the texture's
  alpha channel, which is our transparency, with no separate alpha image.
- ``map_Bump -bm S FILE`` (also ``bump`` / ``map_bump``): Image Texture -> **Normal Map** node
  (tangent space, strength ``S``) -> BSDF Normal. Blender treats this statement as a
  tangent-space normal map, not a height map. ``norm`` is not read at all (silently skipped),
  so we do not write it.
- The importer leaves every image in the sRGB colour space, the normal map included. A user
  (or the Blender side of this project, which builds its own materials) must set the normal
  image to Non-Color for exact shading; MTL has no statement for it.

The alpha follows ``clipmesh.io.alpha.alpha_mode``, the same choice as the glTF's
``alphaMode``. An opaque map gets no ``map_d`` (``d 1``: drawn opaque). With ``alpha="auto"``
(the command line's default) a map with transparency is a mask: the albedo PNG's alpha is
binarized at the cutoff and ``map_d`` points at it, since MTL has no alpha test and every
reader blends ``map_d``, and a blended 0/1 alpha draws as the mask. ``alpha="blend"`` (the
function's default, so that the evaluation scores the maps as optimized) keeps the alpha as
it is, blended through ``map_d``.

With ``glb=True`` the object is also written as ``{name}.glb`` (``clipmesh/io/gltf.py``):
MikkTSpace tangents (``clipmesh/render/tangents.py``) for its normal map, the same PNGs
embedded, the alpha mode as above.

``illum 1`` (colour, no highlights), ``Ks 0 0 0`` and ``Ns 0`` keep the imported material as
matte as the renderer's Lambert + ambient shading. UVs need no flip: the renderer's convention
(UV (0, 0) at the bottom-left of an image whose row 0 is the top, docs/RENDERING.md) is OBJ's
and Blender's, and the renderer's tangent frame (T along +u, B along +v) is Blender's too.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import unicodedata
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from .alpha import (
    ALPHA_OPTIONS,
    BLEND,
    MASK,
    OPAQUE,
    AlphaMode,
    alpha_mode,
    binarize_alpha,
    double_sided,
)
from .atomic import atomic_write
from .gltf import GltfMesh, split_vertices, write_glb
from .obj import write_obj

__all__ = [
    "sanitize_name",
    "to_uint8",
    "write_json",
    "write_object",
    "write_objects",
    "write_png",
    "write_preview_grid",
]

log = logging.getLogger(__name__)

# Names Windows refuses for files whatever the extension ("CON.obj" is still the console).
_RESERVED = {"CON", "PRN", "AUX", "NUL"} | {f"{p}{i}" for p in ("COM", "LPT") for i in range(10)}
_MAX_NAME = 100  # leaves room for suffixes like "_albedo.png" under the usual 255-byte limit


def sanitize_name(name: str) -> str:
    """A file-system and MTL safe version of ``name``.

    ASCII letters, digits, ``.``, ``_`` and ``-`` are kept (accents are dropped, "é" -> "e");
    every other run of characters, whitespace included, becomes one ``_``. Whitespace has to go
    because many OBJ/MTL readers split ``newmtl`` / ``map_Kd`` lines on it. Leading and trailing
    ``.``, ``_``, ``-`` are removed (no hidden files, nothing that reads as a command-line
    option), Windows device names get a ``_`` prefix, the length is capped, and an empty result
    becomes ``"object"``.
    """
    ascii_name = unicodedata.normalize("NFKD", name).encode("ascii", "ignore").decode("ascii")
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "_", ascii_name).strip("._-")[:_MAX_NAME].strip("._-")
    if not cleaned:
        return "object"
    if cleaned.split(".")[0].upper() in _RESERVED:
        cleaned = "_" + cleaned
    return cleaned


def _as_numpy(array: Any) -> np.ndarray:
    """A numpy view of a numpy array or a torch tensor, without importing torch here."""
    if hasattr(array, "detach"):  # torch.Tensor: drop autograd, move to host memory
        tensor = array.detach().cpu()
        if tensor.is_floating_point() and tensor.element_size() < 4:
            tensor = tensor.float()  # numpy has no bfloat16
        return tensor.numpy()
    return np.asarray(array)


def to_uint8(image: Any) -> np.ndarray:
    """Convert a float image in [0, 1] to uint8: ``round(255 x)``, clamped to [0, 255].

    Raises:
        ValueError: if the image holds NaN (a diverged optimization should not be written as if
            it were a texture).
    """
    values = _as_numpy(image).astype(np.float64, copy=False)
    if np.isnan(values).any():
        raise ValueError("image contains NaN values")
    return np.clip(np.rint(values * 255.0), 0, 255).astype(np.uint8)


def write_png(path: str | os.PathLike, image: Any) -> Path:
    """Write ``image`` [H,W,C] (C = 1, 3 or 4; float in [0, 1], row 0 = top) as an 8-bit PNG.

    C = 4 is written as RGBA with straight (not premultiplied) alpha, which is what PNG stores.
    """
    path = Path(path)
    pixels = to_uint8(image)
    if pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[:, :, 0]
    if not (pixels.ndim == 2 or (pixels.ndim == 3 and pixels.shape[2] in (3, 4))) or (
        0 in pixels.shape[:2]
    ):
        raise ValueError(f"{path}: expected an [H,W,1|3|4] image, got shape {pixels.shape}")
    # Pillow picks the mode from the shape of a uint8 array: L, RGB or RGBA.
    picture = Image.fromarray(np.ascontiguousarray(pixels))
    atomic_write(path, lambda handle: picture.save(handle, format="PNG"))
    return path


def _check_image(name: str, image: np.ndarray, channels: int) -> None:
    if image.ndim != 3 or image.shape[2] != channels or 0 in image.shape[:2]:
        raise ValueError(f"{name}: expected shape [H,W,{channels}], got {image.shape}")


def write_object(
    folder: str | os.PathLike,
    name: str,
    vertices: Any,
    faces: Any,
    uvs: Any,
    uv_faces: Any,
    albedo: Any,
    normal_map: Any | None = None,
    normals: Any | None = None,
    *,
    alpha: str = "blend",
    glb: bool = False,
) -> dict[str, Path]:
    """Write one textured mesh as ``{name}.obj``, ``{name}.mtl`` and its PNG maps, and with
    ``glb`` as ``{name}.glb`` too.

    The images are written first, then the MTL, then the OBJ, so that a crash part way leaves
    the previous OBJ (if any) or none, never an OBJ referring to files not yet written. See the
    module docstring for the MTL statements and what Blender's importer makes of them.

    Args:
        folder: destination folder (created if missing).
        name: base name; sanitized with :func:`sanitize_name`, also used as the material name.
        vertices: [N,3] positions (world space, Z up: import into Blender with
            ``forward_axis='Y', up_axis='Z'`` to keep them unchanged).
        faces: [F,3] triangles, 0-based.
        uvs: [T,2] texture coordinates, (0, 0) at the bottom-left of the image.
        uv_faces: [F,3] per-corner indices into ``uvs``.
        albedo: [H,W,4] RGBA in [0, 1], row 0 at the top, straight alpha (alpha = coverage).
        normal_map: [H,W,3] tangent-space normal map stored as (n + 1) / 2, or None.
        normals: [N,3] per-vertex normals for the OBJ (and the .glb: they should be the ones
            the normal map was made on), or None (the .glb then gets Blender's smooth normals).
        alpha: ``"blend"`` keeps the albedo's alpha as it is (blended), ``"auto"`` makes it
            opaque or a mask as the map asks (see the module docstring).
        glb: also write ``{name}.glb``.

    Returns:
        The written paths: keys ``"obj"``, ``"mtl"``, ``"albedo"`` and, with a normal map,
        ``"normal"``, with ``glb`` ``"glb"``.
    """
    if alpha not in ALPHA_OPTIONS:
        raise ValueError(f"alpha must be one of {', '.join(ALPHA_OPTIONS)}, got {alpha!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    base = sanitize_name(name)
    if base != name:
        log.info("object name %r written as %r", name, base)

    vertices = _as_numpy(vertices)
    faces = _as_numpy(faces)
    uvs = _as_numpy(uvs)
    uv_faces = _as_numpy(uv_faces)
    albedo = _as_numpy(albedo)
    _check_image("albedo", albedo, 4)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices: expected shape [N,3], got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or uv_faces.shape != faces.shape:
        raise ValueError(f"faces {faces.shape} and uv_faces {uv_faces.shape} must both be [F,3]")
    if uvs.ndim != 2 or uvs.shape[1] != 2:
        raise ValueError(f"uvs: expected shape [T,2], got {uvs.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError("faces: vertex index out of range")
    if uv_faces.size and (uv_faces.min() < 0 or uv_faces.max() >= len(uvs)):
        raise ValueError("uv_faces: UV index out of range")
    if normals is not None:
        normals = _as_numpy(normals)
        if normals.shape != vertices.shape:
            raise ValueError(f"normals: expected shape {vertices.shape}, got {normals.shape}")

    paths = {
        "obj": folder / f"{base}.obj",
        "mtl": folder / f"{base}.mtl",
        "albedo": folder / f"{base}_albedo.png",
    }
    mode = alpha_mode(albedo[..., 3], keep_blend=alpha == "blend")
    if mode.mode == MASK:
        albedo = np.concatenate(
            [albedo[..., :3], binarize_alpha(albedo[..., 3:], mode.cutoff)], axis=-1
        )
    write_png(paths["albedo"], albedo)
    mtl = [
        "# written by clipmesh",
        f"# alpha: {_alpha_comment(mode)}",
        f"newmtl {base}",
        "Ka 0 0 0",
        "Kd 1 1 1",  # multiplied with map_Kd by most readers; Blender replaces it by the map
        "Ks 0 0 0",
        "Ns 0",
        "d 1",  # opaque, or the per-texel transparency comes from map_d
        "illum 1",
        f"map_Kd {paths['albedo'].name}",
    ]
    if mode.mode != OPAQUE:
        # Readers take the alpha channel of an RGBA map_d.
        mtl.append(f"map_d {paths['albedo'].name}")
    if normal_map is not None:
        normal_map = _as_numpy(normal_map)
        _check_image("normal_map", normal_map, 3)
        paths["normal"] = folder / f"{base}_normal.png"
        write_png(paths["normal"], normal_map)
        mtl.append(f"map_Bump -bm 1 {paths['normal'].name}")

    text = "\n".join(mtl) + "\n"
    atomic_write(paths["mtl"], lambda handle: handle.write(text.encode("utf-8")))
    write_obj(
        paths["obj"],
        vertices,
        faces,
        uvs=uvs,
        uv_faces=uv_faces,
        normals=normals,
        material_library=paths["mtl"].name,
        material=base,
    )
    if glb:
        paths["glb"] = folder / f"{base}.glb"
        mesh = _glb_mesh(base, vertices, normals, faces, uvs, uv_faces, paths, mode)
        write_glb(paths["glb"], [mesh])
    log.debug("wrote %s", ", ".join(str(p) for p in paths.values()))
    return paths


def _alpha_comment(mode: AlphaMode) -> str:
    if mode.mode == MASK:
        return f"mask at {mode.cutoff:g} (map_d: the albedo's alpha, binarized)"
    return "blended (map_d)" if mode.mode == BLEND else "opaque (no map_d)"


def _glb_mesh(
    name: str,
    vertices: np.ndarray,
    normals: np.ndarray | None,
    faces: np.ndarray,
    uvs: np.ndarray,
    uv_faces: np.ndarray,
    paths: dict[str, Path],
    mode: AlphaMode,
) -> GltfMesh:
    """The .glb mesh of a written object: its vertices split per MikkTSpace tangent group, the
    PNGs just written (``paths``) embedded."""
    # The renderer's torch code: imported here, where a .glb is asked for.
    import torch

    from ..render.tangents import mikktspace, vertex_normals

    positions = torch.from_numpy(np.asarray(vertices, dtype=np.float64))
    corners = torch.from_numpy(np.asarray(faces, dtype=np.int64))
    if normals is None:
        unit = vertex_normals(positions, corners)
    else:
        unit = torch.nn.functional.normalize(
            torch.from_numpy(np.asarray(normals, dtype=np.float64)), dim=-1
        )
    frames = mikktspace(
        positions,
        unit,
        corners,
        torch.from_numpy(np.asarray(uvs, dtype=np.float64)),
        torch.from_numpy(np.asarray(uv_faces, dtype=np.int64)),
    )
    split = split_vertices(
        vertices,
        unit.numpy(),
        uvs,
        *(_as_numpy(getattr(frames, f)) for f in ("tangent", "sign", "index", "vertex", "uv")),
    )
    glb_positions, glb_normals, tangents, glb_uvs, indices = split
    return GltfMesh(
        name=name,
        positions=glb_positions,
        normals=glb_normals,
        tangents=tangents,
        uvs=glb_uvs,
        indices=indices,
        albedo_png=paths["albedo"].read_bytes(),
        normal_png=paths["normal"].read_bytes() if "normal" in paths else None,
        alpha=mode,
        double_sided=double_sided(mode, faces),
    )


def write_objects(
    folder: str | os.PathLike, objects: Any, *, alpha: str = "blend", glb: bool = False
) -> None:
    """Write each of a run's objects (``optim.ObjectResult``: its rendered mesh, UVs, maps and
    normals) with :func:`write_object` (``alpha`` and ``glb`` as there)."""
    for obj in objects:
        write_object(
            folder,
            obj.name,
            obj.vertices,
            obj.faces,
            obj.uvs,
            obj.uv_faces,
            obj.albedo,
            obj.normal_map,
            obj.normals,
            alpha=alpha,
            glb=glb,
        )


def write_preview_grid(path: str | os.PathLike, images: Any, columns: int | None = None) -> Path:
    """Tile ``images`` [B,H,W,3] (float in [0, 1]) into one PNG, row-major, black padding.

    Args:
        columns: images per row; default ``ceil(sqrt(B))``, a near-square grid.
    """
    path = Path(path)
    images = _as_numpy(images)
    if images.ndim != 4 or images.shape[3] != 3 or 0 in images.shape[:3]:
        raise ValueError(f"{path}: expected images [B,H,W,3] with B >= 1, got {images.shape}")
    count, height, width, _ = images.shape
    if columns is None:
        columns = math.ceil(math.sqrt(count))
    if columns < 1:
        raise ValueError(f"columns must be at least 1, got {columns}")
    columns = min(columns, count)
    rows = math.ceil(count / columns)
    # Pad to a full grid, then swap the row-of-tiles and tile-row axes: one reshape, no loop.
    padded = np.zeros((rows * columns, height, width, 3), dtype=np.float64)
    padded[:count] = images
    grid = padded.reshape(rows, columns, height, width, 3).transpose(0, 2, 1, 3, 4)
    return write_png(path, grid.reshape(rows * height, columns * width, 3))


def _json_default(value: Any) -> Any:
    """JSON for the few non-JSON types a config holds: paths and numpy scalars or arrays."""
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def write_json(path: str | os.PathLike, data: Mapping[str, Any] | list[Any]) -> Path:
    """Write ``data`` as JSON (sorted keys, indent 2, trailing newline), atomically.

    NaN and infinities are refused (``ValueError``): they are not JSON, and other tools reading
    the config would fail on them.
    """
    path = Path(path)
    text = json.dumps(data, sort_keys=True, indent=2, allow_nan=False, default=_json_default)
    atomic_write(path, lambda handle: handle.write((text + "\n").encode("utf-8")))
    return path
