"""An independent reference renderer: Blender's Cycles on the CPU, through the bpy module.

``render_cycles`` renders a textured triangle mesh with an emission-only material, so that the
colour of a covered pixel is the texture value looked up at the point the pixel centre sees, and
alpha (transparent film) is the silhouette. Tests compare it with our differentiable rasterizer.

Settings that make it a faithful reference (each checked in tests/test_blender_render.py):

- Colour: the image is a float buffer in the 'Non-Color' colour space (no conversion on the way
  in), the material is Emission (strength 1) fed by the Image Texture node, there are no
  bounces, and the render is written as a 32-bit float OpenEXR file, which holds the linear
  render result with no view transform, then read back with ``bpy.data.images.load``. The
  view transform is also set to 'Standard' with look 'None', exposure 0 and gamma 1, although
  the EXR does not use it.
- Silhouette: one sample per pixel by default. Cycles takes its first sample of every pixel
  exactly at the pixel centre (whatever the pixel filter), so alpha is the coverage of the pixel
  centre, as in a rasterizer without antialiasing, texture lookups are made at the pixel
  centre, and the result is deterministic. With an emission-only material and no bounces
  there is no noise, so more samples add nothing for that comparison.
  ``pixel_filter='point'`` (the default) keeps any further samples near the centre too: a
  Blackman-Harris filter of the smallest width allowed, 0.01 px (samples within about 0.01 px
  of the centre, though in bpy 5.0.1 about one sample in 10^4 lands up to 0.45 px off, towards
  +x and +y; the Box filter is not an option here: Cycles makes it 1 px wide whatever
  ``filter_width`` says).
  ``pixel_filter='box'`` spreads them uniformly over the pixel, so with many samples alpha
  approaches the area coverage that an antialiased rasterizer estimates.
- Determinism: fixed seed, no adaptive sampling, no denoising, no compositing.

Conventions are those of docs/RENDERING.md: world Z up, the camera looks down its -Z axis with
+Y up, images and textures [H, W, C] with row 0 at the top, UV (0, 0) at the bottom-left.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np

EXTENSIONS = {"wrap": "REPEAT", "clamp": "EXTEND"}


def look_at_rotation(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """The camera-to-world rotation [3, 3] (columns: camera X, Y, Z in world coordinates).

    The camera's -Z axis points from ``eye`` to ``target``, +X to the right, +Y up-ish (towards
    ``up`` as far as it is perpendicular to the viewing direction).
    """
    eye = np.asarray(eye, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    forward /= np.linalg.norm(forward)
    up = np.asarray(up, dtype=np.float64)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-8:  # looking along up: any perpendicular will do
        right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
        if np.linalg.norm(right) < 1e-8:
            right = np.cross(forward, np.array([1.0, 0.0, 0.0]))
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, forward)
    return np.stack([right, cam_up, -forward], axis=1)


def _build_mesh(bpy, vertices, faces, uvs, uv_faces):
    vertices = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
    uvs = np.asarray(uvs, dtype=np.float32).reshape(-1, 2)
    uv_faces = np.asarray(uv_faces, dtype=np.int64).reshape(-1, 3)
    if uv_faces.shape != faces.shape:
        raise ValueError(f"uv_faces {uv_faces.shape} must match faces {faces.shape}")
    n_faces = len(faces)

    mesh = bpy.data.meshes.new("reference")
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", vertices.ravel())
    mesh.loops.add(3 * n_faces)
    mesh.loops.foreach_set("vertex_index", faces.ravel())
    mesh.polygons.add(n_faces)
    mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * n_faces, 3, dtype=np.int32))
    uv_layer = mesh.uv_layers.new(name="UVMap")
    uv_layer.data.foreach_set("uv", uvs[uv_faces].ravel())
    mesh.update(calc_edges=True)
    if mesh.validate(verbose=False):
        raise ValueError("the mesh arrays do not describe a valid mesh")
    return mesh


def _data_image(bpy, name, pixels):
    """A float Non-Color image of ``pixels`` [h, w, 3 or 4] (row 0 at the top), alpha 1: no
    conversion on the way in, nothing (un)premultiplied."""
    pixels = np.asarray(pixels, dtype=np.float32)
    if pixels.ndim != 3 or pixels.shape[2] not in (3, 4):
        raise ValueError(f"texture must be [h, w, 3 or 4], got {pixels.shape}")
    height, width = pixels.shape[:2]
    rgba = np.ones((height, width, 4), dtype=np.float32)
    rgba[..., :3] = pixels[..., :3]
    image = bpy.data.images.new(name, width=width, height=height, alpha=True, float_buffer=True)
    image.colorspace_settings.name = "Non-Color"
    image.alpha_mode = "STRAIGHT"
    image.pixels.foreach_set(rgba[::-1].ravel())  # Blender stores the bottom row first
    image.update()
    return image


def _emitting_material(bpy, name):
    """(material, nodes, links): a new material with an empty node tree."""
    material = bpy.data.materials.new(name)
    # Blender 5.0 gives every new material a node tree and deprecates use_nodes.
    if material.node_tree is None:
        material.use_nodes = True
    material.node_tree.nodes.clear()
    return material, material.node_tree.nodes, material.node_tree.links


def _image_node(nodes, image, extension):
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.interpolation = "Linear"
    tex.extension = EXTENSIONS[extension]
    return tex


def _build_material(bpy, texture, extension):
    # Only the colour is used (emission ignores alpha).
    material, nodes, links = _emitting_material(bpy, "reference")
    tex = _image_node(nodes, _data_image(bpy, "reference_texture", texture), extension)
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    output = nodes.new("ShaderNodeOutputMaterial")
    output.target = "ALL"
    links.new(tex.outputs["Color"], emission.inputs["Color"])
    links.new(emission.outputs["Emission"], output.inputs["Surface"])
    return material


def _setup_scene(bpy, scene, resolution, samples, pixel_filter, threads):
    render = scene.render
    render.engine = "CYCLES"
    render.resolution_x = render.resolution_y = resolution
    render.resolution_percentage = 100
    render.pixel_aspect_x = render.pixel_aspect_y = 1.0
    render.film_transparent = True
    render.use_compositing = False
    render.use_sequencer = False
    render.dither_intensity = 0.0
    render.use_persistent_data = False
    if threads is None:
        render.threads_mode = "AUTO"
    else:
        render.threads_mode = "FIXED"
        render.threads = threads

    view = scene.view_settings
    scene.display_settings.display_device = "sRGB"
    view.view_transform = "Standard"
    view.look = "None"
    view.exposure = 0.0
    view.gamma = 1.0
    view.use_curve_mapping = False

    cycles = scene.cycles
    cycles.device = "CPU"
    cycles.samples = samples
    cycles.use_adaptive_sampling = False
    cycles.use_denoising = False
    cycles.seed = 0
    cycles.use_animated_seed = False
    if pixel_filter == "point":
        cycles.pixel_filter_type = "BLACKMAN_HARRIS"
        cycles.filter_width = 0.01  # the minimum Blender allows
    else:
        cycles.pixel_filter_type = "BOX"  # always 1 px wide
        cycles.filter_width = 1.0
    cycles.max_bounces = 0
    cycles.diffuse_bounces = cycles.glossy_bounces = cycles.transmission_bounces = 0
    cycles.volume_bounces = cycles.transparent_max_bounces = 0
    cycles.caustics_reflective = cycles.caustics_refractive = False
    cycles.sample_clamp_direct = cycles.sample_clamp_indirect = 0.0
    cycles.use_auto_tile = False

    settings = render.image_settings
    settings.file_format = "OPEN_EXR"
    settings.color_mode = "RGBA"
    settings.color_depth = "32"
    settings.exr_codec = "NONE"


def render_cycles(
    vertices,
    faces,
    uvs,
    uv_faces,
    texture,
    *,
    eye,
    target,
    fov_deg: float,
    resolution: int = 256,
    samples: int = 1,
    up=(0.0, 0.0, 1.0),
    extension: str = "wrap",
    pixel_filter: str = "point",
    threads: int | None = None,
) -> np.ndarray:
    """Render a textured mesh with Cycles (CPU); returns RGBA [H, W, 4] float32, row 0 at top.

    ``vertices`` [V, 3], ``faces`` [F, 3] (indices into vertices), ``uvs`` [T, 2], ``uv_faces``
    [F, 3] (indices into uvs, per face corner), ``texture`` [h, w, 3 or 4] in [0, 1] with row 0
    at the top (alpha is ignored). The camera is perspective with vertical (= horizontal: the
    image is square) field of view ``fov_deg``, at ``eye`` looking at ``target``, its image up
    towards ``up``. ``extension`` is the texture's wrap mode: 'wrap' (Blender's REPEAT) or
    'clamp' (EXTEND). With the default ``samples=1`` every pixel is sampled at its centre only;
    more samples land near the centre (``pixel_filter='point'``) or uniformly over the pixel
    (``'box'``: alpha then approaches the area coverage).

    RGB is Cycles' linear render result, premultiplied by alpha (equal to the texture value
    where alpha is 1); alpha is the silhouette. This resets the bpy session to an empty
    factory scene first.
    """
    import bpy

    if extension not in EXTENSIONS:
        raise ValueError(f"extension must be one of {sorted(EXTENSIONS)}, got {extension!r}")
    if pixel_filter not in ("point", "box"):
        raise ValueError(f"pixel_filter must be 'point' or 'box', got {pixel_filter!r}")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    mesh = _build_mesh(bpy, vertices, faces, uvs, uv_faces)
    mesh.materials.append(_build_material(bpy, texture, extension))
    return _render(bpy, mesh, eye, target, fov_deg, resolution, samples, up, pixel_filter, threads)


def render_cycles_normals(
    vertices, faces, uvs, uv_faces, normal_map, *, eye, target, fov_deg: float,
    resolution: int = 256, up=(0.0, 0.0, 1.0),
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Cycles' shading normals of a smooth-shaded mesh after Blender's Normal Map node.

    The material feeds a tangent-space normal map ``normal_map`` [h, w, 3] (stored as
    (n + 1) / 2, row 0 at the top; a Non-Color float image, linear filtering, repeat) through
    a Normal Map node (tangent space, the mesh's UV map, strength 1), and emits the world
    normal it outputs as ``n / 2 + 1 / 2``; one sample at each pixel centre.

    Returns:
        (normals [H, W, 3] float32 world space, row 0 at the top; covered [H, W] bool).
    """
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    mesh = _build_mesh(bpy, vertices, faces, uvs, uv_faces)
    mesh.shade_smooth()
    mesh.materials.append(_normal_pass_material(bpy, normal_map))
    rgba = _render(bpy, mesh, eye, target, fov_deg, resolution, 1, up, "point", None)
    covered = rgba[..., 3] > 0.5
    normals = 2.0 * rgba[..., :3] / np.maximum(rgba[..., 3:], 1e-6) - 1.0
    return np.where(covered[..., None], normals, 0.0).astype(np.float32), covered


