"""Blender scene -> numpy arrays: the meshes and colours the engine is handed (imports bpy only).

Every function here reads Blender data through ``foreach_get`` (one C-level copy per attribute,
no per-vertex Python loop), so that a mesh of a few hundred thousand vertices converts in
milliseconds. Nothing here imports the engine or torch.

Conventions:

- Vertices are object-local, with the object's ``matrix_world`` beside them: the engine keeps
  each object in its own space and places it with that matrix (as Blender does), and results
  come back in the same local space, ready for the object's mesh datablock.
- Triangles come from ``Mesh.loop_triangles``: Blender's own triangulation, which handles concave
  n-gons (a fan from the first corner would produce flipped triangles) and matches what the
  viewport draws.
- UVs are per triangle corner, indexed: ``uvs[uv_faces[f, k]]`` is the UV of corner ``k`` of
  triangle ``f``.
"""

from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np

__all__ = ["DEFAULT_COLOR", "MeshArrays", "base_color", "object_arrays"]

# Blender's default Principled BSDF base colour; used when an object has no material at all.
DEFAULT_COLOR: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)


@dataclass(frozen=True)
class MeshArrays:
    """One object's evaluated mesh as numpy arrays.

    Attributes:
        name: the object's name.
        vertices: [V,3] float64 object-local positions (modifiers applied).
        triangles: [F,3] int64 vertex indices, Blender's triangulation (``loop_triangles``).
        uvs: [T,2] float64 UV points of the active UV map, or None when the mesh has none.
        uv_faces: [F,3] int64 indices into ``uvs`` per triangle corner, or None.
        matrix_world: [4,4] float64 object-to-world matrix (row-major, column vectors).
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    uvs: np.ndarray | None
    uv_faces: np.ndarray | None
    matrix_world: np.ndarray

    def world_vertices(self) -> np.ndarray:
        """[V,3] float64 world-space positions."""
        matrix = self.matrix_world
        return self.vertices @ matrix[:3, :3].T + matrix[:3, 3]


def _matrix(matrix) -> np.ndarray:
    # mathutils.Matrix iterates by rows, so this is the usual row-major matrix.
    return np.array([list(row) for row in matrix], dtype=np.float64)


def _corner_uvs(mesh: bpy.types.Mesh, uv_layer, loop_index: np.ndarray):
    """UV points and per-corner indices for the triangles' loops ``loop_index`` [F,3].

    Corners that share a vertex and an identical UV share a UV point; corners of one vertex with
    different UVs (a seam) keep separate points, and so do corners of different vertices that
    happen to have the same UV, so the UV topology follows the mesh topology.
    """
    n_loops = len(mesh.loops)
    loop_uv = np.empty(n_loops * 2, dtype=np.float32)
    uv_layer.data.foreach_get("uv", loop_uv)
    loop_uv = loop_uv.reshape(n_loops, 2)
    loop_vertex = np.empty(n_loops, dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", loop_vertex)
    # Compare the float32 values bit for bit: welded UVs are exactly equal in Blender's storage,
    # and exact keys keep the dedupe independent of any tolerance.
    keys = np.column_stack([loop_vertex.astype(np.int64), loop_uv.view(np.int32).astype(np.int64)])
    unique_keys, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    del unique_keys
    uvs = loop_uv[first].astype(np.float64)
    uv_faces = inverse.reshape(-1)[loop_index].astype(np.int64)
    return uvs, uv_faces


def object_arrays(obj: bpy.types.Object, depsgraph: bpy.types.Depsgraph) -> MeshArrays:
    """The evaluated (modifiers applied) mesh of ``obj`` as :class:`MeshArrays`.

    ``depsgraph`` is usually ``context.evaluated_depsgraph_get()``. The temporary mesh from
    ``to_mesh()`` is freed before returning, also on error.

    Raises:
        ValueError: naming the object, if it is not a mesh or has no faces after evaluation.
    """
    if obj.type != "MESH":
        raise ValueError(f"object {obj.name!r} is not a mesh (type {obj.type})")
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        # loop_triangles is a cache that to_mesh() does not fill; without this call it is empty.
        mesh.calc_loop_triangles()
        n_tris = len(mesh.loop_triangles)
        if n_tris == 0:
            raise ValueError(f"object {obj.name!r} has no faces after evaluating its modifiers")
        n_verts = len(mesh.vertices)
        local = np.empty(n_verts * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", local)
        local = local.reshape(n_verts, 3).astype(np.float64)
        tri_verts = np.empty(n_tris * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", tri_verts)
        triangles = tri_verts.reshape(n_tris, 3).astype(np.int64)
        uv_layer = mesh.uv_layers.active
        uvs = uv_faces = None
        if uv_layer is not None:
            tri_loops = np.empty(n_tris * 3, dtype=np.int32)
            mesh.loop_triangles.foreach_get("loops", tri_loops)
            uvs, uv_faces = _corner_uvs(mesh, uv_layer, tri_loops.reshape(n_tris, 3))
        # The evaluated object's matrix includes drivers, constraints and parenting.
        matrix = _matrix(evaluated.matrix_world)
    finally:
        evaluated.to_mesh_clear()
    return MeshArrays(
        name=obj.name,
        vertices=local,
        triangles=triangles,
        uvs=uvs,
        uv_faces=uv_faces,
        matrix_world=matrix,
    )


def _principled_base_color_socket(material: bpy.types.Material):
    tree = material.node_tree
    if tree is None:
        return None
    for node in tree.nodes:
        if node.type == "BSDF_PRINCIPLED":
            return node.inputs.get("Base Color")
    return None


def _image_pixels(image: bpy.types.Image) -> np.ndarray | None:
    """The image as [H,W,4] float32, row 0 = top; None if it has no pixels (e.g. a missing
    file)."""
    width, height = image.size
    channels = image.channels
    if width == 0 or height == 0 or channels == 0:
        return None
    flat = np.empty(width * height * channels, dtype=np.float32)
    image.pixels.foreach_get(flat)
    # Blender stores rows bottom-up (OpenGL convention); the engine's textures are top-down.
    pixels = flat.reshape(height, width, channels)[::-1]
    if channels == 4:
        return np.ascontiguousarray(pixels)
    rgba = np.ones((height, width, 4), dtype=np.float32)
    if channels >= 3:
        rgba[..., :3] = pixels[..., :3]
    else:  # grey (1 channel) or grey + alpha (2 channels)
        rgba[..., :3] = pixels[..., :1]
        if channels == 2:
            rgba[..., 3] = pixels[..., 1]
    return rgba


def base_color(obj: bpy.types.Object) -> np.ndarray | tuple[float, float, float, float]:
    """The colour a frozen (not optimised) object is rendered with.

    Looks at the object's first material: if an Image Texture node feeds the Principled BSDF's
    Base Color, its pixels as [H,W,4] float32, row 0 = top (values as Blender's ``pixels`` gives
    them: linear for float images, the file's encoding for byte images); otherwise the Base
    Color value as an RGBA tuple (linear). Without a usable material: :data:`DEFAULT_COLOR`.
    """
    material = None
    for slot in obj.material_slots:
        material = slot.material
        break
    if material is None:
        return DEFAULT_COLOR
    socket = _principled_base_color_socket(material)
    if socket is None:
        # No Principled BSDF: the viewport display colour is the material's best plain colour.
        return tuple(float(c) for c in material.diffuse_color)
    if socket.is_linked:
        node = socket.links[0].from_node
        if node.type == "TEX_IMAGE" and node.image is not None:
            pixels = _image_pixels(node.image)
            if pixels is not None:
                return pixels
    return tuple(float(c) for c in socket.default_value)
