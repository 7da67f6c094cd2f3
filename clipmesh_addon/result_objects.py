"""The worker's results on Blender objects: a new mesh, a new material, its two images.

Results never overwrite the user's data. :func:`attach_result_mesh` gives an object a new mesh
datablock with the rendered mesh's topology and keeps the user's mesh in
``obj.clipmesh.original_mesh`` (with a fake user, so that it survives saving while nothing else
uses it); :func:`restore_original` puts it back. The material and the images are new
datablocks too; meshes, materials and images a run makes are tagged with :data:`RESULT_TAG`,
so that restoring removes only those.

Materials sit in slots linked to the mesh data (Blender's default), so the result mesh carries
the result material while the original mesh keeps its own slots untouched. Swapping
``obj.data`` resizes the object's own slot list to the new mesh's slot count, which would drop
materials the user linked to the *object*; when there are any, the result mesh gets as many
(empty) slots as the object has, and the first slot is switched to the data link while the run
lasts (:func:`assign_result_material`), to be switched back on restore.

Everything on the update path (:func:`set_vertices`, :func:`set_pixels`) is one ``foreach_set``
of a contiguous float32 array: the mesh's ``position`` attribute takes the raw-copy path (about
100 times faster than ``vertices.foreach_set("co")``). The albedo image is 8-bit sRGB, the way
a PNG loads: the engine's albedo is display-referred (it goes to CLIP, and into the exported
PNGs, as it is), and Blender takes the pixels of a *float* image as scene-linear whatever its
colour space says. The normal map is data (Non-Color), so it is a float image: its pixels are
copied as they are, six times faster than the float -> byte conversion of an 8-bit image, and
without 8-bit banding in the shading. Packed, they become a PNG and an OpenEXR.

While a run goes on, the material shows the albedo's alpha as the optimizer composites it
(dithered). When it ends, :func:`apply_alpha_mode` sets the material up for the mode the final
map asks for (``clipmesh/io/alpha.py``: opaque, alpha clip, or blended when the user keeps it),
in the node patterns Blender's glTF exporter reads as the glTF's ``alphaMode``.

bpy and numpy only.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence

import bpy
import numpy as np

from ..clipmesh.io.alpha import BLEND, MASK, OPAQUE, AlphaMode, alpha_mode, double_sided

__all__ = [
    "RESULT_TAG",
    "UV_MAP_NAME",
    "apply_alpha_mode",
    "assign_result_material",
    "attach_result_mesh",
    "create_result_material",
    "image_alpha",
    "pack_images",
    "restore_original",
    "set_alpha_mode",
    "set_pixels",
    "set_vertices",
]

log = logging.getLogger(__name__)

#: ID property set on the meshes, materials and images a run creates (and only on those).
RESULT_TAG = "clipmesh_result"
#: The UV map of a result mesh; the material's Normal Map node names it.
UV_MAP_NAME = "UVMap"
# ID properties on the object, for restoring: its first material slot was linked to the object
# before the run; the run (not the user) gave the original mesh its fake user.
_SLOT_LINK_KEY = "clipmesh_slot0_object_link"
_FAKE_USER_KEY = "clipmesh_original_fake_user"
# The modifiers a run switched off: the rendered mesh is the evaluated one (modifiers applied),
# so running them again on it would apply them twice (a Subdivision Surface would subdivide
# the subdivided mesh). Restoring the original switches them back on.
_MODIFIERS_KEY = "clipmesh_disabled_modifiers"

# Neutral until the first maps arrive: light grey, and a flat normal ((0,0,1) stored as
# (n + 1) / 2); a black normal map would tilt every normal.
_ALBEDO_FILL = (0.8, 0.8, 0.8, 1.0)
_NORMAL_FILL = (0.5, 0.5, 1.0, 1.0)
# The result material's nodes that set_alpha_mode finds (by name) or adds.
_ALBEDO_NODE = "Albedo"
_BELOW_CUTOFF_NODE = "Alpha Below Cutoff"
_CLIP_NODE = "Alpha Clip"


def _index_array(name: str, array, columns: int) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != 2 or array.shape[1] != columns or not np.issubdtype(array.dtype, np.integer):
        got = f"{array.dtype} {array.shape}"
        raise ValueError(f"{name}: expected an [n,{columns}] integer array, got {got}")
    return array


def _float_rows(name: str, array, columns: int) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim != 2 or array.shape[1] != columns:
        raise ValueError(f"{name}: expected an [n,{columns}] array, got shape {array.shape}")
    return np.ascontiguousarray(array, dtype=np.float32)


def _remove_result_data(mesh: bpy.types.Mesh) -> None:
    """Remove ``mesh`` if a run made it and nothing uses it, then the tagged materials and
    images it held that nothing else uses."""
    if mesh.users > 0 or not mesh.get(RESULT_TAG):
        return
    materials = [m for m in mesh.materials if m is not None and m.get(RESULT_TAG)]
    bpy.data.meshes.remove(mesh)
    for material in materials:
        if material.users > 0:
            continue
        images = []
        if material.node_tree is not None:
            images = [
                node.image
                for node in material.node_tree.nodes
                if node.type == "TEX_IMAGE"
                and node.image is not None
                and node.image.get(RESULT_TAG)
            ]
        bpy.data.materials.remove(material)
        for image in images:
            if image.users == 0:
                bpy.data.images.remove(image)


def attach_result_mesh(
    obj: bpy.types.Object,
    faces: np.ndarray,
    uvs: np.ndarray,
    uv_faces: np.ndarray,
    vertices: np.ndarray,
) -> bpy.types.Mesh:
    """Give ``obj`` a new mesh datablock (named after it) with the rendered mesh's topology.

    One triangle polygon per face, loop ``3f + k`` = corner ``k`` of face ``f``, a UV map
    :data:`UV_MAP_NAME` with ``uvs[uv_faces]`` per loop, smooth shading, edges computed.

    The object's current mesh goes to ``obj.clipmesh.original_mesh`` (fake user on) the first
    time only: on a second run the object holds a previous result, which is replaced (and
    removed, with its tagged material and images, if nothing else uses it), while the saved
    original stays.

    Args:
        obj: a mesh object in object mode (needs the extension's ``Object.clipmesh``).
        faces: [F,3] integer vertex indices.
        uvs: [T,2] UV points.
        uv_faces: [F,3] integer indices into ``uvs`` per corner.
        vertices: [N,3] object-local positions (Blender units): N is the mesh's vertex count,
            loose vertices included (a run passes zeros; its first ``update`` sets them).

    Returns:
        The new mesh (now ``obj.data``).

    Raises:
        ValueError: for a non-mesh object, one in edit mode, or arrays of the wrong shape or
            with indices out of range.
    """
    if obj.type != "MESH":
        raise ValueError(f"object {obj.name!r} is not a mesh (type {obj.type})")
    if obj.mode == "EDIT":
        raise ValueError(f"object {obj.name!r} is in edit mode; leave it first")
    faces, uvs, uv_faces, positions = _checked_topology(faces, uvs, uv_faces, vertices)
    mesh = _new_mesh(obj.name, faces, uvs, uv_faces, positions)
    # Keep the object's slot count when it has object-linked materials (see the module doc),
    # including a first slot that a previous run switched to the data link.
    if obj.get(_SLOT_LINK_KEY) or any(slot.link == "OBJECT" for slot in obj.material_slots):
        for _ in obj.material_slots:
            mesh.materials.append(None)
    previous = obj.data
    if obj.clipmesh.original_mesh is None:
        _keep_original(obj)
        previous = None
    elif previous == obj.clipmesh.original_mesh:
        previous = None  # restored by hand; nothing to clean up
    obj.data = mesh
    if previous is not None:
        _remove_result_data(previous)
    log.debug("attached %d vertices, %d faces to %r", len(positions), len(faces), obj.name)
    return mesh


def _checked_topology(faces, uvs, uv_faces, vertices):
    """(faces, uvs float32, uv_faces, positions [N,3] float32) checked for a Blender mesh;
    ValueError otherwise."""
    faces = _index_array("faces", faces, 3)
    uv_faces = _index_array("uv_faces", uv_faces, 3)
    uvs = _float_rows("uvs", uvs, 2)
    if len(faces) == 0:
        raise ValueError("faces: the result mesh has no faces")
    if uv_faces.shape != faces.shape:
        raise ValueError(f"uv_faces: shape {uv_faces.shape} differs from faces {faces.shape}")
    positions = _float_rows("vertices", vertices, 3)
    n_verts = len(positions)
    if faces.min() < 0 or faces.max() >= n_verts:
        raise ValueError(f"faces: vertex indices outside 0..{n_verts - 1}")
    if uv_faces.min() < 0 or uv_faces.max() >= len(uvs):
        raise ValueError(f"uv_faces: UV indices outside 0..{len(uvs) - 1}")
    # Blender cannot represent a polygon that uses a vertex twice.
    a, b, c = faces.T
    if np.any((a == b) | (b == c) | (a == c)):
        raise ValueError("faces: a triangle uses the same vertex twice")
    return faces, uvs, uv_faces, positions


def _new_mesh(
    name: str, faces: np.ndarray, uvs: np.ndarray, uv_faces: np.ndarray, positions: np.ndarray
) -> bpy.types.Mesh:
    """A tagged mesh datablock: one triangle polygon per face, UV map, smooth shading."""
    n_faces = len(faces)
    mesh = bpy.data.meshes.new(name)
    mesh[RESULT_TAG] = True
    # add() + foreach_set builds the mesh in a few C-level copies; from_pydata walks Python
    # lists (170 ms against about 55 ms for all of attach_result_mesh at 40k vertices).
    mesh.vertices.add(len(positions))
    mesh.loops.add(3 * n_faces)
    mesh.polygons.add(n_faces)
    mesh.attributes["position"].data.foreach_set("vector", positions.reshape(-1))
    mesh.loops.foreach_set("vertex_index", faces.astype(np.int32).reshape(-1))
    # Polygon sizes follow from the start offsets (loop_total is read-only since Blender 4.0).
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * n_faces, 3, dtype=np.int32))
    uv_layer = mesh.uv_layers.new(name=UV_MAP_NAME)
    uv_layer.data.foreach_set("uv", uvs[uv_faces.reshape(-1)].reshape(-1))
    mesh.update(calc_edges=True)
    mesh.shade_smooth()
    return mesh


def _keep_original(obj: bpy.types.Object) -> None:
    """Save the user's mesh for :func:`restore_original` (with a fake user, so that saving
    the file keeps it), and switch off the modifiers the result already has applied."""
    original = obj.data
    if not original.use_fake_user:
        original.use_fake_user = True
        obj[_FAKE_USER_KEY] = True
    obj.clipmesh.original_mesh = original
    disabled = []
    for modifier in obj.modifiers:
        if modifier.show_viewport or modifier.show_render:
            disabled.append([modifier.name, modifier.show_viewport, modifier.show_render])
            modifier.show_viewport = modifier.show_render = False
    if disabled:
        obj[_MODIFIERS_KEY] = json.dumps(disabled)


def restore_original(obj: bpy.types.Object) -> bool:
    """Put the user's mesh back on ``obj`` (the very datablock ``attach_result_mesh`` saved).

    Clears ``obj.clipmesh.original_mesh`` and the fake user the run gave it, switches a first
    material slot back to the object link where the run had changed it, and removes the result
    mesh (and its tagged material and images) when nothing else uses them.

    Returns:
        True if an original was restored, False if there was none (nothing changes).
    """
    settings = getattr(obj, "clipmesh", None)
    if settings is None or settings.original_mesh is None:
        return False
    original = settings.original_mesh
    result = obj.data
    obj.data = original
    settings.original_mesh = None
    if obj.get(_FAKE_USER_KEY):
        original.use_fake_user = False
        del obj[_FAKE_USER_KEY]
    if obj.get(_SLOT_LINK_KEY):
        if obj.material_slots:
            obj.material_slots[0].link = "OBJECT"
        del obj[_SLOT_LINK_KEY]
    if obj.get(_MODIFIERS_KEY):
        for name, viewport, render in json.loads(obj[_MODIFIERS_KEY]):
            modifier = obj.modifiers.get(name)
            if modifier is not None:
                modifier.show_viewport, modifier.show_render = viewport, render
        del obj[_MODIFIERS_KEY]
    if result is not None and result != original:
        _remove_result_data(result)
    return True


def _new_image(name: str, size: int | Sequence[int], non_color: bool) -> bpy.types.Image:
    width, height = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    if width < 1 or height < 1:
        raise ValueError(f"image {name!r}: size must be positive, got {width}x{height}")
    # Float for the non-colour data only (see the module doc).
    image = bpy.data.images.new(
        name, width, height, alpha=True, float_buffer=non_color, is_data=non_color
    )
    # Set before any pixels: changing a generated image's colour space regenerates it.
    wanted = "Non-Color" if non_color else "sRGB"
    if image.colorspace_settings.name != wanted:
        image.colorspace_settings.name = wanted
    # Straight alpha: the engine's RGB is not multiplied by its alpha (transparency). The
    # normal map's alpha carries nothing.
    image.alpha_mode = "NONE" if non_color else "STRAIGHT"
    image.generated_color = _NORMAL_FILL if non_color else _ALBEDO_FILL
    image[RESULT_TAG] = True
    return image


def create_result_material(
    name: str,
    albedo_size: int | Sequence[int],
    normal_size: int | Sequence[int],
    uv_map: str = UV_MAP_NAME,
) -> tuple[bpy.types.Material, bpy.types.Image, bpy.types.Image]:
    """A new material showing a result's albedo (with its alpha) and tangent-space normal map.

    The albedo image is 8-bit sRGB with straight alpha, the normal image float Non-Color with
    its alpha ignored; they start light grey and flat (0.5, 0.5, 1). Nodes: Image Texture
    (albedo) Color -> Principled BSDF Base Color, Alpha -> Alpha; Image Texture (normal) ->
    Normal Map (tangent space, UV map ``uv_map``) -> BSDF Normal; BSDF -> Material Output
    Surface. Roughness 1 and no specular, the engine's
    matte Lambert shading; dithered transparency (valid on Blender 4.2 through 5.x).

    Args:
        name: the material's name; the images are ``"<name> Albedo"`` and ``"<name> Normal"``.
        albedo_size, normal_size: image sides in pixels, an int (square) or (width, height).
        uv_map: the UV map the normal map's tangents follow.

    Returns:
        (material, albedo image, normal image), all new and tagged with :data:`RESULT_TAG`.
    """
    albedo = _new_image(f"{name} Albedo", albedo_size, non_color=False)
    normal = _new_image(f"{name} Normal", normal_size, non_color=True)
    material = bpy.data.materials.new(name)
    if material.node_tree is None:
        material.use_nodes = True  # Blender 4.x; 5.0 gives new materials a node tree already
    material[RESULT_TAG] = True
    # EEVEE Next's setting (4.2+); blend_method is its deprecated predecessor.
    material.surface_render_method = "DITHERED"
    tree = material.node_tree
    tree.nodes.clear()
    nodes, links = tree.nodes, tree.links

    output = nodes.new("ShaderNodeOutputMaterial")
    output.location = (300, 0)
    bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.location = (0, 0)
    bsdf.inputs["Roughness"].default_value = 1.0
    specular = bsdf.inputs.get("Specular IOR Level")
    if specular is not None:
        specular.default_value = 0.0
    albedo_node = nodes.new("ShaderNodeTexImage")
    albedo_node.name = albedo_node.label = _ALBEDO_NODE
    albedo_node.image = albedo
    albedo_node.location = (-400, 200)
    normal_node = nodes.new("ShaderNodeTexImage")
    normal_node.name = normal_node.label = "Normal"
    normal_node.image = normal
    normal_node.location = (-600, -250)
    normal_map = nodes.new("ShaderNodeNormalMap")
    normal_map.space = "TANGENT"
    normal_map.uv_map = uv_map
    normal_map.location = (-250, -250)

    links.new(albedo_node.outputs["Color"], bsdf.inputs["Base Color"])
    links.new(albedo_node.outputs["Alpha"], bsdf.inputs["Alpha"])
    links.new(normal_node.outputs["Color"], normal_map.inputs["Color"])
    links.new(normal_map.outputs["Normal"], bsdf.inputs["Normal"])
    links.new(bsdf.outputs["BSDF"], output.inputs["Surface"])
    return material, albedo, normal


def _principled(material: bpy.types.Material) -> tuple[bpy.types.Node, bpy.types.Node]:
    """(the albedo Image Texture node, the Principled BSDF) of a result material."""
    tree = material.node_tree
    albedo = tree.nodes.get(_ALBEDO_NODE) if tree is not None else None
    bsdf = next((n for n in tree.nodes if n.type == "BSDF_PRINCIPLED"), None) if tree else None
    if albedo is None or bsdf is None:
        raise ValueError(
            f"material {material.name!r} is not a result material (no {_ALBEDO_NODE!r} image "
            "node or no Principled BSDF)"
        )
    return albedo, bsdf


def set_alpha_mode(
    material: bpy.types.Material, mode: AlphaMode, *, double_sided: bool = True
) -> None:
    """Set up a result material (:func:`create_result_material`'s) to draw its albedo's alpha
    as ``mode``, in the node patterns Blender's glTF exporter reads as the glTF's
    ``alphaMode`` (``io_scene_gltf2/blender/exp/material/search_node_tree.py``:
    ``gather_alpha_info`` and ``detect_alpha_clip``, the same in Blender 4.2 and 5.0):

    - ``OPAQUE``: the albedo's alpha unlinked, the BSDF's Alpha 1 (a constant 1 is OPAQUE).
    - ``MASK``: Albedo Alpha -> Math *Less Than* ``cutoff`` -> Math *Subtract* ``1 - x`` ->
      BSDF Alpha, i.e. 1 where alpha >= cutoff and 0 elsewhere, glTF's own rule (the
      exporter's ``1 - (X < cutoff)`` pattern; it omits ``alphaCutoff`` when it is glTF's
      default 0.5).
    - ``BLEND``: Albedo Alpha -> BSDF Alpha directly (a texture alpha without a clip pattern
      is BLEND), and EEVEE's blended render method (sorted, as a game engine would).

    OPAQUE and MASK use the dithered render method (EEVEE's opaque path, with depth; a 0/1
    alpha dithers to a clean cut). ``use_backface_culling`` is ``not double_sided``, which the
    exporter writes as ``doubleSided``. Calling it again replaces the previous setup.

    Raises:
        ValueError: for a material that is not a result material.
    """
    albedo, bsdf = _principled(material)
    tree = material.node_tree
    alpha_in = bsdf.inputs["Alpha"]
    for link in list(alpha_in.links):
        tree.links.remove(link)
    for name in (_BELOW_CUTOFF_NODE, _CLIP_NODE):
        node = tree.nodes.get(name)
        if node is not None:
            tree.nodes.remove(node)
    alpha_in.default_value = 1.0
    if mode.mode == MASK:
        below = tree.nodes.new("ShaderNodeMath")
        below.name = below.label = _BELOW_CUTOFF_NODE
        below.operation = "LESS_THAN"
        below.inputs[1].default_value = mode.cutoff
        below.location = (albedo.location.x + 250, albedo.location.y - 150)
        clip = tree.nodes.new("ShaderNodeMath")
        clip.name = clip.label = _CLIP_NODE
        clip.operation = "SUBTRACT"
        clip.inputs[0].default_value = 1.0
        clip.location = (below.location.x + 180, below.location.y)
        tree.links.new(albedo.outputs["Alpha"], below.inputs[0])
        tree.links.new(below.outputs["Value"], clip.inputs[1])
        tree.links.new(clip.outputs["Value"], alpha_in)
    elif mode.mode == BLEND:
        tree.links.new(albedo.outputs["Alpha"], alpha_in)
    # EEVEE Next's setting (4.2+); blend_method is its deprecated predecessor.
    material.surface_render_method = "BLENDED" if mode.mode == BLEND else "DITHERED"
    material.use_backface_culling = not double_sided
    log.debug("material %r: alpha %s", material.name, mode)


def image_alpha(image: bpy.types.Image) -> np.ndarray:
    """[h,w] float32 alpha channel of a 4-channel image (Blender's layout, row 0 at the
    bottom).

    Raises:
        ValueError: for an image without 4 channels or without pixels.
    """
    width, height = image.size
    if image.channels != 4 or width * height == 0:
        raise ValueError(f"image {image.name!r}: expected RGBA pixels")
    pixels = np.empty(width * height * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    return pixels.reshape(height, width, 4)[:, :, 3]


def apply_alpha_mode(
    material: bpy.types.Material,
    albedo: bpy.types.Image,
    mesh: bpy.types.Mesh,
    *,
    keep_blend: bool = False,
) -> AlphaMode:
    """Set up ``material`` for the alpha of ``albedo``'s pixels: :func:`set_alpha_mode` with
    ``clipmesh.io.alpha.alpha_mode`` (blended only with ``keep_blend``), single-sided only
    for an opaque closed ``mesh`` (triangles, as :func:`attach_result_mesh` makes them).

    Returns:
        The mode set.
    """
    mode = alpha_mode(image_alpha(albedo), keep_blend=keep_blend)
    both_sides = True
    if mode.mode == OPAQUE:
        corners = np.empty(len(mesh.loops), dtype=np.int32)
        mesh.loops.foreach_get("vertex_index", corners)
        both_sides = double_sided(mode, corners.reshape(-1, 3))
    set_alpha_mode(material, mode, double_sided=both_sides)
    return mode


def assign_result_material(obj: bpy.types.Object, material: bpy.types.Material) -> None:
    """Put ``material`` in the first slot of ``obj``'s result mesh (after
    :func:`attach_result_mesh`), linked to the mesh data.

    Raises:
        ValueError: if ``obj`` holds no result mesh (its original is not saved).
    """
    settings = obj.clipmesh
    if settings.original_mesh is None or obj.data == settings.original_mesh:
        raise ValueError(f"object {obj.name!r} has no result mesh; attach one first")
    mesh = obj.data
    if len(mesh.materials) == 0:
        mesh.materials.append(material)
    else:
        mesh.materials[0] = material
    slot = obj.material_slots[0]
    if slot.link == "OBJECT":
        # Remember it once: a second run finds the slot already switched.
        if _SLOT_LINK_KEY not in obj:
            obj[_SLOT_LINK_KEY] = True
        slot.link = "DATA"


def set_vertices(mesh: bpy.types.Mesh, vertices: np.ndarray) -> None:
    """Move the mesh's vertices to ``vertices``: [N,3] object-local positions (Blender units),
    N = the mesh's vertex count; float32 C-contiguous is copied without conversion.

    Raises:
        ValueError: when the shape is not [N,3] for this mesh.
    """
    vertices = np.asarray(vertices)
    n = len(mesh.vertices)
    if vertices.shape != (n, 3):
        raise ValueError(
            f"mesh {mesh.name!r} has {n} vertices; got vertex positions of shape {vertices.shape}"
        )
    flat = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1)
    mesh.attributes["position"].data.foreach_set("vector", flat)
    mesh.update()


def set_pixels(image: bpy.types.Image, pixels: np.ndarray) -> None:
    """Write ``pixels`` into ``image``: [h,w,4] float32 RGBA in [0,1], Blender's layout (row 0
    at the bottom). The image is rescaled first when its size differs.

    Raises:
        ValueError: when ``pixels`` is not [h,w,4] or the image does not have 4 channels.
    """
    pixels = np.asarray(pixels)
    if pixels.ndim != 3 or pixels.shape[2] != 4 or pixels.shape[0] < 1 or pixels.shape[1] < 1:
        raise ValueError(f"image {image.name!r}: expected [h,w,4] pixels, got {pixels.shape}")
    if image.channels != 4:
        raise ValueError(f"image {image.name!r} has {image.channels} channels, expected 4")
    height, width = pixels.shape[:2]
    if tuple(image.size) != (width, height):
        image.scale(width, height)
    # A contiguous float32 buffer goes through foreach_set's buffer path; anything else (a
    # list, float64) is converted element by element or refused.
    image.pixels.foreach_set(np.ascontiguousarray(pixels, dtype=np.float32).reshape(-1))
    image.update()


def pack_images(*images: bpy.types.Image) -> None:
    """Pack ``images`` into the .blend file with their current pixels (Blender writes 8-bit
    images as PNG, float images as OpenEXR); pack again after later ``set_pixels`` calls, or
    the file keeps the older pixels."""
    for image in images:
        image.pack()