def _normal_pass_material(bpy, normal_map):
    material, nodes, links = _emitting_material(bpy, "normal_pass")
    tex = _image_node(nodes, _data_image(bpy, "normal_map", normal_map), "wrap")
    normal = nodes.new("ShaderNodeNormalMap")
    normal.space = "TANGENT"
    normal.uv_map = "UVMap"
    normal.inputs["Strength"].default_value = 1.0
    encode = nodes.new("ShaderNodeVectorMath")
    encode.operation = "MULTIPLY_ADD"
    encode.inputs[1].default_value = (0.5, 0.5, 0.5)
    encode.inputs[2].default_value = (0.5, 0.5, 0.5)
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = 1.0
    output = nodes.new("ShaderNodeOutputMaterial")
    output.target = "ALL"
    links.new(tex.outputs["Color"], normal.inputs["Color"])
    links.new(normal.outputs["Normal"], encode.inputs[0])
    links.new(encode.outputs["Vector"], emission.inputs["Color"])
    links.new(emission.outputs["Emission"], output.inputs["Surface"])
    return material


def _render(bpy, mesh, eye, target, fov_deg, resolution, samples, up, pixel_filter, threads):
    """Render ``mesh`` (with its material) in the current, empty scene; RGBA, row 0 at top."""
    from mathutils import Matrix

    scene = bpy.context.scene
    _setup_scene(bpy, scene, resolution, samples, pixel_filter, threads)
    obj = bpy.data.objects.new("reference", mesh)
    scene.collection.objects.link(obj)

    camera_data = bpy.data.cameras.new("reference_camera")
    camera_data.type = "PERSP"
    camera_data.sensor_fit = "AUTO"
    camera_data.angle = math.radians(fov_deg)
    camera_data.shift_x = camera_data.shift_y = 0.0
    camera_data.clip_start = 1e-3
    camera_data.clip_end = 1e4
    camera = bpy.data.objects.new("reference_camera", camera_data)
    world = np.eye(4)
    world[:3, :3] = look_at_rotation(eye, target, up)
    world[:3, 3] = np.asarray(eye, dtype=np.float64)
    camera.matrix_world = Matrix(world.tolist())
    scene.collection.objects.link(camera)
    scene.camera = camera

    with tempfile.TemporaryDirectory(prefix="clipmesh_cycles_") as tmp:
        path = Path(tmp) / "render.exr"
        scene.render.filepath = str(path)
        bpy.ops.render.render(write_still=True)
        result = bpy.data.images.load(str(path), check_existing=False)
        try:
            width, height = result.size
            pixels = np.empty(width * height * 4, dtype=np.float32)
            result.pixels.foreach_get(pixels)
        finally:
            bpy.data.images.remove(result)
    return np.ascontiguousarray(pixels.reshape(height, width, 4)[::-1])


def blender_tangent_space(vertices, faces, uvs, uv_faces) -> dict[str, np.ndarray]:
    """Blender's own tangent space of a smooth-shaded triangle mesh: ``Mesh.calc_tangents()``
    (MikkTSpace) and its vertex normals, through the bpy module.

    Returns ``tangent`` [F*3,3] and ``sign`` [F*3] (the bitangent sign) per face corner in
    face order (corner 3 f + k is corner k of face f), ``normal`` [F*3,3] the corner normals
    the tangents were made with, and ``vertex_normal`` [V,3]. The mesh is removed afterwards.
    """
    import bpy

    mesh = _build_mesh(bpy, vertices, faces, uvs, uv_faces)
    try:
        mesh.shade_smooth()
        mesh.calc_tangents(uvmap="UVMap")
        n_loops, n_verts = len(mesh.loops), len(mesh.vertices)
        out = {
            "tangent": np.empty(3 * n_loops, np.float32),
            "sign": np.empty(n_loops, np.float32),
            "normal": np.empty(3 * n_loops, np.float32),
            "vertex_normal": np.empty(3 * n_verts, np.float32),
        }
        mesh.loops.foreach_get("tangent", out["tangent"])
        mesh.loops.foreach_get("bitangent_sign", out["sign"])
        mesh.loops.foreach_get("normal", out["normal"])
        mesh.vertex_normals.foreach_get("vector", out["vertex_normal"])
    finally:
        bpy.data.meshes.remove(mesh)
    for key in ("tangent", "normal", "vertex_normal"):
        out[key] = out[key].reshape(-1, 3)
    return out
